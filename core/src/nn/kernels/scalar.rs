//! Scalar reference kernels: the obvious loops, written for clarity. The SIMD
//! kernels are tested against these; the SIMD ones also use them for the last
//! `n % 8` points.

use super::WeightView;
use crate::nn::Activation;

/// `y[m][i] (+)= sum_k a(m, k) x[k][i] (+ b[m])` for points `i` in `begin..end`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
    a: WeightView<'_>,
    bias: Option<&[f32]>,
    m_dim: usize,
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    n: usize,
    begin: usize,
    end: usize,
    accumulate: bool,
) {
    for m in 0..m_dim {
        let y_row = &mut y[m * n + begin..m * n + end];
        let b = bias.map_or(0.0, |b| b[m]);
        if accumulate {
            y_row.iter_mut().for_each(|v| *v += b);
        } else {
            y_row.fill(b);
        }
        for k in 0..k_dim {
            let w = a.get(m, k);
            let x_row = &x[k * n + begin..k * n + end];
            for (yv, xv) in y_row.iter_mut().zip(x_row) {
                *yv += w * xv;
            }
        }
    }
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
