//! The full quantized query `q~ = [p~, h(p~), e(p~), t(p~)]` with every switch
//! of the paper's ablations, forward and backward.
//!
//! Network input block (feature-major, `input_dim * n`, 81 rows by default):
//! rows `0..32` the (quantized) geometry feature `e`, rows `32..80` the one-blob
//! `h`, row `80` the TSDF prior `t` (zero when the TSDF is off). The quantized
//! coordinates `p~` (normalised, SoA `3 * n`) stay in the scratch.
//!
//! Call order per batch: [`QueryEncoder::forward`], optionally
//! [`QueryEncoder::commitment_loss`] (adds `dL_g/dg` into the scratch), then
//! [`QueryEncoder::backward`] once with `dL/d input`. The colour network also
//! reads `h`: add its `dL/dh` into rows `32..80` of `dL/d input` before the
//! backward call. Tracking passes only `QueryGrads::points`; mapping passes
//! `table` (and `points` when keyframe poses are optimised); code gradients come
//! from the two loss functions (the straight-through path gives none).

use super::codebook::{Codebook, CodebookConfig};
use super::coord::{CoordQuantizer, SceneBound};
use super::hashgrid::{normalize_features, normalize_features_backward, HashGrid, HashGridConfig};
use super::oneblob::OneBlob;
use super::{batch_len, part, part_mut, EncodingError};
use crate::arena::{Arena, ArenaPlan};
use crate::error::{check_len, copy_exact};
use crate::tsdf::{TsdfConfig, TsdfVolume};
use core::ops::Range;

/// Network input width with the default configuration (32 + 48 + 1).
pub const INPUT_DIM: usize = 81;

/// Where the TSDF prior is sampled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum TsdfMode {
    /// No prior: the `t` row is zero (ablation "w/o TSDF").
    Off,
    /// Trilinear at the quantized coordinate `p~` (the paper).
    Quantized,
    /// Trilinear at the continuous coordinate `p` (ablation "w/o TSDF1").
    Continuous,
}

/// Every parameter and ablation switch of the quantized query.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct QueryConfig {
    /// Scene bound (world metres).
    pub bound: SceneBound,
    /// Coordinate grid vertices per axis (12800).
    pub coord_resolution: u32,
    /// Snap coordinates (`false`: ablation "w/o Gridcor").
    pub quantize_coords: bool,
    /// One-blob bins per axis (16).
    pub oneblob_bins: u32,
    /// Hash grid.
    pub grid: HashGridConfig,
    /// Normalise the hash feature to unit length (METHOD.md: yes).
    pub normalize_features: bool,
    /// Quantize the feature with the codebook (`false`: ablation "w/o Codebook").
    pub use_codebook: bool,
    /// Codebook (codes 128 / 64 / 256, Bernoulli or uniform init, lambda).
    pub codebook: CodebookConfig,
    /// TSDF prior mode.
    pub tsdf: TsdfMode,
    /// `t <- tanh(t)` augmentation (`false`: ablation "w/o tanh").
    pub tsdf_tanh: bool,
    /// The TSDF volume to build for the prior (256^3, truncation 10 voxels,
    /// fixed-point storage); the runtime creates it with
    /// [`TsdfVolume::new`]`(config.tsdf_volume, config.bound, arena)`.
    pub tsdf_volume: TsdfConfig,
    /// Seed of the table and codebook initialisation.
    pub seed: u64,
}

impl Default for QueryConfig {
    /// METHOD.md's query over the default bound `[-6, 6]^3` with 2 cm finest voxels.
    fn default() -> Self {
        Self::for_bound(SceneBound::default(), Self::DEFAULT_VOXEL)
    }
}

impl QueryConfig {
    /// METHOD.md's finest hash grid voxel indoors, metres.
    pub const DEFAULT_VOXEL: f32 = 0.02;

    /// METHOD.md's defaults for `bound`, the finest hash resolution being
    /// `max_extent / voxel` (Co-SLAM's rule; 2 cm indoors).
    #[must_use]
    pub fn for_bound(bound: SceneBound, voxel: f32) -> Self {
        let finest = bound.max_extent() / voxel;
        Self {
            bound,
            coord_resolution: CoordQuantizer::DEFAULT_RESOLUTION,
            quantize_coords: true,
            oneblob_bins: 16,
            grid: HashGridConfig::with_finest(16, 16, 16, finest),
            normalize_features: true,
            use_codebook: true,
            codebook: CodebookConfig::default(),
            tsdf: TsdfMode::Quantized,
            tsdf_tanh: true,
            tsdf_volume: TsdfConfig::default(),
            seed: 0x5EED_0001,
        }
    }

    /// Checks every part (and that the code width equals the feature width).
    pub fn validate(&self) -> Result<(), EncodingError> {
        CoordQuantizer::new(self.bound, self.coord_resolution, self.quantize_coords)?;
        OneBlob::new(self.oneblob_bins)?;
        self.grid.validate()?;
        self.codebook.validate()?;
        if self.codebook.dim as usize != self.grid.dim() {
            return Err(EncodingError::BadCodebook);
        }
        self.tsdf_volume
            .validate()
            .map_err(|_| EncodingError::BadTsdf)?;
        Ok(())
    }

    /// Width of the geometry feature (`2 * levels`, 32).
    #[must_use]
    pub const fn feature_dim(&self) -> usize {
        self.grid.dim()
    }

    /// Rows of `e` in the input block (`0..32`).
    #[must_use]
    pub const fn feature_rows(&self) -> Range<usize> {
        0..self.feature_dim()
    }

    /// Rows of `h` in the input block (`32..80`).
    #[must_use]
    pub const fn oneblob_rows(&self) -> Range<usize> {
        self.feature_dim()..self.feature_dim() + 3 * self.oneblob_bins as usize
    }

    /// Row of `t` (80).
    #[must_use]
    pub const fn tsdf_row(&self) -> usize {
        self.feature_dim() + 3 * self.oneblob_bins as usize
    }

    /// Rows of the input block (81).
    #[must_use]
    pub const fn input_dim(&self) -> usize {
        self.tsdf_row() + 1
    }
}

/// Per-batch state of a query: what forward stores for backward.
#[derive(Debug)]
pub struct QueryScratch<'a> {
    capacity: usize,
    n: usize,
    ready: bool,
    /// `dg` holds accumulated loss gradients of the current batch.
    dg_live: bool,
    u: &'a mut [f32],
    uq: &'a mut [f32],
    g: &'a mut [f32],
    norms: &'a mut [f32],
    ids: &'a mut [u32],
    dg: &'a mut [f32],
    du: &'a mut [f32],
    tgrad: &'a mut [f32],
    /// Hash-grid Jacobian `d g_raw / d u` (`3 * fd * n`), when forward made it.
    jac: &'a mut [f32],
    jac_ready: bool,
}

impl<'a> QueryScratch<'a> {
    /// Arena memory for batches of up to `max_points` points.
    #[must_use]
    pub fn plan(config: &QueryConfig, max_points: usize) -> ArenaPlan {
        let fd = config.feature_dim();
        let n = max_points;
        // Saturating, as the plan's own sums: an overflow asks for more than any arena.
        let (n3, nfd) = (n.saturating_mul(3), n.saturating_mul(fd));
        ArenaPlan::new()
            .with::<f32>(n3)
            .with::<f32>(n3)
            .with::<f32>(nfd)
            .with::<f32>(n)
            .with::<u32>(n)
            .with::<f32>(nfd)
            .with::<f32>(n3)
            .with::<f32>(n3)
            .with::<f32>(nfd.saturating_mul(3))
    }

    /// Scratch for up to `max_points` points.
    pub fn new(
        config: &QueryConfig,
        max_points: usize,
        arena: &mut Arena<'a>,
    ) -> Result<Self, EncodingError> {
        let fd = config.feature_dim();
        let n = max_points;
        // Checked: the batch slices of forward are cut from these lengths.
        let (n3, nfd, njac) = (batch_len(3, n)?, batch_len(fd, n)?, batch_len(3 * fd, n)?);
        Ok(Self {
            capacity: n,
            n: 0,
            ready: false,
            dg_live: false,
            u: arena.alloc(n3)?,
            uq: arena.alloc(n3)?,
            g: arena.alloc(nfd)?,
            norms: arena.alloc(n)?,
            ids: arena.alloc(n)?,
            dg: arena.alloc(nfd)?,
            du: arena.alloc(n3)?,
            tgrad: arena.alloc(n3)?,
            jac: arena.alloc(njac)?,
            jac_ready: false,
        })
    }

    /// Points of the last forward batch.
    #[inline]
    #[must_use]
    pub fn len(&self) -> usize {
        self.n
    }

    /// Whether the last batch was empty.
    #[inline]
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Maximum batch size.
    #[inline]
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Continuous normalised coordinates `u` (SoA `3 * n`).
    #[must_use]
    pub fn coords(&self) -> &[f32] {
        &self.u[..3 * self.n]
    }

    /// Quantized normalised coordinates `p~` (SoA `3 * n`).
    #[must_use]
    pub fn quantized_coords(&self) -> &[f32] {
        // `3 n <= 3 capacity = uq.len()` (forward checks it); the min only drops the check.
        &self.uq[..(3 * self.n).min(self.uq.len())]
    }

    /// Normalised geometry features `g` (`32 * n`).
    #[must_use]
    pub fn features(&self) -> &[f32] {
        &self.g[..self.g.len() / self.capacity.max(1) * self.n]
    }

    /// Chosen code per point (meaningful when the codebook is on).
    #[must_use]
    pub fn code_ids(&self) -> &[u32] {
        // `n <= capacity = ids.len()` (forward checks it); the min only drops the check.
        &self.ids[..self.n.min(self.ids.len())]
    }
}

/// Gradient destinations of [`QueryEncoder::backward`]; `None` skips that part.
#[derive(Debug, Default)]
pub struct QueryGrads<'g> {
    /// `dL/dtable` (hash table layout), accumulated.
    pub table: Option<&'g mut [f32]>,
    /// `dL/dp` for the world points (SoA `3 * n`), accumulated (tracking).
    pub points: Option<&'g mut [f32]>,
}

/// The quantized query encoder: quantizer, one-blob, hash grid and codebook.
#[derive(Debug)]
pub struct QueryEncoder<'a> {
    config: QueryConfig,
    quantizer: CoordQuantizer,
    oneblob: OneBlob,
    grid: HashGrid<'a>,
    codebook: Codebook<'a>,
}

impl<'a> QueryEncoder<'a> {
    /// Arena memory of the hash table and the codebook.
    #[must_use]
    pub fn plan(config: &QueryConfig) -> ArenaPlan {
        HashGrid::plan(&config.grid).then(Codebook::plan(&config.codebook))
    }

    /// An encoder initialised from `config.seed`.
    pub fn new(config: QueryConfig, arena: &mut Arena<'a>) -> Result<Self, EncodingError> {
        config.validate()?;
        Ok(Self {
            config,
            quantizer: CoordQuantizer::new(
                config.bound,
                config.coord_resolution,
                config.quantize_coords,
            )?,
            oneblob: OneBlob::new(config.oneblob_bins)?,
            grid: HashGrid::new(config.grid, arena, config.seed)?,
            codebook: Codebook::new(config.codebook, arena, config.seed ^ 0xC0DE_B00C)?,
        })
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &QueryConfig {
        &self.config
    }

    /// The coordinate quantizer.
    #[inline]
    #[must_use]
    pub fn quantizer(&self) -> &CoordQuantizer {
        &self.quantizer
    }

    /// The one-blob encoder.
    #[inline]
    #[must_use]
    pub fn oneblob(&self) -> &OneBlob {
        &self.oneblob
    }

    /// The hash grid.
    #[inline]
    #[must_use]
    pub fn grid(&self) -> &HashGrid<'a> {
        &self.grid
    }

    /// The hash grid, mutable (optimiser access to the table).
    #[inline]
    pub fn grid_mut(&mut self) -> &mut HashGrid<'a> {
        &mut self.grid
    }

    /// The codebook.
    #[inline]
    #[must_use]
    pub fn codebook(&self) -> &Codebook<'a> {
        &self.codebook
    }

    /// The codebook, mutable (optimiser access; renormalise after each step).
    #[inline]
    pub fn codebook_mut(&mut self) -> &mut Codebook<'a> {
        &mut self.codebook
    }

    /// Overwrites hash table and codebook with `other`'s (same configuration).
    pub fn copy_from(&mut self, other: &QueryEncoder<'_>) -> Result<(), EncodingError> {
        if self.config != other.config {
            return Err(EncodingError::BadGrid);
        }
        self.grid.copy_from(&other.grid)?;
        self.codebook.copy_from(&other.codebook)
    }

    /// Encodes world `points` (SoA `3 * n`) into the network input block `out`
    /// (`input_dim * n`). `tsdf` is required unless the TSDF mode is `Off`.
    pub fn forward(
        &self,
        points: &[f32],
        n: usize,
        tsdf: Option<&TsdfVolume<'_>>,
        scratch: &mut QueryScratch<'_>,
        out: &mut [f32],
    ) -> Result<(), EncodingError> {
        self.forward_for(points, n, tsdf, scratch, out, false)
    }

    /// [`Self::forward`] for a batch whose backward will want point gradients
    /// (`point_grads`): the hash grid then keeps its Jacobian, so that the
    /// backward need not gather the table a second time. Same outputs.
    pub fn forward_for(
        &self,
        points: &[f32],
        n: usize,
        tsdf: Option<&TsdfVolume<'_>>,
        scratch: &mut QueryScratch<'_>,
        out: &mut [f32],
        point_grads: bool,
    ) -> Result<(), EncodingError> {
        let c = &self.config;
        if n > scratch.capacity {
            return Err(EncodingError::BatchTooLarge {
                got: n,
                max: scratch.capacity,
            });
        }
        check_len(out, batch_len(c.input_dim(), n)?)?;
        if c.tsdf != TsdfMode::Off {
            match tsdf {
                Some(v) if v.bound() == c.bound => {}
                _ => return Err(EncodingError::TsdfMismatch),
            }
        }
        scratch.ready = false;
        scratch.jac_ready = false;
        scratch.n = n;
        let fd = c.feature_dim();
        // The scratch holds `capacity >= n` points (checked above, sized by `new`).
        let (n3, nfd) = (batch_len(3, n)?, batch_len(fd, n)?);
        let u = part_mut(scratch.u, 0, n3)?;
        let uq = part_mut(scratch.uq, 0, n3)?;
        let g = part_mut(scratch.g, 0, nfd)?;
        self.quantizer.forward(points, n, u, uq)?;
        if point_grads {
            let jac = part_mut(scratch.jac, 0, batch_len(3 * fd, n)?)?;
            self.grid.forward_with_jacobian(uq, n, g, jac)?;
        } else {
            self.grid.forward(uq, n, g)?;
        }
        if c.normalize_features {
            normalize_features(g, fd, n, part_mut(scratch.norms, 0, n)?)?;
        }
        // `out` is `input_dim * n` (checked above): features, one-blob, TSDF row.
        let short = EncodingError::Shape(crate::error::ShapeError::Length {
            expected: batch_len(c.input_dim(), n)?,
            got: out.len(),
        });
        let (feat, rest) = out.split_at_mut_checked(nfd).ok_or(short)?;
        if c.use_codebook {
            self.codebook
                .forward(g, n, feat, part_mut(scratch.ids, 0, n)?)?;
        } else {
            copy_exact(feat, g)?;
        }
        let (ob, trow) = rest
            .split_at_mut_checked(batch_len(self.oneblob.dim(), n)?)
            .ok_or(short)?;
        self.oneblob.forward(uq, n, ob)?;
        match (c.tsdf, tsdf) {
            (TsdfMode::Off, _) | (_, None) => trow.fill(0.0),
            (mode, Some(vol)) => {
                let at: &[f32] = if mode == TsdfMode::Continuous { u } else { uq };
                vol.lookup(
                    at,
                    n,
                    c.tsdf_tanh,
                    trow,
                    Some(part_mut(scratch.tgrad, 0, n3)?),
                )
                .map_err(|_| EncodingError::TsdfMismatch)?;
            }
        }
        scratch.dg_live = false;
        scratch.jac_ready = point_grads;
        scratch.ready = true;
        Ok(())
    }

    /// `L_g` of the last forward batch (0 without codebook); adds
    /// `weight * dL_g/dg` to the scratch (consumed by [`Self::backward`]) and
    /// `weight * dL_g/dcodes` to `d_codes` if given.
    pub fn commitment_loss(
        &self,
        scratch: &mut QueryScratch<'_>,
        weight: f32,
        d_codes: Option<&mut [f32]>,
    ) -> Result<f32, EncodingError> {
        if !scratch.ready {
            return Err(EncodingError::NoForward);
        }
        if !self.config.use_codebook {
            return Ok(0.0);
        }
        let n = scratch.n;
        let nfd = batch_len(self.config.feature_dim(), n)?;
        // `n <= capacity`, which sized the scratch (see `forward_for`).
        let dg = part_mut(scratch.dg, 0, nfd)?;
        if !scratch.dg_live {
            dg.fill(0.0);
            scratch.dg_live = true;
        }
        self.codebook.commitment_loss(
            part(scratch.g, 0, nfd)?,
            part(scratch.ids, 0, n)?,
            n,
            weight,
            Some(dg),
            d_codes,
        )
    }

    /// `L_e` of the codebook; adds `weight * dL_e/dcodes` to `d_codes`.
    pub fn diversity_loss(
        &self,
        weight: f32,
        d_codes: Option<&mut [f32]>,
    ) -> Result<f32, EncodingError> {
        self.codebook.diversity_loss(weight, d_codes)
    }

    /// Adds the last batch's code choices to the usage counts.
    pub fn record_usage(&mut self, scratch: &QueryScratch<'_>) {
        if self.config.use_codebook && scratch.ready {
            self.codebook.record_usage(&scratch.ids[..scratch.n]);
        }
    }

    /// Backward of the last [`Self::forward`]: `d_in` is `dL/d input block`
    /// (`input_dim * n`). Accumulates into the requested gradients. Once per forward.
    pub fn backward(
        &self,
        d_in: &[f32],
        scratch: &mut QueryScratch<'_>,
        grads: QueryGrads<'_>,
    ) -> Result<(), EncodingError> {
        if !scratch.ready {
            return Err(EncodingError::NoForward);
        }
        let c = &self.config;
        let n = scratch.n;
        let fd = c.feature_dim();
        let (n3, nfd) = (batch_len(3, n)?, batch_len(fd, n)?);
        check_len(d_in, batch_len(c.input_dim(), n)?)?;
        if let Some(t) = grads.table.as_deref() {
            check_len(t, self.grid.table().len())?;
        }
        if let Some(p) = grads.points.as_deref() {
            check_len(p, n3)?;
        }
        scratch.ready = false;
        // `d_in` is `input_dim * n` (checked above): features, one-blob, TSDF row;
        // the scratch holds `capacity >= n` points (see `forward_for`).
        let d_feat = part(d_in, 0, nfd)?;
        let d_ob = part(d_in, nfd, batch_len(self.oneblob.dim(), n)?)?;
        let d_t = part(d_in, c.tsdf_row() * n, n)?;
        let dg = part_mut(scratch.dg, 0, nfd)?;
        // Straight-through (codebook on) or identity (off): dL/dg = dL/de (+ the
        // loss gradients accumulated since forward).
        if scratch.dg_live {
            for (a, &b) in dg.iter_mut().zip(d_feat) {
                *a += b;
            }
        } else {
            copy_exact(dg, d_feat)?;
        }
        scratch.dg_live = false;
        if c.normalize_features {
            let (g, norms) = (part(scratch.g, 0, nfd)?, part(scratch.norms, 0, n)?);
            normalize_features_backward(g, fd, n, norms, dg)?;
        }
        let uq = part(scratch.uq, 0, n3)?;
        let want_points = grads.points.is_some();
        let du = part_mut(scratch.du, 0, n3)?;
        du.fill(0.0);
        if want_points && scratch.jac_ready {
            // The forward kept d g / d u: only the table needs the corners again.
            if grads.table.is_some() {
                self.grid.backward(uq, n, dg, grads.table, None)?;
            }
            let jac = part(scratch.jac, 0, batch_len(3 * fd, n)?)?;
            self.grid.input_grad_from_jacobian(jac, n, dg, du)?;
        } else if grads.table.is_some() || want_points {
            self.grid.backward(
                uq,
                n,
                dg,
                grads.table,
                if want_points { Some(&mut *du) } else { None },
            )?;
        }
        if let Some(dp) = grads.points {
            self.oneblob.backward(uq, n, d_ob, du)?;
            if c.tsdf != TsdfMode::Off {
                let tg = part(scratch.tgrad, 0, n3)?;
                // Axis rows of `du` and `tg` (checked slices: no zip of exact
                // chunks, whose length division is a panic path).
                for d in 0..3 {
                    let (dd, tgd) = (part_mut(du, d * n, n)?, part(tg, d * n, n)?);
                    for ((a, &t), &gt) in dd.iter_mut().zip(d_t).zip(tgd) {
                        *a += t * gt;
                    }
                }
            }
            self.quantizer.backward(du, n, dp)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoding::CodeInit;
    use crate::tsdf::TsdfStorage;

    #[test]
    fn default_config_is_method_md() {
        let c = QueryConfig::default();
        assert!(c.validate().is_ok());
        assert_eq!((c.input_dim(), c.tsdf_row()), (INPUT_DIM, 80));
        assert_eq!((c.feature_rows(), c.oneblob_rows()), (0..32, 32..80));
        assert_eq!(
            (c.coord_resolution, c.quantize_coords, c.oneblob_bins),
            (12_800, true, 16)
        );
        assert_eq!(
            (
                c.grid.levels,
                c.grid.log2_table_size,
                c.grid.base_resolution
            ),
            (16, 16, 16)
        );
        assert!(
            (c.grid.per_level_scale - libm::expf(libm::logf(600.0 / 16.0) / 15.0)).abs() < 1e-6
        );
        assert_eq!(c.grid.init_range, 1e-4);
        assert!(c.normalize_features && c.use_codebook && c.tsdf_tanh);
        assert_eq!(
            (c.codebook.codes, c.codebook.dim, c.codebook.init),
            (128, 32, CodeInit::Bernoulli)
        );
        assert_eq!(c.codebook.lambda, 0.1);
        assert_eq!(c.tsdf, TsdfMode::Quantized);
        let t = c.tsdf_volume;
        assert_eq!(
            (t.resolution, t.truncation_voxels, t.storage),
            (256, 10.0, TsdfStorage::Fixed)
        );
        let mut bad = c;
        bad.codebook.dim = 16;
        assert_eq!(bad.validate(), Err(EncodingError::BadCodebook));
        bad = c;
        bad.tsdf_volume.resolution = 1;
        assert_eq!(bad.validate(), Err(EncodingError::BadTsdf));
    }
}
