//! What a run reports: its per-frame records and the summary written to
//! `metrics.json`.

use crate::config::Schedule;
use crate::dataset::Frame;
use crate::eval::ate::AteResult;
use crate::report::profile::Profile;
use qqslam_core::camera::Pose;
use qqslam_core::slam::FrameReport;
use serde::Serialize;
use std::path::PathBuf;

/// Tracking (SLAM) or mapping with ground-truth poses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
pub enum Mode {
    /// Track every frame and map (`qqslam run`).
    Slam,
    /// Ground-truth poses, mapping only (`qqslam reconstruct`).
    Reconstruct,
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
    /// Factor the tracking learning rates were scaled by for this frame's
    /// interval (`tracking.reference_interval`; 1 when not tracked).
    pub lr_scale: f32,
    /// Tracking diverged and the constant-velocity pose was used.
    pub fell_back: bool,
    /// This frame became a keyframe.
    pub keyframe: bool,
    /// The frame's depth image had no valid pixel.
    pub no_valid_depth: bool,
    /// Wall time of the frame, milliseconds.
    pub ms: f64,
    #[serde(skip)]
    pub(crate) reference: usize,
    /// Frame index of the keyframe in slot `reference` when this frame was
    /// tracked: a long run reuses the slots of retired keyframes, and then the
    /// slot holds another keyframe's pose.
    #[serde(skip)]
    pub(crate) reference_frame: Option<u32>,
    #[serde(skip)]
    pub(crate) relative: Pose,
    #[serde(skip)]
    pub(crate) pose_at_time: Pose,
    #[serde(skip)]
    pub(crate) gt: Option<Pose>,
}

impl FrameRecord {
    pub(crate) fn new(dataset_index: usize, frame: &Frame, report: &FrameReport, ms: f64) -> Self {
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
            lr_scale: report.tracking.map_or(1.0, |t| t.lr_scale),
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

/// What re-fusion did over a run (`refusion` in `metrics.json`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct RefusionStats {
    /// Keyframes re-fused after a later adjustment moved them.
    pub refusions: usize,
    /// Moves past the thresholds left for a later keyframe by the per-keyframe
    /// budget (counted once per keyframe and adjustment).
    pub deferred: usize,
    /// Seconds spent re-fusing.
    pub seconds: f64,
    /// The most keyframes kept at once.
    pub kept_max: usize,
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
    /// Kernel form the run used (`qqslam_core::isa::Isa::name`).
    pub kernels: &'static str,
    /// How tracking and mapping shared the threads.
    pub schedule: Schedule,
    /// Where the time went under the concurrent schedule.
    pub concurrent: Option<ConcurrentStats>,
    /// Keyframes re-fused into the TSDF prior after later adjustments moved
    /// them (`tsdf.refuse_moved_keyframes`); `None` when off.
    pub refusion: Option<RefusionStats>,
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
    /// Where the frame loop's time went.
    pub profile: Profile,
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
    pub(crate) fn of(errors: &mut [f32]) -> Option<Self> {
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

/// Mean of `values`, or `None` when there are none.
pub(crate) fn mean(values: impl Iterator<Item = f64>) -> Option<f64> {
    let (sum, count) = values.fold((0.0, 0usize), |(s, c), v| (s + v, c + 1));
    (count > 0).then(|| sum / count as f64)
}

/// The first iteration (0-based) whose loss is at most
/// `first - share * (first - lowest)`; `None` without a drop (or with a
/// non-finite loss).
pub(crate) fn iteration_to_share_of_drop(losses: &[f32], share: f32) -> Option<usize> {
    let first = *losses.first()?;
    let lowest = losses.iter().copied().fold(f32::INFINITY, f32::min);
    if !(first.is_finite() && lowest.is_finite() && lowest < first) {
        return None;
    }
    let target = first - share * (first - lowest);
    losses.iter().position(|&l| l <= target)
}

/// Where the time of a concurrent run went.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct ConcurrentStats {
    /// First-frame map initialisation (on all threads, the tracker waiting), s.
    pub init_seconds: f64,
    /// Tracking thread busy tracking, s.
    pub tracking_busy_seconds: f64,
    /// Tracking thread waiting for a map after the initialisation, s.
    pub tracking_wait_seconds: f64,
    /// Tracking thread copying published maps into its snapshot, s.
    pub copy_seconds: f64,
    /// Snapshot copies (after the initialisation's).
    pub copies: usize,
    /// Mapping thread busy with keyframes after the initialisation, s.
    pub mapping_busy_seconds: f64,
    /// Seconds spent evaluating tracking batches.
    pub tracking_eval_seconds: f64,
    /// Tracking evaluations.
    pub tracking_evaluations: usize,
    /// Of those, how many kept to the tracker's own thread because the mapper
    /// was busy (the rest also ran on the mapper's idle core).
    pub tracking_single_thread_evaluations: usize,
    /// Seconds spent evaluating mapping batches (initialisation included).
    pub mapping_eval_seconds: f64,
    /// Mapping evaluations (initialisation included).
    pub mapping_evaluations: usize,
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
