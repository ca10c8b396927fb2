//! The mapping half of the SLAM loop: the scene model with its optimiser, the
//! keyframe ray store, bundle adjustment and TSDF fusion. Each keyframe is fused
//! at the pose it arrives with, stored, bundle-adjusted together with the map and
//! re-fused (exactly) at its refined pose.

use super::bundle::{BundleAdjuster, BundleReport};
use super::keyframes::KeyframeStore;
use super::system::SlamConfig;
use super::{Phase, RayEvaluator};
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::rng::SplitMix64;
use crate::scene::{MapOptimizer, SceneError, SceneModel};

/// How a keyframe enters the map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum KeyframeKind {
    /// The first frame: `init_iterations` on `init_rays`, pose fixed.
    Initial,
    /// A tracked keyframe: regular bundle adjustment, keyframe poses optimised
    /// when `optimize_keyframe_poses`.
    Tracked,
    /// A keyframe with a known pose (reconstruction): poses stay fixed.
    KnownPose,
}

/// What inserting one keyframe did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframeOutcome {
    /// Slot in the keyframe store.
    pub slot: usize,
    /// The keyframe's pose after bundle adjustment.
    pub pose: Pose,
    /// The bundle adjustment run.
    pub bundle: BundleReport,
}

/// Mapping state.
#[derive(Debug)]
pub struct Mapper<'a> {
    config: SlamConfig,
    model: SceneModel<'a>,
    optimizer: MapOptimizer<'a>,
    bundle: BundleAdjuster<'a>,
    store: KeyframeStore<'a>,
    last_keyframe: usize,
}

impl<'a> Mapper<'a> {
    /// Arena memory (the evaluator's scratch is separate).
    pub fn plan(config: &SlamConfig) -> Result<ArenaPlan, SceneError> {
        let s = &config.scene;
        Ok(SceneModel::plan(s)?
            .then(MapOptimizer::plan(s)?)
            .then(BundleAdjuster::plan(
                &config.bundle,
                s,
                config.keyframes.max_keyframes,
            )?)
            .then(KeyframeStore::plan(&config.keyframes)))
    }

    /// An empty map.
    pub fn new(config: SlamConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        if config.keyframe_every == 0 {
            return Err(SceneError::BadConfig);
        }
        let s = &config.scene;
        Ok(Self {
            model: SceneModel::new(*s, arena)?,
            optimizer: MapOptimizer::new(s, config.rates, arena)?,
            bundle: BundleAdjuster::new(config.bundle, s, config.keyframes.max_keyframes, arena)?,
            store: KeyframeStore::new(config.keyframes, arena)?,
            last_keyframe: 0,
            config,
        })
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &SlamConfig {
        &self.config
    }

    /// The scene model.
    #[inline]
    #[must_use]
    pub fn model(&self) -> &SceneModel<'a> {
        &self.model
    }

    /// The scene model, mutable (for restoring a saved map).
    #[must_use]
    pub fn model_mut(&mut self) -> &mut SceneModel<'a> {
        &mut self.model
    }

    /// The keyframe store (current keyframe poses).
    #[inline]
    #[must_use]
    pub fn keyframes(&self) -> &KeyframeStore<'a> {
        &self.store
    }

    /// Slot of the keyframe inserted last (0 before any).
    #[inline]
    #[must_use]
    pub fn last_keyframe(&self) -> usize {
        self.last_keyframe
    }

    /// Fuses `frame`'s depth into the TSDF prior at `pose` without making it a
    /// keyframe.
    pub fn fuse_frame(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: &Pose,
        eval: &mut dyn RayEvaluator,
    ) -> Result<(), SceneError> {
        if !pose.is_finite() {
            return Err(SceneError::BadConfig);
        }
        let parts = eval.fusion_parts();
        self.model.tsdf_mut().integrate_in_parts(
            &frame.depth,
            k,
            pose,
            false,
            parts,
            &mut |p| eval.run_fusion(p),
        )?;
        Ok(())
    }

    /// Stores frame `index` as a keyframe at `pose`, fuses it, runs bundle
    /// adjustment as `kind` says and re-fuses it at the refined pose.
    #[allow(clippy::too_many_arguments)]
    pub fn add_keyframe(
        &mut self,
        frame: &FrameView<'_>,
        k: &Intrinsics,
        pose: Pose,
        index: u32,
        kind: KeyframeKind,
        rng: &mut SplitMix64,
        eval: &mut dyn RayEvaluator,
    ) -> Result<KeyframeOutcome, SceneError> {
        if !pose.is_finite() {
            return Err(SceneError::BadConfig);
        }
        let (iterations, rays, optimize_poses) = match kind {
            KeyframeKind::Initial => (self.config.init_iterations, self.config.init_rays, false),
            KeyframeKind::Tracked => (0, 0, self.config.optimize_keyframe_poses),
            KeyframeKind::KnownPose => (0, 0, false),
        };
        if self.config.fuse_tsdf {
            eval.enter(Phase::Fusion);
            self.fuse_frame(frame, k, &pose, eval)?;
        }
        eval.enter(Phase::KeyframeStore);
        let slot = self.store.add(frame, k, &pose, index, rng)?;
        eval.enter(Phase::Mapping);
        let bundle = self.bundle.run(
            &mut self.model,
            &mut self.optimizer,
            &mut self.store,
            Some((frame, k, slot)),
            iterations,
            rays,
            optimize_poses,
            rng,
            eval,
        )?;
        let refined = self.store.pose(slot).unwrap_or(pose);
        if self.config.fuse_tsdf && self.config.refuse_tsdf && refined != pose {
            eval.enter(Phase::Fusion);
            let parts = eval.fusion_parts();
            self.model.tsdf_mut().refuse_in_parts(
                &frame.depth,
                k,
                &pose,
                &refined,
                parts,
                &mut |p| eval.run_fusion(p),
            )?;
        }
        self.last_keyframe = slot;
        Ok(KeyframeOutcome {
            slot,
            pose: refined,
            bundle,
        })
    }
}
