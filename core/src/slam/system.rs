//! The whole QQ-SLAM loop over arena memory: first-frame map initialisation,
//! per-frame tracking with a constant-velocity guess and divergence fallback,
//! keyframes and bundle adjustment every `keyframe_every` frames, and the TSDF
//! prior fused at each keyframe with its tracked pose and re-fused (exactly)
//! with the pose bundle adjustment refined.
//!
//! Only keyframes enter the TSDF: it is a prior for the networks, and fusing a
//! 256^3 volume for every frame would cost more than tracking. Older keyframes
//! are not re-fused when later bundle adjustments move them again (that would
//! need their depth images kept).

use super::bundle::{BundleAdjuster, BundleConfig, BundleReport};
use super::keyframes::{KeyframeStore, KeyframeStoreConfig};
use super::tracking::{constant_velocity, TrackResult, Tracker, TrackingConfig};
use super::RayEvaluator;
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::rng::SplitMix64;
use crate::scene::{MapLearningRates, MapOptimizer, SceneConfig, SceneError, SceneModel};

/// Every setting of the SLAM loop.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SlamConfig {
    /// Scene model.
    pub scene: SceneConfig,
    /// Tracking.
    pub tracking: TrackingConfig,
    /// Bundle adjustment.
    pub bundle: BundleConfig,
    /// Keyframe store.
    pub keyframes: KeyframeStoreConfig,
    /// Map learning rates.
    pub rates: MapLearningRates,
    /// A keyframe (and a bundle adjustment) every this many frames (5).
    pub keyframe_every: u32,
    /// Mapping iterations on the first frame (200).
    pub init_iterations: usize,
    /// Rays per first-frame iteration (at most `bundle.rays`; 0: `bundle.rays`).
    pub init_rays: usize,
    /// Start tracking from the constant-velocity guess (else from the previous pose).
    pub constant_velocity: bool,
    /// Fuse the TSDF prior.
    pub fuse_tsdf: bool,
    /// Re-fuse each keyframe at its bundle-adjusted pose.
    pub refuse_tsdf: bool,
    /// Optimise keyframe poses in bundle adjustment.
    pub optimize_keyframe_poses: bool,
    /// A frame whose best tracking loss exceeds this multiple of the running
    /// average is treated as diverged (falls back to the constant-velocity guess).
    pub divergence_ratio: f32,
    /// Seed of every random choice (rays, samples).
    pub seed: u64,
}

impl Default for SlamConfig {
    fn default() -> Self {
        Self {
            scene: SceneConfig::default(),
            tracking: TrackingConfig::default(),
            bundle: BundleConfig::default(),
            keyframes: KeyframeStoreConfig::default(),
            rates: MapLearningRates::default(),
            keyframe_every: 5,
            init_iterations: 200,
            init_rays: 0,
            constant_velocity: true,
            fuse_tsdf: true,
            refuse_tsdf: true,
            optimize_keyframe_poses: true,
            divergence_ratio: 20.0,
            seed: 1,
        }
    }
}

/// What happened to one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FrameReport {
    /// Frame number (0 for the first frame processed).
    pub index: u32,
    /// The frame's pose estimate now.
    pub pose: Pose,
    /// Tracking outcome (none for the first frame).
    pub tracking: Option<TrackResult>,
    /// The keyframe slot this frame became, if any.
    pub keyframe: Option<usize>,
    /// Bundle adjustment run after this frame, if any.
    pub bundle: Option<BundleReport>,
    /// Tracking diverged and the constant-velocity guess was used instead.
    pub fell_back: bool,
    /// Keyframe slot the pose is expressed against (see [`Self::relative`]).
    pub reference_keyframe: usize,
    /// `T_keyframe^-1 T_frame`: compose with the keyframe's final pose to get this
    /// frame's final pose after later bundle adjustments.
    pub relative: Pose,
}

/// The SLAM system.
#[derive(Debug)]
pub struct SlamSystem<'a> {
    config: SlamConfig,
    model: SceneModel<'a>,
    optimizer: MapOptimizer<'a>,
    tracker: Tracker<'a>,
    bundle: BundleAdjuster<'a>,
    store: KeyframeStore<'a>,
    rng: SplitMix64,
    frames: u32,
    prev: Pose,
    prev2: Pose,
    last_keyframe: usize,
    loss_average: f64,
}

impl<'a> SlamSystem<'a> {
    /// Arena memory of the whole system (the evaluator's scratch is separate).
    pub fn plan(config: &SlamConfig) -> Result<ArenaPlan, SceneError> {
        let s = &config.scene;
        Ok(SceneModel::plan(s)?
            .then(MapOptimizer::plan(s)?)
            .then(Tracker::plan(&config.tracking, s))
            .then(BundleAdjuster::plan(
                &config.bundle,
                s,
                config.keyframes.max_keyframes,
            )?)
            .then(KeyframeStore::plan(&config.keyframes)))
    }

    /// A fresh system.
    pub fn new(config: SlamConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        if config.keyframe_every == 0
            || config.divergence_ratio.is_nan()
            || config.divergence_ratio <= 1.0
        {
            return Err(SceneError::BadConfig);
        }
        let s = &config.scene;
        Ok(Self {
            model: SceneModel::new(*s, arena)?,
            optimizer: MapOptimizer::new(s, config.rates, arena)?,
            tracker: Tracker::new(config.tracking, s, arena)?,
            bundle: BundleAdjuster::new(config.bundle, s, config.keyframes.max_keyframes, arena)?,
            store: KeyframeStore::new(config.keyframes, arena)?,
            rng: SplitMix64::new(config.seed),
            frames: 0,
            prev: Pose::IDENTITY,
            prev2: Pose::IDENTITY,
            last_keyframe: 0,
            loss_average: f64::NAN,
            config,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &SlamConfig {
        &self.config
    }

    /// The scene model.
    #[must_use]
    pub fn model(&self) -> &SceneModel<'a> {
        &self.model
    }

    /// The scene model, mutable: for restoring a saved map
    /// ([`crate::persist::restore`]); the trajectory state is left as it is.
    #[must_use]
    pub fn model_mut(&mut self) -> &mut SceneModel<'a> {
        &mut self.model
    }

    /// The keyframe store (final keyframe poses).
    #[must_use]
    pub fn keyframes(&self) -> &KeyframeStore<'a> {
        &self.store
    }

    /// Frames processed.
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Processes the next frame. `first_pose` sets the first frame's pose
    /// (identity when `None`) and is ignored afterwards.
    pub fn process_frame(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        first_pose: Option<Pose>,
        eval: &mut dyn RayEvaluator,
    ) -> Result<FrameReport, SceneError> {
        let index = self.frames;
        let mut report = FrameReport {
            index,
            pose: Pose::IDENTITY,
            tracking: None,
            keyframe: None,
            bundle: None,
            fell_back: false,
            reference_keyframe: self.last_keyframe,
            relative: Pose::IDENTITY,
        };
        let pose = if index == 0 {
            let pose = first_pose.filter(Pose::is_finite).unwrap_or(Pose::IDENTITY);
            let (it, rays) = (self.config.init_iterations, self.config.init_rays);
            self.add_keyframe(frame, k, pose, index, it, rays, false, eval, &mut report)?
        } else {
            let has_motion = index >= 2 && self.config.constant_velocity;
            let guess = if has_motion {
                constant_velocity(&self.prev, &self.prev2)
            } else {
                self.prev
            };
            let iterations = if index == 1 {
                self.config.tracking.warmup_iterations
            } else {
                self.config.tracking.iterations
            };
            let t = self.tracker.track_for(
                &self.model,
                frame,
                k,
                guess,
                iterations,
                &mut self.rng,
                eval,
            )?;
            let too_high = self.loss_average.is_finite()
                && t.best_loss > f64::from(self.config.divergence_ratio) * self.loss_average;
            let diverged = t.diverged || too_high || !t.pose.is_finite();
            report.tracking = Some(t);
            report.fell_back = diverged;
            let pose = if diverged { guess } else { t.pose };
            if !diverged {
                self.loss_average = if self.loss_average.is_finite() {
                    0.9 * self.loss_average + 0.1 * t.best_loss
                } else {
                    t.best_loss
                };
            }
            if index % self.config.keyframe_every == 0 {
                let opt = self.config.optimize_keyframe_poses;
                self.add_keyframe(frame, k, pose, index, 0, 0, opt, eval, &mut report)?
            } else {
                pose
            }
        };
        report.pose = pose;
        report.reference_keyframe = self.last_keyframe;
        let kf = self
            .store
            .pose(self.last_keyframe)
            .unwrap_or(Pose::IDENTITY);
        report.relative = kf.inverse().compose(&pose);
        self.prev2 = if index == 0 { pose } else { self.prev };
        self.prev = pose;
        self.frames += 1;
        #[cfg(feature = "defmt")]
        defmt::debug!(
            "qqslam frame {=u32}: loss {=f64}, keyframe {}, fell back {=bool}",
            index,
            report.tracking.map_or(f64::NAN, |t| t.best_loss),
            report.keyframe.map(|k| k as u32),
            report.fell_back
        );
        Ok(report)
    }

    /// Reconstruction mode (known poses, no tracking): the first frame initialises
    /// the map, every `keyframe_every`-th frame becomes a keyframe followed by
    /// bundle adjustment with fixed poses; other frames are only recorded.
    pub fn map_known_pose(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: Pose,
        eval: &mut dyn RayEvaluator,
    ) -> Result<FrameReport, SceneError> {
        if !pose.is_finite() {
            return Err(SceneError::BadConfig);
        }
        let index = self.frames;
        let mut report = FrameReport {
            index,
            pose,
            tracking: None,
            keyframe: None,
            bundle: None,
            fell_back: false,
            reference_keyframe: self.last_keyframe,
            relative: Pose::IDENTITY,
        };
        if index == 0 {
            let (it, rays) = (self.config.init_iterations, self.config.init_rays);
            self.add_keyframe(frame, k, pose, index, it, rays, false, eval, &mut report)?;
        } else if index % self.config.keyframe_every == 0 {
            self.add_keyframe(frame, k, pose, index, 0, 0, false, eval, &mut report)?;
        }
        report.pose = pose;
        self.prev2 = self.prev;
        self.prev = pose;
        self.frames += 1;
        Ok(report)
    }

    /// Stores a keyframe, fuses it, runs bundle adjustment, re-fuses it at the
    /// refined pose; returns the refined pose.
    #[allow(clippy::too_many_arguments)]
    fn add_keyframe(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: Pose,
        index: u32,
        iterations: usize,
        rays: usize,
        optimize_poses: bool,
        eval: &mut dyn RayEvaluator,
        report: &mut FrameReport,
    ) -> Result<Pose, SceneError> {
        if self.config.fuse_tsdf {
            self.model.tsdf_mut().fuse(&frame.depth, k, &pose)?;
        }
        let slot = self.store.add(frame, k, &pose, index, &mut self.rng)?;
        let b = self.bundle.run(
            &mut self.model,
            &mut self.optimizer,
            &mut self.store,
            Some((frame, k, slot)),
            iterations,
            rays,
            optimize_poses,
            &mut self.rng,
            eval,
        )?;
        let refined = self.store.pose(slot).unwrap_or(pose);
        if self.config.fuse_tsdf && self.config.refuse_tsdf && refined != pose {
            self.model
                .tsdf_mut()
                .refuse(&frame.depth, k, &pose, &refined)?;
        }
        report.keyframe = Some(slot);
        report.bundle = Some(b);
        self.last_keyframe = slot;
        Ok(refined)
    }
}
