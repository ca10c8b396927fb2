//! The runtime's TOML [`Config`] turned into the core's [`SlamConfig`], and the
//! core's validation ([`SlamConfig::validate`]) reported by the TOML key that
//! sets the refused value.

use crate::config::{Config, OutOfRange};
use anyhow::Result;
use qqslam_core::encoding::{CodeInit, HashGridConfig, QueryConfig, SceneBound, TsdfMode};
use qqslam_core::optim::AdamConfig;
use qqslam_core::render::{LossWeights, SamplingConfig};
use qqslam_core::scene::{MapLearningRates, SceneConfig};
use qqslam_core::slam::{
    BundleConfig, KeyframeStoreConfig, PoseAdamConfig, SlamConfig, TrackingConfig,
};
use qqslam_core::slam::{ConfigError, ConfigField};
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage};

/// The core configuration for `cfg` over `bound`, validated by the core; a
/// refusal names the TOML key.
pub fn slam_config(cfg: &Config, bound: SceneBound) -> Result<SlamConfig> {
    checked_slam_config(cfg, bound).map_err(|e| anyhow::anyhow!("{e}"))
}

/// [`slam_config`] with the refusal as the runtime's [`OutOfRange`]: the
/// runtime's own key rules first, then the core's.
pub(crate) fn checked_slam_config(
    cfg: &Config,
    bound: SceneBound,
) -> std::result::Result<SlamConfig, OutOfRange> {
    cfg.check_runtime_keys()?;
    let slam = core_config(cfg, bound);
    slam.validate().map_err(|e| out_of_range(cfg, e))?;
    Ok(slam)
}

/// The core configuration for `cfg` over `bound`, not validated.
fn core_config(cfg: &Config, bound: SceneBound) -> SlamConfig {
    let e = &cfg.encoding;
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
    query.tsdf = match (
        cfg.tsdf.enabled && cfg.tsdf.network_input,
        cfg.tsdf.continuous,
    ) {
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
        warmup_iterations: if t.warmup_iterations == 0 {
            t.iterations
        } else {
            t.warmup_iterations
        } as usize,
        resample_rays: t.resample_rays,
        observed_only: t.observed_only,
        reference_interval: t.reference_interval,
        max_lr_scale: t.max_lr_scale,
        scale_iterations: t.scale_iterations,
        stop_patience: t.stop_patience as usize,
        stop_tolerance: t.stop_tolerance,
        stratified_samples: t.stratified_samples as usize,
        depth_margin: t.depth_margin,
        min_valid_depth: if t.divergence_fallback {
            TrackingConfig::default().min_valid_depth
        } else {
            0.0
        },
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
    SlamConfig {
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
        fuse_every_frame: cfg.tsdf.fuse_every_frame,
        optimize_keyframe_poses: m.pose_step_every > 0,
        refined_motion_model: t.refined_motion_model,
        divergence_ratio: if t.divergence_fallback {
            SlamConfig::default().divergence_ratio
        } else {
            f32::INFINITY
        },
        ..SlamConfig::default()
    }
    .with_seed(cfg.seed)
}

/// A refusal of the core as the runtime's [`OutOfRange`]: the TOML key that
/// sets the field and its value, or (for a field no key sets, or a rule of the
/// model as a whole) the core's own words under [`super::CORE_RULE`].
fn out_of_range(cfg: &Config, e: ConfigError) -> OutOfRange {
    match e {
        ConfigError::OutOfRange { field, allowed } => match toml_key(field) {
            Some((key, related)) => OutOfRange {
                key,
                related,
                value: cfg.value_text(key),
                allowed: allowed.to_string(),
            },
            None => OutOfRange::core(format!(
                "core setting `{}`, which no key sets, must be {allowed}",
                field.path()
            )),
        },
        ConfigError::Scene(_) => OutOfRange::core(e.to_string()),
    }
}

/// The TOML key that sets a core field, and the keys it is computed with;
/// `None` for fields the runtime fixes.
#[must_use]
pub fn toml_key(field: ConfigField) -> Option<(&'static str, &'static [&'static str])> {
    use ConfigField as F;
    Some(match field {
        F::Bound => ("bound", &["bound.min", "bound.max"]),
        F::CoordResolution => ("encoding.quantization_resolution", &[]),
        F::OneblobBins => ("encoding.oneblob_bins", &[]),
        F::HashLevels => ("encoding.hash_levels", &[]),
        F::HashLog2TableSize => ("encoding.hash_log2_table_size", &[]),
        F::HashBaseResolution => ("encoding.hash_base_resolution", &[]),
        F::HashPerLevelScale => (
            "encoding.voxel",
            &[
                "encoding.hash_levels",
                "encoding.hash_base_resolution",
                "bound",
            ],
        ),
        F::HashInitRange => ("encoding.hash_init_range", &[]),
        F::CodebookCodes => ("codebook.size", &[]),
        F::CodebookDim => ("codebook.dim", &["encoding.hash_levels"]),
        F::CodebookLambda => ("codebook.commitment", &[]),
        F::TsdfResolution => ("tsdf.resolution", &[]),
        F::TsdfTruncationVoxels => ("tsdf.truncation_voxels", &[]),
        F::StratifiedSamples => ("rendering.stratified_samples", &[]),
        F::SurfaceSamples => (
            "rendering.surface_samples",
            &["rendering.stratified_samples"],
        ),
        F::Near => ("rendering.near", &[]),
        F::Far => ("rendering.far", &["rendering.near"]),
        F::SurfaceRange => ("rendering.surface_range", &[]),
        F::DepthMargin => ("rendering.depth_margin", &[]),
        F::Truncation => ("rendering.truncation", &[]),
        F::LossWeight => ("loss", &[]),
        F::SdfHidden => ("network.sdf_hidden", &[]),
        F::GeoFeatures => ("network.geometry_features", &[]),
        F::RgbHidden => ("network.color_hidden", &[]),
        F::ChunkRays => ("rendering.chunk_rays", &[]),
        F::TrackingIterations => ("tracking.iterations", &[]),
        F::TrackingWarmupIterations => ("tracking.warmup_iterations", &["tracking.iterations"]),
        F::TrackingRays => ("tracking.rays", &[]),
        F::TrackingLrRotation => ("tracking.lr_rotation", &[]),
        F::TrackingLrTranslation => ("tracking.lr_translation", &[]),
        F::TrackingConvergedRgb => ("mapping.convergence_threshold", &[]),
        F::TrackingLrFinalRatio => ("tracking.lr_final_ratio", &[]),
        F::TrackingReferenceInterval => ("tracking.reference_interval", &[]),
        F::TrackingMaxLrScale => ("tracking.max_lr_scale", &[]),
        F::TrackingStopTolerance => ("tracking.stop_tolerance", &[]),
        F::TrackingStratifiedSamples => (
            "tracking.stratified_samples",
            &["rendering.stratified_samples"],
        ),
        F::TrackingDepthMargin => ("tracking.depth_margin", &[]),
        F::BundleRays => ("mapping.rays", &["mapping.first_rays"]),
        F::BundleLrPose => ("mapping.lr_pose", &[]),
        F::KeyframeMaxRays => ("mapping.keyframe_capacity", &[]),
        F::MaxKeyframes => ("mapping.max_keyframes", &[]),
        F::KeyframePixelFraction => ("mapping.keyframe_pixel_fraction", &[]),
        F::RatesGrid | F::RatesNetworks => {
            ("mapping.lr", &["mapping.adam_beta1", "mapping.adam_beta2"])
        }
        F::KeyframeEvery => ("mapping.keyframe_every", &[]),
        F::InitRays => ("mapping.first_rays", &["mapping.rays"]),
        F::TsdfEmptyValue
        | F::TrackingAdamMoments
        | F::TrackingMinValidDepth
        | F::BundleAdamMoments
        | F::RatesCodes
        | F::DivergenceRatio => return None,
    })
}
