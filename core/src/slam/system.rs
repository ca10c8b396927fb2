//! The whole QQ-SLAM loop over arena memory: first-frame map initialisation,
//! per-frame tracking with a constant-velocity guess and divergence fallback,
//! keyframes and bundle adjustment every `keyframe_every` frames, and the TSDF
//! prior fused at each keyframe with its tracked pose and re-fused (exactly)
//! with the pose bundle adjustment refined.
//!
//! [`SlamSystem`] runs the two halves in step on the caller's thread: the
//! [`TrackingFrontEnd`] tracks every frame against the [`Mapper`]'s model, and a
//! keyframe's bundle adjustment finishes before the next frame is tracked. A
//! runtime may drive the halves on separate threads instead (the tracker then
//! reads a snapshot of the map, see [`SceneModel::copy_from`]).
//!
//! By default only keyframes enter the TSDF: it is a prior for the networks, and
//! fusing a 256^3 volume for every frame costs more than tracking it.
//! `fuse_every_frame` fuses every other frame too, at its tracked pose, as the
//! paper does. Older keyframes are not re-fused when later bundle adjustments
//! move them again (that would need their depth images kept).

use super::bundle::{BundleConfig, BundleReport};
use super::frontend::TrackingFrontEnd;
use super::keyframes::{KeyframeStore, KeyframeStoreConfig};
use super::mapper::{KeyframeKind, KeyframeOutcome, Mapper};
use super::tracking::{TrackResult, TrackingConfig};
use super::validate::ConfigError;
use super::{Phase, RayEvaluator};
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::rng::SplitMix64;
use crate::scene::{MapLearningRates, SceneConfig, SceneError, SceneModel};

/// Every setting of the SLAM loop.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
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
    /// Fuse every frame, not only keyframes, into the TSDF (at its tracked or
    /// known pose); with `fuse_tsdf`.
    pub fuse_every_frame: bool,
    /// Optimise keyframe poses in bundle adjustment.
    pub optimize_keyframe_poses: bool,
    /// When bundle adjustment moves a keyframe, move the motion model's
    /// previous pose with it (see [`TrackingFrontEnd::finish_refined`]).
    pub refined_motion_model: bool,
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
            fuse_every_frame: false,
            optimize_keyframe_poses: true,
            refined_motion_model: true,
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

/// The SLAM system: both halves in step, one random stream.
#[derive(Debug)]
pub struct SlamSystem<'a> {
    front: TrackingFrontEnd<'a>,
    mapper: Mapper<'a>,
    rng: SplitMix64,
}

impl<'a> SlamSystem<'a> {
    /// Arena memory of the whole system (the evaluator's scratch is separate);
    /// refuses what [`SlamConfig::validate`] refuses.
    pub fn plan(config: &SlamConfig) -> Result<ArenaPlan, SceneError> {
        config.validate().map_err(ConfigError::into_scene)?;
        Ok(Mapper::plan(config)?.then(TrackingFrontEnd::plan(config)))
    }

    /// A fresh system; refuses what [`SlamConfig::validate`] refuses.
    pub fn new(config: SlamConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        config.validate().map_err(ConfigError::into_scene)?;
        Ok(Self {
            mapper: Mapper::new(config, arena)?,
            front: TrackingFrontEnd::new(config, arena)?,
            rng: SplitMix64::new(config.seed),
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &SlamConfig {
        self.mapper.config()
    }

    /// The scene model.
    #[must_use]
    pub fn model(&self) -> &SceneModel<'a> {
        self.mapper.model()
    }

    /// The scene model, mutable: for restoring a saved map
    /// ([`crate::persist::restore`]); the trajectory state is left as it is.
    #[must_use]
    pub fn model_mut(&mut self) -> &mut SceneModel<'a> {
        self.mapper.model_mut()
    }

    /// The keyframe store (final keyframe poses).
    #[must_use]
    pub fn keyframes(&self) -> &KeyframeStore<'a> {
        self.mapper.keyframes()
    }

    /// The mapping half.
    #[must_use]
    pub fn mapper(&self) -> &Mapper<'a> {
        &self.mapper
    }

    /// Frames processed.
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.front.frames()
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
        self.step(frame, k, first_pose, None, eval)
    }

    /// Diagnostic: like [`Self::process_frame`], but a keyframe enters the map
    /// at `known` (its ground truth) with poses fixed in bundle adjustment,
    /// while every frame, keyframes included, is still tracked and reported at
    /// its tracked pose. The trajectory then shows tracking error on a map
    /// without drift; compared with a normal run it splits tracking error from
    /// map drift.
    pub fn process_frame_known_keyframes(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        known: Pose,
        eval: &mut dyn RayEvaluator,
    ) -> Result<FrameReport, SceneError> {
        if !known.is_finite() {
            return Err(SceneError::BadConfig);
        }
        self.step(frame, k, Some(known), Some(known), eval)
    }

    /// Sets the time (s) between the next frame and the previous one, which
    /// scales the next frame's tracking learning rates and iterations
    /// ([`super::TrackingConfig::lr_scale`], [`super::TrackingConfig::iterations_for`]);
    /// without it the configured ones are used.
    pub fn set_frame_interval(&mut self, seconds: f32) {
        self.front.set_interval(seconds);
    }

    fn step(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        first_pose: Option<Pose>,
        known_keyframe: Option<Pose>,
        eval: &mut dyn RayEvaluator,
    ) -> Result<FrameReport, SceneError> {
        let index = self.front.frames();
        let mut report = self.empty_report(index);
        let mut tracked = None;
        let pose = if index == 0 {
            let pose = first_pose.filter(Pose::is_finite).unwrap_or(Pose::IDENTITY);
            let kind = KeyframeKind::Initial;
            self.keyframe(frame, k, pose, index, kind, eval, &mut report)?
        } else {
            let t = self
                .front
                .track(self.mapper.model(), frame, k, &mut self.rng, eval)?;
            report.tracking = Some(t.tracking);
            report.fell_back = t.fell_back;
            tracked = Some(t.pose);
            if !self.front.is_keyframe(index) {
                self.fuse_other_frame(frame, k, &t.pose, eval)?;
                t.pose
            } else if let Some(known) = known_keyframe {
                let kind = KeyframeKind::KnownPose;
                self.keyframe(frame, k, known, index, kind, eval, &mut report)?;
                t.pose
            } else {
                let kind = KeyframeKind::Tracked;
                self.keyframe(frame, k, t.pose, index, kind, eval, &mut report)?
            }
        };
        report.pose = pose;
        report.reference_keyframe = self.mapper.last_keyframe();
        let kf = self
            .mapper
            .keyframes()
            .pose(report.reference_keyframe)
            .unwrap_or(Pose::IDENTITY);
        report.relative = kf.inverse().compose(&pose);
        match tracked {
            Some(t) if self.config().refined_motion_model => self.front.finish_refined(t, pose),
            _ => self.front.finish(pose),
        }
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
        let index = self.front.frames();
        let mut report = self.empty_report(index);
        report.pose = pose;
        if index == 0 {
            let kind = KeyframeKind::Initial;
            self.keyframe(frame, k, pose, index, kind, eval, &mut report)?;
        } else if self.front.is_keyframe(index) {
            let kind = KeyframeKind::KnownPose;
            self.keyframe(frame, k, pose, index, kind, eval, &mut report)?;
        } else {
            self.fuse_other_frame(frame, k, &pose, eval)?;
        }
        self.front.finish(pose);
        Ok(report)
    }

    /// Fuses a frame that is not a keyframe, when `fuse_every_frame` asks.
    fn fuse_other_frame(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: &Pose,
        eval: &mut dyn RayEvaluator,
    ) -> Result<(), SceneError> {
        let c = *self.config();
        if c.fuse_tsdf && c.fuse_every_frame {
            eval.enter(Phase::Fusion);
            self.mapper.fuse_frame(frame, k, pose, eval)?;
        }
        Ok(())
    }

    fn empty_report(&self, index: u32) -> FrameReport {
        FrameReport {
            index,
            pose: Pose::IDENTITY,
            tracking: None,
            keyframe: None,
            bundle: None,
            fell_back: false,
            reference_keyframe: self.mapper.last_keyframe(),
            relative: Pose::IDENTITY,
        }
    }

    /// Inserts a keyframe into the map and notes it in `report`; returns the refined pose.
    #[allow(clippy::too_many_arguments)]
    fn keyframe(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: Pose,
        index: u32,
        kind: KeyframeKind,
        eval: &mut dyn RayEvaluator,
        report: &mut FrameReport,
    ) -> Result<Pose, SceneError> {
        let o: KeyframeOutcome =
            self.mapper
                .add_keyframe(frame, k, pose, index, kind, &mut self.rng, eval)?;
        report.keyframe = Some(o.slot);
        report.bundle = Some(o.bundle);
        Ok(o.pose)
    }
}
