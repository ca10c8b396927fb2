//! `qqslam track-check MAP DATASET`: how precisely the tracker finds a frame's
//! pose on a fixed map. Each checked frame is tracked twice on the map in
//! `map.qqm`: once from its ground-truth pose (where the loss minimum lies
//! relative to the truth: the tracker's bias on this map) and once from the
//! ground truth moved by a fixed offset in a random direction (whether the
//! configured iterations pull it back). On a map reconstructed with
//! ground-truth poses this separates tracking error from map drift in SLAM.

use crate::app::cli::ConfigSource;
use crate::dataset;
use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use crate::io::Overwrite;
use anyhow::{bail, Context, Result};
use qqslam_core::camera::Pose;
use qqslam_core::glam::Vec3;
use qqslam_core::persist;
use qqslam_core::render::LossNormalizers;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{sample_batch, Ray, SceneModel};
use qqslam_core::slam::{
    recast_rays, sample_frame_rays, GradientRequest, PoseGroups, RayEvaluator, Tracker,
};
use qqslam_core::Arena;
use std::path::PathBuf;

/// `qqslam track-check` arguments.
#[derive(Debug, clap::Args)]
pub struct TrackCheckArgs {
    /// Serialised map (`map.qqm` of a `qqslam reconstruct` or `run`).
    pub map: PathBuf,
    /// The dataset the map was trained on (ground-truth poses).
    pub dataset: PathBuf,
    /// Frames checked (evenly spaced over the sequence).
    #[arg(long, default_value_t = 24)]
    pub frames: usize,
    /// Check only frames among the first n of the sequence (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_frames: usize,
    /// Translation offset of the perturbed start, centimetres.
    #[arg(long, default_value_t = 1.0)]
    pub offset_cm: f32,
    /// Rotation offset of the perturbed start, degrees.
    #[arg(long, default_value_t = 0.5)]
    pub offset_deg: f32,
    /// Tracking iterations (default: the configuration's).
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Seed of the offsets and the tracker's rays.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Instead of tracking, compare the analytic pose gradient with central
    /// differences of the loss (same rays) at the offset pose of each frame.
    #[arg(long)]
    pub gradient_check: bool,
    /// Write the tracked poses (from the offset start) here, TUM format, one per
    /// checked frame; `qqslam eval --dataset D --est FILE --no-align` then gives
    /// their errors. An existing file is left alone (error) unless `--force`.
    #[arg(long)]
    pub poses_out: Option<PathBuf>,
    /// Overwrite an existing `--poses-out` file.
    #[arg(long)]
    pub force: bool,
    /// Preset, file and overrides for the tracking settings and dataset options
    /// (the preset defaults to the dataset's layout).
    #[command(flatten)]
    pub source: ConfigSource,
}

/// How a map and a frame at a pose disagree ([`map_mismatch`]).
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Mismatch {
    /// Most of the frame's depth points lie outside the map's bound: another
    /// scene, or a pose that is not in the map's frame.
    OutsideBound(String),
    /// The points are inside, but the map's surface is not where they are:
    /// another scene, or a part of it the map has not learnt (or forgot).
    OffSurface(String),
}

impl std::fmt::Display for Mismatch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::OutsideBound(s) | Self::OffSurface(s) => f.write_str(s),
        }
    }
}

/// Why the map seems not to be of this dataset, if it does not: the given
/// frames' depth points at the given poses should lie inside the map's
/// bound and near its surface (where a map of this scene has |SDF| well under
/// one truncation).
pub(crate) fn map_mismatch(
    model: &SceneModel<'_>,
    ds: &dyn dataset::Dataset,
    frames: &[(usize, Pose)],
    threads: usize,
) -> Result<Option<Mismatch>> {
    const PER_FRAME: usize = 256;
    let k = ds.intrinsics();
    let b = model.config().query.bound;
    let inside = |p: Vec3| (0..3).all(|d| p[d] > b.min[d] && p[d] < b.max[d]);
    let (mut total, mut points) = (0usize, Vec::new());
    for &(i, pose) in frames {
        let f = ds.frame(i)?;
        let valid: Vec<usize> = (0..f.depth.len())
            .filter(|&j| f.depth[j].is_finite() && f.depth[j] > 0.0)
            .collect();
        for &j in valid.iter().step_by(valid.len().div_ceil(PER_FRAME).max(1)) {
            let (u, v) = ((j as u32 % f.width) as f32, (j as u32 / f.width) as f32);
            let p = pose.transform_point(k.unproject(u, v, f.depth[j]));
            total += 1;
            if inside(p) {
                points.push(p);
            }
        }
    }
    if total == 0 {
        return Ok(None);
    }
    let share = points.len() as f64 / total as f64;
    if share < 0.5 {
        return Ok(Some(Mismatch::OutsideBound(format!(
            "only {:.0}% of the depth points lie inside its bound {:?}..{:?}",
            100.0 * share,
            b.min,
            b.max
        ))));
    }
    let mut sdf = vec![0.0f32; points.len()];
    crate::engine::extract::QueryWorkers::new(model.config(), threads)?
        .query(model, &points, &mut sdf, None)?;
    let mut sdf_abs: Vec<f32> = sdf.iter().map(|s| s.abs()).collect();
    sdf_abs.sort_by(f32::total_cmp);
    let median = sdf_abs[sdf_abs.len() / 2];
    // The surface of this scene sits at |SDF| ~ 0; a map of another scene
    // gives values of the order of a truncation or more.
    // NaN (a diverged map) counts as a mismatch.
    Ok((median.is_nan() || median >= 0.5).then(|| {
        Mismatch::OffSurface(format!("the median |SDF| at the depth points is {median:.2} truncations (a map of this scene: near 0)"))
    }))
}

/// Translation (m) and rotation (degrees) between two poses.
fn pose_error(a: &Pose, b: &Pose) -> (f32, f32) {
    let t = (a.translation - b.translation).length();
    (t, a.rotation_angle_to(b).to_degrees())
}

/// A unit vector in a random direction.
fn random_unit(rng: &mut SplitMix64) -> Vec3 {
    loop {
        let v = Vec3::new(
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
            rng.uniform(-1.0, 1.0),
        );
        let n = v.length();
        if n > 0.1 && n <= 1.0 {
            return v / n;
        }
    }
}

fn mean(v: &[f32]) -> f32 {
    v.iter().sum::<f32>() / v.len().max(1) as f32
}

/// Loss and pose gradient (rotation about the camera centre) of `rays` cast
/// from `base`, seen from `pose`.
fn loss_at(
    model: &SceneModel<'_>,
    base: &Pose,
    cast: &[Ray],
    z: &[f32],
    norm: &LossNormalizers,
    pose: &Pose,
    eval: &mut ThreadedEvaluator<'_>,
) -> Result<(f64, [f32; 6])> {
    let mut rays = cast.to_vec();
    recast_rays(cast, base, pose, &mut rays);
    let mut g = [[0.0f32; 6]; 1];
    let centres = [pose.translation];
    let terms = eval.evaluate(
        model,
        &rays,
        z,
        norm,
        GradientRequest::Pose(PoseGroups {
            groups: None,
            centres: &centres,
            grads: &mut g,
        }),
    )?;
    Ok((terms.total(&model.config().loss), g[0]))
}

/// Prints the analytic pose gradient at `pose` next to central differences.
#[allow(clippy::too_many_arguments)]
fn gradient_check(
    model: &SceneModel<'_>,
    view: &qqslam_core::camera::FrameView<'_>,
    k: &qqslam_core::camera::Intrinsics,
    pose: &Pose,
    tracking: &qqslam_core::slam::TrackingConfig,
    seed: u64,
    eval: &mut ThreadedEvaluator<'_>,
) -> Result<()> {
    let mut rng = SplitMix64::new(seed);
    let mut cast = vec![Ray::default(); tracking.rays];
    let observed = tracking.observed_only.then(|| model.tsdf());
    sample_frame_rays(
        view,
        k,
        pose,
        tracking.border,
        observed,
        &mut rng,
        &mut cast,
    );
    let mut z = vec![0.0f32; cast.len() * model.config().sampling.per_ray()];
    let norm = sample_batch(model.config(), &cast, &mut z, &mut rng)?;
    let (l0, g) = loss_at(model, pose, &cast, &z, &norm, pose, eval)?;
    println!("  loss {l0:.6}; axis: analytic | central differences at 0.5, 2, 5 mm (mrad)");
    for axis in 0..6 {
        let mut fd = [0.0f64; 3];
        for (f, h) in fd.iter_mut().zip([5e-4f32, 2e-3, 5e-3]) {
            let step = |sign: f32| {
                let mut xi = [0.0f32; 6];
                xi[axis] = sign * h;
                let d = Pose::exp([0.0, 0.0, 0.0, xi[3], xi[4], xi[5]]).rotation;
                Pose {
                    rotation: d * pose.rotation,
                    translation: pose.translation + Vec3::new(xi[0], xi[1], xi[2]),
                }
            };
            let (lp, _) = loss_at(model, pose, &cast, &z, &norm, &step(1.0), eval)?;
            let (lm, _) = loss_at(model, pose, &cast, &z, &norm, &step(-1.0), eval)?;
            *f = (lp - lm) / (2.0 * f64::from(h));
        }
        println!(
            "  {} {:+.4} | {:+.4} {:+.4} {:+.4}",
            ["tx", "ty", "tz", "rx", "ry", "rz"][axis],
            g[axis],
            fd[0],
            fd[1],
            fd[2]
        );
    }
    Ok(())
}

/// Mean errors over the checked frames (centimetres, degrees).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackCheckReport {
    /// Frames checked.
    pub frames: usize,
    /// Where tracking that starts at the ground truth ends: translation.
    pub from_gt_cm: f32,
    /// ... and rotation.
    pub from_gt_deg: f32,
    /// Where tracking that starts at the offset pose ends: translation.
    pub from_offset_cm: f32,
    /// ... and rotation.
    pub from_offset_deg: f32,
    /// Share of frames whose best loss from the offset start stayed above the
    /// loss at the ground truth (the optimiser, not the map, fell short).
    pub offset_above_gt_loss: f32,
}

/// `qqslam track-check`: prints a row per frame and the means.
pub fn run(a: &TrackCheckArgs) -> Result<()> {
    check(a, true).map(|_| ())
}

/// Tracks the frames (see the module docs); prints a row per frame when `verbose`.
pub fn check(a: &TrackCheckArgs, verbose: bool) -> Result<TrackCheckReport> {
    let max = qqslam_core::slam::MAX_TRACKING_ITERATIONS;
    if let Some(i) = a.iterations.filter(|i| !(1..=max).contains(i)) {
        bail!("--iterations {i}: out of range (allowed: 1..={max})");
    }
    // Refused before any work, not after it.
    if let Some(p) = &a.poses_out {
        crate::io::check_writable(p, Overwrite(a.force))?;
    }
    let mut source = a.source.clone();
    if source.preset.is_none() && source.config.is_none() {
        source.preset = Some(crate::app::commands::default_preset(&a.dataset, None)?.to_string());
    }
    let cfg = source.resolve()?;
    let ds = dataset::open(&a.dataset, cfg.load_options())?;
    let last = if a.max_frames == 0 {
        ds.len()
    } else {
        a.max_frames.min(ds.len())
    };
    let frames: Vec<usize> = (0..last).filter(|&i| ds.gt_pose(i).is_some()).collect();
    if a.frames == 0 {
        bail!("--frames must be at least 1");
    }
    if frames.is_empty() {
        bail!(
            "{}: this {} dataset has no ground-truth poses{}, which track-check starts from",
            a.dataset.display(),
            ds.format(),
            if last < ds.len() {
                format!(" in its first {last} frames")
            } else {
                String::new()
            }
        );
    }
    // The map is read once the dataset is known to have what the check needs.
    let bytes = std::fs::read(&a.map).with_context(|| format!("reading {}", a.map.display()))?;
    let scene =
        persist::read_config(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    let mut mmem = crate::engine::memory::arena_buffer(SceneModel::plan(&scene)?.bytes());
    let mut model = SceneModel::new(scene, &mut Arena::new(&mut mmem))?;
    persist::restore(&bytes, &mut model)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;

    let step = frames.len().div_ceil(a.frames).max(1);
    let checked: Vec<usize> = frames.iter().copied().step_by(step).collect();
    let at_gt = checked
        .iter()
        .map(|&i| Ok((i, ds.gt_pose(i).context("ground-truth pose")?)))
        .collect::<Result<Vec<_>>>()?;
    if let Some(why) = map_mismatch(&model, ds.as_ref(), &at_gt, a.threads.max(1))? {
        eprintln!(
            "warning: {} does not look like a map of {}: {why}; the figures below mean little",
            a.map.display(),
            a.dataset.display()
        );
    }

    let mut tracking = crate::config::slam::slam_config(&cfg, scene.query.bound)?.tracking;
    if let Some(i) = a.iterations {
        tracking.iterations = i;
        tracking.warmup_iterations = tracking.warmup_iterations.max(i);
    }
    let k = ds.intrinsics();
    let mut tmem = crate::engine::memory::arena_buffer(Tracker::plan(&tracking, &scene).bytes());
    let mut tracker = Tracker::new(tracking, &scene, &mut Arena::new(&mut tmem))?;
    let mut workers = (0..a.threads.max(1))
        .map(|_| WorkerMemory::new(&scene))
        .collect::<Result<Vec<_>, _>>()?;
    let mut eval = ThreadedEvaluator::new(&scene, &mut workers)?;
    let mut rng = SplitMix64::new(a.seed ^ 0x7AC4);

    if verbose {
        println!(
            "{} iterations, {} rays; offset {:.2} cm / {:.2} deg",
            tracking.iterations, tracking.rays, a.offset_cm, a.offset_deg
        );
        println!("frame   from GT: cm    deg | offset start -> final: cm    deg | loss at GT, best from GT, best from offset");
    }
    let mut tracked = Trajectory { poses: vec![] };
    let (mut gt_t, mut gt_r, mut off_t, mut off_r) = (vec![], vec![], vec![], vec![]);
    let mut losses = vec![];
    for &i in &checked {
        let gt = ds.gt_pose(i).context("ground-truth pose")?;
        let frame = ds.frame(i)?;
        let view = frame
            .view()
            .map_err(|e| anyhow::anyhow!("frame {i}: {e}"))?;
        // Both runs draw the same pixels and samples, so their losses compare.
        let frame_seed = a.seed ^ (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut ray_rng = SplitMix64::new(frame_seed);
        let from_gt = tracker.track(&model, &view, &k, gt, &mut ray_rng, &mut eval)?;
        let (t0, r0) = pose_error(&gt, &from_gt.pose);
        let dt = random_unit(&mut rng) * (a.offset_cm / 100.0);
        let dr = random_unit(&mut rng) * a.offset_deg.to_radians();
        let moved = Pose {
            rotation: Pose::exp([0.0, 0.0, 0.0, dr.x, dr.y, dr.z]).rotation * gt.rotation,
            translation: gt.translation + dt,
        };
        if a.gradient_check {
            gradient_check(&model, &view, &k, &moved, &tracking, frame_seed, &mut eval)?;
            gt_t.push(t0 * 100.0);
            gt_r.push(r0);
            continue;
        }
        let mut ray_rng = SplitMix64::new(frame_seed);
        let from_off = tracker.track(&model, &view, &k, moved, &mut ray_rng, &mut eval)?;
        losses.push((
            from_gt.losses[0],
            from_gt.best_loss as f32,
            from_off.best_loss as f32,
        ));
        let (t1, r1) = pose_error(&gt, &from_off.pose);
        tracked
            .poses
            .push(StampedPose::from_pose(ds.timestamp(i), &from_off.pose));
        let l = losses.last().copied().unwrap_or_default();
        if verbose {
            println!(
                "{i:5}   {:6.2} {:6.3}     | {:5.2} {:5.3} -> {:6.2} {:6.3} | {:.5} {:.5} {:.5}",
                t0 * 100.0,
                r0,
                a.offset_cm,
                a.offset_deg,
                t1 * 100.0,
                r1,
                l.0,
                l.1,
                l.2
            );
        }
        gt_t.push(t0 * 100.0);
        gt_r.push(r0);
        off_t.push(t1 * 100.0);
        off_r.push(r1);
    }
    if let Some(p) = &a.poses_out {
        tracked.write_tum(p, Overwrite(a.force))?;
    }
    let report = TrackCheckReport {
        frames: gt_t.len(),
        from_gt_cm: mean(&gt_t),
        from_gt_deg: mean(&gt_r),
        from_offset_cm: mean(&off_t),
        from_offset_deg: mean(&off_r),
        offset_above_gt_loss: losses.iter().filter(|l| l.2 > l.0).count() as f32
            / losses.len().max(1) as f32,
    };
    if verbose {
        println!(
            "mean    {:6.2} {:6.3}     |              {:6.2} {:6.3} | best from offset above the loss at GT in {:.0}% of frames",
            report.from_gt_cm,
            report.from_gt_deg,
            report.from_offset_cm,
            report.from_offset_deg,
            100.0 * report.offset_above_gt_loss
        );
    }
    Ok(report)
}
