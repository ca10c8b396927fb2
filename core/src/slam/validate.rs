//! [`SlamConfig::validate`]: every range rule of the core in one place, each
//! failure naming the setting and what it must be, so that a runtime or the C
//! ABI can tell its user which of *their* keys is wrong.
//!
//! The constructors still refuse what they cannot build (`SceneError::BadConfig`);
//! this check runs first and says why.

use super::system::SlamConfig;
use super::tracking::MAX_TRACKING_ITERATIONS;
use crate::encoding::codebook::{MAX_CODES, MAX_CODE_DIM};
use crate::encoding::hashgrid::MAX_LEVELS;
use crate::nn::MAX_WIDTH;
use crate::optim::AdamConfig;
use crate::render::MAX_SAMPLES;
use crate::scene::SceneError;
use core::fmt;

/// A setting of [`SlamConfig`], named by its path in the struct.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[allow(missing_docs)] // Each variant is documented by its `path()`.
pub enum ConfigField {
    Bound,
    CoordResolution,
    OneblobBins,
    HashLevels,
    HashLog2TableSize,
    HashBaseResolution,
    HashPerLevelScale,
    HashInitRange,
    CodebookCodes,
    CodebookDim,
    CodebookLambda,
    TsdfResolution,
    TsdfTruncationVoxels,
    TsdfEmptyValue,
    StratifiedSamples,
    SurfaceSamples,
    Near,
    Far,
    SurfaceRange,
    DepthMargin,
    Truncation,
    LossWeight,
    SdfHidden,
    GeoFeatures,
    RgbHidden,
    ChunkRays,
    TrackingIterations,
    TrackingWarmupIterations,
    TrackingRays,
    TrackingLrRotation,
    TrackingLrTranslation,
    TrackingAdamMoments,
    TrackingConvergedRgb,
    TrackingMinValidDepth,
    TrackingLrFinalRatio,
    TrackingReferenceInterval,
    TrackingMaxLrScale,
    TrackingStopTolerance,
    TrackingStratifiedSamples,
    TrackingDepthMargin,
    BundleRays,
    BundleLrPose,
    BundleAdamMoments,
    KeyframeMaxRays,
    MaxKeyframes,
    KeyframePixelFraction,
    RatesGrid,
    RatesNetworks,
    RatesCodes,
    KeyframeEvery,
    InitRays,
    DivergenceRatio,
}

impl ConfigField {
    /// The field's path in [`SlamConfig`] (`tracking.iterations`).
    #[must_use]
    pub const fn path(self) -> &'static str {
        match self {
            Self::Bound => "scene.query.bound",
            Self::CoordResolution => "scene.query.coord_resolution",
            Self::OneblobBins => "scene.query.oneblob_bins",
            Self::HashLevels => "scene.query.grid.levels",
            Self::HashLog2TableSize => "scene.query.grid.log2_table_size",
            Self::HashBaseResolution => "scene.query.grid.base_resolution",
            Self::HashPerLevelScale => "scene.query.grid.per_level_scale",
            Self::HashInitRange => "scene.query.grid.init_range",
            Self::CodebookCodes => "scene.query.codebook.codes",
            Self::CodebookDim => "scene.query.codebook.dim",
            Self::CodebookLambda => "scene.query.codebook.lambda",
            Self::TsdfResolution => "scene.query.tsdf_volume.resolution",
            Self::TsdfTruncationVoxels => "scene.query.tsdf_volume.truncation_voxels",
            Self::TsdfEmptyValue => "scene.query.tsdf_volume.empty_value",
            Self::StratifiedSamples => "scene.sampling.stratified",
            Self::SurfaceSamples => "scene.sampling.surface",
            Self::Near => "scene.sampling.near",
            Self::Far => "scene.sampling.far",
            Self::SurfaceRange => "scene.sampling.surface_range",
            Self::DepthMargin => "scene.sampling.depth_margin",
            Self::Truncation => "scene.truncation",
            Self::LossWeight => "scene.loss",
            Self::SdfHidden => "scene.sdf_hidden",
            Self::GeoFeatures => "scene.geo_features",
            Self::RgbHidden => "scene.rgb_hidden",
            Self::ChunkRays => "scene.chunk_rays",
            Self::TrackingIterations => "tracking.iterations",
            Self::TrackingWarmupIterations => "tracking.warmup_iterations",
            Self::TrackingRays => "tracking.rays",
            Self::TrackingLrRotation => "tracking.adam.lr_rotation",
            Self::TrackingLrTranslation => "tracking.adam.lr_translation",
            Self::TrackingAdamMoments => "tracking.adam",
            Self::TrackingConvergedRgb => "tracking.converged_rgb",
            Self::TrackingMinValidDepth => "tracking.min_valid_depth",
            Self::TrackingLrFinalRatio => "tracking.lr_final_ratio",
            Self::TrackingReferenceInterval => "tracking.reference_interval",
            Self::TrackingMaxLrScale => "tracking.max_lr_scale",
            Self::TrackingStopTolerance => "tracking.stop_tolerance",
            Self::TrackingStratifiedSamples => "tracking.stratified_samples",
            Self::TrackingDepthMargin => "tracking.depth_margin",
            Self::BundleRays => "bundle.rays",
            Self::BundleLrPose => "bundle.pose_adam",
            Self::BundleAdamMoments => "bundle.pose_adam.beta",
            Self::KeyframeMaxRays => "keyframes.max_rays",
            Self::MaxKeyframes => "keyframes.max_keyframes",
            Self::KeyframePixelFraction => "keyframes.pixel_fraction",
            Self::RatesGrid => "rates.grid",
            Self::RatesNetworks => "rates.networks",
            Self::RatesCodes => "rates.codes",
            Self::KeyframeEvery => "keyframe_every",
            Self::InitRays => "init_rays",
            Self::DivergenceRatio => "divergence_ratio",
        }
    }
}

/// The values a setting allows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Allowed {
    /// An integer in `lo..=hi`.
    Range(u64, u64),
    /// An integer of at least this.
    AtLeast(u64),
    /// A finite number above 0.
    Positive,
    /// A finite number of at least 0.
    NonNegative,
    /// A finite number.
    Finite,
    /// A rule that relates settings, in words.
    Rule(&'static str),
}

impl fmt::Display for Allowed {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Range(lo, hi) => write!(f, "in {lo}..={hi}"),
            Self::AtLeast(lo) => write!(f, "at least {lo}"),
            Self::Positive => f.write_str("finite and > 0"),
            Self::NonNegative => f.write_str("finite and >= 0"),
            Self::Finite => f.write_str("finite"),
            Self::Rule(r) => f.write_str(r),
        }
    }
}

/// Why [`SlamConfig::validate`] refused a configuration.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ConfigError {
    /// One setting is out of its range.
    OutOfRange {
        /// The setting.
        field: ConfigField,
        /// What it must be.
        allowed: Allowed,
    },
    /// Each setting is in range but the scene model cannot be built from them
    /// together (a rule of the model's parts).
    Scene(SceneError),
}

impl ConfigError {
    /// As the constructors report it.
    #[must_use]
    pub const fn into_scene(self) -> SceneError {
        match self {
            Self::OutOfRange { .. } => SceneError::BadConfig,
            Self::Scene(e) => e,
        }
    }

    /// The setting at fault, if one is.
    #[must_use]
    pub const fn field(&self) -> Option<ConfigField> {
        match self {
            Self::OutOfRange { field, .. } => Some(*field),
            Self::Scene(_) => None,
        }
    }
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::OutOfRange { field, allowed } => {
                write!(f, "`{}` must be {allowed}", field.path())
            }
            Self::Scene(e) => write!(f, "configuration rejected by the core: {e}"),
        }
    }
}

impl core::error::Error for ConfigError {}

fn check(ok: bool, field: ConfigField, allowed: Allowed) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::OutOfRange { field, allowed })
    }
}

fn non_negative(v: f32) -> bool {
    v.is_finite() && v >= 0.0
}

fn positive(v: f32) -> bool {
    v.is_finite() && v > 0.0
}

fn adam(a: &AdamConfig, field: ConfigField) -> Result<(), ConfigError> {
    check(
        a.validate().is_ok(),
        field,
        Allowed::Rule(
            "Adam settings with lr and weight decay finite and >= 0, betas in [0, 1), eps > 0",
        ),
    )
}

impl SlamConfig {
    /// Checks every range the core imposes, naming the first setting out of
    /// range (see [`ConfigField::path`]); then that the scene model can be built.
    pub fn validate(&self) -> Result<(), ConfigError> {
        use ConfigField as F;
        let s = &self.scene;
        let q = &s.query;
        check(
            q.bound.validate().is_ok(),
            F::Bound,
            Allowed::Rule("finite with min below max on every axis"),
        )?;
        check(
            q.coord_resolution >= 2,
            F::CoordResolution,
            Allowed::AtLeast(2),
        )?;
        check(q.oneblob_bins >= 1, F::OneblobBins, Allowed::AtLeast(1))?;
        let g = &q.grid;
        check(
            (1..=MAX_LEVELS as u32).contains(&g.levels),
            F::HashLevels,
            Allowed::Range(1, MAX_LEVELS as u64),
        )?;
        check(
            (1..=26).contains(&g.log2_table_size),
            F::HashLog2TableSize,
            Allowed::Range(1, 26),
        )?;
        check(
            g.base_resolution >= 1,
            F::HashBaseResolution,
            Allowed::AtLeast(1),
        )?;
        check(
            g.per_level_scale.is_finite() && g.per_level_scale >= 1.0,
            F::HashPerLevelScale,
            Allowed::Rule("finite and >= 1 (the finest resolution at least the base resolution)"),
        )?;
        check(
            non_negative(g.init_range),
            F::HashInitRange,
            Allowed::NonNegative,
        )?;
        check(
            g.validate().is_ok(),
            F::HashPerLevelScale,
            Allowed::Rule("small enough that the finest level has fewer than 2^24 cells per axis"),
        )?;
        let c = &q.codebook;
        check(
            (1..=MAX_CODES as u32).contains(&c.codes),
            F::CodebookCodes,
            Allowed::Range(1, MAX_CODES as u64),
        )?;
        check(
            (1..=MAX_CODE_DIM as u32).contains(&c.dim) && c.dim as usize == g.dim(),
            F::CodebookDim,
            Allowed::Rule("twice the hash grid levels (2 features per level)"),
        )?;
        check(
            non_negative(c.lambda),
            F::CodebookLambda,
            Allowed::NonNegative,
        )?;
        let t = &q.tsdf_volume;
        check(
            (2..=2048).contains(&t.resolution),
            F::TsdfResolution,
            Allowed::Range(2, 2048),
        )?;
        check(
            positive(t.truncation_voxels),
            F::TsdfTruncationVoxels,
            Allowed::Positive,
        )?;
        check(
            t.empty_value.is_finite() && t.empty_value.abs() <= 1.0,
            F::TsdfEmptyValue,
            Allowed::Rule("in -1..=1"),
        )?;
        let sp = &s.sampling;
        check(
            (1..=MAX_SAMPLES).contains(&sp.stratified),
            F::StratifiedSamples,
            Allowed::Range(1, MAX_SAMPLES as u64),
        )?;
        check(
            sp.stratified.saturating_add(sp.surface) <= MAX_SAMPLES,
            F::SurfaceSamples,
            Allowed::Rule("at most 128 samples per ray with the stratified samples"),
        )?;
        check(non_negative(sp.near), F::Near, Allowed::NonNegative)?;
        check(
            sp.far.is_finite() && sp.far > sp.near,
            F::Far,
            Allowed::Rule("finite and beyond the near plane"),
        )?;
        check(
            non_negative(sp.surface_range),
            F::SurfaceRange,
            Allowed::NonNegative,
        )?;
        check(
            non_negative(sp.depth_margin),
            F::DepthMargin,
            Allowed::NonNegative,
        )?;
        check(positive(s.truncation), F::Truncation, Allowed::Positive)?;
        let l = &s.loss;
        check(
            [
                l.rgb,
                l.depth,
                l.commitment,
                l.diversity,
                l.sdf,
                l.free_space,
            ]
            .iter()
            .all(|w| w.is_finite()),
            F::LossWeight,
            Allowed::Finite,
        )?;
        check(
            (1..=MAX_WIDTH).contains(&s.sdf_hidden),
            F::SdfHidden,
            Allowed::Range(1, MAX_WIDTH as u64),
        )?;
        check(
            s.geo_features < MAX_WIDTH,
            F::GeoFeatures,
            Allowed::Range(0, MAX_WIDTH as u64 - 1),
        )?;
        check(
            (1..=MAX_WIDTH).contains(&s.rgb_hidden),
            F::RgbHidden,
            Allowed::Range(1, MAX_WIDTH as u64),
        )?;
        check(
            (1..=4096).contains(&s.chunk_rays),
            F::ChunkRays,
            Allowed::Range(1, 4096),
        )?;

        let tr = &self.tracking;
        check(
            (1..=MAX_TRACKING_ITERATIONS).contains(&tr.iterations),
            F::TrackingIterations,
            Allowed::Range(1, MAX_TRACKING_ITERATIONS as u64),
        )?;
        check(
            (tr.iterations..=MAX_TRACKING_ITERATIONS).contains(&tr.warmup_iterations),
            F::TrackingWarmupIterations,
            Allowed::Rule("at least the tracking iterations and at most 64"),
        )?;
        check(tr.rays >= 1, F::TrackingRays, Allowed::AtLeast(1))?;
        check(
            non_negative(tr.adam.lr_rotation),
            F::TrackingLrRotation,
            Allowed::NonNegative,
        )?;
        check(
            non_negative(tr.adam.lr_translation),
            F::TrackingLrTranslation,
            Allowed::NonNegative,
        )?;
        check(
            tr.adam.is_valid(),
            F::TrackingAdamMoments,
            Allowed::Rule("betas in [0, 1) and eps finite and > 0"),
        )?;
        check(
            tr.converged_rgb.is_finite(),
            F::TrackingConvergedRgb,
            Allowed::Finite,
        )?;
        check(
            (0.0..=1.0).contains(&tr.min_valid_depth),
            F::TrackingMinValidDepth,
            Allowed::Rule("in 0..=1"),
        )?;
        check(
            positive(tr.lr_final_ratio),
            F::TrackingLrFinalRatio,
            Allowed::Positive,
        )?;
        check(
            non_negative(tr.reference_interval),
            F::TrackingReferenceInterval,
            Allowed::NonNegative,
        )?;
        check(
            tr.max_lr_scale.is_finite() && tr.max_lr_scale >= 1.0,
            F::TrackingMaxLrScale,
            Allowed::Rule("finite and at least 1"),
        )?;
        check(
            (0.0..1.0).contains(&tr.stop_tolerance),
            F::TrackingStopTolerance,
            Allowed::Rule("in 0..1"),
        )?;
        check(
            tr.stratified_samples <= self.scene.sampling.stratified,
            F::TrackingStratifiedSamples,
            Allowed::Rule("at most the scene's stratified samples (0: the scene's)"),
        )?;
        check(
            non_negative(tr.depth_margin),
            F::TrackingDepthMargin,
            Allowed::NonNegative,
        )?;

        let b = &self.bundle;
        check(b.rays >= 1, F::BundleRays, Allowed::AtLeast(1))?;
        check(
            non_negative(b.pose_adam.lr_rotation) && non_negative(b.pose_adam.lr_translation),
            F::BundleLrPose,
            Allowed::NonNegative,
        )?;
        check(
            b.pose_adam.is_valid(),
            F::BundleAdamMoments,
            Allowed::Rule("betas in [0, 1) and eps finite and > 0"),
        )?;
        let k = &self.keyframes;
        check(k.max_rays >= 1, F::KeyframeMaxRays, Allowed::AtLeast(1))?;
        check(
            (2..=usize::from(u16::MAX) - 1).contains(&k.max_keyframes),
            F::MaxKeyframes,
            Allowed::Range(2, u16::MAX as u64 - 1),
        )?;
        check(
            k.pixel_fraction > 0.0 && k.pixel_fraction <= 1.0,
            F::KeyframePixelFraction,
            Allowed::Rule("in (0, 1]"),
        )?;
        adam(&self.rates.grid, F::RatesGrid)?;
        adam(&self.rates.networks, F::RatesNetworks)?;
        adam(&self.rates.codes, F::RatesCodes)?;
        check(
            self.keyframe_every >= 1,
            F::KeyframeEvery,
            Allowed::AtLeast(1),
        )?;
        check(
            self.init_rays <= b.rays,
            F::InitRays,
            Allowed::Rule("at most the mapping rays (0: the mapping rays)"),
        )?;
        check(
            self.divergence_ratio > 1.0,
            F::DivergenceRatio,
            Allowed::Rule("above 1 (a multiple of the running loss average)"),
        )?;
        // Rules that tie several settings together (the coordinate grid over
        // the bound, network shapes).
        s.validate().map_err(ConfigError::Scene)
    }

    /// The configuration with `seed` and the seeds derived from it: the map
    /// initialisation's and the networks' (one seed names one run everywhere).
    #[must_use]
    pub fn with_seed(mut self, seed: u64) -> Self {
        self.seed = seed;
        self.scene.query.seed = seed ^ 0x5EED_0001;
        self.scene.seed = seed ^ 0x51A4_0001;
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_defaults_are_valid() {
        SlamConfig::default().validate().unwrap();
    }

    #[test]
    fn each_rule_names_its_field() {
        type Break = fn(&mut SlamConfig);
        let cases: [(Break, ConfigField); 12] = [
            (
                |c| c.tracking.iterations = 0,
                ConfigField::TrackingIterations,
            ),
            (
                |c| c.tracking.iterations = 65,
                ConfigField::TrackingIterations,
            ),
            (
                |c| c.tracking.warmup_iterations = 5,
                ConfigField::TrackingWarmupIterations,
            ),
            (|c| c.tracking.rays = 0, ConfigField::TrackingRays),
            (
                |c| c.tracking.adam.lr_rotation = f32::NAN,
                ConfigField::TrackingLrRotation,
            ),
            (|c| c.scene.query.grid.levels = 0, ConfigField::HashLevels),
            (
                |c| c.scene.query.codebook.dim = 30,
                ConfigField::CodebookDim,
            ),
            (
                |c| c.scene.sampling.surface = 100,
                ConfigField::SurfaceSamples,
            ),
            (|c| c.keyframes.max_keyframes = 1, ConfigField::MaxKeyframes),
            (
                |c| c.keyframes.pixel_fraction = 0.0,
                ConfigField::KeyframePixelFraction,
            ),
            (|c| c.keyframe_every = 0, ConfigField::KeyframeEvery),
            (
                |c| c.divergence_ratio = f32::NAN,
                ConfigField::DivergenceRatio,
            ),
        ];
        for (break_it, field) in cases {
            let mut c = SlamConfig::default();
            break_it(&mut c);
            assert_eq!(c.validate().unwrap_err().field(), Some(field), "{field:?}");
        }
    }

    #[test]
    fn with_seed_sets_every_derived_seed() {
        let c = SlamConfig::default().with_seed(7);
        assert_eq!(c.seed, 7);
        assert_eq!(c.scene.query.seed, 7 ^ 0x5EED_0001);
        assert_eq!(c.scene.seed, 7 ^ 0x51A4_0001);
    }
}
