//! `qqslam run` (SLAM) and `qqslam reconstruct` (known poses): load a dataset,
//! drive the core's [`SlamSystem`] with a ray-parallel evaluator (or its two
//! halves on two threads, [`crate::engine::concurrent`]), and write the trajectory, mesh,
//! previews and metrics.

use crate::config::slam::slam_config;
use crate::config::{Config, Schedule};
use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::dataset::{Dataset, Frame};
use crate::engine::concurrent::{ConcurrentStats, TimedEvaluator};
use crate::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use crate::eval::ate::{ate, AteResult};
use crate::io::{write_bytes, Overwrite};
use crate::mesh::cull::{keep_faces, observed_streaming, CullParams, DepthRule};
use crate::mesh::marching_cubes::{marching_cubes_batched, McParams};
use crate::mesh::ply::{write_ply, PlyFormat};
use crate::mesh::Mesh;
use anyhow::{bail, Context, Result};
use glam::Vec3;
use qqslam_core::camera::{Intrinsics, Pose};
use qqslam_core::encoding::SceneBound;
use qqslam_core::scene::{ChunkScratch, Ray, SceneConfig, SceneModel};
use qqslam_core::slam::{FrameReport, KeyframeStore, Mapper, SlamConfig, SlamSystem};
use qqslam_core::tsdf::TsdfVolume;
use qqslam_core::Arena;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

/// Tracking (SLAM) or mapping with ground-truth poses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Mode {
    /// Track every frame and map (`qqslam run`).
    Slam,
    /// Ground-truth poses, mapping only (`qqslam reconstruct`).
    Reconstruct,
}

/// What a run needs besides the configuration.
#[derive(Clone, Debug)]
pub struct RunOptions {
    /// Output folder.
    pub out: PathBuf,
    /// Worker threads.
    pub threads: usize,
    /// Overwrite existing outputs.
    pub force: bool,
    /// No progress bar.
    pub quiet: bool,
    /// Skip mesh extraction.
    pub no_mesh: bool,
    /// Also write the unculled mesh as `mesh_raw.ply`.
    pub mesh_raw: bool,
    /// Do not write the trained map (`map.qqm`).
    pub no_map: bool,
    /// Start from the identity instead of the first ground-truth pose.
    pub identity_start: bool,
    /// SLAM only: the first frame's pose, instead of its ground truth (or the
    /// identity when the dataset has none); excludes `identity_start`.
    pub first_pose: Option<Pose>,
    /// Diagnostic (SLAM only): keyframes enter the map at their ground-truth
    /// poses, frames are still tracked (ray-parallel schedule); see
    /// [`SlamSystem::process_frame_known_keyframes`].
    pub gt_keyframes: bool,
}

/// One processed frame.
#[derive(Clone, Debug, Serialize)]
pub struct FrameRecord {
    /// Position in the dataset.
    pub dataset_index: usize,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Tracking iterations run (0 without tracking).
    pub iterations: usize,
    /// Iteration of the lowest loss.
    pub best_iteration: usize,
    /// First iteration with colour loss below the threshold.
    pub converged_at: Option<usize>,
    /// Tracking loss per iteration.
    pub losses: Vec<f32>,
    /// Colour loss per iteration.
    pub rgb_losses: Vec<f32>,
    /// Tracking diverged and the constant-velocity pose was used.
    pub fell_back: bool,
    /// This frame became a keyframe.
    pub keyframe: bool,
    /// The frame's depth image had no valid pixel.
    pub no_valid_depth: bool,
    /// Wall time of the frame, milliseconds.
    pub ms: f64,
    #[serde(skip)]
    reference: usize,
    /// Frame index of the keyframe in slot `reference` when this frame was
    /// tracked: a long run reuses the slots of retired keyframes, and then the
    /// slot holds another keyframe's pose.
    #[serde(skip)]
    reference_frame: Option<u32>,
    #[serde(skip)]
    relative: Pose,
    #[serde(skip)]
    pose_at_time: Pose,
    #[serde(skip)]
    gt: Option<Pose>,
}

impl FrameRecord {
    fn new(dataset_index: usize, frame: &Frame, report: &FrameReport, ms: f64) -> Self {
        let (iterations, best_iteration, converged_at, losses, rgb_losses) = match report.tracking {
            Some(t) => (
                t.iterations,
                t.best_iteration,
                t.converged_at,
                t.losses[..t.iterations].to_vec(),
                t.rgb_losses[..t.iterations].to_vec(),
            ),
            None => (0, 0, None, Vec::new(), Vec::new()),
        };
        Self {
            dataset_index,
            timestamp: frame.timestamp,
            iterations,
            best_iteration,
            converged_at,
            losses,
            rgb_losses,
            fell_back: report.fell_back,
            keyframe: report.keyframe.is_some(),
            no_valid_depth: !frame.has_valid_depth(),
            ms,
            reference: report.reference_keyframe,
            reference_frame: None,
            relative: report.relative,
            pose_at_time: report.pose,
            gt: frame.gt_pose,
        }
    }
}

/// Summary written to `metrics.json`.
#[derive(Clone, Debug, Serialize)]
pub struct RunSummary {
    /// SLAM or reconstruction.
    pub mode: Mode,
    /// Dataset folder.
    pub dataset: PathBuf,
    /// Frames processed.
    pub frames: usize,
    /// Threads used.
    pub threads: usize,
    /// How tracking and mapping shared the threads.
    pub schedule: Schedule,
    /// Where the time went under the concurrent schedule.
    pub concurrent: Option<ConcurrentStats>,
    /// Frames per second over the whole loop (loading overlapped).
    pub fps: f64,
    /// Seconds spent evaluating tracking batches.
    pub tracking_seconds: f64,
    /// Seconds spent evaluating mapping batches.
    pub mapping_seconds: f64,
    /// Seconds of the whole frame loop.
    pub loop_seconds: f64,
    /// Seconds from the start of the frame loop (before the first frame is
    /// decoded) until the second frame's pose: the first tracked frame of a
    /// SLAM run, or the second mapped frame of a reconstruction. `None` with
    /// fewer than two frames.
    pub first_tracked_seconds: Option<f64>,
    /// Tracking evaluations (iterations) run.
    pub tracking_evaluations: usize,
    /// Mapping evaluations (iterations) run.
    pub mapping_evaluations: usize,
    /// Processed frames with a ground-truth pose.
    pub ground_truth_poses: usize,
    /// ATE against the ground truth; `None` without ground truth (fewer than 3
    /// processed frames with a pose).
    pub ate: Option<AteResult>,
    /// Mean iteration at which the colour loss first fell below the threshold,
    /// over the frames that got there.
    pub mean_convergence_iteration: Option<f64>,
    /// Share of tracked frames that reached the threshold.
    pub converged_share: Option<f64>,
    /// Mean iteration (0-based) of each frame's lowest tracking loss.
    pub mean_best_iteration: Option<f64>,
    /// Mean iteration (0-based) at which a frame's tracking loss first covers
    /// 90% of its drop from the first loss to the lowest, over the tracked
    /// frames whose loss dropped at all (a convergence speed that needs no
    /// absolute threshold).
    pub mean_iteration_to_90_percent: Option<f64>,
    /// Mean over frames of (lowest / first) tracking loss.
    pub mean_loss_reduction: Option<f64>,
    /// Frames whose tracking diverged.
    pub fallbacks: usize,
    /// Dataset indices of the frames whose depth image had no valid pixel.
    pub frames_without_depth: Vec<usize>,
    /// Scene bound used.
    pub bound: [[f32; 3]; 2],
    /// Held-out (non-keyframe) views the depth L1 is measured at.
    pub depth_views: usize,
    /// Mean depth L1 (m) of volume-rendered depth at the held-out views against
    /// their depth images (near-surface samples placed with the observed depth, as
    /// in Co-SLAM's evaluation).
    pub depth_l1: Option<f64>,
    /// Distribution of the same errors.
    pub depth_errors: Option<DepthErrors>,
    /// Mean depth L1 (m) of the SDF network's first zero crossing along each ray
    /// (256 samples + interpolation, no depth guidance) at the same views, over the
    /// pixels where the ray crosses a surface.
    pub surface_depth_l1: Option<f64>,
    /// Distribution of the same errors.
    pub surface_depth_errors: Option<DepthErrors>,
    /// Share of valid-depth pixels whose ray crosses a surface.
    pub surface_hit_rate: Option<f64>,
    /// Mean depth L1 (m) of the extracted mesh, rasterised at the same held-out
    /// views (full resolution), over the valid-depth pixels the mesh covers
    /// (how NICE-SLAM and Co-SLAM measure depth L1: crisp silhouettes, no
    /// volume-rendering blur at depth discontinuities).
    pub mesh_depth_l1: Option<f64>,
    /// Distribution of the same errors.
    pub mesh_depth_errors: Option<DepthErrors>,
    /// Share of valid-depth pixels the mesh covers.
    pub mesh_depth_hit_rate: Option<f64>,
    /// Vertices / faces of `mesh.ply`.
    pub mesh: Option<(usize, usize)>,
    /// What culling `mesh.ply` to the observed surface kept.
    pub mesh_cull: Option<MeshCullStats>,
    /// Where the time after the frame loop went.
    pub output_seconds: OutputSeconds,
}

/// Wall time of each step after the frame loop, seconds.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct OutputSeconds {
    /// Trajectory, ATE and the three plots.
    pub trajectory_and_plots: f64,
    /// Depth L1 at the held-out views and their previews (decoding included).
    pub depth_evaluation: f64,
    /// Marching cubes of the SDF network (with its colours).
    pub mesh_extraction: f64,
    /// Culling the mesh to the measured surface (see [`MeshCullStats`]).
    pub mesh_cull: f64,
    /// Writing the mesh files, their two renderings and the mesh depth L1.
    pub mesh_write_and_render: f64,
    /// Writing `map.qqm`.
    pub map: f64,
    /// Everything from the end of the frame loop to `metrics.json`.
    pub total: f64,
}

/// What culling the mesh to the observed surface did (see [`cull_to_observed`]
/// and the `mesh.cull*` configuration keys).
#[derive(Clone, Copy, Debug, Serialize)]
pub struct MeshCullStats {
    /// Faces kept.
    pub faces_kept: usize,
    /// Faces of the unculled mesh.
    pub faces_total: usize,
    /// Surface area kept, square metres.
    pub area_kept_m2: f64,
    /// Surface area of the unculled mesh, square metres.
    pub area_total_m2: f64,
    /// Culling views (every `stride`-th processed frame).
    pub views: usize,
    /// Processed frames between two culling views.
    pub stride: usize,
    /// Largest vertex-to-measured-depth distance, metres.
    pub band: f32,
    /// The TSDF prior's observed region was required too.
    pub tsdf: bool,
    /// Wall time of the culling, including reading the views' depth images, seconds.
    pub seconds: f64,
}

/// The bound: from the configuration, or estimated from `first` seen from `pose`.
pub fn scene_bound(cfg: &Config, first: &Frame, k: &Intrinsics, pose: &Pose) -> Result<SceneBound> {
    if !cfg.bound.auto {
        return Ok(SceneBound::new(cfg.bound.min, cfg.bound.max));
    }
    let mut lo = pose.translation;
    let mut hi = pose.translation;
    let mut any = false;
    for v in (0..first.height).step_by(4) {
        for u in (0..first.width).step_by(4) {
            let d = first.depth[(v * first.width + u) as usize];
            if d.is_finite() && d > 0.0 && d <= cfg.rendering.far {
                let p = pose.transform_point(k.unproject(u as f32, v as f32, d));
                lo = lo.min(p);
                hi = hi.max(p);
                any = true;
            }
        }
    }
    if !any {
        bail!("cannot estimate the scene bound: the first frame has no valid depth (set bound.min/max)");
    }
    let m = Vec3::splat(cfg.bound.margin);
    Ok(SceneBound::new((lo - m).into(), (hi + m).into()))
}

/// Frames of `dataset` to process, honouring `dataset.stride` and `dataset.max_frames`.
pub fn frame_indices(cfg: &Config, dataset: &dyn Dataset) -> Vec<usize> {
    let stride = cfg.dataset.stride.max(1);
    let mut v: Vec<usize> = (0..dataset.len()).step_by(stride).collect();
    if cfg.dataset.max_frames > 0 {
        v.truncate(cfg.dataset.max_frames);
    }
    v
}

/// Runs the whole job and writes every output into `opts.out`.
pub fn run(cfg: &Config, dataset_path: &Path, mode: Mode, opts: &RunOptions) -> Result<RunSummary> {
    let dataset = crate::dataset::open(dataset_path, cfg.load_options())?;
    let indices = frame_indices(cfg, dataset.as_ref());
    if indices.is_empty() {
        bail!("{}: the dataset has no frames", dataset_path.display());
    }
    if opts.first_pose.is_some() && (opts.identity_start || mode != Mode::Slam || opts.gt_keyframes)
    {
        bail!("a given first pose is for SLAM only, without --identity-start or --gt-keyframes");
    }
    // Refused before anything is written or computed.
    let needs_gt = match mode {
        Mode::Reconstruct => Some(
            "`qqslam reconstruct` maps at known poses (`qqslam run` tracks the camera instead)",
        ),
        Mode::Slam if opts.gt_keyframes => {
            Some("--gt-keyframes maps the keyframes at their ground-truth poses")
        }
        Mode::Slam => None,
    };
    if let Some(why) = needs_gt {
        let missing: Vec<usize> = indices
            .iter()
            .copied()
            .filter(|&i| dataset.gt_pose(i).is_none())
            .collect();
        if missing.len() == indices.len() {
            bail!(
                "{}: this {} dataset has no ground-truth poses, and {why}",
                dataset_path.display(),
                dataset.format()
            );
        }
        if let Some(&i) = missing.first() {
            bail!(
                "{}: {} of the {} frames have no ground-truth pose (the first: frame {i}, t = {:.6} s), and {why}",
                dataset_path.display(),
                missing.len(),
                indices.len(),
                dataset.timestamp(i)
            );
        }
    }
    let overwrite = Overwrite(opts.force);
    // Refuse up front (not after a long run) if any output exists already.
    let mut outputs: Vec<String> = RUN_FILES.iter().map(|s| s.to_string()).collect();
    if !opts.no_map {
        outputs.push("map.qqm".into());
    }
    if opts.mesh_raw && !opts.no_mesh {
        outputs.push("mesh_raw.ply".into());
    }
    let depth_views = depth_view_picks(indices.len(), cfg.mapping.keyframe_every as usize);
    for r in preview_picks(&depth_views) {
        outputs.push(format!("preview_{:06}.png", indices[r]));
    }
    for name in &outputs {
        crate::io::check_writable(&opts.out.join(name), overwrite)?;
    }
    let k = dataset.intrinsics();
    let first = dataset.frame(indices[0])?;
    // The map starts from the first frame's depth; with none the run would
    // "succeed" on an empty map (a wrong depth scale or blank depth images).
    if !first.has_valid_depth() {
        bail!(
            "{}: frame {} (t = {:.6} s), the first processed one, has no valid depth (every pixel is 0 or invalid); \
             check the depth images and `dataset.depth_scale`",
            dataset_path.display(),
            indices[0],
            first.timestamp
        );
    }
    // All outputs go to a staging folder first: the output folder changes only
    // when the run is complete, so an error or an interrupt leaves it as it was.
    let out_existed = opts.out.exists();
    let staging = crate::io::Staging::new(&opts.out)?;
    let _cooperative = crate::io::interrupt::cooperative();
    // Without ground truth SLAM starts at the identity: the world frame is the
    // first camera's, and the scene bound is estimated around it.
    let first_pose = match opts.first_pose {
        Some(p) => p,
        None if opts.identity_start => Pose::IDENTITY,
        None => first.gt_pose.unwrap_or(Pose::IDENTITY),
    };
    let bound = scene_bound(cfg, &first, &k, &first_pose)?;
    let slam_cfg = slam_config(cfg, bound)?;
    let mut will_write = outputs;
    if opts.no_mesh {
        will_write.retain(|n| {
            !matches!(
                n.as_str(),
                "mesh.ply" | "mesh_view.png" | "mesh_normals.png"
            )
        });
    }
    let staged = RunOptions {
        out: staging.dir().to_path_buf(),
        ..opts.clone()
    };
    let result = run_frames(
        &slam_cfg,
        dataset,
        &indices,
        first_pose,
        mode,
        &staged,
        bound,
        cfg,
        dataset_path,
    );
    let kept = || {
        let out = opts.out.display();
        if out_existed {
            format!("nothing of this run was kept; {out} is as it was")
        } else {
            format!("nothing of this run was kept; {out} was not created")
        }
    };
    let summary = match result {
        Ok(_) if crate::io::interrupt::requested() => {
            return Err(crate::Error::Interrupted {
                at: WRITING_OUTPUTS.into(),
                kept: kept(),
            }
            .into())
        }
        Ok(summary) => summary,
        Err(e) => {
            return Err(match e.downcast_ref::<crate::Error>() {
                Some(crate::Error::Interrupted { at, .. }) => crate::Error::Interrupted {
                    at: at.clone(),
                    kept: kept(),
                }
                .into(),
                _ => e,
            })
        }
    };
    staging.commit("metrics.json", || {
        if opts.force {
            remove_stale_outputs(&opts.out, &will_write)?;
        }
        Ok(())
    })?;
    Ok(summary)
}

/// Where a run was when a signal arrived after its frame loop.
const WRITING_OUTPUTS: &str = "while the outputs were written";

/// Stops a run at a point where nothing is half done, if SIGINT or SIGTERM
/// arrived; [`run`] discards the staged outputs and says so.
fn stop_if_interrupted(at: impl FnOnce() -> String) -> Result<()> {
    if crate::io::interrupt::requested() {
        return Err(crate::Error::Interrupted {
            at: at(),
            kept: String::new(),
        }
        .into());
    }
    Ok(())
}

/// The files every run writes (or, with `--no-mesh`, refuses to leave from an
/// earlier run); `map.qqm`, `mesh_raw.ply` and the previews depend on options.
const RUN_FILES: [&str; 9] = [
    "trajectory.txt",
    "metrics.json",
    "frames.json",
    "mesh.ply",
    "trajectory.png",
    "losses.png",
    "convergence.png",
    "mesh_view.png",
    "mesh_normals.png",
];

/// Whether `name` is a file some run writes into its output folder.
fn is_run_output(name: &str) -> bool {
    let preview = name
        .strip_prefix("preview_")
        .and_then(|r| r.strip_suffix(".png"))
        .is_some_and(|n| !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()));
    RUN_FILES.contains(&name) || matches!(name, "mesh_raw.ply" | "map.qqm") || preview
}

/// The entries of `out` named as files some run writes (name and path, in
/// name order);
/// none when `out` does not exist.
fn run_outputs_in(out: &Path) -> crate::Result<Vec<(String, PathBuf)>> {
    let entries = match std::fs::read_dir(out) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => return Err(crate::Error::io(out, e)),
    };
    let mut found = Vec::new();
    for e in entries {
        let e = e.map_err(|e| crate::Error::io(out, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if is_run_output(&name) {
            found.push((name, e.path()));
        }
    }
    found.sort();
    Ok(found)
}

/// The first file in `out` (in name order) that a run writes, if any.
pub fn existing_run_output(out: &Path) -> crate::Result<Option<PathBuf>> {
    Ok(run_outputs_in(out)?.into_iter().next().map(|(_, p)| p))
}

/// Removes the outputs of an earlier run in `out` that this run (writing
/// `keep`) will not replace, so that a forced run never leaves a stale map,
/// mesh or preview beside its own results; other files stay.
fn remove_stale_outputs(out: &Path, keep: &[String]) -> crate::Result<()> {
    for (name, path) in run_outputs_in(out)? {
        if !keep.contains(&name) && path.is_file() {
            std::fs::remove_file(&path).map_err(|e| crate::Error::io(&path, e))?;
        }
    }
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn run_frames(
    slam_cfg: &SlamConfig,
    dataset: Box<dyn Dataset>,
    indices: &[usize],
    first_pose: Pose,
    mode: Mode,
    opts: &RunOptions,
    bound: SceneBound,
    cfg: &Config,
    dataset_path: &Path,
) -> Result<RunSummary> {
    let k = dataset.intrinsics();
    let threads = opts.threads.max(1);
    let pb = crate::report::progress::progress_bar(
        indices.len() as u64,
        if mode == Mode::Slam {
            "run"
        } else {
            "reconstruct"
        },
        opts.quiet,
    );
    let mut records: Vec<FrameRecord> = Vec::with_capacity(indices.len());
    let loop_start = Instant::now();
    let mut first_tracked: Option<f64> = None;
    // Decode frames on a second thread while the first one computes.
    let (tx, rx) = mpsc::sync_channel::<(usize, crate::Result<Frame>)>(3);
    let wanted = indices.to_vec();
    let ds = &dataset;
    let loader = move |tx: mpsc::SyncSender<(usize, crate::Result<Frame>)>| {
        for i in wanted {
            if tx.send((i, ds.frame(i))).is_err() {
                break;
            }
        }
    };
    let schedule = match mode {
        Mode::Slam if !opts.gt_keyframes => cfg.runtime.schedule,
        _ => Schedule::RayParallel,
    };
    if schedule == Schedule::Concurrent {
        let plan = Mapper::plan(slam_cfg)?;
        let mut memory = crate::engine::memory::arena_buffer(plan.bytes());
        let mut arena = Arena::new(&mut memory);
        let mut mapper = Mapper::new(*slam_cfg, &mut arena)?;
        let (slots, stats) = std::thread::scope(|s| {
            s.spawn(move || loader(tx));
            let tracking_threads = cfg.runtime.tracking_threads;
            crate::engine::concurrent::run(
                slam_cfg,
                &mut mapper,
                rx,
                &k,
                first_pose,
                threads,
                tracking_threads,
                |t| {
                    stop_if_interrupted(|| {
                        format!("at frame {} of {}", records.len() + 1, indices.len())
                    })?;
                    records.push(FrameRecord::new(t.dataset_index, t.frame, &t.report, t.ms));
                    if records.len() == 2 {
                        first_tracked = Some(loop_start.elapsed().as_secs_f64());
                    }
                    if t.report.fell_back && !opts.quiet {
                        pb.println(format!(
                            "frame {}: tracking diverged, using the constant-velocity pose",
                            t.dataset_index
                        ));
                    }
                    pb.inc(1);
                    let n = records.len();
                    if n % 10 == 0 || n == indices.len() {
                        let fps = n as f64 / loop_start.elapsed().as_secs_f64();
                        pb.set_message(format!("{fps:.2} fps"));
                    }
                    Ok(())
                },
            )
        })?;
        pb.finish_and_clear();
        let loop_seconds = loop_start.elapsed().as_secs_f64();
        // References were keyframe frame indices; now that mapping is done, slots.
        for r in &mut records {
            r.reference_frame = Some(r.reference as u32);
            r.reference = *slots
                .get(&(r.reference as u32))
                .context("a frame's keyframe was never mapped")?;
        }
        let times = LoopTimes {
            loop_seconds,
            first_tracked_seconds: first_tracked,
            tracking_seconds: stats.tracking_eval_seconds,
            mapping_seconds: stats.mapping_eval_seconds,
            tracking_evaluations: stats.tracking_evaluations,
            mapping_evaluations: stats.mapping_evaluations,
            schedule,
            concurrent: Some(stats),
        };
        let (model, store) = (mapper.model(), mapper.keyframes());
        return finish_run(
            &records,
            model,
            store,
            times,
            mode,
            opts,
            bound,
            cfg,
            dataset,
            dataset_path,
        );
    }

    let plan = SlamSystem::plan(slam_cfg)?;
    let mut memory = crate::engine::memory::arena_buffer(plan.bytes());
    let mut arena = Arena::new(&mut memory);
    let mut system = SlamSystem::new(*slam_cfg, &mut arena)?;
    let mut worker_memory: Vec<WorkerMemory> = (0..threads)
        .map(|_| WorkerMemory::new(&slam_cfg.scene))
        .collect::<Result<_, _>>()?;
    let mut threaded = ThreadedEvaluator::new(&slam_cfg.scene, &mut worker_memory)?;
    let mut eval = TimedEvaluator::new(&mut threaded);
    std::thread::scope(|s| -> Result<()> {
        s.spawn(move || loader(tx));
        for (n, (i, frame)) in rx.iter().enumerate() {
            stop_if_interrupted(|| format!("at frame {} of {}", n + 1, indices.len()))?;
            let frame = frame?;
            let view = frame
                .view()
                .with_context(|| format!("frame {i} of {}", dataset_path.display()))?;
            let t = Instant::now();
            let report: FrameReport = match mode {
                Mode::Slam if opts.gt_keyframes => {
                    let pose = frame.gt_pose.context("missing ground-truth pose")?;
                    system.process_frame_known_keyframes(&view, &k, pose, &mut eval)?
                }
                Mode::Slam => {
                    system.process_frame(&view, &k, (n == 0).then_some(first_pose), &mut eval)?
                }
                Mode::Reconstruct => {
                    let pose = frame.gt_pose.context("missing ground-truth pose")?;
                    system.map_known_pose(&view, &k, pose, &mut eval)?
                }
            };
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let mut record = FrameRecord::new(i, &frame, &report, ms);
            record.reference_frame = system.keyframes().frame_index(report.reference_keyframe);
            records.push(record);
            if records.len() == 2 {
                first_tracked = Some(loop_start.elapsed().as_secs_f64());
            }
            if report.fell_back && !opts.quiet {
                pb.println(format!(
                    "frame {i}: tracking diverged, using the constant-velocity pose"
                ));
            }
            pb.inc(1);
            if n % 10 == 9 || n + 1 == indices.len() {
                let fps = (n + 1) as f64 / loop_start.elapsed().as_secs_f64();
                let live = live_ate(&records, system.keyframes())
                    .map(|a| format!(", ATE {:.2} cm", a * 100.0))
                    .unwrap_or_default();
                pb.set_message(format!("{fps:.2} fps{live}"));
            }
        }
        Ok(())
    })?;
    pb.finish_and_clear();
    let times = LoopTimes {
        loop_seconds: loop_start.elapsed().as_secs_f64(),
        first_tracked_seconds: first_tracked,
        tracking_seconds: eval.tracking,
        mapping_seconds: eval.mapping,
        tracking_evaluations: eval.tracking_calls,
        mapping_evaluations: eval.mapping_calls,
        schedule,
        concurrent: None,
    };
    finish_run(
        &records,
        system.model(),
        system.keyframes(),
        times,
        mode,
        opts,
        bound,
        cfg,
        dataset,
        dataset_path,
    )
}

/// Timings of the frame loop.
struct LoopTimes {
    loop_seconds: f64,
    first_tracked_seconds: Option<f64>,
    tracking_seconds: f64,
    mapping_seconds: f64,
    tracking_evaluations: usize,
    mapping_evaluations: usize,
    schedule: Schedule,
    concurrent: Option<ConcurrentStats>,
}

/// Trajectory, ATE, plots, previews, mesh and metrics of a finished loop.
#[allow(clippy::too_many_arguments)]
fn finish_run(
    records: &[FrameRecord],
    model: &SceneModel<'_>,
    store: &KeyframeStore<'_>,
    times: LoopTimes,
    mode: Mode,
    opts: &RunOptions,
    bound: SceneBound,
    cfg: &Config,
    dataset: Box<dyn Dataset>,
    dataset_path: &Path,
) -> Result<RunSummary> {
    let k = dataset.intrinsics();
    let threads = opts.threads.max(1);
    let loop_seconds = times.loop_seconds;
    let outputs_start = Instant::now();
    let mut output_seconds = OutputSeconds::default();
    let mut step = Instant::now();
    let mut lap = move || {
        let dt = step.elapsed().as_secs_f64();
        step = Instant::now();
        dt
    };
    // Final trajectory: every frame through its keyframe's final pose.
    let est = final_trajectory(records, store, mode);
    let overwrite = Overwrite(opts.force);
    est.write_tum(&opts.out.join("trajectory.txt"), overwrite)?;
    let gt = Trajectory {
        poses: records
            .iter()
            .filter_map(|r| r.gt.map(|p| StampedPose::from_pose(r.timestamp, &p)))
            .collect(),
    };
    let ground_truth_poses = gt.len();
    let ate = (gt.len() >= 3)
        .then(|| ate(&gt, &est, crate::eval::ate::EVO_MAX_DT, true))
        .transpose()?;

    write_plots(records, &est, &gt, ate.as_ref(), &opts.out, overwrite)?;
    output_seconds.trajectory_and_plots = lap();

    let tracked: Vec<&FrameRecord> = records.iter().filter(|r| r.iterations > 0).collect();
    let converged: Vec<usize> = tracked.iter().filter_map(|r| r.converged_at).collect();
    let mean_convergence_iteration = mean(converged.iter().map(|&c| c as f64));
    let converged_share =
        (!tracked.is_empty()).then(|| converged.len() as f64 / tracked.len() as f64);
    let mean_best_iteration = mean(tracked.iter().map(|r| r.best_iteration as f64));
    let mean_iteration_to_90_percent = mean(
        tracked
            .iter()
            .filter_map(|r| iteration_to_share_of_drop(&r.losses, 0.9))
            .map(|i| i as f64),
    );
    let mean_loss_reduction = mean(
        tracked
            .iter()
            .map(|r| f64::from(r.losses[r.best_iteration]) / f64::from(r.losses[0]).max(1e-30)),
    );

    stop_if_interrupted(|| WRITING_OUTPUTS.into())?;
    // Depth L1 at held-out views, previews at three of them.
    let depth_views = depth_view_picks(records.len(), cfg.mapping.keyframe_every as usize);
    // Decoded once for the volume, zero-crossing and mesh depth errors.
    let view_frames = depth_views
        .iter()
        .map(|&r| dataset.frame(records[r].dataset_index))
        .collect::<crate::Result<Vec<Frame>>>()?;
    let (depth_l1, surface) = previews(
        model,
        &view_frames,
        records,
        &depth_views,
        &est,
        &k,
        threads,
        &opts.out,
        overwrite,
    )?;
    output_seconds.depth_evaluation = lap();

    stop_if_interrupted(|| WRITING_OUTPUTS.into())?;
    let mesh = if opts.no_mesh {
        None
    } else {
        let raw = extract_mesh(
            model,
            bound,
            cfg.mesh.voxel,
            threads,
            cfg.mesh.color_by_code,
            opts.quiet,
        )?;
        output_seconds.mesh_extraction = lap();
        if opts.mesh_raw {
            write_ply(
                &opts.out.join("mesh_raw.ply"),
                &raw,
                PlyFormat::BinaryLittleEndian,
                overwrite,
            )?;
        }
        let (mesh, cull) = if cfg.mesh.cull {
            let stride = cfg.mesh.cull_stride.max(1) as usize;
            let views: Vec<(usize, Pose)> = (0..records.len())
                .step_by(stride)
                .map(|r| (records[r].dataset_index, est.poses[r].to_pose()))
                .collect();
            let c = CullParams {
                intrinsics: k,
                near: cfg.rendering.near,
                far: cfg.rendering.far,
                rule: DepthRule::NearSurface {
                    band: cfg.mesh.cull_band,
                },
            };
            let tsdf = cfg.tsdf.enabled.then(|| model.tsdf());
            let start = Instant::now();
            let mesh = cull_to_observed(&raw, tsdf, dataset.as_ref(), &views, &c, threads)?;
            let stats = MeshCullStats {
                faces_kept: mesh.faces.len(),
                faces_total: raw.faces.len(),
                area_kept_m2: mesh.area(),
                area_total_m2: raw.area(),
                views: views.len(),
                stride,
                band: cfg.mesh.cull_band,
                tsdf: tsdf.is_some(),
                seconds: start.elapsed().as_secs_f64(),
            };
            (mesh, Some(stats))
        } else {
            (raw, None)
        };
        output_seconds.mesh_cull = cull.map_or(0.0, |c| c.seconds);
        write_ply(
            &opts.out.join("mesh.ply"),
            &mesh,
            PlyFormat::BinaryLittleEndian,
            overwrite,
        )?;
        // What the map looks like: the mesh rendered at the middle processed view.
        let mid = &est.poses[records.len() / 2];
        let view_k = k.downscaled((k.width / 320).max(1));
        png(
            crate::mesh::render_view(&mesh, &view_k, &mid.to_pose(), false),
            &opts.out.join("mesh_view.png"),
            overwrite,
        )?;
        png(
            crate::mesh::render_view(&mesh, &view_k, &mid.to_pose(), true),
            &opts.out.join("mesh_normals.png"),
            overwrite,
        )?;
        let depth = mesh_depth_errors(&mesh, &view_frames, &depth_views, &est, &k);
        output_seconds.mesh_write_and_render = lap() - output_seconds.mesh_cull;
        Some(((mesh.vertices.len(), mesh.faces.len()), depth, cull))
    };
    let (mesh, mesh_depth, mesh_cull) = match mesh {
        Some((m, d, c)) => (Some(m), d, c),
        None => (None, None, None),
    };

    stop_if_interrupted(|| WRITING_OUTPUTS.into())?;
    // The trained map (float + fixed point), for `qqslam fixed-eval` and the C ABI.
    if !opts.no_map {
        lap();
        super::map_file::save_map(model, &opts.out.join("map.qqm"), overwrite)?;
        output_seconds.map = lap();
    }
    output_seconds.total = outputs_start.elapsed().as_secs_f64();

    let summary = RunSummary {
        mode,
        dataset: dataset_path.to_path_buf(),
        frames: records.len(),
        threads,
        fps: records.len() as f64 / loop_seconds,
        schedule: times.schedule,
        concurrent: times.concurrent,
        tracking_seconds: times.tracking_seconds,
        mapping_seconds: times.mapping_seconds,
        loop_seconds,
        first_tracked_seconds: times.first_tracked_seconds,
        tracking_evaluations: times.tracking_evaluations,
        mapping_evaluations: times.mapping_evaluations,
        ground_truth_poses,
        ate,
        mean_convergence_iteration,
        converged_share,
        mean_best_iteration,
        mean_iteration_to_90_percent,
        mean_loss_reduction,
        fallbacks: records.iter().filter(|r| r.fell_back).count(),
        frames_without_depth: records
            .iter()
            .filter(|r| r.no_valid_depth)
            .map(|r| r.dataset_index)
            .collect(),
        bound: [bound.min, bound.max],
        depth_views: depth_views.len(),
        depth_l1: depth_l1.map(|d| d.mean),
        depth_errors: depth_l1,
        surface_depth_l1: surface.map(|s| s.0.mean),
        surface_depth_errors: surface.map(|s| s.0),
        surface_hit_rate: surface.map(|s| s.1),
        mesh_depth_l1: mesh_depth.map(|d| d.0.mean),
        mesh_depth_errors: mesh_depth.map(|d| d.0),
        mesh_depth_hit_rate: mesh_depth.map(|d| d.1),
        mesh,
        mesh_cull,
        output_seconds,
    };
    write_bytes(
        &opts.out.join("metrics.json"),
        overwrite,
        serde_json::to_string_pretty(&summary)?.as_bytes(),
    )?;
    write_bytes(
        &opts.out.join("frames.json"),
        overwrite,
        serde_json::to_string(records)?.as_bytes(),
    )?;
    Ok(summary)
}

fn png(img: image::RgbImage, path: &Path, overwrite: Overwrite) -> Result<()> {
    let mut bytes = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .context("encoding a plot")?;
    write_bytes(path, overwrite, &bytes)?;
    Ok(())
}

/// `trajectory.png`, `losses.png` and `convergence.png` (see [`crate::report::plot`]).
fn write_plots(
    records: &[FrameRecord],
    est: &Trajectory,
    gt: &Trajectory,
    ate: Option<&AteResult>,
    out: &Path,
    overwrite: Overwrite,
) -> Result<()> {
    use crate::report::plot::{
        convergence_plot, losses_plot, trajectory_plot, ConvergencePlot, TrajectoryPlot,
    };
    let align = |p: &StampedPose| {
        let t = p.translation;
        let v = [t.x, t.y, t.z];
        match ate {
            Some(a) => {
                let r = a.rotation;
                let mut o = a.translation;
                for i in 0..3 {
                    for j in 0..3 {
                        o[i] += r[i][j] * v[j];
                    }
                }
                o
            }
            None => v,
        }
    };
    let aligned: Vec<[f64; 3]> = est.poses.iter().map(align).collect();
    let gt_pts: Vec<[f64; 3]> = gt
        .poses
        .iter()
        .map(|p| [p.translation.x, p.translation.y, p.translation.z])
        .collect();
    let frames: Vec<f64> = records.iter().map(|r| r.dataset_index as f64).collect();
    // One estimated pose per record, so a frame's ground truth pairs with the
    // estimate at the same index (the ATE associates the same pairs).
    let errors: Vec<(f64, f64)> = if ate.is_some() {
        records
            .iter()
            .zip(&aligned)
            .filter_map(|(r, e)| {
                let g = StampedPose::from_pose(r.timestamp, &r.gt?).translation;
                let d = [e[0] - g.x, e[1] - g.y, e[2] - g.z];
                Some((
                    r.dataset_index as f64,
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt(),
                ))
            })
            .collect()
    } else {
        Vec::new()
    };
    let map = TrajectoryPlot {
        estimate: &aligned,
        ground_truth: &gt_pts,
        ate,
        errors: &errors,
    };
    png(
        trajectory_plot(&map).context("trajectory.png")?,
        &out.join("trajectory.png"),
        overwrite,
    )?;
    let loss_at = |r: &FrameRecord, i: usize| r.losses.get(i).map_or(f64::NAN, |&v| f64::from(v));
    let first: Vec<f64> = records.iter().map(|r| loss_at(r, 0)).collect();
    let best: Vec<f64> = records
        .iter()
        .map(|r| loss_at(r, r.best_iteration))
        .collect();
    png(
        losses_plot(&frames, &first, &best).context("losses.png")?,
        &out.join("losses.png"),
        overwrite,
    )?;
    let tracked = |r: &FrameRecord, v: usize| if r.iterations > 0 { v as f64 } else { f64::NAN };
    let reached: Vec<f64> = records
        .iter()
        .map(|r| r.converged_at.map_or(f64::NAN, |c| c as f64))
        .collect();
    let best_it: Vec<f64> = records
        .iter()
        .map(|r| tracked(r, r.best_iteration))
        .collect();
    let last: Vec<f64> = records
        .iter()
        .map(|r| tracked(r, r.iterations.saturating_sub(1)))
        .collect();
    let conv = ConvergencePlot {
        frames: &frames,
        best: &best_it,
        reached: &reached,
        last: &last,
    };
    png(
        convergence_plot(&conv).context("convergence.png")?,
        &out.join("convergence.png"),
        overwrite,
    )?;
    Ok(())
}

fn final_pose(r: &FrameRecord, store: &KeyframeStore<'_>, mode: Mode) -> Pose {
    if mode == Mode::Reconstruct {
        return r.pose_at_time;
    }
    // A slot since given to a later keyframe: the pose tracked at the time.
    if r.reference_frame != store.frame_index(r.reference) {
        return r.pose_at_time;
    }
    match store.pose(r.reference) {
        Some(kf) => {
            let p = kf.compose(&r.relative);
            if p.is_finite() {
                p
            } else {
                r.pose_at_time
            }
        }
        None => r.pose_at_time,
    }
}

fn final_trajectory(records: &[FrameRecord], store: &KeyframeStore<'_>, mode: Mode) -> Trajectory {
    Trajectory {
        poses: records
            .iter()
            .map(|r| StampedPose::from_pose(r.timestamp, &final_pose(r, store, mode)))
            .collect(),
    }
}

fn live_ate(records: &[FrameRecord], store: &KeyframeStore<'_>) -> Option<f64> {
    let est = final_trajectory(records, store, Mode::Slam);
    let gt = Trajectory {
        poses: records
            .iter()
            .filter_map(|r| r.gt.map(|p| StampedPose::from_pose(r.timestamp, &p)))
            .collect(),
    };
    if gt.len() < 3 {
        return None;
    }
    ate(&gt, &est, crate::eval::ate::EVO_MAX_DT, true)
        .ok()
        .map(|a| a.rmse)
}

/// Per-thread memory for model queries.
pub(crate) struct QueryWorkers {
    memory: Vec<Vec<u8>>,
}

impl QueryWorkers {
    pub(crate) fn new(config: &SceneConfig, threads: usize) -> Result<Self> {
        let bytes = ChunkScratch::plan(config)?.bytes();
        Ok(Self {
            memory: (0..threads.max(1))
                .map(|_| crate::engine::memory::arena_buffer(bytes))
                .collect(),
        })
    }

    /// SDF (and colour when `rgb`) at `points`, split over the threads.
    pub(crate) fn query(
        &mut self,
        model: &SceneModel<'_>,
        points: &[Vec3],
        sdf: &mut [f32],
        rgb: Option<&mut [[f32; 3]]>,
    ) -> Result<()> {
        let threads = self.memory.len();
        let per = points.len().div_ceil(threads).max(1);
        let cfg = *model.config();
        let rgb_parts: Vec<Option<&mut [[f32; 3]]>> = match rgb {
            Some(r) => r.chunks_mut(per).map(Some).collect(),
            None => (0..threads).map(|_| None).collect(),
        };
        std::thread::scope(|s| -> Result<()> {
            let mut handles = Vec::new();
            for (((mem, pts), out), col) in self
                .memory
                .iter_mut()
                .zip(points.chunks(per))
                .zip(sdf.chunks_mut(per))
                .zip(rgb_parts)
            {
                handles.push(s.spawn(move || -> Result<()> {
                    let mut arena = Arena::new(mem);
                    let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
                    let cap = cfg.chunk_points();
                    let mut soa = vec![0.0f32; 3 * cap];
                    let mut c = vec![0.0f32; 3 * cap];
                    let mut col = col;
                    for (b, batch) in pts.chunks(cap).enumerate() {
                        let n = batch.len();
                        for (i, p) in batch.iter().enumerate() {
                            soa[i] = p.x;
                            soa[n + i] = p.y;
                            soa[2 * n + i] = p.z;
                        }
                        let o = &mut out[b * cap..b * cap + n];
                        match col.as_deref_mut() {
                            Some(cc) => {
                                model.query(
                                    &soa[..3 * n],
                                    n,
                                    &mut scratch,
                                    o,
                                    Some(&mut c[..3 * n]),
                                )?;
                                for i in 0..n {
                                    cc[b * cap + i] = [c[i], c[n + i], c[2 * n + i]];
                                }
                            }
                            None => model.query(&soa[..3 * n], n, &mut scratch, o, None)?,
                        }
                    }
                    Ok(())
                }));
            }
            for h in handles {
                h.join()
                    .map_err(|_| anyhow::anyhow!("query thread panicked"))??;
            }
            Ok(())
        })
    }
}

/// Marching cubes over `params` of the SDF that `query(points, sdf, rgb)` answers
/// (the first failed query aborts the mesh with its error), with a progress bar
/// labelled `label`; returns the mesh and the colour `query` gives each vertex.
pub fn mesh_from_query(
    mut query: impl FnMut(&[Vec3], &mut [f32], Option<&mut [[f32; 3]]>) -> Result<()>,
    params: &McParams,
    label: &str,
    quiet: bool,
) -> Result<(Mesh, Vec<[f32; 3]>)> {
    let pb = crate::report::progress::progress_bar(1, label, quiet);
    let mut failure = None;
    let mesh = marching_cubes_batched(
        |pts, vals| {
            if let Err(e) = query(pts, vals, None) {
                vals.fill(f32::NAN);
                failure.get_or_insert(e);
            }
        },
        params,
        |done, total| {
            pb.set_length(total);
            pb.set_position(done);
        },
    );
    pb.finish_and_clear();
    if let Some(e) = failure {
        return Err(e);
    }
    let mut sdf = vec![0.0f32; mesh.vertices.len()];
    let mut rgb = vec![[0.0f32; 3]; mesh.vertices.len()];
    query(&mesh.vertices, &mut sdf, Some(&mut rgb))?;
    Ok((mesh, rgb))
}

/// Colours in `[0, 1]` as 8-bit vertex colours.
#[must_use]
pub fn rgb8(colors: &[[f32; 3]]) -> Vec<[u8; 3]> {
    colors
        .iter()
        .map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
        .collect()
}

/// The faces of `mesh` on surface the cameras measured: a vertex is kept when
/// `tsdf` (if given) observed it ([`TsdfVolume::observed`]: some fused keyframe
/// saw it, in front of its surface or within the truncation behind) and one of
/// `views` (dataset frame index, camera-to-world pose; its depth image is read
/// again) observes it under `c` ([`crate::mesh::cull`]); a face is kept when its
/// three vertices are. Vertex colours stay with their vertices.
pub fn cull_to_observed(
    mesh: &Mesh,
    tsdf: Option<&TsdfVolume<'_>>,
    dataset: &dyn Dataset,
    views: &[(usize, Pose)],
    c: &CullParams,
    threads: usize,
) -> Result<Mesh> {
    // Only the vertices the TSDF observed are tested against the views.
    let candidates: Vec<u32> = (0..mesh.vertices.len() as u32)
        .filter(|&i| tsdf.is_none_or(|t| t.observed(mesh.vertices[i as usize])))
        .collect();
    let points: Vec<Vec3> = candidates
        .iter()
        .map(|&i| mesh.vertices[i as usize])
        .collect();
    let seen = observed_streaming(
        &points,
        views.len(),
        |j| -> Result<(Pose, Option<Vec<f32>>)> {
            let (index, pose) = views[j];
            if index >= dataset.len() {
                bail!(
                    "{}: culling view {index} is not a frame (the dataset has {})",
                    dataset.root().display(),
                    dataset.len()
                );
            }
            let frame = dataset
                .frame(index)
                .with_context(|| format!("reading frame {index} again to cull the mesh"))?;
            Ok((pose, Some(frame.depth)))
        },
        c,
        threads,
    )?;
    let mut keep = vec![false; mesh.vertices.len()];
    for (&i, &s) in candidates.iter().zip(&seen) {
        keep[i as usize] = s;
    }
    Ok(keep_faces(mesh, &keep))
}

/// Marching cubes of the model's SDF over `bound`, coloured by the colour network
/// (or by code id).
pub fn extract_mesh(
    model: &SceneModel<'_>,
    bound: SceneBound,
    voxel: f32,
    threads: usize,
    by_code: bool,
    quiet: bool,
) -> Result<Mesh> {
    let mut workers = QueryWorkers::new(model.config(), threads)?;
    let params = McParams {
        min: Vec3::from(bound.min),
        max: Vec3::from(bound.max),
        voxel,
        chunk: 64,
    };
    let (mut mesh, mut rgb) = mesh_from_query(
        |pts, sdf, rgb| workers.query(model, pts, sdf, rgb),
        &params,
        "mesh",
        quiet,
    )?;
    // Colouring by code id needs codes: without the codebook, network colours stay.
    if by_code && model.config().query.use_codebook {
        rgb = code_colors(model, &mesh.vertices)?;
    }
    mesh.colors = Some(rgb8(&rgb));
    Ok(mesh)
}

/// A colour per point from a hash of the code its query chose.
fn code_colors(model: &SceneModel<'_>, points: &[Vec3]) -> Result<Vec<[f32; 3]>> {
    let cfg = *model.config();
    let mut mem = crate::engine::memory::arena_buffer(ChunkScratch::plan(&cfg)?.bytes());
    let mut arena = Arena::new(&mut mem);
    let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
    let cap = cfg.chunk_points();
    let mut soa = vec![0.0f32; 3 * cap];
    let mut sdf = vec![0.0f32; cap];
    let mut out = Vec::with_capacity(points.len());
    for batch in points.chunks(cap) {
        let n = batch.len();
        for (i, p) in batch.iter().enumerate() {
            soa[i] = p.x;
            soa[n + i] = p.y;
            soa[2 * n + i] = p.z;
        }
        model.query(&soa[..3 * n], n, &mut scratch, &mut sdf[..n], None)?;
        for &id in scratch.code_ids().iter().take(n) {
            let h = (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            out.push([
                ((h >> 8) & 255) as f32 / 255.0,
                ((h >> 24) & 255) as f32 / 255.0,
                ((h >> 40) & 255) as f32 / 255.0,
            ]);
        }
    }
    Ok(out)
}

/// Depth errors at the preview views: volume-rendered L1, and zero-crossing L1
/// with its hit rate.
/// Depth error statistics at the held-out views.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct DepthErrors {
    /// Mean absolute error (m).
    pub mean: f64,
    /// Median absolute error (m).
    pub median: f64,
    /// 90th percentile of the absolute error (m).
    pub p90: f64,
    /// Share of pixels off by more than 10 cm.
    pub over_10cm: f64,
    /// Pixels compared.
    pub pixels: usize,
}

impl DepthErrors {
    /// Statistics of absolute errors (sorted in place); `None` when empty.
    fn of(errors: &mut [f32]) -> Option<Self> {
        if errors.is_empty() {
            return None;
        }
        errors.sort_unstable_by(f32::total_cmp);
        let n = errors.len();
        let at = |q: f64| f64::from(errors[((n - 1) as f64 * q).round() as usize]);
        Some(Self {
            mean: errors.iter().map(|&e| f64::from(e)).sum::<f64>() / n as f64,
            median: at(0.5),
            p90: at(0.9),
            over_10cm: errors.iter().filter(|&&e| e > 0.1).count() as f64 / n as f64,
            pixels: n,
        })
    }
}

/// Depth L1 of volume rendering, and of the SDF's zero crossing with its hit rate.
type PreviewDepth = (Option<DepthErrors>, Option<(DepthErrors, f64)>);

/// Number of held-out views the depth L1 is measured at.
const DEPTH_VIEWS: usize = 12;

/// Mean of `values`, or `None` when there are none.
fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, count) = values.fold((0.0, 0usize), |(s, c), v| (s + v, c + 1));
    (count > 0).then(|| sum / count as f64)
}

/// The first iteration (0-based) whose loss is at most
/// `first - share * (first - lowest)`; `None` without a drop (or with a
/// non-finite loss).
fn iteration_to_share_of_drop(losses: &[f32], share: f32) -> Option<usize> {
    let first = *losses.first()?;
    let lowest = losses.iter().copied().fold(f32::INFINITY, f32::min);
    if !(first.is_finite() && lowest.is_finite() && lowest < first) {
        return None;
    }
    let target = first - share * (first - lowest);
    losses.iter().position(|&l| l <= target)
}

/// Processed frames the depth L1 is measured at: up to [`DEPTH_VIEWS`] frames
/// spread evenly over the sequence that are *not* keyframes (keyframes are frames
/// `r` with `r % keyframe_every == 0`, whose rays the map was trained on), so the
/// views are held out. Falls back to any frame for sequences too short for that.
fn depth_view_picks(frames: usize, keyframe_every: usize) -> Vec<usize> {
    let ke = keyframe_every.max(1);
    let held_out: Vec<usize> = (0..frames).filter(|r| ke == 1 || r % ke != 0).collect();
    let pool = if held_out.is_empty() {
        (0..frames).collect()
    } else {
        held_out
    };
    let n = pool.len().min(DEPTH_VIEWS);
    let mut v: Vec<usize> = (0..n)
        .map(|i| pool[(2 * i + 1) * pool.len() / (2 * n)])
        .collect();
    v.dedup();
    v
}

/// Which depth views also get a preview PNG: first, middle, last.
fn preview_picks(views: &[usize]) -> Vec<usize> {
    let mut v: Vec<usize> = match views {
        [] => vec![],
        [a] => vec![*a],
        _ => vec![views[0], views[views.len() / 2], views[views.len() - 1]],
    };
    v.dedup();
    v
}

/// Renders colour and depth at the held-out `views` using the frame's depth to
/// place the near-surface samples (as Co-SLAM's evaluation does), writes
/// side-by-side PNGs (observed | rendered) for three of them, and returns the
/// depth errors over valid pixels.
#[allow(clippy::too_many_arguments)]
fn previews(
    model: &SceneModel<'_>,
    frames: &[Frame],
    records: &[FrameRecord],
    views: &[usize],
    est: &Trajectory,
    k: &Intrinsics,
    threads: usize,
    out: &Path,
    overwrite: Overwrite,
) -> Result<PreviewDepth> {
    let pngs = preview_picks(views);
    let mut workers = QueryWorkers::new(model.config(), threads)?;
    let (mut surface_errors, mut s_total) = (Vec::new(), 0usize);
    let step = (k.width / 160).max(1);
    let mut volume_errors = Vec::new();
    let cfg = *model.config();
    let mut mem: Vec<Vec<u8>> = (0..threads.max(1))
        .map(|_| {
            crate::engine::memory::arena_buffer(
                ChunkScratch::plan(&cfg).map(|p| p.bytes()).unwrap_or(0),
            )
        })
        .collect();
    for (&r, frame) in views.iter().zip(frames) {
        let rec = &records[r];
        let pose = est.poses[r].to_pose();
        let (w, h) = (k.width / step, k.height / step);
        let mut rays = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let (pu, pv) = (u * step, v * step);
                let d = frame.depth[(pv * frame.width + pu) as usize];
                let dir = pose.transform_vector(k.ray_direction(pu as f32, pv as f32));
                rays.push(Ray {
                    origin: pose.translation.into(),
                    dir: dir.into(),
                    rgb: [0.0; 3],
                    depth: if d > 0.0 { d } else { 0.0 },
                });
            }
        }
        let rendered = render_rays(model, &rays, &mut mem)?;
        let surface = surface_depths(
            model,
            &mut workers,
            &rays,
            cfg.sampling.near.max(0.05),
            cfg.sampling.far,
            256,
        )?;
        for (ray, s) in rays.iter().zip(&surface) {
            if ray.depth > 0.0 {
                s_total += 1;
                if let Some(d) = s {
                    surface_errors.push((d - ray.depth).abs());
                }
            }
        }
        // observed | rendered | volume-depth error (top); depths | zero-crossing error.
        let mut img = image::RgbImage::new(3 * w, 2 * h);
        let dmax = cfg.sampling.far;
        for v in 0..h {
            for u in 0..w {
                let i = (v * w + u) as usize;
                let (pu, pv) = (u * step, v * step);
                let src = 3 * (pv * frame.width + pu) as usize;
                img.put_pixel(
                    u,
                    v,
                    image::Rgb([frame.rgb[src], frame.rgb[src + 1], frame.rgb[src + 2]]),
                );
                let c = rendered[i];
                img.put_pixel(
                    w + u,
                    v,
                    image::Rgb([c[0], c[1], c[2]].map(|x| (x.clamp(0.0, 1.0) * 255.0) as u8)),
                );
                let d_obs = rays[i].depth;
                let shade = |d: f32| (255.0 * (1.0 - (d / dmax).clamp(0.0, 1.0))) as u8;
                img.put_pixel(u, h + v, image::Rgb([shade(d_obs); 3]));
                img.put_pixel(w + u, h + v, image::Rgb([shade(c[3]); 3]));
                let (e_volume, e_surface) = if d_obs > 0.0 {
                    volume_errors.push((c[3] - d_obs).abs());
                    (
                        Some((c[3] - d_obs).abs()),
                        Some(surface[i].map_or(f32::INFINITY, |d| (d - d_obs).abs())),
                    )
                } else {
                    (None, None)
                };
                img.put_pixel(2 * w + u, v, error_colour(e_volume));
                img.put_pixel(2 * w + u, h + v, error_colour(e_surface));
            }
        }
        if !pngs.contains(&r) {
            continue;
        }
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .context("encoding a preview")?;
        write_bytes(
            &out.join(format!("preview_{:06}.png", rec.dataset_index)),
            overwrite,
            &png,
        )?;
    }
    let hit_rate = surface_errors.len() as f64 / s_total.max(1) as f64;
    let volume = DepthErrors::of(&mut volume_errors);
    let surface = DepthErrors::of(&mut surface_errors).map(|e| (e, hit_rate));
    Ok((volume, surface))
}

/// Depth errors of `mesh` rasterised at the held-out `views` (their decoded
/// `frames`) against their depth images, and the share of valid pixels it covers.
fn mesh_depth_errors(
    mesh: &crate::mesh::Mesh,
    frames: &[Frame],
    views: &[usize],
    est: &Trajectory,
    k: &Intrinsics,
) -> Option<(DepthErrors, f64)> {
    let (mut errors, mut valid) = (Vec::new(), 0usize);
    for (&r, frame) in views.iter().zip(frames) {
        let rendered = crate::mesh::depth_map(mesh, k, &est.poses[r].to_pose());
        for (&d, &m) in frame.depth.iter().zip(&rendered) {
            if d > 0.0 && d.is_finite() {
                valid += 1;
                if m.is_finite() {
                    errors.push((m - d).abs());
                }
            }
        }
    }
    let coverage = errors.len() as f64 / valid.max(1) as f64;
    DepthErrors::of(&mut errors).map(|e| (e, coverage))
}

/// Colour of an absolute depth error: black 0, through red to yellow at 10 cm and
/// beyond; blue for pixels without valid depth; white where no surface was hit.
fn error_colour(error: Option<f32>) -> image::Rgb<u8> {
    match error {
        None => image::Rgb([0, 0, 96]),
        Some(e) if !e.is_finite() => image::Rgb([255, 255, 255]),
        Some(e) => {
            let t = (e / 0.1).clamp(0.0, 1.0);
            let red = (255.0 * (2.0 * t).min(1.0)) as u8;
            let green = (255.0 * (2.0 * t - 1.0).max(0.0)) as u8;
            image::Rgb([red, green, 0])
        }
    }
}

/// Depth of the first zero crossing (+ to -) of the SDF network along each ray,
/// from `steps` evenly spaced samples in `[near, far]` and linear interpolation
/// between the two samples around the crossing; `None` where the ray crosses no
/// surface.
fn surface_depths(
    model: &SceneModel<'_>,
    workers: &mut QueryWorkers,
    rays: &[Ray],
    near: f32,
    far: f32,
    steps: usize,
) -> Result<Vec<Option<f32>>> {
    // The first + -> - crossing of `steps` samples, searched a segment of
    // samples at a time: a ray leaves the search at its crossing, so most of
    // the samples behind the surfaces are never queried.
    const SEGMENT: usize = 32;
    let z: Vec<f32> = (0..steps)
        .map(|k| near + (far - near) * (k as f32 + 0.5) / steps as f32)
        .collect();
    let mut out = vec![None; rays.len()];
    let mut pts = Vec::new();
    let mut sdf = Vec::new();
    for (b, batch) in rays.chunks(256).enumerate() {
        let base = b * 256;
        // Rays still searching, with the SDF of their last sample.
        let mut pending: Vec<(usize, Option<f32>)> = (0..batch.len()).map(|i| (i, None)).collect();
        for start in (0..steps).step_by(SEGMENT) {
            if pending.is_empty() {
                break;
            }
            let seg = &z[start..(start + SEGMENT).min(steps)];
            pts.clear();
            for &(i, _) in &pending {
                let (o, d) = (Vec3::from(batch[i].origin), Vec3::from(batch[i].dir));
                pts.extend(seg.iter().map(|&zk| o + d * zk));
            }
            sdf.resize(pts.len(), 0.0);
            workers.query(model, &pts, &mut sdf, None)?;
            let mut still = Vec::with_capacity(pending.len());
            for (&(i, last), s) in pending.iter().zip(sdf.chunks(seg.len())) {
                let mut prev = last;
                let mut hit = None;
                for (j, &cur) in s.iter().enumerate() {
                    if let Some(p) = prev {
                        if p > 0.0 && cur <= 0.0 {
                            let k = start + j - 1;
                            let t = p / (p - cur);
                            hit = Some(z[k] + (z[k + 1] - z[k]) * t);
                            break;
                        }
                    }
                    prev = Some(cur);
                }
                match hit {
                    Some(d) => out[base + i] = Some(d),
                    None => still.push((i, prev)),
                }
            }
            pending = still;
        }
    }
    Ok(out)
}

/// Rendered `[r, g, b, depth]` per ray, over threads.
fn render_rays(
    model: &SceneModel<'_>,
    rays: &[Ray],
    memory: &mut [Vec<u8>],
) -> Result<Vec<[f32; 4]>> {
    let cfg = *model.config();
    let per_ray = cfg.sampling.per_ray();
    let mut out = vec![[0.0f32; 4]; rays.len()];
    let per = rays.len().div_ceil(memory.len()).max(1);
    std::thread::scope(|s| -> Result<()> {
        let mut handles = Vec::new();
        for (t, (mem, (part, dst))) in memory
            .iter_mut()
            .zip(rays.chunks(per).zip(out.chunks_mut(per)))
            .enumerate()
        {
            handles.push(s.spawn(move || -> Result<()> {
                let mut arena = Arena::new(mem);
                let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
                let mut rng = qqslam_core::rng::SplitMix64::new(0xBEEF ^ t as u64);
                let mut z = vec![0.0f32; cfg.chunk_rays * per_ray];
                for (c, d) in part
                    .chunks(cfg.chunk_rays)
                    .zip(dst.chunks_mut(cfg.chunk_rays))
                {
                    let zc = &mut z[..c.len() * per_ray];
                    let norm = qqslam_core::scene::sample_batch(&cfg, c, zc, &mut rng)?;
                    model.chunk_loss(c, zc, &norm, zc.len(), &mut scratch, None, false)?;
                    let r = scratch.rendered();
                    let n = c.len();
                    for i in 0..n {
                        d[i] = [r[i], r[n + i], r[2 * n + i], r[3 * n + i]];
                    }
                }
                Ok(())
            }));
        }
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("render thread panicked"))??;
        }
        Ok(())
    })?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::iteration_to_share_of_drop;

    #[test]
    fn share_of_drop_is_the_first_iteration_within_the_target() {
        // Drop 1.0 -> 0.5: 90% of it is reached at 0.55, first at index 3.
        let l = [1.0, 0.8, 0.6, 0.55, 0.5, 0.52];
        assert_eq!(iteration_to_share_of_drop(&l, 0.9), Some(3));
        assert_eq!(iteration_to_share_of_drop(&l, 1.0), Some(4));
        assert_eq!(iteration_to_share_of_drop(&l, 0.0), Some(0));
        // No drop, or a NaN: no answer.
        assert_eq!(iteration_to_share_of_drop(&[1.0, 1.0, 1.2], 0.9), None);
        assert_eq!(iteration_to_share_of_drop(&[1.0, f32::NAN], 0.9), None);
        assert_eq!(iteration_to_share_of_drop(&[], 0.9), None);
    }
}
