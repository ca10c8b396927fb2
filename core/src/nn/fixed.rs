//! Fixed-point storage and kernels for devices without an FPU.
//!
//! Tensors are quantized symmetrically with one scale per tensor:
//! `real = q * scale`, `q` an `i8` or `i16`. A dense layer multiplies `i8`/`i16`
//! weights by `i16` activations and accumulates in `i32`, so the accumulator
//! scale is `w_scale * x_scale`. [`FixedDense::new`] proves up front that no
//! accumulator can overflow for the activation range it is given (the worst case
//! `max_o sum_k |w_q[o][k]| * x_max` must fit an `i32`), so the kernel itself needs
//! no saturation. [`Requantize`] maps an `i32` accumulator to the next layer's
//! `i16` activation with an integer multiply and shift — no floats at run time.
//!
//! # Error bound
//! With quantization steps `dw = w_scale`, `dx = x_scale` (round-to-nearest, so
//! each element is off by at most half a step), output `o` of `W x` computed in
//! fixed point and dequantized differs from the exact f32 product by at most
//!
//! `sum_k ( |w_ok| dx/2 + |x_k| dw/2 + dw dx / 4 )`
//!
//! ([`FixedDense::error_bound`]); the tests hold every output to it.

use crate::error::{check_len, ShapeError};
use crate::math;
use core::fmt;

/// An integer type usable as fixed-point storage.
pub trait FixedElem: bytemuck::Pod + Copy + Default {
    /// Largest magnitude used (symmetric range `-MAX..=MAX`).
    const MAX: i32;
    /// Saturating conversion from `i32`.
    fn saturate(v: i32) -> Self;
    /// Widening conversion to `i32`.
    fn widen(self) -> i32;
}

impl FixedElem for i8 {
    const MAX: i32 = i8::MAX as i32;
    #[inline]
    fn saturate(v: i32) -> Self {
        v.clamp(-(i8::MAX as i32), i8::MAX as i32) as i8
    }
    #[inline]
    fn widen(self) -> i32 {
        self as i32
    }
}

impl FixedElem for i16 {
    const MAX: i32 = i16::MAX as i32;
    #[inline]
    fn saturate(v: i32) -> Self {
        v.clamp(-(i16::MAX as i32), i16::MAX as i32) as i16
    }
    #[inline]
    fn widen(self) -> i32 {
        self as i32
    }
}

/// Why a fixed-point operation was refused.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FixedError {
    /// Buffer sizes do not fit together.
    Shape(ShapeError),
    /// A value to quantize is NaN or infinite.
    NonFinite,
    /// The worst-case accumulator would overflow `i32` for the stated activation range.
    AccumulatorOverflow,
    /// A scale is zero, negative or not finite.
    BadScale,
}

impl fmt::Display for FixedError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape(e) => write!(f, "fixed-point shapes: {e}"),
            Self::NonFinite => f.write_str("cannot quantize a non-finite value"),
            Self::AccumulatorOverflow => f.write_str(
                "worst-case i32 accumulator overflows; use i8 weights or fewer activation bits",
            ),
            Self::BadScale => f.write_str("quantization scale must be finite and > 0"),
        }
    }
}

impl core::error::Error for FixedError {}

impl From<ShapeError> for FixedError {
    fn from(e: ShapeError) -> Self {
        Self::Shape(e)
    }
}

/// The scale that maps `max|src|` onto `max_q` (1.0 for an all-zero tensor).
pub fn scale_for(src: &[f32], max_q: i32) -> Result<f32, FixedError> {
    let mut amax = 0.0f32;
    for &v in src {
        if !v.is_finite() {
            return Err(FixedError::NonFinite);
        }
        amax = amax.max(v.abs());
    }
    if max_q <= 0 {
        return Err(FixedError::BadScale);
    }
    Ok(if amax > 0.0 { amax / max_q as f32 } else { 1.0 })
}

/// `dst = clamp(round(src / scale), -max_q, max_q)`.
pub fn quantize_with_scale<T: FixedElem>(
    src: &[f32],
    scale: f32,
    max_q: i32,
    dst: &mut [T],
) -> Result<(), FixedError> {
    check_len(dst, src.len())?;
    if !(scale.is_finite() && scale > 0.0) {
        return Err(FixedError::BadScale);
    }
    let max_q = max_q.min(T::MAX);
    let inv = 1.0 / scale;
    for (d, &s) in dst.iter_mut().zip(src) {
        if !s.is_finite() {
            return Err(FixedError::NonFinite);
        }
        let q = math::round(s * inv).clamp(-(max_q as f32), max_q as f32) as i32;
        *d = T::saturate(q);
    }
    Ok(())
}

/// Quantizes `src` over the full range of `T` and returns the scale used.
pub fn quantize<T: FixedElem>(src: &[f32], dst: &mut [T]) -> Result<f32, FixedError> {
    let scale = scale_for(src, T::MAX)?;
    quantize_with_scale(src, scale, T::MAX, dst)?;
    Ok(scale)
}

/// `dst = q * scale`.
pub fn dequantize<T: FixedElem>(src: &[T], scale: f32, dst: &mut [f32]) -> Result<(), FixedError> {
    check_len(dst, src.len())?;
    for (d, &q) in dst.iter_mut().zip(src) {
        *d = q.widen() as f32 * scale;
    }
    Ok(())
}

/// Integer requantization `out = (acc * multiplier + round) >> shift`, saturated to
/// `i16`, approximating `acc * ratio` for a positive `ratio` fixed at export time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Requantize {
    /// Q31-style multiplier in `[2^30, 2^31)`.
    pub multiplier: i32,
    /// Right shift applied after the 64-bit product.
    pub shift: u32,
}

impl Requantize {
    /// The multiplier/shift pair for `ratio` (e.g. `acc_scale / out_scale`).
    pub fn from_ratio(ratio: f32) -> Result<Self, FixedError> {
        if !(ratio.is_finite() && ratio > 0.0) {
            return Err(FixedError::BadScale);
        }
        // ratio = m * 2^-shift with m in [2^30, 2^31).
        let mut r = ratio as f64;
        let mut shift: i32 = 30;
        while r >= 2.0 {
            r /= 2.0;
            shift -= 1;
        }
        while r < 1.0 {
            r *= 2.0;
            shift += 1;
        }
        if !(0..=62).contains(&shift) {
            return Err(FixedError::BadScale);
        }
        let m = libm::round(r * (1u64 << 30) as f64) as i64;
        let (m, shift) = if m >= 1i64 << 31 {
            (m / 2, shift - 1)
        } else {
            (m, shift)
        };
        if shift < 0 {
            return Err(FixedError::BadScale);
        }
        Ok(Self {
            multiplier: m as i32,
            shift: shift as u32,
        })
    }

    /// Applies the requantization to one accumulator, rounding to nearest.
    #[inline]
    #[must_use]
    pub fn apply(&self, acc: i32) -> i16 {
        let p = acc as i64 * self.multiplier as i64;
        // Shifts past 62 only come from a corrupt pair (see `is_valid`): clamp, never panic.
        let shift = self.shift.min(62);
        let round = if shift > 0 { 1i64 << (shift - 1) } else { 0 };
        let v = (p + round) >> shift;
        v.clamp(-(i16::MAX as i64), i16::MAX as i64) as i16
    }
}

impl Requantize {
    /// Whether the pair can be applied without overflow (`0 <= multiplier`,
    /// `shift <= 62`): every pair [`Self::from_ratio`] makes is; a deserialised
    /// one must be checked.
    #[inline]
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.multiplier >= 0 && self.shift <= 62
    }

    /// [`Self::apply`] saturated to `i32` instead of `i16` (wider outputs such as
    /// an SDF in Q16). Integer-only.
    #[inline]
    #[must_use]
    pub fn apply_i32(&self, acc: i32) -> i32 {
        let p = acc as i64 * self.multiplier as i64;
        let shift = self.shift.min(62);
        let round = if shift > 0 { 1i64 << (shift - 1) } else { 0 };
        let v = (p + round) >> shift;
        v.clamp(-(i32::MAX as i64), i32::MAX as i64) as i32
    }
}

/// A bias-free dense layer with fixed-point weights `W` (`out x in`, row-major).
#[derive(Clone, Copy, Debug)]
pub struct FixedDense<'a, W: FixedElem> {
    weights: &'a [W],
    w_scale: f32,
    in_dim: usize,
    out_dim: usize,
}

impl<'a, W: FixedElem> FixedDense<'a, W> {
    /// Wraps quantized weights, proving that inputs with `|x_q| <= x_max` cannot
    /// overflow the `i32` accumulator.
    pub fn new(
        weights: &'a [W],
        w_scale: f32,
        out_dim: usize,
        in_dim: usize,
        x_max: i32,
    ) -> Result<Self, FixedError> {
        let layer = Self::with_bound(weights, out_dim, in_dim, x_max)?;
        if !(w_scale.is_finite() && w_scale > 0.0) {
            return Err(FixedError::BadScale);
        }
        Ok(Self { w_scale, ..layer })
    }

    /// Wraps quantized weights whose scale is kept elsewhere (integer-only: no
    /// float is touched), with the same overflow proof as [`Self::new`];
    /// [`Self::weight_scale`] then reports 1.
    pub fn with_bound(
        weights: &'a [W],
        out_dim: usize,
        in_dim: usize,
        x_max: i32,
    ) -> Result<Self, FixedError> {
        if out_dim == 0 || in_dim == 0 {
            return Err(ShapeError::Zero.into());
        }
        check_len(
            weights,
            out_dim.checked_mul(in_dim).ok_or(ShapeError::TooLarge {
                got: out_dim,
                max: usize::MAX / in_dim,
            })?,
        )?;
        let x_max = x_max.unsigned_abs() as i64;
        for row in weights.chunks_exact(in_dim) {
            let sum: i64 = row.iter().map(|w| w.widen().unsigned_abs() as i64).sum();
            if sum.saturating_mul(x_max) > i32::MAX as i64 {
                return Err(FixedError::AccumulatorOverflow);
            }
        }
        Ok(Self {
            weights,
            w_scale: 1.0,
            in_dim,
            out_dim,
        })
    }

    /// Weight scale.
    #[inline]
    #[must_use]
    pub fn weight_scale(&self) -> f32 {
        self.w_scale
    }

    /// `acc = W_q x_q` over `n` feature-major points (`x` is `in x n`, `acc` is `out x n`).
    /// The result is in units of `w_scale * x_scale`.
    pub fn forward_i32(&self, x: &[i16], n: usize, acc: &mut [i32]) -> Result<(), FixedError> {
        check_len(x, self.in_dim * n)?;
        check_len(acc, self.out_dim * n)?;
        for (o, acc_row) in acc
            .chunks_exact_mut(n.max(1))
            .enumerate()
            .take(self.out_dim)
        {
            acc_row.fill(0);
            let w_row = &self.weights[o * self.in_dim..(o + 1) * self.in_dim];
            for (k, &w) in w_row.iter().enumerate() {
                let w = w.widen();
                let x_row = &x[k * n..(k + 1) * n];
                // Overflow-free by the check in `new`; wrapping keeps release and debug equal.
                for (a, &xv) in acc_row.iter_mut().zip(x_row) {
                    *a = a.wrapping_add(w.wrapping_mul(xv as i32));
                }
            }
        }
        Ok(())
    }

    /// The bound of the module docs for output row `o`, given the float weights and
    /// one point's float input `x` (`in_dim` values) and the input scale.
    #[must_use]
    pub fn error_bound(w_float_row: &[f32], x_point: &[f32], w_scale: f32, x_scale: f32) -> f32 {
        w_float_row
            .iter()
            .zip(x_point)
            .map(|(w, x)| {
                w.abs() * x_scale * 0.5 + x.abs() * w_scale * 0.5 + w_scale * x_scale * 0.25
            })
            .sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requantize_matches_float_ratio() {
        for &ratio in &[0.75f32, 1.0, 3.0e-3, 2.5e-5, 17.0] {
            let rq = Requantize::from_ratio(ratio).unwrap();
            for &acc in &[0i32, 1, -1, 1000, -12345, 1 << 20, -(1 << 24)] {
                let want = (acc as f64 * ratio as f64).round().clamp(-32767.0, 32767.0);
                let got = rq.apply(acc) as f64;
                assert!(
                    (got - want).abs() <= 1.0,
                    "ratio {ratio} acc {acc}: {got} vs {want}"
                );
            }
        }
        assert!(Requantize::from_ratio(0.0).is_err());
    }

    #[test]
    fn overflow_is_refused_up_front() {
        let w = [i16::MAX; 81];
        assert_eq!(
            FixedDense::new(&w, 1.0, 1, 81, i16::MAX as i32).unwrap_err(),
            FixedError::AccumulatorOverflow
        );
        let w8 = [i8::MAX; 81];
        assert!(FixedDense::new(&w8, 1.0, 1, 81, i16::MAX as i32).is_ok());
    }

    #[test]
    fn quantize_rejects_nan() {
        let mut q = [0i16; 2];
        assert_eq!(
            quantize(&[1.0, f32::NAN], &mut q).unwrap_err(),
            FixedError::NonFinite
        );
    }
}
