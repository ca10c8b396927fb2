//! Multiresolution hash grid (Instant-NGP) with tiny-cuda-nn semantics
//! (METHOD.md step 3), forward and backward to the table and to the input.
//!
//! Per level `l`: `scale_l = exp2(l log2(b)) * base - 1` (in f32, as tiny-cuda-nn),
//! `res_l = ceil(scale_l) + 1`, `size_l = min(next_multiple_of_8(res_l^3), T)`,
//! `pos = fma(u, scale_l, 0.5)`, corner `c` (bit 0 = x, bit 1 = y, bit 2 = z) at
//! `floor(pos) + bits(c)` with weight `prod_d (bit ? frac_d : 1 - frac_d)`;
//! index `(x + y res + z res^2) mod size_l` while `res_l^3 <= size_l` (dense),
//! else `(x * 1 ^ y * 2654435761 ^ z * 805459861) mod size_l` (u32 wrapping).
//!
//! Memory layout: the table is level-major, 2 features per entry, f32:
//! `table[2 * (offset_l + index) + f]`; a gradient buffer has the same layout.
//! Output: `2 * levels` rows of `n` (row `2 l + f`, tiny-cuda-nn's order).
//!
//! Kernels process 8 points at a time, level by level (one level's table stays
//! hot in cache): positions, weights and their derivatives are `f32x8`, corner
//! indices are computed in integer lanes and the gathers/scatters are scalar.
//! Where [`crate::isa::active`] is AVX-512F, the forward (with or without the
//! Jacobian) and the backward run 16 points at a time, with the processor's
//! gathers and the scatter in the 8-lane form's order, giving the same bits.
//! Backward recomputes corner indices instead of caching them (8 x u32 per point
//! and level would be 22 MB for 44 032 points, more traffic than the hashing).
//!
//! Files by concern: `config` (hyper-parameters and the level table), `hash`
//! (corner indices and weights, scalar and 8-lane), `forward` (features and
//! their Jacobian), `avx512` (both passes' 16-lane form), `backward` (to the
//! table and to the input) and `normalize` (the unit-length feature
//! normalisation).
// Index loops over lanes/corners read better than zipped iterators in these kernels.
#![allow(clippy::needless_range_loop)]

#[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
mod avx512;
mod backward;
mod config;
mod forward;
mod hash;
mod normalize;

pub use config::{HashGridConfig, Level, FEATURES_PER_LEVEL, MAX_LEVELS};
pub use hash::PRIMES;
pub use normalize::{normalize_features, normalize_features_backward, NORM_EPS};

use super::EncodingError;
use crate::arena::{Arena, ArenaPlan};
use crate::error::copy_exact;
use crate::rng::SplitMix64;

/// The hash grid: configuration, per-level geometry and the table (in arena memory).
#[derive(Debug)]
pub struct HashGrid<'a> {
    config: HashGridConfig,
    levels: [Level; MAX_LEVELS],
    table: &'a mut [f32],
}

impl<'a> HashGrid<'a> {
    /// Arena memory of the table of a grid with `config`.
    #[must_use]
    pub fn plan(config: &HashGridConfig) -> ArenaPlan {
        ArenaPlan::new().with::<f32>(config.param_count())
    }

    /// Arena memory of a gradient buffer for the table (same layout).
    #[must_use]
    pub fn grad_plan(config: &HashGridConfig) -> ArenaPlan {
        Self::plan(config)
    }

    /// A grid whose table is taken from `arena` and initialised uniform in
    /// `[-init_range, init_range)` from `seed`.
    pub fn new(
        config: HashGridConfig,
        arena: &mut Arena<'a>,
        seed: u64,
    ) -> Result<Self, EncodingError> {
        config.validate()?;
        let mut levels = [Level::default(); MAX_LEVELS];
        let mut offset = 0u32;
        for (l, lv) in levels.iter_mut().enumerate().take(config.levels as usize) {
            *lv = config.level_no_offset(l as u32, offset);
            offset = offset.checked_add(lv.size).ok_or(EncodingError::BadGrid)?;
        }
        let table = arena.alloc::<f32>(config.param_count())?;
        let mut grid = Self {
            config,
            levels,
            table,
        };
        grid.reinit(seed);
        Ok(grid)
    }

    /// Re-draws the table uniform in `[-init_range, init_range)`.
    pub fn reinit(&mut self, seed: u64) {
        let mut rng = SplitMix64::new(seed);
        let r = self.config.init_range;
        for v in self.table.iter_mut() {
            *v = rng.uniform(-r, r);
        }
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &HashGridConfig {
        &self.config
    }

    /// Geometry of the levels.
    #[inline]
    #[must_use]
    pub fn levels(&self) -> &[Level] {
        // `levels <= MAX_LEVELS` (validated in `new`); the min only drops the check.
        &self.levels[..(self.config.levels as usize).min(MAX_LEVELS)]
    }

    /// Output rows (`2 * levels`).
    #[inline]
    #[must_use]
    pub fn dim(&self) -> usize {
        self.config.dim()
    }

    /// The table, `table[2 * (offset_l + index) + f]` (the optimiser's parameters).
    #[inline]
    #[must_use]
    pub fn table(&self) -> &[f32] {
        self.table
    }

    /// The table, mutable.
    #[inline]
    pub fn table_mut(&mut self) -> &mut [f32] {
        self.table
    }

    /// Overwrites the table with `other`'s (same configuration).
    pub fn copy_from(&mut self, other: &HashGrid<'_>) -> Result<(), EncodingError> {
        if self.config != other.config {
            return Err(EncodingError::BadGrid);
        }
        Ok(copy_exact(self.table, other.table)?)
    }
}
