//! Bundle adjustment over the keyframe ray store plus the current frame:
//! networks, hash grid and codebook every iteration, keyframe poses (the first
//! fixed) with gradients accumulated over `pose_every` iterations (Co-SLAM's
//! `pose_accum_step`).

use super::keyframes::KeyframeStore;
use super::pose_adam::{PoseAdam, PoseAdamConfig};
use super::tracking::sample_frame_rays;
use super::{GradientRequest, PoseGroups, RayEvaluator};
use crate::arena::{Arena, ArenaPlan};
use crate::camera::{FrameView, Intrinsics, Pose};
use crate::error::ShapeError;
use crate::glam::Vec3;
use crate::render::LossTerms;
use crate::rng::SplitMix64;
use crate::scene::{
    sample_batch, MapOptimizer, ModelGrads, Ray, SceneConfig, SceneError, SceneModel,
};

/// Bundle-adjustment settings (METHOD.md: 10 iterations on 2048 rays, pose step every 5).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct BundleConfig {
    /// Iterations per call.
    pub iterations: usize,
    /// Rays per iteration (keyframe rays + current-frame rays).
    pub rays: usize,
    /// Fewest current-frame rays per iteration (Co-SLAM's `min_pixels_cur`).
    pub min_current_rays: usize,
    /// Pose step every this many iterations (0: poses fixed).
    pub pose_every: usize,
    /// Keyframe pose optimiser.
    pub pose_adam: PoseAdamConfig,
    /// Border excluded when sampling the current frame.
    pub border: u32,
}

impl Default for BundleConfig {
    fn default() -> Self {
        Self {
            iterations: 10,
            rays: 2048,
            min_current_rays: 128,
            pose_every: 5,
            pose_adam: PoseAdamConfig::default(),
            border: 20,
        }
    }
}

/// What one bundle adjustment did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct BundleReport {
    /// Loss terms of the first iteration.
    pub first: LossTerms,
    /// Loss terms of the last iteration.
    pub last: LossTerms,
    /// Iterations run.
    pub iterations: usize,
    /// Pose steps taken.
    pub pose_steps: usize,
}

/// Buffers of bundle adjustment.
#[derive(Debug)]
pub struct BundleAdjuster<'a> {
    config: BundleConfig,
    max_keyframes: usize,
    rays: &'a mut [Ray],
    groups: &'a mut [u16],
    z: &'a mut [f32],
    centres: &'a mut [Vec3],
    pose_grads: &'a mut [[f32; 6]],
    adams: &'a mut [PoseAdam],
    grads: ModelGrads<'a>,
}

impl<'a> BundleAdjuster<'a> {
    /// Arena memory for up to `max_keyframes` keyframes.
    pub fn plan(
        config: &BundleConfig,
        scene: &SceneConfig,
        max_keyframes: usize,
    ) -> Result<ArenaPlan, SceneError> {
        let g = max_keyframes + 1;
        Ok(ArenaPlan::new()
            .with::<Ray>(config.rays)
            .with::<u16>(config.rays)
            .with::<f32>(config.rays.saturating_mul(scene.sampling.per_ray()))
            .with::<Vec3>(g)
            .with::<[f32; 6]>(g)
            .with::<PoseAdam>(g)
            .then(ModelGrads::plan(scene)?))
    }

    /// Buffers carved from `arena`.
    pub fn new(
        config: BundleConfig,
        scene: &SceneConfig,
        max_keyframes: usize,
        arena: &mut Arena<'a>,
    ) -> Result<Self, SceneError> {
        if config.rays == 0 || !config.pose_adam.is_valid() || max_keyframes >= u16::MAX as usize {
            return Err(SceneError::BadConfig);
        }
        let g = max_keyframes + 1;
        Ok(Self {
            config,
            max_keyframes,
            rays: arena.alloc(config.rays)?,
            groups: arena.alloc(config.rays)?,
            z: arena.alloc(config.rays.saturating_mul(scene.sampling.per_ray()))?,
            centres: arena.alloc(g)?,
            pose_grads: arena.alloc(g)?,
            adams: arena.alloc(g)?,
            grads: ModelGrads::new(scene, arena)?,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &BundleConfig {
        &self.config
    }

    /// Runs `iterations` (0: the configured number) of joint optimisation on `rays`
    /// rays per iteration (0 or more than configured: the configured number). When
    /// `current` is given (a frame, its intrinsics, its keyframe slot in `store`),
    /// part of every batch comes from the whole current frame.
    #[allow(clippy::too_many_arguments)]
    pub fn run(
        &mut self,
        model: &mut SceneModel<'_>,
        optimizer: &mut MapOptimizer<'_>,
        store: &mut KeyframeStore<'_>,
        current: Option<(&FrameView<'_>, &Intrinsics, usize)>,
        iterations: usize,
        rays: usize,
        optimize_poses: bool,
        rng: &mut SplitMix64,
        eval: &mut dyn RayEvaluator,
    ) -> Result<BundleReport, SceneError> {
        let mut cfg = self.config;
        let iterations = if iterations == 0 {
            cfg.iterations
        } else {
            iterations
        };
        if rays > 0 {
            cfg.rays = rays.min(cfg.rays);
        }
        let kfs = store.keyframes().min(self.max_keyframes);
        let mut report = BundleReport::default();
        self.adams
            .iter_mut()
            .take(kfs)
            .for_each(|a| *a = PoseAdam::new());
        self.pose_grads
            .iter_mut()
            .take(kfs)
            .for_each(|g| *g = [0.0; 6]);
        let poses_on = optimize_poses && cfg.pose_every > 0 && kfs > 1;
        for it in 0..iterations {
            // Current-frame share, then keyframe rays.
            let mut n = 0;
            if let Some((frame, k, slot)) = current {
                if let Some(pose) = store.pose(slot) {
                    // `kfs < u16::MAX` (`new`), so `kfs + 1` is never 0.
                    let m = (cfg.rays.checked_div(kfs + 1).unwrap_or(0))
                        .max(cfg.min_current_rays)
                        .min(cfg.rays);
                    sample_frame_rays(frame, k, &pose, cfg.border, None, rng, &mut self.rays[..m]);
                    self.groups[..m].fill(slot as u16);
                    n = m;
                }
            }
            n += store.sample(
                rng,
                &mut self.rays[n..cfg.rays],
                &mut self.groups[n..cfg.rays],
            );
            if n == 0 {
                break;
            }
            let per_ray = model.config().sampling.per_ray();
            let rays = &self.rays[..n];
            // The model may come from another configuration than `new`'s.
            let max = self.z.len();
            let z =
                self.z
                    .get_mut(..n * per_ray)
                    .ok_or(SceneError::Shape(ShapeError::TooLarge {
                        got: n * per_ray,
                        max,
                    }))?;
            let norm = sample_batch(model.config(), rays, z, rng)?;
            for (id, c) in self.centres[..kfs].iter_mut().enumerate() {
                *c = store.pose(id).map_or(Vec3::ZERO, |p| p.translation);
            }
            eval.zero_grads(&mut self.grads);
            let poses = if poses_on {
                Some(PoseGroups {
                    groups: Some(&self.groups[..n]),
                    centres: &self.centres[..kfs],
                    grads: &mut self.pose_grads[..kfs],
                })
            } else {
                None
            };
            let mut terms = eval.evaluate(
                model,
                rays,
                z,
                &norm,
                GradientRequest::Map {
                    grads: &mut self.grads,
                    poses,
                },
            )?;
            if model.config().query.use_codebook {
                let gamma = model.config().loss.diversity;
                terms.diversity = f64::from(
                    model
                        .encoder()
                        .diversity_loss(-gamma, Some(self.grads.codes))?,
                );
            }
            eval.optimizer_step(optimizer, model, &self.grads)?;
            if it == 0 {
                report.first = terms;
            }
            report.last = terms;
            report.iterations = it + 1;
            // `poses_on` implies `pose_every > 0`; checked_rem drops the
            // divide-by-zero path all the same.
            if poses_on && (it + 1).checked_rem(cfg.pose_every) == Some(0) {
                // Slot 0 anchors the map.
                let slots = self.pose_grads.iter().zip(self.adams.iter_mut());
                for (id, (&g, adam)) in slots.enumerate().take(kfs).skip(1) {
                    if let Some(mut pose) = store.pose(id) {
                        adam.step(&cfg.pose_adam, &mut pose, g);
                        store.set_pose(id, &pose);
                    }
                }
                self.pose_grads
                    .iter_mut()
                    .take(kfs)
                    .for_each(|g| *g = [0.0; 6]);
                report.pose_steps += 1;
            }
        }
        Ok(report)
    }
}

/// The pose of keyframe `slot` after bundle adjustment (identity when absent).
#[must_use]
pub fn keyframe_pose(store: &KeyframeStore<'_>, slot: usize) -> Pose {
    store.pose(slot).unwrap_or(Pose::IDENTITY)
}
