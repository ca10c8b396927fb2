//! A trained map exported to fixed point, queried and rendered with integer
//! arithmetic only (issue 7, for devices without an FPU).
//!
//! [`FixedSceneMap::export`] (floats allowed: it runs once, on the host or at
//! load time) turns a [`SceneModel`] into integer tensors held in arena memory
//! ([`FixedSceneMap::plan`]):
//!
//! | part | storage | scale |
//! |---|---|---|
//! | hash table | `i16` | one per level (`real = q * level_scale[l]`) |
//! | codebook | `i16` | `2^-15` (codes are unit length) |
//! | TSDF prior | `i16` | `1/32767` (what [`crate::tsdf::TsdfStorage::Fixed`] stores) |
//! | `f_s`, `f_c` weights | `i16` | one per tensor, range chosen so that no `i32` accumulator can overflow |
//! | sigmoid, tanh, bell weight | look-up tables | `i16`/`u32` |
//!
//! **FPU-free functions** (no `f32`/`f64` operation is executed): [`FixedSceneMap::query`],
//! [`FixedSceneMap::render`], [`FixedSceneMap::sample_ray`] and everything they call
//! (see [`query`] and [`render`]). Floats are used by [`FixedSceneMap::new`]
//! (the integer geometry of the configuration), [`FixedSceneMap::export`] and the
//! conversion helpers [`to_q16`] / [`from_q16`].
//!
//! **Number formats at run time** (all stated in the constants below):
//! world points, ray origins, directions and depths are `i32` with
//! [`POINT_FRAC_BITS`] = 16 fractional bits (metres; range +-32 km); the SDF
//! comes out as `i32` in truncation units with [`SDF_FRAC_BITS`] = 16; colours
//! are `i16` with `1.0 = 32767` ([`COLOR_ONE`]).
//!
//! The pipeline mirrors the float query ([`crate::encoding::QueryEncoder::forward`]
//! and [`SceneModel::query`]) step by step: coordinate quantization, one-blob,
//! hash-grid trilinear interpolation ([`crate::encoding::Level::index`] is reused),
//! unit-length normalisation (integer square root and reciprocal), nearest code
//! (integer dot products), TSDF trilinear + tanh (LUT), `f_s` and `f_c` through
//! [`crate::nn::fixed::FixedDense`] and [`crate::nn::fixed::Requantize`], sigmoid
//! (LUT); rendering mirrors [`crate::render::composite_ray`].

mod export;
pub mod query;
pub mod render;

use crate::arena::{Arena, ArenaPlan};
use crate::encoding::hashgrid::MAX_LEVELS;
use crate::encoding::{Level, TsdfMode};
use crate::error::{ArenaError, ShapeError};
use crate::nn::fixed::{FixedError, Requantize};
use crate::scene::{SceneConfig, SceneError, SceneModel};
use core::fmt;

pub use query::FixedScratch;
pub use render::{FixedRay, FixedRender};

/// Fractional bits of world coordinates, ray directions and depths (`i32`, metres).
pub const POINT_FRAC_BITS: u32 = 16;
/// Fractional bits of the SDF output (`i32`, truncation units).
pub const SDF_FRAC_BITS: u32 = 16;
/// Colour `1.0` as `i16`.
pub const COLOR_ONE: i32 = 32_767;
/// First-layer network inputs (code, one-blob, TSDF prior) are `i16` with `1.0 = 2^14`.
pub const INPUT_ONE: i32 = 1 << 14;
/// Fractional bits of the colour logits fed to the sigmoid table (range +-32).
pub const LOGIT_FRAC_BITS: u32 = 10;
/// Entries of the sigmoid table: `sigmoid(x)` for `x` in `[-16, 16]`, step `1/32`.
pub const SIGMOID_LUT_LEN: usize = 1025;
/// Entries of the tanh table: `tanh(t)` for `t` in `[-1, 1]`, step `1/512`, in units of [`INPUT_ONE`].
pub const TANH_LUT_LEN: usize = 1025;
/// Entries of the bell table: `sigmoid(a) sigmoid(-a)` for `a` in `[0, 24]`,
/// step `1/64`, `u32` with `1.0 = 2^30` (beyond 24 the weight is below `4e-11`: 0).
pub const BELL_LUT_LEN: usize = 24 * 64 + 1;
/// Fractional bits of the bell weights.
pub const BELL_FRAC_BITS: u32 = 30;

/// Converts metres (or any real) to the `i32` format with [`POINT_FRAC_BITS`]
/// (saturating; NaN gives 0). Uses floats: a host-side helper.
#[must_use]
pub fn to_q16(x: f32) -> i32 {
    let v = crate::math::round(x * 65_536.0);
    if v.is_nan() {
        0
    } else {
        v.clamp(i32::MIN as f32, i32::MAX as f32) as i32
    }
}

/// Converts an `i32` with 16 fractional bits back to `f32`. Uses floats: a host-side helper.
#[must_use]
pub fn from_q16(q: i32) -> f32 {
    q as f32 / 65_536.0
}

/// Why a fixed-point map operation was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FixedMapError {
    /// Buffer sizes do not fit together.
    Shape(ShapeError),
    /// Not enough arena memory.
    Arena(ArenaError),
    /// A tensor could not be quantized, or a stored layer fails its overflow proof.
    Quantize(FixedError),
    /// The scene configuration is invalid.
    Scene(SceneError),
    /// A setting the integer path does not implement (unnormalised hash
    /// features, or ranges whose fixed-point factors would overflow).
    Unsupported,
    /// The model was built from a different configuration than the map.
    ConfigMismatch,
    /// The batch exceeds the scratch capacity.
    BatchTooLarge {
        /// Points (or samples) requested.
        got: usize,
        /// Capacity of the scratch.
        max: usize,
    },
}

impl fmt::Display for FixedMapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape(e) => write!(f, "fixed-point map buffer: {e}"),
            Self::Arena(e) => write!(f, "fixed-point map memory: {e}"),
            Self::Quantize(e) => write!(f, "fixed-point map quantization: {e}"),
            Self::Scene(e) => write!(f, "fixed-point map configuration: {e}"),
            Self::Unsupported => f.write_str(
                "fixed-point map: setting not supported by the integer path (unnormalised features or out-of-range factors)",
            ),
            Self::ConfigMismatch => {
                f.write_str("fixed-point map and scene model have different configurations")
            }
            Self::BatchTooLarge { got, max } => {
                write!(f, "batch of {got} exceeds the fixed-point scratch capacity {max}")
            }
        }
    }
}

impl core::error::Error for FixedMapError {}

impl From<ShapeError> for FixedMapError {
    fn from(e: ShapeError) -> Self {
        Self::Shape(e)
    }
}
impl From<ArenaError> for FixedMapError {
    fn from(e: ArenaError) -> Self {
        Self::Arena(e)
    }
}
impl From<FixedError> for FixedMapError {
    fn from(e: FixedError) -> Self {
        Self::Quantize(e)
    }
}
impl From<SceneError> for FixedMapError {
    fn from(e: SceneError) -> Self {
        Self::Scene(e)
    }
}

/// Widths of the two networks (from [`SceneConfig::network_specs`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FixedDims {
    /// Rows of the query input block (81).
    pub input: usize,
    /// Geometry feature rows `e` (32).
    pub feature: usize,
    /// One-blob bins per axis (16).
    pub bins: usize,
    /// Hidden width of `f_s` (32).
    pub sdf_hidden: usize,
    /// Geometry features passed to `f_c` (15).
    pub geo: usize,
    /// Hidden width of `f_c` (32).
    pub rgb_hidden: usize,
    /// Codes (128).
    pub codes: usize,
    /// Hash levels (16).
    pub levels: usize,
    /// Hash table entries (`i16` pairs).
    pub table_entries: usize,
    /// TSDF vertices stored (0 when the prior is off).
    pub tsdf_vertices: usize,
    /// TSDF vertices per axis.
    pub tsdf_resolution: usize,
}

impl FixedDims {
    fn of(config: &SceneConfig) -> Self {
        let q = &config.query;
        let r = q.tsdf_volume.resolution as usize;
        Self {
            input: q.input_dim(),
            feature: q.feature_dim(),
            bins: q.oneblob_bins as usize,
            sdf_hidden: config.sdf_hidden,
            geo: config.geo_features,
            rgb_hidden: config.rgb_hidden,
            codes: q.codebook.codes as usize,
            levels: q.grid.levels as usize,
            table_entries: q.grid.total_entries(),
            tsdf_vertices: if q.tsdf == TsdfMode::Off {
                0
            } else {
                q.tsdf_volume.voxel_count()
            },
            tsdf_resolution: r,
        }
    }

    /// Input width of `f_c` (`geo + 3 bins`).
    #[must_use]
    pub const fn rgb_in(&self) -> usize {
        self.geo + 3 * self.bins
    }

    /// Weight counts of the five layers: `f_s` 1, 2, `f_c` 1, 2, 3.
    #[must_use]
    pub const fn weight_counts(&self) -> [usize; 5] {
        [
            self.sdf_hidden * self.input,
            (1 + self.geo) * self.sdf_hidden,
            self.rgb_hidden * self.rgb_in(),
            self.rgb_hidden * self.rgb_hidden,
            3 * self.rgb_hidden,
        ]
    }

    /// `(out, in)` of the five layers.
    #[must_use]
    pub const fn layer_shapes(&self) -> [(usize, usize); 5] {
        [
            (self.sdf_hidden, self.input),
            (1 + self.geo, self.sdf_hidden),
            (self.rgb_hidden, self.rgb_in()),
            (self.rgb_hidden, self.rgb_hidden),
            (3, self.rgb_hidden),
        ]
    }

    /// Largest activation `x_max` each layer's inputs can reach (overflow proof of
    /// [`crate::nn::fixed::FixedDense`]): [`INPUT_ONE`] for the first, `i16::MAX` after.
    #[must_use]
    pub const fn layer_x_max(&self) -> [i32; 5] {
        [
            INPUT_ONE,
            i16::MAX as i32,
            i16::MAX as i32,
            i16::MAX as i32,
            i16::MAX as i32,
        ]
    }
}

/// The integer factors a configuration implies (computed once, with floats, in
/// [`FixedSceneMap::new`]; never serialised: the fingerprint pins the configuration).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Geometry {
    /// Bound minimum, Q16 metres.
    pub bmin: [i64; 3],
    /// `2^48 / extent_d`: Q16 metres times this is `u` in Q64.
    pub ustep: [i64; 3],
    /// `(R - 1) / extent_d * 2^48`: Q16 metres times this is the vertex index in Q64.
    pub kstep: [i64; 3],
    /// Snap coordinates.
    pub quantize: bool,
    /// Vertices of the coordinate grid minus one (the denominator of snapped coordinates).
    pub r1: i64,
    /// Per hash level, `scale_l / D * 2^46` (`D` the coordinate denominator).
    pub grid_step: [i64; MAX_LEVELS],
    /// Hash level geometry.
    pub levels: [Level; MAX_LEVELS],
    /// `bins / D * 2^46`.
    pub ob_step: i64,
    /// `(tsdf_res - 1) / D_t * 2^46` (`D_t` of the coordinate the prior reads).
    pub tsdf_step: i64,
    /// The prior reads the continuous coordinate.
    pub tsdf_continuous: bool,
    /// Prior mode.
    pub tsdf_mode: TsdfMode,
    /// Apply tanh to the prior.
    pub tsdf_tanh: bool,
    /// Quantize the feature with the codebook.
    pub use_codebook: bool,
    /// Rendering truncation, Q16 metres.
    pub trunc: i64,
    /// `2^16 / truncation` (Q16 of `1 / t`).
    pub inv_trunc: i64,
    /// Sampling range and near-surface half-width, Q16 metres.
    pub near: i64,
    /// Far end, Q16 metres.
    pub far: i64,
    /// Near-surface half-width, Q16 metres.
    pub surface_range: i64,
    /// Stratified samples per ray.
    pub stratified: usize,
    /// Near-surface samples per ray.
    pub surface: usize,
}

/// `round(x)` as i64 if it is finite and below `2^62` in magnitude.
fn fixed_factor(x: f64) -> Result<i64, FixedMapError> {
    let r = libm::round(x);
    if r.is_finite() && r.abs() < 4.611_686e18 {
        Ok(r as i64)
    } else {
        Err(FixedMapError::Unsupported)
    }
}

impl Geometry {
    fn of(config: &SceneConfig) -> Result<Self, FixedMapError> {
        let q = &config.query;
        if !q.normalize_features {
            return Err(FixedMapError::Unsupported);
        }
        let b = q.bound;
        let e = b.extent();
        let r1 = i64::from(q.coord_resolution.saturating_sub(1).max(1));
        let two48 = 281_474_976_710_656.0f64;
        let two46 = 70_368_744_177_664.0f64;
        let mut bmin = [0i64; 3];
        let mut ustep = [0i64; 3];
        let mut kstep = [0i64; 3];
        for d in 0..3 {
            bmin[d] = fixed_factor(f64::from(b.min[d]) * 65_536.0)?;
            ustep[d] = fixed_factor(two48 / f64::from(e[d]))?;
            kstep[d] = fixed_factor(r1 as f64 * two48 / f64::from(e[d]))?;
            // Q16 metres up to 2^33 times the step must fit an i128 comfortably and
            // the result (Q64 coordinates in [-1, 2]) must fit an i64 after the shift.
            if bmin[d].abs() >= 1 << 40 {
                return Err(FixedMapError::Unsupported);
            }
        }
        let den = if q.quantize_coords {
            r1 as f64
        } else {
            4_294_967_296.0
        };
        let mut grid_step = [0i64; MAX_LEVELS];
        let mut levels = [Level::default(); MAX_LEVELS];
        for l in 0..(q.grid.levels as usize).min(MAX_LEVELS) {
            levels[l] = q.grid.level(l as u32);
            grid_step[l] = fixed_factor(f64::from(levels[l].scale) / den * two46)?;
            // Positions (Q32) must stay far from i64 overflow for u in [-1, 2].
            if levels[l].scale.abs() > 65_536.0 {
                return Err(FixedMapError::Unsupported);
            }
        }
        let ob_step = fixed_factor(f64::from(q.oneblob_bins) / den * two46)?;
        let tsdf_continuous = q.tsdf == TsdfMode::Continuous || !q.quantize_coords;
        let tden = if tsdf_continuous {
            4_294_967_296.0
        } else {
            r1 as f64
        };
        let tsdf_step =
            fixed_factor(f64::from(q.tsdf_volume.resolution.saturating_sub(1)) / tden * two46)?;
        let s = &config.sampling;
        let q16 = |x: f32| -> Result<i64, FixedMapError> {
            let v = fixed_factor(f64::from(x) * 65_536.0)?;
            if v.abs() >= 1 << 30 {
                return Err(FixedMapError::Unsupported);
            }
            Ok(v)
        };
        Ok(Self {
            bmin,
            ustep,
            kstep,
            quantize: q.quantize_coords,
            r1,
            grid_step,
            levels,
            ob_step,
            tsdf_step,
            tsdf_continuous,
            tsdf_mode: q.tsdf,
            tsdf_tanh: q.tsdf_tanh,
            use_codebook: q.use_codebook,
            trunc: q16(config.truncation)?,
            inv_trunc: fixed_factor(65_536.0 / f64::from(config.truncation))?,
            near: q16(s.near)?,
            far: q16(s.far)?,
            surface_range: q16(s.surface_range)?,
            stratified: s.stratified,
            surface: s.surface,
        })
    }
}

/// The scalar parameters of an exported map (requantization pairs, per-level
/// multipliers) and the float scales they came from (kept for dequantizing and
/// reporting; never read at query time).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FixedParams {
    /// Per hash level, `level_scale[l] / max_l level_scale` in Q24 (brings every
    /// level's interpolated feature to one scale before normalisation).
    pub level_mul: [i32; MAX_LEVELS],
    /// Per hash level, the table scale (`real = q * scale`).
    pub level_scale: [f32; MAX_LEVELS],
    /// Weight scales of the five layers (`f_s` 1, 2, `f_c` 1, 2, 3).
    pub weight_scale: [f32; 5],
    /// Activation scales: `f_s` hidden, `f_c` input, `f_c` hidden 1, `f_c` hidden 2.
    pub act_scale: [f32; 4],
    /// `f_s` layer-1 accumulator to hidden activation.
    pub rq_sdf_hidden: Requantize,
    /// `f_s` output accumulator to the SDF in Q16.
    pub rq_sdf: Requantize,
    /// `f_s` output accumulator to `f_c` input (geometry features).
    pub rq_geo: Requantize,
    /// One-blob ([`INPUT_ONE`] units) to `f_c` input.
    pub rq_oneblob: Requantize,
    /// `f_c` layer-1 accumulator to hidden activation.
    pub rq_rgb_hidden1: Requantize,
    /// `f_c` layer-2 accumulator to hidden activation.
    pub rq_rgb_hidden2: Requantize,
    /// `f_c` output accumulator to logits with [`LOGIT_FRAC_BITS`].
    pub rq_logit: Requantize,
}

impl FixedParams {
    const ZERO_RQ: Requantize = Requantize {
        multiplier: 0,
        shift: 0,
    };

    /// All-zero parameters (a map before export or restore).
    pub const ZERO: Self = Self {
        level_mul: [0; MAX_LEVELS],
        level_scale: [0.0; MAX_LEVELS],
        weight_scale: [0.0; 5],
        act_scale: [0.0; 4],
        rq_sdf_hidden: Self::ZERO_RQ,
        rq_sdf: Self::ZERO_RQ,
        rq_geo: Self::ZERO_RQ,
        rq_oneblob: Self::ZERO_RQ,
        rq_rgb_hidden1: Self::ZERO_RQ,
        rq_rgb_hidden2: Self::ZERO_RQ,
        rq_logit: Self::ZERO_RQ,
    };

    /// The seven requantization pairs in a fixed order (serialisation).
    #[must_use]
    pub fn requantizers(&self) -> [Requantize; 7] {
        [
            self.rq_sdf_hidden,
            self.rq_sdf,
            self.rq_geo,
            self.rq_oneblob,
            self.rq_rgb_hidden1,
            self.rq_rgb_hidden2,
            self.rq_logit,
        ]
    }

    /// Sets the seven pairs from [`Self::requantizers`] order.
    pub fn set_requantizers(&mut self, r: [Requantize; 7]) {
        self.rq_sdf_hidden = r[0];
        self.rq_sdf = r[1];
        self.rq_geo = r[2];
        self.rq_oneblob = r[3];
        self.rq_rgb_hidden1 = r[4];
        self.rq_rgb_hidden2 = r[5];
        self.rq_logit = r[6];
    }

    /// Whether every integer parameter is in range for overflow-free use.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.level_mul.iter().all(|&m| (0..=1 << 24).contains(&m))
            && self.requantizers().iter().all(Requantize::is_valid)
    }
}

/// A scene map in fixed point, in arena memory.
#[derive(Debug)]
pub struct FixedSceneMap<'a> {
    pub(crate) config: SceneConfig,
    pub(crate) dims: FixedDims,
    pub(crate) geo: Geometry,
    pub(crate) params: FixedParams,
    /// Hash table, `table[2 * (offset_l + index) + f]`.
    pub(crate) table: &'a mut [i16],
    /// Codes, `codes[b * dim + f]`, scale `2^-15`.
    pub(crate) codes: &'a mut [i16],
    /// `||code_b||^2` in `2^-30` units (derived from `codes`).
    pub(crate) code_sq: &'a mut [i64],
    /// TSDF averages, `1/32767` units.
    pub(crate) tsdf: &'a mut [i16],
    /// Weights of the five layers, concatenated (row-major `[out][in]` each).
    pub(crate) weights: &'a mut [i16],
    /// `round(sigmoid(x) * 32767)`.
    pub(crate) lut_sigmoid: &'a mut [i16],
    /// `round(tanh(t) * 2^14)`.
    pub(crate) lut_tanh: &'a mut [i16],
    /// `round(sigmoid(a) sigmoid(-a) * 2^30)`.
    pub(crate) lut_bell: &'a mut [u32],
}

impl<'a> FixedSceneMap<'a> {
    /// Arena memory of a fixed-point map of `config`.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, FixedMapError> {
        config.validate()?;
        let d = FixedDims::of(config);
        let w: usize = d.weight_counts().iter().sum();
        Ok(ArenaPlan::new()
            .with::<i16>(2 * d.table_entries)
            .with::<i16>(d.codes * d.feature)
            .with::<i64>(d.codes)
            .with::<i16>(d.tsdf_vertices)
            .with::<i16>(w)
            .with::<i16>(SIGMOID_LUT_LEN)
            .with::<i16>(TANH_LUT_LEN)
            .with::<u32>(BELL_LUT_LEN))
    }

    /// An all-zero map for `config` (fill it with [`Self::export`] or
    /// [`crate::persist::restore_fixed`]). Uses floats (the configuration's factors).
    pub fn new(config: SceneConfig, arena: &mut Arena<'a>) -> Result<Self, FixedMapError> {
        config.validate()?;
        let dims = FixedDims::of(&config);
        let geo = Geometry::of(&config)?;
        let w: usize = dims.weight_counts().iter().sum();
        Ok(Self {
            config,
            dims,
            geo,
            params: FixedParams::ZERO,
            table: arena.alloc(2 * dims.table_entries)?,
            codes: arena.alloc(dims.codes * dims.feature)?,
            code_sq: arena.alloc(dims.codes)?,
            tsdf: arena.alloc(dims.tsdf_vertices)?,
            weights: arena.alloc(w)?,
            lut_sigmoid: arena.alloc(SIGMOID_LUT_LEN)?,
            lut_tanh: arena.alloc(TANH_LUT_LEN)?,
            lut_bell: arena.alloc(BELL_LUT_LEN)?,
        })
    }

    /// Quantizes `model` (built from the same configuration) into this map. Uses floats.
    pub fn export(&mut self, model: &SceneModel<'_>) -> Result<(), FixedMapError> {
        export::export(self, model)
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    /// Network and table sizes.
    #[inline]
    #[must_use]
    pub fn dims(&self) -> &FixedDims {
        &self.dims
    }

    /// Scalar parameters (requantization pairs, scales).
    #[inline]
    #[must_use]
    pub fn params(&self) -> &FixedParams {
        &self.params
    }

    /// The hash table (`i16`, per-level scales in [`FixedParams::level_scale`]).
    #[inline]
    #[must_use]
    pub fn table(&self) -> &[i16] {
        self.table
    }

    /// The codes (`i16`, scale `2^-15`).
    #[inline]
    #[must_use]
    pub fn codes(&self) -> &[i16] {
        self.codes
    }

    /// The TSDF averages (`1/32767` units; empty when the prior is off).
    #[inline]
    #[must_use]
    pub fn tsdf(&self) -> &[i16] {
        self.tsdf
    }

    /// The weights of the five layers, concatenated.
    #[inline]
    #[must_use]
    pub fn weights(&self) -> &[i16] {
        self.weights
    }

    /// Recomputes the squared code norms after the codes changed (integer-only).
    pub(crate) fn refresh_code_norms(&mut self) {
        let dim = self.dims.feature.max(1);
        for (s, c) in self.code_sq.iter_mut().zip(self.codes.chunks_exact(dim)) {
            *s = c.iter().map(|&x| i64::from(x) * i64::from(x)).sum();
        }
    }

    /// Weights of layer `i` (0..5), or an empty slice.
    pub(crate) fn layer(&self, i: usize) -> &[i16] {
        let counts = self.dims.weight_counts();
        let start: usize = counts.iter().take(i).sum();
        let len = counts.get(i).copied().unwrap_or(0);
        self.weights.get(start..start + len).unwrap_or(&[])
    }
}
