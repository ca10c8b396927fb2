//! Pose-only tracking of one frame against the frozen map (QQ-SLAM "Details in
//! SLAM"): constant-velocity initial guess, a few Adam iterations on the pose
//! over freshly sampled rays each, and the lowest-loss pose kept.

use super::pose_adam::{PoseAdam, PoseAdamConfig};
use super::{GradientRequest, PoseGroups, RayEvaluator};
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::render::{LossNormalizers, LossTerms, SamplingConfig};
use crate::rng::SplitMix64;
use crate::scene::{sample_batch_with, Ray, SceneConfig, SceneError, SceneModel};
use crate::tsdf::TsdfVolume;
use glam::Vec3;

/// Most tracking iterations per frame (the loss record is fixed-size).
pub const MAX_TRACKING_ITERATIONS: usize = 64;

/// Tracking settings (METHOD.md: 10 iterations on 1024 rays, 20 px border, lr 1e-3).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TrackingConfig {
    /// Iterations per frame (at most [`MAX_TRACKING_ITERATIONS`]).
    pub iterations: usize,
    /// Rays per iteration.
    pub rays: usize,
    /// Pixels excluded at each image border.
    pub border: u32,
    /// Pose optimiser.
    pub adam: PoseAdamConfig,
    /// Colour loss below which a frame counts as converged (2e-4).
    pub converged_rgb: f32,
    /// Fewer sampled rays with valid depth than this share marks the frame diverged.
    pub min_valid_depth: f32,
    /// Learning-rate ratio between the last and the first iteration: the rate
    /// decays geometrically from `adam.lr_*` to `lr_final_ratio * adam.lr_*`, so
    /// early iterations can correct a large constant-velocity error and late ones
    /// settle (1: constant rate).
    pub lr_final_ratio: f32,
    /// Iterations for a frame without a motion estimate (the second frame of a
    /// sequence, where the constant-velocity guess is just the previous pose):
    /// Adam moves a pose by about one learning rate per iteration, so 10
    /// iterations at 1e-3 cannot undo more than ~1 cm of unmodelled motion.
    /// At least `iterations`, at most [`MAX_TRACKING_ITERATIONS`].
    pub warmup_iterations: usize,
    /// Draw fresh pixels and sample depths every iteration (Co-SLAM's choice).
    /// Off (the default), a frame's iterations share one set of pixels and
    /// sample depths, re-cast from the current pose: the losses of different
    /// iterations are then comparable, so "keep the lowest-loss pose" picks the
    /// best pose rather than the luckiest ray batch (with fresh rays the batch
    /// noise, ~10% of the loss, exceeds the change the pose makes).
    pub resample_rays: bool,
    /// Sample only pixels whose surface the map's TSDF has observed (see
    /// [`sample_frame_rays`]).
    pub observed_only: bool,
    /// Frame interval (s) the learning rates `adam.lr_*` are set for. Tracking
    /// starts from the constant-velocity guess, whose error (the unmodelled
    /// acceleration) grows with the square of the time since the previous
    /// frame, so a frame that came `dt` after it runs with the rates scaled by
    /// `(dt / reference_interval)^2` (see [`Self::lr_scale`]). 0: no scaling.
    pub reference_interval: f32,
    /// Bound on that scale: within `1 / max_lr_scale ..= max_lr_scale` (at least 1).
    pub max_lr_scale: f32,
    /// Also scale the iterations by `dt / reference_interval` (within
    /// `1..=MAX_TRACKING_ITERATIONS`): the same tracking work per second of
    /// input, so a camera at a third of the rate gets three times the
    /// iterations per frame (see [`Self::iterations_for`]).
    pub scale_iterations: bool,
    /// End a frame early once its lowest loss has not fallen by more than
    /// `stop_tolerance` (relative) for this many iterations: the iterations
    /// left would return the same lowest-loss pose or one no better than the
    /// tolerance (0: always run every iteration).
    pub stop_patience: usize,
    /// The relative loss decrease that counts as progress for `stop_patience`
    /// (in `0..1`).
    pub stop_tolerance: f32,
    /// Stratified samples per tracking ray; 0: the scene's
    /// `sampling.stratified`, which is also the most allowed (the chunk
    /// buffers are sized for it). The near-surface samples, which carry most
    /// of the pose's depth and colour signal, are the scene's either way.
    pub stratified_samples: usize,
    /// When positive, tracking's stratified samples of a ray with depth `d`
    /// cover `[near, min(far, d + depth_margin)]` (as
    /// `SamplingConfig::depth_margin` does for every ray); 0: the scene's.
    pub depth_margin: f32,
}

impl Default for TrackingConfig {
    fn default() -> Self {
        Self {
            iterations: 10,
            rays: 1024,
            border: 20,
            adam: PoseAdamConfig::default(),
            converged_rgb: 2e-4,
            min_valid_depth: 0.05,
            lr_final_ratio: 1.0,
            warmup_iterations: 30,
            resample_rays: false,
            observed_only: true,
            reference_interval: 1.0 / 30.0,
            max_lr_scale: 16.0,
            scale_iterations: true,
            stop_patience: 0,
            stop_tolerance: 0.0,
            stratified_samples: 0,
            depth_margin: 0.0,
        }
    }
}

impl TrackingConfig {
    /// Whether every field is in range.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        (1..=MAX_TRACKING_ITERATIONS).contains(&self.iterations)
            && (self.iterations..=MAX_TRACKING_ITERATIONS).contains(&self.warmup_iterations)
            && self.rays > 0
            && self.adam.is_valid()
            && self.converged_rgb.is_finite()
            && (0.0..=1.0).contains(&self.min_valid_depth)
            && self.lr_final_ratio.is_finite()
            && self.lr_final_ratio > 0.0
            && self.reference_interval.is_finite()
            && self.reference_interval >= 0.0
            && self.max_lr_scale.is_finite()
            && self.max_lr_scale >= 1.0
            && (0.0..1.0).contains(&self.stop_tolerance)
            && self.depth_margin.is_finite()
            && self.depth_margin >= 0.0
    }

    /// The sampling of tracking rays: the scene's, with this configuration's
    /// stratified count and depth margin where they are set.
    #[must_use]
    pub fn sampling(&self, scene: &SamplingConfig) -> SamplingConfig {
        SamplingConfig {
            stratified: if self.stratified_samples == 0 {
                scene.stratified
            } else {
                self.stratified_samples.min(scene.stratified)
            },
            depth_margin: if self.depth_margin > 0.0 {
                self.depth_margin
            } else {
                scene.depth_margin
            },
            ..*scene
        }
    }

    /// The interval over the reference interval, or `None` when the
    /// configured rates and iterations hold: no or a bad interval, no
    /// reference, or within 10% of it (timestamp jitter of a camera at its
    /// nominal rate).
    fn interval_ratio(&self, interval: Option<f32>) -> Option<f32> {
        let dt = interval?;
        if !(dt.is_finite() && dt > 0.0 && self.reference_interval > 0.0) {
            return None;
        }
        let ratio = dt / self.reference_interval;
        (ratio.is_finite() && !(0.9..=1.1).contains(&ratio)).then_some(ratio)
    }

    /// Tracking iterations for a frame that came `interval` seconds after the
    /// previous one: `iterations * interval / reference_interval`, rounded,
    /// within `1..=MAX_TRACKING_ITERATIONS`, with `scale_iterations`; else
    /// (and whenever [`Self::lr_scale`] keeps the rates) `iterations`.
    #[must_use]
    pub fn iterations_for(&self, interval: Option<f32>) -> usize {
        match self.interval_ratio(interval) {
            Some(ratio) if self.scale_iterations => {
                let n = libm::roundf(self.iterations as f32 * ratio);
                // `as` saturates; NaN cannot occur (finite ratio, finite count).
                (n as usize).clamp(1, MAX_TRACKING_ITERATIONS)
            }
            _ => self.iterations,
        }
    }

    /// The learning-rate scale for a frame that came `interval` seconds after
    /// the previous one: `(interval / reference_interval)^2` within
    /// `1 / max_lr_scale ..= max_lr_scale`. An interval within 10% of the
    /// reference (timestamp jitter of a camera at its nominal rate) keeps the
    /// configured rates exactly, as do an unknown (`None`), non-positive or
    /// non-finite interval and `reference_interval == 0`.
    #[must_use]
    pub fn lr_scale(&self, interval: Option<f32>) -> f32 {
        let Some(ratio) = self.interval_ratio(interval) else {
            return 1.0;
        };
        let max = if self.max_lr_scale.is_finite() {
            self.max_lr_scale.max(1.0)
        } else {
            1.0
        };
        // max/min, not clamp: clamp carries a panic path (its min <= max check).
        (ratio * ratio).max(1.0 / max).min(max)
    }
}

/// The outcome of tracking one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackResult {
    /// The lowest-loss pose seen.
    pub pose: Pose,
    /// Its total loss.
    pub best_loss: f64,
    /// Iteration that produced it.
    pub best_iteration: usize,
    /// First iteration whose colour loss fell below the threshold.
    pub converged_at: Option<usize>,
    /// Total loss per iteration.
    pub losses: [f32; MAX_TRACKING_ITERATIONS],
    /// Colour loss per iteration.
    pub rgb_losses: [f32; MAX_TRACKING_ITERATIONS],
    /// Iterations run.
    pub iterations: usize,
    /// Share of sampled rays with valid depth (first iteration).
    pub valid_depth: f32,
    /// The factor the learning rates were multiplied by.
    pub lr_scale: f32,
    /// Too few valid depths or a non-finite loss/pose: the caller should fall back.
    pub diverged: bool,
}

/// `T_t = T_{t-1} T_{t-2}^{-1} T_{t-1}`: the previous motion applied once more.
#[must_use]
pub fn constant_velocity(prev: &Pose, prev2: &Pose) -> Pose {
    let motion = prev.compose(&prev2.inverse());
    let p = motion.compose(prev);
    if p.is_finite() {
        p
    } else {
        *prev
    }
}

/// Draws of a pixel before [`sample_frame_rays`] keeps one whose surface the
/// map has not observed.
pub const OBSERVED_DRAWS: usize = 8;

/// Fills `out` with rays through uniformly random pixels of `frame` (excluding
/// `border` pixels at each side) seen from `pose`; returns how many have valid
/// depth. Rays without valid depth carry depth 0.
///
/// With `observed`, a pixel whose depth back-projects (from `pose`) to a point
/// no fused frame saw is drawn again, up to [`OBSERVED_DRAWS`] times: the map
/// predicts nothing there yet, and such rays pull the pose towards whatever it
/// does predict (newly revealed surfaces at the image edges and behind
/// occluders; the same role as SplaTAM's silhouette mask).
pub fn sample_frame_rays(
    frame: &FrameView<'_>,
    k: &Intrinsics,
    pose: &Pose,
    border: u32,
    observed: Option<&TsdfVolume<'_>>,
    rng: &mut SplitMix64,
    out: &mut [Ray],
) -> usize {
    let (w, h) = (frame.depth.width(), frame.depth.height());
    let b = border
        .min(w.saturating_sub(1) / 2)
        .min(h.saturating_sub(1) / 2);
    let (uw, vh) = (w - 2 * b, h - 2 * b);
    let draws = if observed.is_some() {
        OBSERVED_DRAWS
    } else {
        1
    };
    let mut valid = 0;
    for ray in out.iter_mut() {
        let (mut u, mut v, mut dir) = (0, 0, Vec3::ZERO);
        let mut depth = 0.0;
        for _ in 0..draws {
            u = b + rng.below(uw);
            v = b + rng.below(vh);
            depth = frame.depth.valid_at(u, v).unwrap_or(0.0);
            dir = pose.transform_vector(k.ray_direction(u as f32, v as f32));
            let seen = |tsdf: &TsdfVolume<'_>| tsdf.observed(pose.translation + dir * depth);
            if depth <= 0.0 || observed.is_none_or(seen) {
                break;
            }
        }
        valid += usize::from(depth > 0.0);
        let rgb = frame.rgb.at(u, v).unwrap_or([0.0; 3]);
        *ray = Ray {
            origin: pose.translation.into(),
            dir: dir.into(),
            rgb,
            depth,
        };
    }
    valid
}

/// Writes into `out` the rays of `cast` (cast from `from`) seen from `pose`:
/// the same pixels, colours, depths and sample depths along the ray, with the
/// origin and direction moved by `pose from^-1`.
pub fn recast_rays(cast: &[Ray], from: &Pose, pose: &Pose, out: &mut [Ray]) {
    let delta = pose.compose(&from.inverse());
    for (ray, c) in out.iter_mut().zip(cast) {
        *ray = Ray {
            origin: pose.translation.into(),
            dir: delta.transform_vector(c.dir.into()).into(),
            ..*c
        };
    }
}

/// Tracking buffers: the rays and sample depths of one iteration, and the rays
/// as first cast (re-cast from the current pose when rays are not resampled).
#[derive(Debug)]
pub struct Tracker<'a> {
    config: TrackingConfig,
    rays: &'a mut [Ray],
    cast: &'a mut [Ray],
    z: &'a mut [f32],
}

impl<'a> Tracker<'a> {
    /// Arena memory.
    #[must_use]
    pub fn plan(config: &TrackingConfig, scene: &SceneConfig) -> ArenaPlan {
        ArenaPlan::new()
            .with::<Ray>(config.rays)
            .with::<Ray>(config.rays)
            .with::<f32>(
                config
                    .rays
                    .saturating_mul(config.sampling(&scene.sampling).per_ray()),
            )
    }

    /// A tracker with its buffers carved from `arena`.
    pub fn new(
        config: TrackingConfig,
        scene: &SceneConfig,
        arena: &mut Arena<'a>,
    ) -> Result<Self, SceneError> {
        if !config.is_valid() {
            return Err(SceneError::BadConfig);
        }
        Ok(Self {
            config,
            rays: arena.alloc(config.rays)?,
            cast: arena.alloc(config.rays)?,
            z: arena.alloc(
                config
                    .rays
                    .saturating_mul(config.sampling(&scene.sampling).per_ray()),
            )?,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &TrackingConfig {
        &self.config
    }

    /// Tracks `frame` starting from `initial` with the configured iterations.
    pub fn track(
        &mut self,
        model: &SceneModel<'_>,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        initial: Pose,
        rng: &mut SplitMix64,
        eval: &mut dyn RayEvaluator,
    ) -> Result<TrackResult, SceneError> {
        let iterations = self.config.iterations;
        self.track_for(model, frame, k, initial, iterations, 1.0, rng, eval)
    }

    /// Tracks `frame` starting from `initial` for `iterations` iterations
    /// (clamped to `1..=MAX_TRACKING_ITERATIONS`), with the learning rates
    /// multiplied by `lr_scale` (a non-finite or non-positive scale counts as 1).
    #[allow(clippy::too_many_arguments)]
    pub fn track_for(
        &mut self,
        model: &SceneModel<'_>,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        initial: Pose,
        iterations: usize,
        lr_scale: f32,
        rng: &mut SplitMix64,
        eval: &mut dyn RayEvaluator,
    ) -> Result<TrackResult, SceneError> {
        let lr_scale = if lr_scale.is_finite() && lr_scale > 0.0 {
            lr_scale
        } else {
            1.0
        };
        let mut cfg = TrackingConfig {
            iterations: iterations.clamp(1, MAX_TRACKING_ITERATIONS),
            ..self.config
        };
        cfg.adam.lr_rotation *= lr_scale;
        cfg.adam.lr_translation *= lr_scale;
        let scene = model.config();
        let sampling = cfg.sampling(&scene.sampling);
        let mut pose = initial;
        let mut adam = PoseAdam::new();
        let mut result = TrackResult {
            pose: initial,
            best_loss: f64::INFINITY,
            best_iteration: 0,
            converged_at: None,
            losses: [0.0; MAX_TRACKING_ITERATIONS],
            rgb_losses: [0.0; MAX_TRACKING_ITERATIONS],
            iterations: 0,
            valid_depth: 0.0,
            lr_scale,
            diverged: false,
        };
        let mut norm = LossNormalizers::default();
        let mut progress_at = 0usize;
        for it in 0..cfg.iterations {
            if it == 0 || cfg.resample_rays {
                let observed = cfg.observed_only.then(|| model.tsdf());
                let valid =
                    sample_frame_rays(frame, k, &pose, cfg.border, observed, rng, self.rays);
                if it == 0 {
                    result.valid_depth = valid as f32 / self.rays.len() as f32;
                    if result.valid_depth < cfg.min_valid_depth {
                        result.diverged = true;
                        return Ok(result);
                    }
                    crate::error::copy_exact(self.cast, self.rays)?;
                }
                norm = sample_batch_with(&sampling, scene.truncation, self.rays, self.z, rng)?;
            } else {
                recast_rays(self.cast, &initial, &pose, self.rays);
            }
            let mut g = [[0.0f32; 6]; 1];
            let centres = [pose.translation];
            let terms: LossTerms = eval.evaluate(
                model,
                self.rays,
                self.z,
                &norm,
                GradientRequest::Pose(PoseGroups {
                    groups: None,
                    centres: &centres,
                    grads: &mut g,
                }),
            )?;
            let loss = terms.total(&scene.loss);
            result.losses[it] = loss as f32;
            result.rgb_losses[it] = terms.rgb as f32;
            result.iterations = it + 1;
            if !loss.is_finite() {
                result.diverged = true;
                break;
            }
            if result.converged_at.is_none() && terms.rgb < f64::from(cfg.converged_rgb) {
                result.converged_at = Some(it);
            }
            if loss < result.best_loss * (1.0 - f64::from(cfg.stop_tolerance)) {
                progress_at = it;
            }
            if loss < result.best_loss {
                result.best_loss = loss;
                result.best_iteration = it;
                result.pose = pose;
            }
            if cfg.stop_patience > 0 && it.saturating_sub(progress_at) >= cfg.stop_patience {
                break;
            }
            let decay = if cfg.iterations > 1 {
                libm::powf(cfg.lr_final_ratio, it as f32 / (cfg.iterations - 1) as f32)
            } else {
                1.0
            };
            let step_cfg = PoseAdamConfig {
                lr_rotation: cfg.adam.lr_rotation * decay,
                lr_translation: cfg.adam.lr_translation * decay,
                ..cfg.adam
            };
            adam.step(&step_cfg, &mut pose, g[0]);
            if !pose.is_finite() {
                result.diverged = true;
                break;
            }
        }
        Ok(result)
    }
}

#[cfg(test)]
mod tests {
    use super::TrackingConfig;

    #[test]
    fn the_learning_rate_scale_grows_with_the_square_of_the_interval() {
        let c = TrackingConfig::default();
        let r = c.reference_interval;
        assert_eq!(c.lr_scale(None), 1.0);
        assert_eq!(c.lr_scale(Some(r)), 1.0);
        // Timestamp jitter of a camera at its nominal rate changes nothing.
        assert_eq!(c.lr_scale(Some(1.08 * r)), 1.0);
        assert_eq!(c.lr_scale(Some(0.92 * r)), 1.0);
        assert!((c.lr_scale(Some(3.0 * r)) - 9.0).abs() < 1e-4);
        assert!((c.lr_scale(Some(0.5 * r)) - 0.25).abs() < 1e-6);
        // Bounded both ways.
        assert_eq!(c.lr_scale(Some(100.0 * r)), c.max_lr_scale);
        assert_eq!(c.lr_scale(Some(1e-3 * r)), 1.0 / c.max_lr_scale);
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            assert_eq!(c.lr_scale(Some(bad)), 1.0, "{bad}");
        }
        let off = TrackingConfig {
            reference_interval: 0.0,
            ..c
        };
        assert_eq!(off.lr_scale(Some(3.0 * r)), 1.0);
    }

    #[test]
    fn the_iterations_grow_with_the_interval_when_asked_to() {
        let c = TrackingConfig::default();
        let r = c.reference_interval;
        assert_eq!(c.iterations_for(None), c.iterations);
        assert_eq!(c.iterations_for(Some(1.05 * r)), c.iterations);
        assert_eq!(c.iterations_for(Some(3.0 * r)), 3 * c.iterations);
        assert_eq!(c.iterations_for(Some(0.5 * r)), c.iterations / 2);
        assert_eq!(
            c.iterations_for(Some(1e3 * r)),
            super::MAX_TRACKING_ITERATIONS
        );
        assert_eq!(c.iterations_for(Some(1e-6 * r)), 1);
        assert_eq!(c.iterations_for(Some(f32::NAN)), c.iterations);
        let fixed = TrackingConfig {
            scale_iterations: false,
            ..c
        };
        assert_eq!(fixed.iterations_for(Some(3.0 * r)), c.iterations);
    }
}
