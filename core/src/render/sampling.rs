//! Depths of the samples along each ray: stratified over `[near, far]` plus a
//! uniform grid around the measured depth, merged in sorted order.

use core::fmt;

/// Most samples per ray (fixed at compile time for stack buffers).
pub const MAX_SAMPLES: usize = 128;

/// Why a [`SamplingConfig`] was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SamplingError {
    /// No samples, or more than [`MAX_SAMPLES`].
    SampleCount,
    /// `near`/`far` are not finite with `0 <= near < far`.
    Range,
    /// The near-surface half-range is negative or not finite.
    SurfaceRange,
}

impl fmt::Display for SamplingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::SampleCount => "samples per ray must be between 1 and 128",
            Self::Range => {
                "sampling range must satisfy 0 <= near < far and depth_margin >= 0, all finite"
            }
            Self::SurfaceRange => "near-surface sampling range must be finite and >= 0",
        })
    }
}

impl core::error::Error for SamplingError {}

/// How samples are placed along a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SamplingConfig {
    /// Stratified samples over `[near, far]` (32).
    pub stratified: usize,
    /// Near-surface samples, evenly spaced in `depth +- surface_range` (11).
    pub surface: usize,
    /// Half-width of the near-surface interval, metres (0.1).
    pub surface_range: f32,
    /// Nearest sample depth, metres.
    pub near: f32,
    /// Farthest sample depth, metres.
    pub far: f32,
    /// When positive, the stratified samples of a ray with a measured depth `d`
    /// cover `[near, min(far, d + depth_margin)]` instead of `[near, far]`:
    /// samples more than the truncation behind the surface carry no loss and
    /// (once the surface is learned) no render weight, so this puts all 32
    /// where the free-space and surface terms can use them. 0: off (the paper).
    /// Measured on the 100-frame synthetic room with known poses, 0.3 m made the
    /// held-out depth L1 worse (1.35 vs 1.04 cm), so it stays off.
    pub depth_margin: f32,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        Self {
            stratified: 32,
            surface: 11,
            surface_range: 0.1,
            near: 0.1,
            far: 5.0,
            depth_margin: 0.0,
        }
    }
}

impl SamplingConfig {
    /// Samples per ray.
    #[inline]
    #[must_use]
    pub fn per_ray(&self) -> usize {
        self.stratified.saturating_add(self.surface)
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), SamplingError> {
        let n = self.per_ray();
        if n == 0 || n > MAX_SAMPLES || self.stratified == 0 {
            return Err(SamplingError::SampleCount);
        }
        if !(self.near.is_finite()
            && self.far.is_finite()
            && self.near >= 0.0
            && self.near < self.far)
        {
            return Err(SamplingError::Range);
        }
        if !(self.depth_margin.is_finite() && self.depth_margin >= 0.0) {
            return Err(SamplingError::Range);
        }
        if !(self.surface_range.is_finite() && self.surface_range >= 0.0) {
            return Err(SamplingError::SurfaceRange);
        }
        Ok(())
    }
}

/// Writes the sorted sample depths of one ray into `z` (`per_ray()` values).
///
/// `depth` is the measured depth (`<= 0` or non-finite: none, and the
/// near-surface samples are spread over `[near, far]` instead). `uniform01` gives
/// the stratified jitter in `[0, 1)`. `z` shorter than `per_ray()` is left untouched.
pub fn sample_ray(
    cfg: &SamplingConfig,
    depth: f32,
    uniform01: &mut impl FnMut() -> f32,
    z: &mut [f32],
) {
    let ns = cfg.stratified;
    let nd = cfg.surface;
    if z.len() < ns + nd || ns + nd > MAX_SAMPLES {
        return;
    }
    let mut strat = [0.0f32; MAX_SAMPLES];
    let far = if cfg.depth_margin > 0.0 && depth.is_finite() && depth > 0.0 {
        // Not `clamp`: it panics when `near + 1e-3 > far`, which `validate` allows.
        (depth + cfg.depth_margin).max(cfg.near + 1e-3).min(cfg.far)
    } else {
        cfg.far
    };
    let width = (far - cfg.near) / ns as f32;
    for (k, s) in strat.iter_mut().enumerate().take(ns) {
        *s = cfg.near + (k as f32 + uniform01().clamp(0.0, 1.0)) * width;
    }
    let mut surf = [0.0f32; MAX_SAMPLES];
    let (lo, hi) = if depth.is_finite() && depth > 0.0 {
        (
            (depth - cfg.surface_range).max(0.0),
            depth + cfg.surface_range,
        )
    } else {
        (cfg.near, cfg.far)
    };
    for (k, s) in surf.iter_mut().enumerate().take(nd) {
        let t = if nd > 1 {
            k as f32 / (nd - 1) as f32
        } else {
            0.5
        };
        *s = lo + (hi - lo) * t;
    }
    // Both lists are sorted: merge (`ns + nd <= MAX_SAMPLES`, checked above).
    let mut a = strat.iter().take(ns).peekable();
    let mut b = surf.iter().take(nd).peekable();
    for out in z.iter_mut() {
        let from_strat = match (a.peek(), b.peek()) {
            (Some(x), Some(y)) => x <= y,
            (Some(_), None) => true,
            (None, _) => false,
        };
        let next = if from_strat { a.next() } else { b.next() };
        let Some(&v) = next else { break };
        *out = v;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_are_sorted_and_in_range() {
        let cfg = SamplingConfig::default();
        let mut state = 1u32;
        let mut rnd = || {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            (state >> 8) as f32 / (1u32 << 24) as f32
        };
        let mut z = [0.0f32; 43];
        for depth in [0.0, 1.3, 4.99, f32::NAN, -1.0] {
            sample_ray(&cfg, depth, &mut rnd, &mut z);
            assert!(z.windows(2).all(|w| w[0] <= w[1]), "{z:?}");
            assert!(z
                .iter()
                .all(|&v| v >= 0.0 && v <= cfg.far + cfg.surface_range));
            if depth == 1.3 {
                let near_surface = z.iter().filter(|&&v| (v - 1.3).abs() <= 0.1 + 1e-6).count();
                assert!(near_surface >= 11);
            }
        }
        assert!(cfg.validate().is_ok());
        assert!(SamplingConfig {
            near: 2.0,
            far: 1.0,
            ..cfg
        }
        .validate()
        .is_err());
        // A valid range narrower than the 1 mm floor of the depth-margin cap.
        let narrow = SamplingConfig {
            near: 4.9995,
            far: 5.0,
            depth_margin: 0.1,
            ..cfg
        };
        assert!(narrow.validate().is_ok());
        sample_ray(&narrow, 1.0, &mut rnd, &mut z);
        assert!(z.iter().all(|v| v.is_finite()));
        assert!(SamplingConfig {
            stratified: 200,
            ..cfg
        }
        .validate()
        .is_err());
    }
}
