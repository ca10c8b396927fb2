//! `qqslam run` (SLAM) and `qqslam reconstruct` (known poses): load a dataset,
//! drive the core's [`SlamSystem`] with a ray-parallel evaluator (or its two
//! halves on two threads, [`crate::engine::concurrent`]), and write the trajectory, mesh,
//! previews and metrics.

use crate::config::slam::slam_config;
use crate::config::{Config, Schedule};
use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::dataset::{Dataset, Frame};
use crate::engine::depth_eval::{depth_view_picks, mesh_depth_errors, preview_picks, previews};
use crate::engine::extract::{cull_to_observed, extract_mesh, wide_chunk_copy};
use crate::engine::outputs::{remove_stale_outputs, RUN_FILES};
use crate::engine::parallel::{ThreadedEvaluator, WorkerMemory};
use crate::engine::profile::TimedReceiver;
use crate::engine::refusion::{store_slots, Refusion};
use crate::eval::ate::ate;
use crate::io::{write_bytes, Overwrite};
use crate::mesh::cull::{CullParams, DepthRule};
use crate::mesh::ply::{write_ply, PlyFormat};
use crate::report::profile::Profile;
use crate::report::run_plots::{png, write_plots};
use crate::report::summary::{
    iteration_to_share_of_drop, mean, ConcurrentStats, FrameRecord, MeshCullStats, OutputSeconds,
    RefusionStats, RunSummary,
};
use anyhow::{bail, Context, Result};
use glam::Vec3;
use qqslam_core::camera::{Intrinsics, Pose};
use qqslam_core::encoding::SceneBound;
use qqslam_core::scene::SceneModel;
use qqslam_core::slam::{FrameReport, KeyframeStore, Mapper, RayEvaluator, SlamConfig, SlamSystem};
use qqslam_core::Arena;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

pub use crate::report::summary::Mode;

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

/// The bound: from the configuration, or estimated from `first` seen from `pose`.
pub fn scene_bound(cfg: &Config, first: &Frame, k: &Intrinsics, pose: &Pose) -> Result<SceneBound> {
    if !cfg.bound.auto {
        return Ok(cfg.bound.configured());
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

/// Refuses a configuration the schedule cannot run as asked: the concurrent
/// schedule fuses keyframes only, so it cannot fuse every tracked frame
/// (mapping at ground-truth poses, `gt_keyframes`, tracks nothing).
pub fn check_schedule(cfg: &Config, mode: Mode, gt_keyframes: bool) -> Result<()> {
    if mode == Mode::Slam
        && !gt_keyframes
        && cfg.tsdf.fuse_every_frame
        && cfg.runtime.schedule == Schedule::Concurrent
    {
        bail!(
            "key `tsdf.fuse_every_frame` = true needs `runtime.schedule = \"ray-parallel\"` \
             (`--schedule ray-parallel`): the concurrent schedule fuses keyframes only"
        );
    }
    Ok(())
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
    check_schedule(cfg, mode, opts.gt_keyframes)?;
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
    // Returns its seconds reading and decoding.
    let loader = move |tx: mpsc::SyncSender<(usize, crate::Result<Frame>)>| -> f64 {
        let mut decode = 0.0;
        for i in wanted {
            let t = Instant::now();
            let frame = ds.frame(i);
            decode += t.elapsed().as_secs_f64();
            if tx.send((i, frame)).is_err() {
                break;
            }
        }
        decode
    };
    let schedule = match mode {
        Mode::Slam if !opts.gt_keyframes => cfg.runtime.schedule,
        _ => Schedule::RayParallel,
    };
    let mut refusion = Refusion::new(&cfg.tsdf);
    if schedule == Schedule::Concurrent {
        let plan = Mapper::plan(slam_cfg)?;
        let mut memory = crate::engine::memory::arena_buffer(plan.bytes());
        let mut arena = Arena::new(&mut memory);
        let mut mapper = Mapper::new(*slam_cfg, &mut arena)?;
        let (slots, stats, mut profile, decode) = std::thread::scope(|s| {
            let decoding = s.spawn(move || loader(tx));
            let tracking_threads = cfg.runtime.tracking_threads;
            let run = crate::engine::concurrent::run(
                slam_cfg,
                &mut mapper,
                rx,
                &k,
                first_pose,
                threads,
                tracking_threads,
                refusion.as_mut(),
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
                    if n.is_multiple_of(10) || n == indices.len() {
                        let fps = n as f64 / loop_start.elapsed().as_secs_f64();
                        pb.set_message(format!("{fps:.2} fps"));
                    }
                    Ok(())
                },
            );
            let decode = join_loader(decoding);
            run.map(|(slots, stats, profile)| (slots, stats, profile, decode))
        })?;
        pb.finish_and_clear();
        let loop_seconds = loop_start.elapsed().as_secs_f64();
        profile.decode_seconds = decode;
        profile.refusion_seconds = refusion.as_ref().map_or(0.0, |r| r.stats().seconds);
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
            refusion: refusion.as_ref().map(Refusion::stats),
            profile,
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
    let mut eval = ThreadedEvaluator::new(&slam_cfg.scene, &mut worker_memory)?;
    let mut frame_wait_seconds = 0.0;
    let decode = std::thread::scope(|s| -> Result<f64> {
        let decoding = s.spawn(move || loader(tx));
        let mut received = TimedReceiver::new(rx);
        let looped = (|| -> Result<()> {
            let mut previous_timestamp: Option<f64> = None;
            for (n, (i, frame)) in received.by_ref().enumerate() {
                stop_if_interrupted(|| format!("at frame {} of {}", n + 1, indices.len()))?;
                let frame = frame?;
                if let Some(t) = previous_timestamp.replace(frame.timestamp) {
                    system.set_frame_interval((frame.timestamp - t) as f32);
                }
                let view = frame
                    .view()
                    .with_context(|| format!("frame {i} of {}", dataset_path.display()))?;
                let t = Instant::now();
                let report: Result<FrameReport, _> = match mode {
                    Mode::Slam if opts.gt_keyframes => {
                        let pose = frame.gt_pose.context("missing ground-truth pose")?;
                        system.process_frame_known_keyframes(&view, &k, pose, &mut eval)
                    }
                    Mode::Slam => {
                        system.process_frame(&view, &k, (n == 0).then_some(first_pose), &mut eval)
                    }
                    Mode::Reconstruct => {
                        let pose = frame.gt_pose.context("missing ground-truth pose")?;
                        system.map_known_pose(&view, &k, pose, &mut eval)
                    }
                };
                eval.stop_phase();
                let report = report?;
                if let (Some(r), Some(slot)) = (refusion.as_mut(), report.keyframe) {
                    let slots = store_slots(system.keyframes());
                    let tsdf = system.model_mut().tsdf_mut();
                    let parts = eval.fusion_parts();
                    r.after_keyframe(slot, &frame.depth, &slots, tsdf, &k, parts, &mut |p| {
                        eval.run_fusion(p)
                    })?;
                }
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
        })();
        frame_wait_seconds = received.waited;
        // Dropping the receiver stops a loader blocked on a full channel.
        drop(received);
        let decode = join_loader(decoding);
        looped.map(|()| decode)
    })?;
    pb.finish_and_clear();
    let eval_times = eval.times();
    let refusion = refusion.as_ref().map(Refusion::stats);
    let profile = Profile {
        decode_seconds: decode,
        frame_wait_seconds,
        phases: eval.phases(),
        refusion_seconds: refusion.map_or(0.0, |r| r.seconds),
        snapshot_copy_seconds: 0.0,
        tracking: eval_times.tracking,
        mapping: eval_times.mapping,
    };
    let times = LoopTimes {
        loop_seconds: loop_start.elapsed().as_secs_f64(),
        first_tracked_seconds: first_tracked,
        tracking_seconds: eval_times.tracking.seconds,
        mapping_seconds: eval_times.mapping.seconds,
        tracking_evaluations: eval_times.tracking.batches,
        mapping_evaluations: eval_times.mapping.batches,
        schedule,
        concurrent: None,
        refusion,
        profile,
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
    refusion: Option<RefusionStats>,
    profile: Profile,
}

/// The loader's seconds of reading and decoding; its panic (a bug) continues here.
fn join_loader(h: std::thread::ScopedJoinHandle<'_, f64>) -> f64 {
    h.join()
        .unwrap_or_else(|payload| std::panic::resume_unwind(payload))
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
    // Depth evaluation and meshing query a copy with larger chunks when the
    // map's are small; the map file is written from the model itself.
    let mut copy_memory = Vec::new();
    let copy = wide_chunk_copy(model, &mut copy_memory)?;
    let query_model = copy.as_ref().unwrap_or(model);
    let (depth_l1, surface) = previews(
        query_model,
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
            query_model,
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
        kernels: qqslam_core::isa::active().name(),
        fps: records.len() as f64 / loop_seconds,
        schedule: times.schedule,
        concurrent: times.concurrent,
        refusion: times.refusion,
        profile: times.profile,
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
