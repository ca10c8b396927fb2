//! The SLAM loop's building blocks, allocation-free: pose optimisation in the
//! tangent space ([`pose_adam`]), per-frame tracking ([`tracking`]), the
//! fixed-capacity keyframe ray store ([`keyframes`]), bundle adjustment over
//! keyframe rays ([`bundle`]), and the loop ([`system`]) built from a tracking
//! half ([`frontend`]) and a mapping half ([`mapper`]); tracking alone against
//! a loaded map ([`localizer`]).
//!
//! Work that a runtime may want to parallelise (evaluating the loss and its
//! gradients over a batch of rays) goes through the [`RayEvaluator`] trait:
//! [`SerialEvaluator`] runs the chunks one after the other; the desktop runtime
//! supplies a multi-threaded one.

pub mod bundle;
pub mod frontend;
pub mod keyframes;
pub mod localizer;
pub mod mapper;
pub mod pose_adam;
pub mod system;
pub mod tracking;
pub mod validate;

use crate::arena::{Arena, ArenaPlan};
use crate::glam::Vec3;
use crate::render::rays::{pose_terms, soa_rows};
use crate::render::{pose_gradient_about, LossNormalizers, LossTerms};
use crate::scene::{
    ChunkScratch, MapOptimizer, ModelGrads, Ray, SceneConfig, SceneError, SceneModel, Stage,
};
use crate::tsdf::{run_in_turn, FusePart};

pub use bundle::{BundleAdjuster, BundleConfig, BundleReport};
pub use frontend::{TrackedFrame, TrackingFrontEnd};
pub use keyframes::{KeyframeRay, KeyframeStore, KeyframeStoreConfig};
pub use localizer::Localizer;
pub use mapper::{KeyframeKind, KeyframeOutcome, Mapper};
pub use pose_adam::{PoseAdam, PoseAdamConfig};
pub use system::{FrameReport, SlamConfig, SlamSystem};
pub use tracking::{
    constant_velocity, recast_rays, sample_frame_rays, TrackResult, Tracker, TrackingConfig,
    MAX_TRACKING_ITERATIONS,
};
pub use validate::{Allowed, ConfigError, ConfigField};

/// Pose gradients per ray group: `grads[g]` receives `[d t, d omega]` (rotation
/// about `centres[g]`, the camera centre) summed over the rays of group `g`.
#[derive(Debug)]
pub struct PoseGroups<'g> {
    /// Group of each ray (`None`: every ray is in group 0).
    pub groups: Option<&'g [u16]>,
    /// Rotation centre of each group.
    pub centres: &'g [Vec3],
    /// Gradient per group, accumulated.
    pub grads: &'g mut [[f32; 6]],
}

/// What a batch evaluation should compute besides the loss.
#[derive(Debug)]
pub enum GradientRequest<'g, 'm> {
    /// Only pose gradients (tracking).
    Pose(PoseGroups<'g>),
    /// Parameter gradients (accumulated into `grads`) and optionally pose gradients.
    Map {
        /// Parameter gradients.
        grads: &'g mut ModelGrads<'m>,
        /// Pose gradients, when poses are optimised too.
        poses: Option<PoseGroups<'g>>,
    },
}

/// The part of the SLAM loop a thread is in, announced through
/// [`RayEvaluator::enter`] so that a runtime with a clock can profile the loop
/// (the core has no clock).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Phase {
    /// Tracking one frame: ray and sample draws, loss evaluations, pose steps.
    Tracking,
    /// Fusing a depth image into the TSDF prior (or re-fusing it at a refined pose).
    Fusion,
    /// Drawing a keyframe's rays into the keyframe store.
    KeyframeStore,
    /// Mapping: the first frame's initialisation or a bundle adjustment.
    Mapping,
}

impl Phase {
    /// Every phase, in loop order.
    pub const ALL: [Phase; 4] = [
        Phase::Tracking,
        Phase::Fusion,
        Phase::KeyframeStore,
        Phase::Mapping,
    ];
}

/// Evaluates the loss of a batch of rays with its gradients.
pub trait RayEvaluator {
    /// `z` holds `rays.len() * per_ray` sample depths (see
    /// [`SceneModel::samples_per_ray`]); `norm` the batch normalisers.
    fn evaluate(
        &mut self,
        model: &SceneModel<'_>,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        request: GradientRequest<'_, '_>,
    ) -> Result<LossTerms, SceneError>;

    /// Zeroes `grads` before a batch (a threaded evaluator splits the work).
    /// No default body: a wrapper that forgot to forward it would silently
    /// fall back to the serial path.
    fn zero_grads(&mut self, grads: &mut ModelGrads<'_>);

    /// `optimizer.step(model, grads)` (a threaded evaluator splits the hash
    /// table's update across its threads; the result is the same).
    fn optimizer_step(
        &mut self,
        optimizer: &mut MapOptimizer<'_>,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
    ) -> Result<(), SceneError>;

    /// Parts a TSDF fusion pass is split into for [`Self::run_fusion`] (1: not split).
    fn fusion_parts(&self) -> usize {
        1
    }

    /// Runs the parts of one TSDF fusion pass. Each writes only its own slab
    /// of the volume, so any order, or running them at once, gives the same
    /// volume; the default runs them in turn on the calling thread.
    fn run_fusion(&mut self, parts: &mut [FusePart<'_>]) {
        run_in_turn(parts);
    }

    /// The calling thread now works on `phase` until the next call. Only for
    /// profiling: the default ignores it, and nothing computed depends on it.
    fn enter(&mut self, phase: Phase) {
        let _ = phase;
    }
}

/// Runs the chunks of a batch one after the other on the calling thread.
#[derive(Debug)]
pub struct SerialEvaluator<'a> {
    chunk: ChunkScratch<'a>,
}

impl<'a> SerialEvaluator<'a> {
    /// Arena memory.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, SceneError> {
        ChunkScratch::plan(config)
    }

    /// An evaluator with its own chunk scratch.
    pub fn new(config: &SceneConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        Ok(Self {
            chunk: ChunkScratch::new(config, arena)?,
        })
    }

    /// Its chunk scratch, for point queries ([`SceneModel::query`]) between batches.
    #[inline]
    pub fn scratch(&mut self) -> &mut ChunkScratch<'a> {
        &mut self.chunk
    }
}

/// Evaluates `rays` chunk by chunk with `chunk`; the shared body of every evaluator
/// (a threaded one calls it on its share of the batch).
pub fn evaluate_chunks(
    model: &SceneModel<'_>,
    rays: &[Ray],
    z: &[f32],
    norm: &LossNormalizers,
    batch_points: usize,
    chunk: &mut ChunkScratch<'_>,
    request: GradientRequest<'_, '_>,
) -> Result<LossTerms, SceneError> {
    let mut ignore = |_| {};
    evaluate_chunks_staged(
        model,
        rays,
        z,
        norm,
        batch_points,
        chunk,
        request,
        &mut ignore,
    )
}

/// [`evaluate_chunks`], calling `on_stage(stage)` when each [`Stage`] of each
/// chunk *ends* ([`SceneModel::chunk_loss_staged`]'s stages, then
/// [`Stage::PoseGradient`] when pose gradients are asked for).
#[allow(clippy::too_many_arguments)]
pub fn evaluate_chunks_staged(
    model: &SceneModel<'_>,
    rays: &[Ray],
    z: &[f32],
    norm: &LossNormalizers,
    batch_points: usize,
    chunk: &mut ChunkScratch<'_>,
    request: GradientRequest<'_, '_>,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<LossTerms, SceneError> {
    let per_ray = model.samples_per_ray(rays.len(), z.len())?;
    let cr = model.config().chunk_rays;
    let mut terms = LossTerms::default();
    let (mut grads, poses) = match request {
        GradientRequest::Pose(p) => (None, Some(p)),
        GradientRequest::Map { grads, poses } => (Some(grads), poses),
    };
    let (groups, centres, mut pose_grads) = match poses {
        Some(p) => (p.groups, p.centres, Some(p.grads)),
        None => (None, &[][..], None),
    };
    let want_points = pose_grads.is_some();
    // `validate` (in `SceneModel::new`) keeps both sizes >= 1; max(1) drops the
    // zero-chunk-size panic path.
    let (cr, cz) = (cr.max(1), cr.saturating_mul(per_ray).max(1));
    for (ci, (c, zc)) in rays.chunks(cr).zip(z.chunks(cz)).enumerate() {
        let t = model.chunk_loss_staged(
            c,
            zc,
            norm,
            batch_points,
            chunk,
            grads.as_deref_mut(),
            want_points,
            on_stage,
        )?;
        terms.add(&t);
        let Some(out) = pose_grads.as_deref_mut() else {
            continue;
        };
        let n = zc.len();
        let (pts, g) = (chunk.points(), chunk.point_grads());
        match groups {
            None => {
                let centre = centres.first().copied().unwrap_or(Vec3::ZERO);
                let pg = pose_gradient_about(pts, g, n, centre);
                if let Some(o) = out.first_mut() {
                    for j in 0..6 {
                        o[j] += pg[j];
                    }
                }
            }
            Some(ids) => {
                // `chunk_loss` left `3 x n` points and gradients, `n = zc.len()`.
                let (Some([px, py, pz]), Some([gx, gy, gz])) = (soa_rows(pts, n), soa_rows(g, n))
                else {
                    continue;
                };
                // Per ray: its samples are contiguous in the chunk.
                for r in 0..c.len() {
                    let id = ids.get(ci * cr + r).copied().unwrap_or(0) as usize;
                    let (Some(o), Some(&centre)) = (out.get_mut(id), centres.get(id)) else {
                        continue;
                    };
                    let span = r * per_ray..(r + 1) * per_ray;
                    fn rows<'s>(
                        s: [&'s [f32]; 3],
                        span: &core::ops::Range<usize>,
                    ) -> [&'s [f32]; 3] {
                        s.map(|s| s.get(span.clone()).unwrap_or(&[]))
                    }
                    let (ray_points, ray_grads) =
                        (rows([px, py, pz], &span), rows([gx, gy, gz], &span));
                    for t in pose_terms(ray_points, ray_grads, centre) {
                        for (a, t) in o.iter_mut().zip(t) {
                            *a += t;
                        }
                    }
                }
            }
        }
        on_stage(Stage::PoseGradient);
    }
    Ok(terms)
}

impl RayEvaluator for SerialEvaluator<'_> {
    fn evaluate(
        &mut self,
        model: &SceneModel<'_>,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        request: GradientRequest<'_, '_>,
    ) -> Result<LossTerms, SceneError> {
        evaluate_chunks(model, rays, z, norm, z.len(), &mut self.chunk, request)
    }

    fn zero_grads(&mut self, grads: &mut ModelGrads<'_>) {
        grads.zero();
    }

    fn optimizer_step(
        &mut self,
        optimizer: &mut MapOptimizer<'_>,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
    ) -> Result<(), SceneError> {
        optimizer.step(model, grads)
    }
}
