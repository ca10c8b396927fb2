//! Scalar reference kernels: the obvious loops, written for clarity. The SIMD
//! kernels are tested against these.

use super::WeightView;
use crate::error::ShapeError;
use crate::nn::Activation;

/// `y[m][i] (+)= sum_k a(m, k) x[k][i] (+ b[m])` for the `n` points.
///
/// Rows are taken as exact chunks (`n >= 1` by check_dims; the `max` lets the
/// compiler see it) and the weights and bias with `get`: the callers' checked
/// lengths cover every index, and a miscount is an error rather than a panic.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    a: WeightView<'_>,
    bias: Option<&[f32]>,
    m_dim: usize,
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    n: usize,
    accumulate: bool,
) -> Result<(), ShapeError> {
    let miscount = ShapeError::Length {
        expected: m_dim.saturating_mul(k_dim),
        got: a.len(),
    };
    let x_rows = x.chunks_exact(n.max(1)).take(k_dim);
    for (m, y_row) in y.chunks_exact_mut(n.max(1)).take(m_dim).enumerate() {
        let b = match bias {
            Some(b) => *b.get(m).ok_or(miscount)?,
            None => 0.0,
        };
        if accumulate {
            y_row.iter_mut().for_each(|v| *v += b);
        } else {
            y_row.fill(b);
        }
        for (k, x_row) in x_rows.clone().enumerate() {
            let w = a.try_get(m, k).ok_or(miscount)?;
            for (yv, xv) in y_row.iter_mut().zip(x_row) {
                *yv += w * xv;
            }
        }
    }
    Ok(())
}

/// `dw[o][k] += sum_i dz[o][i] x[k][i]`.
pub(crate) fn weight_grad(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
) {
    // Rows as exact chunks (`n`, `in_dim` >= 1 by check_dims; the `max` lets
    // the compiler see it): no index to check.
    let x_rows = x.chunks_exact(n.max(1)).take(in_dim);
    let dz_rows = dz.chunks_exact(n.max(1));
    for (dw_row, dz_row) in dw
        .chunks_exact_mut(in_dim.max(1))
        .zip(dz_rows)
        .take(out_dim)
    {
        for (g, x_row) in dw_row.iter_mut().zip(x_rows.clone()) {
            let s: f32 = dz_row.iter().zip(x_row).map(|(a, b)| a * b).sum();
            *g += s;
        }
    }
}

/// Applies `act` in place.
pub(crate) fn activate(act: Activation, y: &mut [f32]) {
    if act == Activation::Identity {
        return;
    }
    y.iter_mut().for_each(|v| *v = act.apply(*v));
}

/// `dy *= act'(y)` in place.
pub(crate) fn activation_backward(act: Activation, y: &[f32], dy: &mut [f32]) {
    if act == Activation::Identity {
        return;
    }
    for (d, &v) in dy.iter_mut().zip(y) {
        *d *= act.derivative_from_output(v);
    }
}
