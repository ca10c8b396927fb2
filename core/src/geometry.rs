//! Plain geometry shared by the encodings and the TSDF volume: the scene bound.
//! Nothing here depends on another module of the crate.

/// Axis-aligned scene bound in world metres.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SceneBound {
    /// Minimum corner.
    pub min: [f32; 3],
    /// Maximum corner (strictly greater than `min` on every axis).
    pub max: [f32; 3],
}

impl Default for SceneBound {
    /// `[-6, 6]^3`, the bound of the reference benchmark.
    fn default() -> Self {
        Self {
            min: [-6.0; 3],
            max: [6.0; 3],
        }
    }
}

impl SceneBound {
    /// A bound from its two corners.
    #[must_use]
    pub const fn new(min: [f32; 3], max: [f32; 3]) -> Self {
        Self { min, max }
    }

    /// Extent per axis.
    #[inline]
    #[must_use]
    pub fn extent(&self) -> [f32; 3] {
        [
            self.max[0] - self.min[0],
            self.max[1] - self.min[1],
            self.max[2] - self.min[2],
        ]
    }

    /// Largest extent over the three axes.
    #[inline]
    #[must_use]
    pub fn max_extent(&self) -> f32 {
        let e = self.extent();
        e[0].max(e[1]).max(e[2])
    }

    /// Whether the bound is finite and non-empty on every axis (the check
    /// behind `SceneBound::validate`, which each user maps to its own error).
    #[inline]
    #[must_use]
    pub(crate) fn is_valid(&self) -> bool {
        (0..3).all(|d| {
            let (lo, hi) = (self.min[d], self.max[d]);
            lo.is_finite() && hi.is_finite() && hi > lo && (hi - lo).is_finite()
        })
    }

    /// World point to normalised `[0, 1]^3` coordinates (not clamped).
    #[inline]
    #[must_use]
    pub fn normalize(&self, p: [f32; 3]) -> [f32; 3] {
        let e = self.extent();
        [
            (p[0] - self.min[0]) / e[0],
            (p[1] - self.min[1]) / e[1],
            (p[2] - self.min[2]) / e[2],
        ]
    }
}
