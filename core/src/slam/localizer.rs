//! Tracking only: a camera localised against a map made elsewhere (built on a
//! desktop and saved with [`crate::persist::serialize`]), for a device that
//! has the memory for a map but not for learning one. It holds the model, the
//! tracking front end and the serial evaluator's scratch, and nothing of the
//! mapper: no optimiser state, gradients, keyframe store or bundle adjustment,
//! so it needs [`crate::Budget::tracking_only`] bytes (and the start padding)
//! where the whole system needs [`crate::Budget::total`].
//!
//! The map is never changed, so the TSDF prior is not fused either: every frame
//! is tracked against what the map held when it was loaded.

use super::frontend::{TrackedFrame, TrackingFrontEnd};
use super::system::SlamConfig;
use super::validate::ConfigError;
use super::SerialEvaluator;
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::persist::{self, PersistError};
use crate::rng::SplitMix64;
use crate::scene::{ChunkScratch, SceneError, SceneModel};

/// A tracking-only system over a loaded map.
#[derive(Debug)]
pub struct Localizer<'a> {
    model: SceneModel<'a>,
    front: TrackingFrontEnd<'a>,
    eval: SerialEvaluator<'a>,
    rng: SplitMix64,
}

impl<'a> Localizer<'a> {
    /// Arena memory: the model, the tracker's rays and the evaluator's scratch;
    /// refuses what [`SlamConfig::validate`] refuses.
    pub fn plan(config: &SlamConfig) -> Result<ArenaPlan, SceneError> {
        config.validate().map_err(ConfigError::into_scene)?;
        Ok(SceneModel::plan(&config.scene)?
            .then(TrackingFrontEnd::plan(config))
            .then(SerialEvaluator::plan(&config.scene)?))
    }

    /// A localizer with a freshly initialised (untrained) model: load a map
    /// with [`Self::load_map`] and give the first pose with [`Self::start`]
    /// before tracking.
    pub fn new(config: SlamConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        config.validate().map_err(ConfigError::into_scene)?;
        Ok(Self {
            model: SceneModel::new(config.scene, arena)?,
            front: TrackingFrontEnd::new(config, arena)?,
            eval: SerialEvaluator::new(&config.scene, arena)?,
            rng: SplitMix64::new(config.seed),
        })
    }

    /// Replaces the map with a saved one made with the same scene
    /// configuration; on an error the map is unchanged.
    pub fn load_map(&mut self, buf: &[u8]) -> Result<(), PersistError> {
        persist::restore(buf, &mut self.model)
    }

    /// The map tracked against.
    #[must_use]
    pub fn model(&self) -> &SceneModel<'a> {
        &self.model
    }

    /// The map and the evaluator's scratch together, for queries
    /// ([`SceneModel::query`]) between frames.
    pub fn model_and_scratch(&mut self) -> (&SceneModel<'a>, &mut ChunkScratch<'a>) {
        (&self.model, self.eval.scratch())
    }

    /// Sets the camera pose of a starting frame in the map's frame (it is not
    /// tracked) and restarts the motion model from it: the next frame is
    /// tracked from this pose, the ones after from the constant-velocity guess.
    pub fn start(&mut self, pose: Pose) -> Result<(), SceneError> {
        if !pose.is_finite() {
            return Err(SceneError::BadConfig);
        }
        self.front.restart();
        self.front.finish(pose);
        Ok(())
    }

    /// Frames since [`Self::start`], the starting one included (0 before it).
    #[must_use]
    pub fn frames(&self) -> u32 {
        self.front.frames()
    }

    /// Whether [`Self::start`] has given a pose to track from.
    #[must_use]
    pub fn started(&self) -> bool {
        self.frames() > 0
    }

    /// Sets the time (s) between the next frame and the previous one (see
    /// [`TrackingFrontEnd::set_interval`]).
    pub fn set_frame_interval(&mut self, seconds: f32) {
        self.front.set_interval(seconds);
    }

    /// Tracks the next frame against the map; its pose then seeds the motion
    /// model. Before [`Self::start`] this is [`SceneError::BadConfig`].
    pub fn track(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
    ) -> Result<TrackedFrame, SceneError> {
        if !self.started() {
            return Err(SceneError::BadConfig);
        }
        let t = self
            .front
            .track(&self.model, frame, k, &mut self.rng, &mut self.eval)?;
        self.front.finish(t.pose);
        Ok(t)
    }
}
