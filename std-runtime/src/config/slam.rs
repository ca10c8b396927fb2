//! The runtime's TOML [`Config`] turned into the core's [`SlamConfig`], with every
//! setting the core cannot honour reported by its key.

use crate::config::Config;
use anyhow::{bail, Result};
use qqslam_core::encoding::{CodeInit, HashGridConfig, QueryConfig, SceneBound, TsdfMode};
use qqslam_core::optim::AdamConfig;
use qqslam_core::render::{LossWeights, SamplingConfig};
use qqslam_core::scene::{MapLearningRates, SceneConfig};
use qqslam_core::slam::{
    BundleConfig, KeyframeStoreConfig, PoseAdamConfig, SlamConfig, TrackingConfig,
};
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage};

/// The core configuration for `cfg` over `bound`.
pub fn slam_config(cfg: &Config, bound: SceneBound) -> Result<SlamConfig> {
    let e = &cfg.encoding;
    if e.hash_features_per_level != 2 {
        bail!("key `encoding.hash_features_per_level`: only 2 features per level are supported");
    }
    if cfg.network.color_hidden_layers != 2 {
        bail!("key `network.color_hidden_layers`: the colour network has exactly 2 hidden layers");
    }
    if cfg.mapping.every != cfg.mapping.keyframe_every {
        bail!("key `mapping.every`: bundle adjustment runs at keyframes, so it must equal `mapping.keyframe_every`");
    }
    let mut query = QueryConfig::for_bound(bound, e.voxel);
    query.coord_resolution = e.quantization_resolution;
    query.quantize_coords = e.quantize_coordinates;
    query.oneblob_bins = e.oneblob_bins;
    let finest = bound.max_extent() / e.voxel;
    query.grid = HashGridConfig {
        init_range: e.hash_init_range,
        ..HashGridConfig::with_finest(
            e.hash_levels,
            e.hash_log2_table_size,
            e.hash_base_resolution,
            finest,
        )
    };
    query.use_codebook = cfg.codebook.enabled;
    query.codebook.codes = cfg.codebook.size;
    query.codebook.dim = cfg.codebook.dim;
    query.codebook.lambda = cfg.codebook.commitment;
    query.codebook.init = if cfg.codebook.bernoulli_init {
        CodeInit::Bernoulli
    } else {
        CodeInit::Uniform
    };
    query.tsdf = match (cfg.tsdf.enabled, cfg.tsdf.continuous) {
        (false, _) => TsdfMode::Off,
        (true, false) => TsdfMode::Quantized,
        (true, true) => TsdfMode::Continuous,
    };
    query.tsdf_tanh = cfg.tsdf.tanh;
    query.tsdf_volume = TsdfConfig {
        resolution: cfg.tsdf.resolution,
        truncation_voxels: cfg.tsdf.truncation_voxels,
        storage: TsdfStorage::Fixed,
        ..TsdfConfig::default()
    };
    query.seed = cfg.seed ^ 0x5EED_0001;
    let r = &cfg.rendering;
    let scene = SceneConfig {
        query,
        sampling: SamplingConfig {
            stratified: r.stratified_samples as usize,
            surface: r.surface_samples as usize,
            surface_range: r.surface_range,
            near: r.near,
            far: r.far,
            depth_margin: r.depth_margin,
        },
        truncation: r.truncation,
        loss: LossWeights {
            rgb: cfg.loss.color,
            depth: cfg.loss.depth,
            commitment: cfg.loss.quantization,
            diversity: cfg.loss.diversity,
            sdf: cfg.loss.sdf,
            free_space: cfg.loss.free_space,
        },
        sdf_hidden: cfg.network.sdf_hidden as usize,
        geo_features: cfg.network.geometry_features as usize,
        rgb_hidden: cfg.network.color_hidden as usize,
        chunk_rays: r.chunk_rays as usize,
        seed: cfg.seed ^ 0x51A4_0001,
        ..SceneConfig::default()
    };
    let t = &cfg.tracking;
    let m = &cfg.mapping;
    let tracking = TrackingConfig {
        iterations: t.iterations as usize,
        rays: t.rays as usize,
        border: t.border,
        adam: PoseAdamConfig {
            lr_rotation: t.lr_rotation,
            lr_translation: t.lr_translation,
            ..PoseAdamConfig::default()
        },
        converged_rgb: m.convergence_threshold,
        lr_final_ratio: t.lr_final_ratio,
        warmup_iterations: t.warmup_iterations as usize,
        resample_rays: t.resample_rays,
        observed_only: t.observed_only,
        ..TrackingConfig::default()
    };
    let bundle = BundleConfig {
        iterations: m.iterations as usize,
        rays: m.rays.max(m.first_rays) as usize,
        pose_every: m.pose_step_every as usize,
        min_current_rays: m.min_current_rays as usize,
        pose_adam: PoseAdamConfig {
            lr_rotation: m.lr_pose,
            lr_translation: m.lr_pose,
            ..PoseAdamConfig::default()
        },
        border: t.border,
    };
    let adam = AdamConfig {
        lr: m.lr,
        beta1: m.adam_beta1,
        beta2: m.adam_beta2,
        eps: 1e-15,
        weight_decay: 0.0,
    };
    let rates = MapLearningRates {
        grid: adam,
        networks: adam,
        ..MapLearningRates::default()
    };
    let slam = SlamConfig {
        scene,
        tracking,
        bundle,
        keyframes: KeyframeStoreConfig {
            max_rays: m.keyframe_capacity as usize,
            max_keyframes: m.max_keyframes as usize,
            pixel_fraction: m.keyframe_pixel_fraction,
        },
        rates,
        keyframe_every: m.keyframe_every,
        init_iterations: m.first_iterations as usize,
        init_rays: m.first_rays as usize,
        constant_velocity: t.constant_velocity,
        fuse_tsdf: cfg.tsdf.enabled,
        refuse_tsdf: cfg.tsdf.refuse_with_refined_poses,
        optimize_keyframe_poses: m.pose_step_every > 0,
        refined_motion_model: t.refined_motion_model,
        seed: cfg.seed,
        ..SlamConfig::default()
    };
    if let Err(e) = slam.scene.validate() {
        bail!("configuration rejected by the core: {e}");
    }
    if !slam.tracking.is_valid() {
        bail!("key `tracking`: iterations must be 1..=64, warmup_iterations iterations..=64, rays > 0, learning rates finite");
    }
    Ok(slam)
}
