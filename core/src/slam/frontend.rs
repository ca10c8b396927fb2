//! The tracking half of the SLAM loop: per-frame tracking with the
//! constant-velocity guess, the longer warm-up on the second frame, the
//! divergence fallback and the running loss average. It only reads a map, so a
//! runtime can drive it on its own thread against a snapshot of the mapper's
//! model ([`super::system`] drives it in step with the [`super::Mapper`]).

use super::system::SlamConfig;
use super::tracking::{constant_velocity, TrackResult, Tracker};
use super::{Phase, RayEvaluator};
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
    interval: Option<f32>,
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
            interval: None,
        })
    }

    /// Forgets every frame, the motion model and the loss average: the next
    /// finished frame is frame 0 again.
    pub fn restart(&mut self) {
        self.frames = 0;
        self.prev = Pose::IDENTITY;
        self.prev2 = Pose::IDENTITY;
        self.loss_average = f64::NAN;
        self.interval = None;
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
        // `keyframe_every >= 1` (`new`); checked_rem drops the divide-by-zero path.
        index.checked_rem(self.config.keyframe_every) == Some(0)
    }

    /// Sets the time (s) between the next frame and the previous one, which
    /// scales the tracking learning rates and iterations
    /// ([`TrackingConfig::lr_scale`], [`TrackingConfig::iterations_for`]); it
    /// holds for the next frame only. Without it the configured ones are used.
    ///
    /// [`TrackingConfig::lr_scale`]: super::tracking::TrackingConfig::lr_scale
    /// [`TrackingConfig::iterations_for`]: super::tracking::TrackingConfig::iterations_for
    pub fn set_interval(&mut self, seconds: f32) {
        self.interval = Some(seconds);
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
        eval.enter(Phase::Tracking);
        let guess = self.guess();
        let tracking = &self.config.tracking;
        let iterations = tracking.iterations_for(self.interval);
        let iterations = if index == 1 {
            tracking.warmup_iterations.max(iterations)
        } else {
            iterations
        };
        let lr_scale = tracking.lr_scale(self.interval);
        let t = self
            .tracker
            .track_for(model, frame, k, guess, iterations, lr_scale, rng, eval)?;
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

    /// Where tracking of the next frame starts: the constant-velocity guess
    /// (the previous pose before two frames are finished, or without the model).
    #[must_use]
    pub fn guess(&self) -> Pose {
        if self.frames >= 2 && self.config.constant_velocity {
            constant_velocity(&self.prev, &self.prev2)
        } else {
            self.prev
        }
    }

    /// Ends the current frame with its pose estimate (for a keyframe, whatever
    /// the caller has: the bundle-adjusted pose when mapping ran in step, the
    /// tracked pose when it runs behind), which the motion model extrapolates.
    pub fn finish(&mut self, pose: Pose) {
        self.interval = None;
        self.prev2 = if self.frames == 0 { pose } else { self.prev };
        self.prev = pose;
        self.frames = self.frames.saturating_add(1);
    }

    /// Ends a keyframe that was tracked at `tracked` and that bundle adjustment
    /// moved to `refined`: the previous pose moves with it, so the motion model
    /// keeps the tracked velocity (with only the keyframe moved, the correction
    /// would enter the velocity and be extrapolated twice into the next guess).
    pub fn finish_refined(&mut self, tracked: Pose, refined: Pose) {
        let correction = refined.compose(&tracked.inverse());
        let prev = correction.compose(&self.prev);
        self.finish(refined);
        if self.frames > 1 && prev.is_finite() {
            self.prev2 = prev;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::glam::{Quat, Vec3};
    use crate::scene::SceneConfig;

    fn front(buf: &mut [u8]) -> TrackingFrontEnd<'_> {
        let mut config = SlamConfig::default();
        config.tracking.rays = 4;
        config.scene = SceneConfig {
            chunk_rays: 4,
            ..SceneConfig::default()
        };
        let mut arena = Arena::new(buf);
        TrackingFrontEnd::new(config, &mut arena).unwrap()
    }

    fn close(a: &Pose, b: &Pose) -> bool {
        (a.translation - b.translation).length() < 1e-5 && a.rotation_angle_to(b) < 1e-3
    }

    #[test]
    fn a_refined_keyframe_moves_the_motion_model_with_it() {
        let mut buf = [0u8; 1 << 16];
        let mut f = front(&mut buf);
        let step =
            Pose::from_quat_translation(Quat::from_rotation_y(0.02), Vec3::new(0.01, 0.0, 0.0));
        let p0 = Pose::IDENTITY;
        let p1 = step.compose(&p0);
        let tracked = step.compose(&p1);
        f.finish(p0);
        f.finish(p1);
        assert!(close(&f.guess(), &tracked), "constant velocity");
        // Bundle adjustment moved the keyframe by 5 mm: the next guess is the
        // tracked motion continued from the refined pose, not extrapolated
        // from a velocity that now contains the correction.
        let correction = Pose::from_quat_translation(Quat::IDENTITY, Vec3::new(0.0, 0.005, 0.0));
        let refined = correction.compose(&tracked);
        f.finish_refined(tracked, refined);
        let expected = correction.compose(&step.compose(&tracked));
        assert!(close(&f.guess(), &expected));
        // The plain finish would have doubled the correction.
        let mut buf2 = [0u8; 1 << 16];
        let mut g = front(&mut buf2);
        g.finish(p0);
        g.finish(p1);
        g.finish(refined);
        let off = (g.guess().translation - expected.translation).length();
        assert!(off > 0.004, "plain finish is off by {off}");
    }
}
