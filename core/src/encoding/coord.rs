//! Coordinate quantization (METHOD.md step 1): world points are normalised into
//! the scene bound and snapped to the nearest vertex of a `R^3` grid; the
//! gradient passes straight through.
//!
//! Layout: points and normalised coordinates are SoA, `3 * n` floats (x row,
//! y row, z row), element `d * n + i` is axis `d` of point `i`.

use super::{batch_len, EncodingError};
use crate::error::check_len;
use crate::simd::{load, store};
use wide::f32x8;

pub use crate::geometry::SceneBound;

impl SceneBound {
    /// Checks that the bound is finite and non-empty on every axis.
    pub fn validate(&self) -> Result<(), EncodingError> {
        if self.is_valid() {
            Ok(())
        } else {
            Err(EncodingError::BadBound)
        }
    }
}

/// Normalises world points into the bound and snaps them to a `resolution^3`
/// vertex grid: `u~ = round(u (R - 1)) / (R - 1)` (ties to even), or passes
/// `u` through when disabled (ablation "w/o Gridcor").
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CoordQuantizer {
    bound: SceneBound,
    resolution: u32,
    enabled: bool,
}

impl CoordQuantizer {
    /// Default grid resolution per axis (METHOD.md: 12800).
    pub const DEFAULT_RESOLUTION: u32 = 12_800;

    /// A quantizer over `bound` with `resolution >= 2` vertices per axis.
    pub fn new(bound: SceneBound, resolution: u32, enabled: bool) -> Result<Self, EncodingError> {
        bound.validate()?;
        if !(2..=(1 << 24)).contains(&resolution) {
            return Err(EncodingError::BadResolution);
        }
        Ok(Self {
            bound,
            resolution,
            enabled,
        })
    }

    /// The scene bound.
    #[inline]
    #[must_use]
    pub fn bound(&self) -> SceneBound {
        self.bound
    }

    /// Vertices per axis.
    #[inline]
    #[must_use]
    pub fn resolution(&self) -> u32 {
        self.resolution
    }

    /// Whether snapping is on.
    #[inline]
    #[must_use]
    pub fn enabled(&self) -> bool {
        self.enabled
    }

    /// Quantizes one normalised coordinate (scalar reference of the batch kernel).
    #[inline]
    #[must_use]
    pub fn quantize_scalar(&self, u: f32) -> f32 {
        if !self.enabled {
            return u;
        }
        let r = (self.resolution - 1) as f32;
        (f32x8::splat(u * r).round() / f32x8::splat(r)).to_array()[0]
    }

    /// Normalises `points` (SoA `3 * n`) into `u` (continuous, `3 * n`) and
    /// writes the quantized coordinates into `u_q` (`3 * n`; equal to `u` when
    /// quantization is disabled).
    pub fn forward(
        &self,
        points: &[f32],
        n: usize,
        u: &mut [f32],
        u_q: &mut [f32],
    ) -> Result<(), EncodingError> {
        let len = batch_len(3, n)?;
        check_len(points, len)?;
        check_len(u, len)?;
        check_len(u_q, len)?;
        if n == 0 {
            return Ok(());
        }
        let ext = self.bound.extent();
        let r = (self.resolution - 1) as f32;
        let rv = f32x8::splat(r);
        // The three axis rows of each buffer (lengths checked above).
        let rows = points
            .chunks_exact(n)
            .zip(u.chunks_exact_mut(n))
            .zip(u_q.chunks_exact_mut(n))
            .zip(self.bound.min.iter().zip(ext));
        for (((src, dst), dq), (&lo, e)) in rows {
            let inv = 1.0 / e;
            for (o, &p) in dst.iter_mut().zip(src) {
                *o = (p - lo) * inv;
            }
            if !self.enabled {
                dq.copy_from_slice(dst);
                continue;
            }
            let mut qc = dq.chunks_exact_mut(8);
            let mut uc = dst.chunks_exact(8);
            for (q, x) in (&mut qc).zip(&mut uc) {
                // Divide (not multiply by 1/r) so that grid vertices k/(R-1) come out
                // exactly as the f32 quotient.
                let v = (load(x) * rv).round() / rv;
                store(q, v);
            }
            for (q, &x) in qc.into_remainder().iter_mut().zip(uc.remainder()) {
                *q = self.quantize_scalar(x);
            }
        }
        Ok(())
    }

    /// Straight-through backward: `d_points += d_u / extent` (per axis).
    /// `d_u` is `dL/du~` (or `dL/du`, the same under straight-through), SoA `3 * n`.
    pub fn backward(
        &self,
        d_u: &[f32],
        n: usize,
        d_points: &mut [f32],
    ) -> Result<(), EncodingError> {
        let len = batch_len(3, n)?;
        check_len(d_u, len)?;
        check_len(d_points, len)?;
        if n == 0 {
            return Ok(());
        }
        let ext = self.bound.extent();
        for ((dst, src), e) in d_points
            .chunks_exact_mut(n)
            .zip(d_u.chunks_exact(n))
            .zip(ext)
        {
            let inv = 1.0 / e;
            for (o, &g) in dst.iter_mut().zip(src) {
                *o += g * inv;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snaps_to_vertices_and_passes_gradient_straight_through() {
        let b = SceneBound::new([-1.0, 0.0, 2.0], [1.0, 4.0, 3.0]);
        let q = CoordQuantizer::new(b, 11, true).unwrap();
        let n = 9;
        let mut pts = [0.0f32; 27];
        for i in 0..n {
            pts[i] = -1.0 + 0.23 * i as f32;
            pts[n + i] = 0.37 * i as f32;
            pts[2 * n + i] = 2.0 + 0.11 * i as f32;
        }
        let (mut u, mut uq) = ([0.0f32; 27], [0.0f32; 27]);
        q.forward(&pts, n, &mut u, &mut uq).unwrap();
        for k in 0..27 {
            let v = uq[k] * 10.0;
            assert!((v - libm::roundf(v)).abs() < 1e-4, "not on a vertex: {v}");
            assert!((uq[k] - u[k]).abs() <= 0.05 + 1e-6);
        }
        assert!((u[1] - (-0.77 + 1.0) / 2.0).abs() < 1e-6);
        let d_u = [1.0f32; 27];
        let mut dp = [0.0f32; 27];
        q.backward(&d_u, n, &mut dp).unwrap();
        assert_eq!((dp[0], dp[n], dp[2 * n]), (0.5, 0.25, 1.0));
        let off = CoordQuantizer::new(b, 11, false).unwrap();
        off.forward(&pts, n, &mut u, &mut uq).unwrap();
        assert_eq!(u, uq);
        assert!(CoordQuantizer::new(b, 1, true).is_err());
        assert!(CoordQuantizer::new(SceneBound::new([0.0; 3], [0.0; 3]), 10, true).is_err());
        assert!(q.forward(&pts, 8, &mut u, &mut uq).is_err());
    }
}
