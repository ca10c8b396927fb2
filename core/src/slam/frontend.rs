//! The tracking half of the SLAM loop: per-frame tracking with the
//! constant-velocity guess, the longer warm-up on the second frame, the
//! divergence fallback and the running loss average. It only reads a map, so a
//! runtime can drive it on its own thread against a snapshot of the mapper's
//! model ([`super::system`] drives it in step with the [`super::Mapper`]).

use super::system::SlamConfig;
use super::tracking::{constant_velocity, TrackResult, Tracker};
use super::RayEvaluator;
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::rng::SplitMix64;
use crate::scene::{SceneError, SceneModel};

/// One tracked frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackedFrame {
    /// The pose estimate: the lowest-loss pose, or the initial guess if tracking diverged.
    pub pose: Pose,
    /// The initial guess tracking started from.
    pub guess: Pose,
    /// Tracking outcome.
    pub tracking: TrackResult,
    /// Tracking diverged and the guess was used instead.
    pub fell_back: bool,
}

/// Tracking state across frames: the tracker's buffers and the motion model.
#[derive(Debug)]
pub struct TrackingFrontEnd<'a> {
    config: SlamConfig,
    tracker: Tracker<'a>,
    frames: u32,
    prev: Pose,
    prev2: Pose,
    loss_average: f64,
}

impl<'a> TrackingFrontEnd<'a> {
    /// Arena memory.
    #[must_use]
    pub fn plan(config: &SlamConfig) -> ArenaPlan {
        Tracker::plan(&config.tracking, &config.scene)
    }

    /// A front end before its first frame.
    pub fn new(config: SlamConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        if config.keyframe_every == 0
            || config.divergence_ratio.is_nan()
            || config.divergence_ratio <= 1.0
        {
            return Err(SceneError::BadConfig);
        }
        Ok(Self {
            tracker: Tracker::new(config.tracking, &config.scene, arena)?,
            config,
            frames: 0,
            prev: Pose::IDENTITY,
            prev2: Pose::IDENTITY,
            loss_average: f64::NAN,
        })
    }

    /// Frames finished so far (the index of the next frame).
    #[inline]
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.frames
    }

    /// Whether frame `index` becomes a keyframe (every `keyframe_every`-th, from 0).
    #[inline]
    #[must_use]
    pub fn is_keyframe(&self, index: u32) -> bool {
        index % self.config.keyframe_every == 0
    }

    /// Tracks the next frame (index [`Self::frames`], at least 1) against `model`
    /// from the constant-velocity guess; falls back to the guess when tracking
    /// diverges or its best loss exceeds `divergence_ratio` times the running
    /// average. Call [`Self::finish`] with the frame's pose afterwards.
    pub fn track(
        &mut self,
        model: &SceneModel<'_>,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        rng: &mut SplitMix64,
        eval: &mut dyn RayEvaluator,
    ) -> Result<TrackedFrame, SceneError> {
        let index = self.frames;
        if index == 0 {
            // The first frame has a given pose; there is nothing to track against.
            return Err(SceneError::BadConfig);
        }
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
        let t = self
            .tracker
            .track_for(model, frame, k, guess, iterations, rng, eval)?;
        let too_high = self.loss_average.is_finite()
            && t.best_loss > f64::from(self.config.divergence_ratio) * self.loss_average;
        let diverged = t.diverged || too_high || !t.pose.is_finite();
        if !diverged {
            self.loss_average = if self.loss_average.is_finite() {
                0.9 * self.loss_average + 0.1 * t.best_loss
            } else {
                t.best_loss
            };
        }
        Ok(TrackedFrame {
            pose: if diverged { guess } else { t.pose },
            guess,
            tracking: t,
            fell_back: diverged,
        })
    }

    /// Ends the current frame with its pose estimate (for a keyframe, whatever
    /// the caller has: the bundle-adjusted pose when mapping ran in step, the
    /// tracked pose when it runs behind), which the motion model extrapolates.
    pub fn finish(&mut self, pose: Pose) {
        self.prev2 = if self.frames == 0 { pose } else { self.prev };
        self.prev = pose;
        self.frames = self.frames.saturating_add(1);
    }
}
