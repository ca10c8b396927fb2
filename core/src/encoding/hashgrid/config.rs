//! The grid's hyper-parameters and the level table derived from them, as
//! tiny-cuda-nn computes it.

use crate::encoding::EncodingError;

/// Most levels a grid may have.
pub const MAX_LEVELS: usize = 24;
/// Features per level (fixed, as in METHOD.md).
pub const FEATURES_PER_LEVEL: usize = 2;

/// Hash grid hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct HashGridConfig {
    /// Number of levels (METHOD.md: 16).
    pub levels: u32,
    /// log2 of the per-level table size T (16; 19 for large scenes).
    pub log2_table_size: u32,
    /// Coarsest resolution (16).
    pub base_resolution: u32,
    /// Per-level scale factor `b` (`exp(ln(R_f / base) / (levels - 1))`).
    pub per_level_scale: f32,
    /// Half-width of the uniform initialisation (1e-4).
    pub init_range: f32,
}

impl Default for HashGridConfig {
    /// METHOD.md's grid for the default `[-6, 6]^3` bound and 2 cm voxels
    /// (finest resolution 600).
    fn default() -> Self {
        Self::with_finest(16, 16, 16, 600.0)
    }
}

impl HashGridConfig {
    /// A grid of `levels` levels whose finest level has resolution `finest`
    /// (`b = exp(ln(finest / base) / (levels - 1))`, computed in f64 like the
    /// Python configs that feed tiny-cuda-nn).
    #[must_use]
    pub fn with_finest(
        levels: u32,
        log2_table_size: u32,
        base_resolution: u32,
        finest: f32,
    ) -> Self {
        let per_level_scale = if levels > 1 && base_resolution > 0 {
            crate::math::exp_f64(
                crate::math::ln_f64(f64::from(finest) / f64::from(base_resolution))
                    / f64::from(levels - 1),
            ) as f32
        } else {
            1.0
        };
        Self {
            levels,
            log2_table_size,
            base_resolution,
            per_level_scale,
            init_range: 1e-4,
        }
    }

    /// Output width (`2 * levels`).
    #[inline]
    #[must_use]
    pub const fn dim(&self) -> usize {
        self.levels as usize * FEATURES_PER_LEVEL
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), EncodingError> {
        if self.levels == 0
            || self.levels as usize > MAX_LEVELS
            || !(1..=26).contains(&self.log2_table_size)
            || self.base_resolution == 0
            || !(self.per_level_scale.is_finite() && self.per_level_scale >= 1.0)
            || !(self.init_range.is_finite() && self.init_range >= 0.0)
        {
            return Err(EncodingError::BadGrid);
        }
        let top = self.level(self.levels - 1);
        if !(top.scale.is_finite() && top.scale < 16_777_216.0) {
            return Err(EncodingError::BadGrid);
        }
        Ok(())
    }

    /// Geometry of level `l` (offset included), computed as tiny-cuda-nn does.
    #[must_use]
    pub fn level(&self, l: u32) -> Level {
        let mut offset = 0u32;
        let mut out = Level::default();
        for k in 0..=l.min(MAX_LEVELS as u32) {
            out = self.level_no_offset(k, offset);
            offset = offset.saturating_add(out.size);
        }
        out
    }

    pub(super) fn level_no_offset(&self, l: u32, offset: u32) -> Level {
        let log2_b = crate::math::log2(self.per_level_scale);
        let scale = crate::math::exp2(l as f32 * log2_b) * self.base_resolution as f32 - 1.0;
        // Saturating: absurd configurations must reach validate() without overflow.
        let res = (crate::math::ceil(scale) as u32).saturating_add(1);
        let cells = u64::from(res).saturating_pow(3);
        let t = 1u64 << self.log2_table_size.min(31);
        let size = cells.div_ceil(8).saturating_mul(8).min(t) as u32;
        Level {
            scale,
            resolution: res,
            offset,
            size,
            dense: cells <= u64::from(size),
        }
    }

    /// Entries of all levels together (`sum size_l`).
    #[must_use]
    pub fn total_entries(&self) -> usize {
        let l = self.level(self.levels.saturating_sub(1));
        l.offset as usize + l.size as usize
    }

    /// Floats in the table (and in its gradient buffer).
    #[must_use]
    pub fn param_count(&self) -> usize {
        self.total_entries() * FEATURES_PER_LEVEL
    }
}

/// Geometry of one level.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Level {
    /// `scale_l` (positions are `u * scale + 0.5`).
    pub scale: f32,
    /// Grid vertices per axis, `ceil(scale) + 1`.
    pub resolution: u32,
    /// First entry of the level in the table.
    pub offset: u32,
    /// Entries of the level (`params_in_level`).
    pub size: u32,
    /// Dense (`res^3 <= size`) or hashed indexing.
    pub dense: bool,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_levels_match_the_reference_table() {
        // Bench restatement (finest 400): levels 0-4 dense, 5-15 hashed.
        let c = HashGridConfig::with_finest(16, 16, 16, 400.0);
        let dense: usize = (0..16).filter(|&l| c.level(l).dense).count();
        assert_eq!(dense, 5);
        assert_eq!(c.level(0).resolution, 16);
        assert_eq!(c.level(0).size, 4096);
        assert_eq!(c.level(15).size, 65536);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn absurd_configurations_are_errors_not_panics() {
        let mut c = HashGridConfig::with_finest(16, 16, 16, 1e30);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c.per_level_scale = f32::INFINITY;
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c = HashGridConfig::with_finest(0, 16, 16, 100.0);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c = HashGridConfig::with_finest(24, 40, 16, 100.0);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        let _ = HashGridConfig::with_finest(30, 16, u32::MAX, f32::MAX).param_count();
    }
}
