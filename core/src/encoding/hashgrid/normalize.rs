//! Unit-length normalisation of the per-point feature vectors, with backward.

use crate::encoding::{batch_len, part, part_mut, EncodingError};
use crate::error::check_len;
use crate::simd::{load, store};
use wide::f32x8;

/// Smallest norm the feature normalisation divides by.
pub const NORM_EPS: f32 = 1e-12;

/// Normalises each point's `dim`-vector (rows of `g`, `dim * n`) to unit length in
/// place and records the pre-normalisation norms in `norms` (`n`).
pub fn normalize_features(
    g: &mut [f32],
    dim: usize,
    n: usize,
    norms: &mut [f32],
) -> Result<(), EncodingError> {
    check_len(g, batch_len(dim, n)?)?;
    check_len(norms, n)?;
    let mut i = 0;
    while i < n {
        let lanes = (n - i).min(8);
        let mut ss = f32x8::ZERO;
        for f in 0..dim {
            let v = load(&g[f * n + i..f * n + i + lanes]);
            ss = v.mul_add(v, ss);
        }
        let norm = ss.sqrt();
        let inv = f32x8::ONE / norm.fast_max(f32x8::splat(NORM_EPS));
        store(&mut norms[i..i + lanes], norm);
        for f in 0..dim {
            let row = &mut g[f * n + i..f * n + i + lanes];
            let v = load(row);
            store(row, v * inv);
        }
        i += lanes;
    }
    Ok(())
}

/// Backward of [`normalize_features`]: turns `d` (`dL/d g_normalised`, `dim * n`)
/// into `dL/d g_raw` in place, given the normalised `g` and the recorded norms:
/// `d_raw = (d - g (g . d)) / norm`.
pub fn normalize_features_backward(
    g: &[f32],
    dim: usize,
    n: usize,
    norms: &[f32],
    d: &mut [f32],
) -> Result<(), EncodingError> {
    let len = batch_len(dim, n)?;
    check_len(g, len)?;
    check_len(d, len)?;
    check_len(norms, n)?;
    let eps = f32x8::splat(NORM_EPS);
    let mut i = 0;
    while i < n {
        let lanes = (n - i).min(8);
        let mut dot = f32x8::ZERO;
        for f in 0..dim {
            let a = load(part(g, f * n + i, lanes)?);
            let b = load(part(d, f * n + i, lanes)?);
            dot = a.mul_add(b, dot);
        }
        let norm = load(part(norms, i, lanes)?);
        // Below eps the forward divided by the constant eps: the Jacobian is 1/eps.
        let small = norm.simd_lt(eps);
        let dot = small.select(f32x8::ZERO, dot);
        let inv = f32x8::ONE / norm.fast_max(eps);
        for f in 0..dim {
            let a = load(part(g, f * n + i, lanes)?);
            let row = part_mut(d, f * n + i, lanes)?;
            let b = load(row);
            store(row, (b - a * dot) * inv);
        }
        i += lanes;
    }
    Ok(())
}
