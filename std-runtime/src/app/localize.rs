//! `qqslam localize MAP DATASET`: tracking only, against a map made elsewhere.
//! The frames are tracked by the core's [`Localizer`] in an arena of exactly
//! [`Localizer::plan`] bytes, the memory a device running the same
//! configuration needs; the map is never changed (no mapping, no fusion).
//! Writes the tracked trajectory and a JSON summary (memory, ATE, time).

use crate::app::cli::ConfigSource;
use crate::app::track_check::Mismatch;
use crate::dataset;
use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::eval::ate::{ate, AteResult, EVO_MAX_DT};
use crate::io::{check_writable, write_bytes, Overwrite};
use anyhow::{bail, Context, Result};
use qqslam_core::persist;
use qqslam_core::slam::Localizer;
use qqslam_core::Arena;
use serde::Serialize;
use std::path::PathBuf;
use std::time::Instant;

/// `qqslam localize` arguments.
#[derive(Debug, clap::Args)]
pub struct LocalizeArgs {
    /// Serialised map (`map.qqm` of a `qqslam run` or `reconstruct`).
    pub map: PathBuf,
    /// The frames to track (any layout `qqslam run` reads).
    pub dataset: PathBuf,
    /// Output folder: `trajectory.txt` (TUM) and `localize.json`.
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Overwrite the outputs of an earlier localisation in `--out`.
    #[arg(long)]
    pub force: bool,
    /// The first frame's camera pose in the map's frame, "tx ty tz qx qy qz qw"
    /// (default: the frame's ground-truth pose).
    #[arg(long, value_name = "POSE")]
    pub first_pose: Option<String>,
    /// Use every n-th frame (overrides `dataset.stride`).
    #[arg(long, value_parser = crate::app::cli::frame_stride)]
    pub stride: Option<usize>,
    /// Track at most this many frames (overrides `dataset.max_frames`).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Preset, file and overrides for the tracking settings and dataset options
    /// (the preset defaults to the dataset's layout); the map's own scene
    /// configuration (grid, networks, bound) always wins.
    #[command(flatten)]
    pub source: ConfigSource,
}

/// What `qqslam localize` measured (`localize.json`).
#[derive(Clone, Debug, Serialize)]
pub struct LocalizeReport {
    /// Frames tracked after the first (given) one.
    pub frames: usize,
    /// Arena bytes of the localizer (model, tracker, evaluator scratch).
    pub arena_bytes: usize,
    /// Bytes of the map file.
    pub map_bytes: usize,
    /// Tracking iterations per frame.
    pub iterations: usize,
    /// Rays per tracking iteration.
    pub rays: usize,
    /// Frames whose tracking diverged and fell back to the motion model's guess.
    pub fallbacks: usize,
    /// Seconds of tracking (the frame loop without image loading).
    pub tracking_seconds: f64,
    /// Frames per second of tracking.
    pub fps: f64,
    /// ATE after a rigid alignment (evo's `-a`); with ground truth.
    pub ate: Option<AteResult>,
    /// Translational RMSE in the map's frame, no alignment, metres: how far
    /// the device is from where it is, as the map places it.
    pub unaligned_rmse: Option<f64>,
    /// Why the map's surface did not fit the first frame at the first pose,
    /// when it did not (tracking went ahead).
    pub map_warning: Option<String>,
}

const OUTPUTS: [&str; 2] = ["trajectory.txt", "localize.json"];

/// Runs `qqslam localize`; prints the summary.
pub fn run(a: &LocalizeArgs, quiet: bool) -> Result<LocalizeReport> {
    let mut source = a.source.clone();
    if source.preset.is_none() && source.config.is_none() {
        source.preset = Some(crate::app::commands::default_preset(&a.dataset, None)?.to_string());
    }
    let mut cfg = source.resolve()?;
    if let Some(s) = a.stride {
        cfg.dataset.stride = s;
    }
    if let Some(m) = a.max_frames {
        cfg.dataset.max_frames = m;
    }
    cfg.validate(std::path::Path::new("<command line>"))?;
    let out = a.out.clone().unwrap_or_else(|| {
        let name = a
            .dataset
            .file_name()
            .map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
        PathBuf::from("out").join(format!("localize-{name}"))
    });
    let overwrite = Overwrite(a.force);
    for name in OUTPUTS {
        check_writable(&out.join(name), overwrite)?;
    }
    let ds = dataset::open(&a.dataset, cfg.load_options())?;
    let indices = crate::engine::pipeline::frame_indices(&cfg, ds.as_ref());
    if indices.len() < 2 {
        bail!(
            "{}: {} frame(s) to localize; needs at least 2 (the first one's pose is given)",
            a.dataset.display(),
            indices.len()
        );
    }
    let first_pose = match &a.first_pose {
        Some(text) => crate::dataset::trajectory::parse_pose_arg(text)
            .context("--first-pose")?
            .to_pose(),
        None => ds.gt_pose(indices[0]).with_context(|| {
            format!(
                "{}: frame {} has no ground-truth pose; give the first pose in the map's frame with --first-pose",
                a.dataset.display(),
                indices[0]
            )
        })?,
    };

    let bytes = std::fs::read(&a.map).with_context(|| format!("reading {}", a.map.display()))?;
    let scene =
        persist::read_config(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    let mut slam = crate::config::slam::slam_config(&cfg, scene.query.bound)?;
    slam.scene = scene;
    let plan = Localizer::plan(&slam).map_err(|e| {
        anyhow::anyhow!(
            "{}: the map's configuration with these tracking settings: {e}",
            a.map.display()
        )
    })?;
    let mut mem = crate::engine::memory::arena_buffer(plan.bytes());
    let mut arena = Arena::new(&mut mem);
    let mut loc = Localizer::new(slam, &mut arena)?;
    loc.load_map(&bytes)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    loc.start(first_pose)?;
    // A first pose outside the map is refused; a map whose surface is off
    // there (another scene, or a part it forgot) is tracked with a warning.
    let first = [(indices[0], first_pose)];
    let map_warning =
        match crate::app::track_check::map_mismatch(loc.model(), ds.as_ref(), &first, 2)? {
            Some(Mismatch::OutsideBound(why)) => bail!(
                "{} does not look like a map of {} at the first pose: {why} (check --first-pose and the map)",
                a.map.display(),
                a.dataset.display()
            ),
            Some(Mismatch::OffSurface(why)) => {
                eprintln!(
                    "warning: {} does not fit {} at the first pose: {why}; tracking may fail",
                    a.map.display(),
                    a.dataset.display()
                );
                Some(why)
            }
            None => None,
        };

    let k = ds.intrinsics();
    let mut est = Trajectory {
        poses: vec![StampedPose::from_pose(
            ds.timestamp(indices[0]),
            &first_pose,
        )],
    };
    let mut gt = Trajectory { poses: vec![] };
    if let Some(p) = ds.gt_pose(indices[0]) {
        gt.poses
            .push(StampedPose::from_pose(ds.timestamp(indices[0]), &p));
    }
    let bar = crate::report::progress::progress_bar((indices.len() - 1) as u64, "localize", quiet);
    let (mut seconds, mut fallbacks) = (0.0f64, 0usize);
    let mut previous = ds.timestamp(indices[0]);
    for &i in &indices[1..] {
        let frame = ds.frame(i)?;
        let view = frame
            .view()
            .map_err(|e| anyhow::anyhow!("{}: frame {i}: {e}", a.dataset.display()))?;
        loc.set_frame_interval((frame.timestamp - previous) as f32);
        previous = frame.timestamp;
        let t0 = Instant::now();
        let t = loc
            .track(&view, &k)
            .map_err(|e| anyhow::anyhow!("{}: frame {i}: {e}", a.dataset.display()))?;
        seconds += t0.elapsed().as_secs_f64();
        fallbacks += usize::from(t.fell_back);
        est.poses
            .push(StampedPose::from_pose(frame.timestamp, &t.pose));
        if let Some(p) = frame.gt_pose {
            gt.poses.push(StampedPose::from_pose(frame.timestamp, &p));
        }
        bar.inc(1);
    }
    bar.finish_and_clear();

    let with_gt = gt.poses.len() >= 3;
    let ate_aligned = with_gt
        .then(|| ate(&gt, &est, EVO_MAX_DT, true))
        .transpose()?;
    let unaligned = with_gt
        .then(|| ate(&gt, &est, EVO_MAX_DT, false))
        .transpose()?;
    let frames = indices.len() - 1;
    let report = LocalizeReport {
        frames,
        arena_bytes: plan.bytes(),
        map_bytes: bytes.len(),
        iterations: slam.tracking.iterations,
        rays: slam.tracking.rays,
        fallbacks,
        tracking_seconds: seconds,
        fps: frames as f64 / seconds.max(1e-9),
        ate: ate_aligned,
        unaligned_rmse: unaligned.map(|u| u.rmse),
        map_warning,
    };
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    est.write_tum(&out.join("trajectory.txt"), overwrite)?;
    write_bytes(
        &out.join("localize.json"),
        overwrite,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;

    println!(
        "{frames} frames tracked on {} in {seconds:.1} s ({:.2} frames/s, one thread); localizer arena {} bytes ({:.1} KiB), map {} bytes",
        a.map.display(),
        report.fps,
        report.arena_bytes,
        report.arena_bytes as f64 / 1024.0,
        report.map_bytes
    );
    match (&report.ate, report.unaligned_rmse) {
        (Some(t), Some(u)) => println!(
            "  ATE RMSE {:.2} cm over {} poses (rigid alignment); {:.2} cm in the map's frame (no alignment)",
            t.rmse * 100.0,
            t.pairs,
            u * 100.0
        ),
        _ => println!(
            "  {}",
            crate::app::commands::no_ate_note(&a.dataset, gt.poses.len())
        ),
    }
    if fallbacks > 0 {
        println!("  {fallbacks} frames fell back to the constant-velocity pose");
    }
    println!("  outputs in {}", out.display());
    Ok(report)
}
