//! Dense-layer kernels over feature-major batches: a scalar reference
//! ([`scalar`]) and a `wide::f32x8` implementation ([`simd`]) that is tested
//! against it. Both take the same validated arguments; the public functions
//! here check every length once and dispatch on a [`Backend`].
//!
//! Notation: `W` is `out x in` row-major, `x` is `in x n`, `y`/`dz` are `out x n`.

#[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
mod avx512;
pub mod scalar;
pub mod simd;
pub mod sparse;

use super::Activation;
use crate::error::{check_len, ShapeError};

/// Which kernel implementation to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum Backend {
    /// Plain loops: the reference the SIMD path is tested against.
    Scalar,
    /// `wide::f32x8` register-tiled kernels (FMA when the target has it).
    #[default]
    Simd,
}

/// A read-only weight matrix, possibly viewed transposed.
///
/// `get(m, k)` is element `(m, k)` of the (possibly transposed) matrix.
#[derive(Clone, Copy, Debug)]
pub(crate) struct WeightView<'a> {
    data: &'a [f32],
    row_stride: usize,
    col_stride: usize,
}

impl<'a> WeightView<'a> {
    /// `W` itself: `rows x cols` row-major.
    #[inline]
    pub(crate) fn normal(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: cols,
            col_stride: 1,
        }
    }

    /// `W^T` of a `rows x cols` row-major `W`.
    #[inline]
    pub(crate) fn transposed(data: &'a [f32], cols: usize) -> Self {
        Self {
            data,
            row_stride: 1,
            col_stride: cols,
        }
    }

    #[inline(always)]
    pub(crate) fn get(&self, m: usize, k: usize) -> f32 {
        self.data[m * self.row_stride + k * self.col_stride]
    }

    /// [`Self::get`], `None` outside the data.
    #[inline(always)]
    pub(crate) fn try_get(&self, m: usize, k: usize) -> Option<f32> {
        self.data
            .get(m * self.row_stride + k * self.col_stride)
            .copied()
    }

    /// Floats of the underlying data.
    #[inline]
    pub(crate) fn len(&self) -> usize {
        self.data.len()
    }
}

fn check_dims(out_dim: usize, in_dim: usize, n: usize) -> Result<(), ShapeError> {
    if out_dim == 0 || in_dim == 0 || n == 0 {
        return Err(ShapeError::Zero);
    }
    let too_large = |v: usize| v > (1usize << 30);
    // The kernels index below `out_dim * in_dim`, `in_dim * n` and `out_dim * n`;
    // with a 32-bit usize those products of dims up to 2^30 can wrap, and a
    // wrapped length would pass `check_len`.
    let wraps = |a: usize, b: usize| a.checked_mul(b).is_none();
    if too_large(out_dim)
        || too_large(in_dim)
        || too_large(n)
        || wraps(out_dim, in_dim)
        || wraps(in_dim, n)
        || wraps(out_dim, n)
    {
        return Err(ShapeError::TooLarge {
            got: out_dim.max(in_dim).max(n),
            max: 1 << 30,
        });
    }
    Ok(())
}

/// `y = act(W x + b)` for `n` points.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    backend: Backend,
    w: &[f32],
    bias: Option<&[f32]>,
    out_dim: usize,
    in_dim: usize,
    act: Activation,
    x: &[f32],
    y: &mut [f32],
    n: usize,
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(w, out_dim * in_dim)?;
    if let Some(b) = bias {
        check_len(b, out_dim)?;
    }
    check_len(x, in_dim * n)?;
    check_len(y, out_dim * n)?;
    let a = WeightView::normal(w, in_dim);
    match backend {
        Backend::Scalar => scalar::gemm(a, bias, out_dim, in_dim, x, y, n, false)?,
        Backend::Simd => simd::gemm(a, bias, out_dim, in_dim, x, y, n, false),
    }
    activate(backend, act, y);
    Ok(())
}

/// Applies `act` in place.
pub fn activate(backend: Backend, act: Activation, y: &mut [f32]) {
    match backend {
        Backend::Scalar => scalar::activate(act, y),
        Backend::Simd => simd::activate(act, y),
    }
}

/// `dy <- dy * act'(y)`, in place (turns dL/d(output) into dL/d(pre-activation)).
pub fn activation_backward(
    backend: Backend,
    act: Activation,
    y: &[f32],
    dy: &mut [f32],
) -> Result<(), ShapeError> {
    check_len(dy, y.len())?;
    match backend {
        Backend::Scalar => scalar::activation_backward(act, y, dy),
        Backend::Simd => simd::activation_backward(act, y, dy),
    }
    Ok(())
}

/// `dx (+)= W^T dz`: the gradient with respect to the layer input.
/// With `accumulate` false, `dx` is overwritten.
#[allow(clippy::too_many_arguments)]
pub fn backward_input(
    backend: Backend,
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    dz: &[f32],
    dx: &mut [f32],
    n: usize,
    accumulate: bool,
) -> Result<(), ShapeError> {
    backward_input_rows(backend, w, out_dim, in_dim, in_dim, dz, dx, n, accumulate)
}

/// [`backward_input`] for the first `rows` input features only (`rows <= in_dim`;
/// rows `rows..in_dim` of `dx` are left untouched): for callers that need the
/// gradient of part of the input.
#[allow(clippy::too_many_arguments)]
pub fn backward_input_rows(
    backend: Backend,
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    rows: usize,
    dz: &[f32],
    dx: &mut [f32],
    n: usize,
    accumulate: bool,
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(w, out_dim * in_dim)?;
    check_len(dz, out_dim * n)?;
    check_len(dx, in_dim * n)?;
    if rows == 0 || rows > in_dim {
        return Err(ShapeError::TooLarge {
            got: rows,
            max: in_dim,
        });
    }
    let a = WeightView::transposed(w, in_dim);
    let got = dx.len();
    let dx = dx.get_mut(..rows * n).ok_or(ShapeError::Length {
        expected: rows * n,
        got,
    })?;
    match backend {
        Backend::Scalar => scalar::gemm(a, None, rows, out_dim, dz, dx, n, accumulate)?,
        Backend::Simd => simd::gemm(a, None, rows, out_dim, dz, dx, n, accumulate),
    }
    Ok(())
}

/// `dW += dz x^T` and `db += sum_i dz`: the gradients with respect to the parameters.
#[allow(clippy::too_many_arguments)]
pub fn weight_grad(
    backend: Backend,
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
    db: Option<&mut [f32]>,
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(dz, out_dim * n)?;
    check_len(x, in_dim * n)?;
    check_len(dw, out_dim * in_dim)?;
    if let Some(db) = db.as_deref() {
        check_len(db, out_dim)?;
    }
    match backend {
        Backend::Scalar => scalar::weight_grad(dz, x, out_dim, in_dim, n, dw),
        Backend::Simd => simd::weight_grad(dz, x, out_dim, in_dim, n, dw),
    }
    if let Some(db) = db {
        // `n >= 1` (check_dims); the `max` only lets the compiler see it.
        for (g, row) in db.iter_mut().zip(dz.chunks_exact(n.max(1))) {
            *g += row.iter().sum::<f32>();
        }
    }
    Ok(())
}
