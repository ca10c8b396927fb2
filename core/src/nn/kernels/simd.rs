//! `wide::f32x8` kernels: register tiles of (outputs x 8-point vectors) for the
//! matrix products, vectorised across points. With the FMA target feature
//! `mul_add` is a fused multiply-add; without it `wide` emulates it, so the
//! kernels are correct on every target.
//!
//! Tile shapes are chosen so accumulators + operands fit the 16 AVX registers:
//! `gemm` keeps 4 output rows x 3 vectors (12 accumulators, 3 loads + 4 broadcasts
//! per 12 FMAs); `weight_grad` keeps 4 x 2 dot products (8 accumulators, 6 loads
//! per 8 FMAs). The last `n % 8` points are one zero-padded vector.

use super::{scalar, WeightView};
use crate::nn::Activation;
use crate::simd::{load_at, load_part, store_at, store_part, vectors, vectors_mut, LANES};
use wide::f32x8;

/// Same contract as [`scalar::gemm`] (its arguments checked by the caller).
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
) {
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    if crate::isa::active() == crate::isa::Isa::Avx512
        && super::avx512::gemm(a, bias, m_dim, k_dim, x, y, n, accumulate)
    {
        return;
    }
    let n8 = n - n % LANES;
    let args = GemmArgs {
        a,
        bias,
        k_dim,
        x,
        n,
        accumulate,
    };
    let mut m0 = 0;
    while m0 < m_dim {
        let rows = (m_dim - m0).min(4);
        match rows {
            4 => gemm_rows::<4>(&args, m0, y, n8),
            3 => gemm_rows::<3>(&args, m0, y, n8),
            2 => gemm_rows::<2>(&args, m0, y, n8),
            _ => gemm_rows::<1>(&args, m0, y, n8),
        }
        m0 += rows;
    }
    if n8 < n {
        // The ragged end as one zero-padded vector (a scalar loop here cost as
        // much as a tenth of the vector work on 516-point chunks).
        let lanes = n - n8;
        let mut m0 = 0;
        while m0 < m_dim {
            let rows = (m_dim - m0).min(4);
            match rows {
                4 => gemm_tail::<4>(&args, m0, y, n8, lanes),
                3 => gemm_tail::<3>(&args, m0, y, n8, lanes),
                2 => gemm_tail::<2>(&args, m0, y, n8, lanes),
                _ => gemm_tail::<1>(&args, m0, y, n8, lanes),
            }
            m0 += rows;
        }
    }
}

#[inline(always)]
fn gemm_tail<const MO: usize>(
    args: &GemmArgs<'_, '_>,
    m0: usize,
    y: &mut [f32],
    i0: usize,
    lanes: usize,
) {
    let n = args.n;
    let mut acc = [f32x8::ZERO; MO];
    for (r, a) in acc.iter_mut().enumerate() {
        let b = f32x8::splat(args.bias.map_or(0.0, |b| b[m0 + r]));
        *a = if args.accumulate {
            b + load_part(y, (m0 + r) * n + i0, lanes)
        } else {
            b
        };
    }
    for k in 0..args.k_dim {
        let xv = load_part(args.x, k * n + i0, lanes);
        for (r, a) in acc.iter_mut().enumerate() {
            *a = f32x8::splat(args.a.get(m0 + r, k)).mul_add(xv, *a);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        store_part(y, (m0 + r) * n + i0, lanes, *a);
    }
}

struct GemmArgs<'a, 'b> {
    a: WeightView<'a>,
    bias: Option<&'b [f32]>,
    k_dim: usize,
    x: &'b [f32],
    n: usize,
    accumulate: bool,
}

/// Widest reduction dimension whose weights [`gemm_rows`] packs on the stack.
const PANEL_K: usize = 128;

#[inline(always)]
fn gemm_rows<const MO: usize>(args: &GemmArgs<'_, '_>, m0: usize, y: &mut [f32], n8: usize) {
    // The MO rows' weights, k-major and contiguous: the tiles then broadcast
    // them without index arithmetic (a wider layer reads them through the view).
    if args.k_dim > PANEL_K {
        return gemm_tiles::<MO>(args, m0, y, n8, |k| from_view(args, m0, k));
    }
    let mut packed = [[0.0f32; MO]; PANEL_K];
    for (k, wk) in packed[..args.k_dim].iter_mut().enumerate() {
        for (r, w) in wk.iter_mut().enumerate() {
            *w = args.a.get(m0 + r, k);
        }
    }
    // Indexed as the fixed-size array, not as a `k_dim` slice of it: with the
    // slice, LLVM rotated the 4 x 3 tile's accumulators through registers and
    // spilled one on every `k` (20 moves per 12 FMAs); this loop has none and
    // runs these layers about 1.5x faster.
    let panel = &packed;
    gemm_tiles::<MO>(args, m0, y, n8, |k| panel[k])
}

/// The tiles of rows `m0..m0 + MO` over the first `n8` points: three vectors
/// wide, then one.
#[inline(always)]
fn gemm_tiles<const MO: usize>(
    args: &GemmArgs<'_, '_>,
    m0: usize,
    y: &mut [f32],
    n8: usize,
    weights: impl Fn(usize) -> [f32; MO] + Copy,
) {
    const V: usize = 3;
    let mut i = 0;
    while i + V * LANES <= n8 {
        gemm_tile::<MO, V>(args, m0, y, i, weights);
        i += V * LANES;
    }
    while i < n8 {
        gemm_tile::<MO, 1>(args, m0, y, i, weights);
        i += LANES;
    }
}

/// The weights of reduction index `k` for rows `m0..m0 + MO`, read through the view.
#[inline(always)]
fn from_view<const MO: usize>(args: &GemmArgs<'_, '_>, m0: usize, k: usize) -> [f32; MO] {
    core::array::from_fn(|r| args.a.get(m0 + r, k))
}

/// One register tile: rows `m0..m0 + MO` of `y` for the `8 V` points from `i0`,
/// with `weights(k)` the rows' weights of reduction index `k`.
#[inline(always)]
fn gemm_tile<const MO: usize, const V: usize>(
    args: &GemmArgs<'_, '_>,
    m0: usize,
    y: &mut [f32],
    i0: usize,
    weights: impl Fn(usize) -> [f32; MO],
) {
    let n = args.n;
    let mut acc: [[f32x8; V]; MO] = core::array::from_fn(|r| {
        let b = f32x8::splat(args.bias.map_or(0.0, |b| b[m0 + r]));
        core::array::from_fn(|v| {
            if args.accumulate {
                b + load_at(y, (m0 + r) * n + i0 + v * LANES)
            } else {
                b
            }
        })
    });
    for k in 0..args.k_dim {
        // One bounds check per k for the V vectors of this row of x.
        let xr = &args.x[k * n + i0..k * n + i0 + V * LANES];
        let xv: [f32x8; V] = core::array::from_fn(|v| load_at(xr, v * LANES));
        for (row, w) in acc.iter_mut().zip(weights(k)) {
            let w = f32x8::splat(w);
            for (a, xv) in row.iter_mut().zip(xv.iter()) {
                *a = w.mul_add(*xv, *a);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (v, a) in row.iter().enumerate() {
            store_at(y, (m0 + r) * n + i0 + v * LANES, *a);
        }
    }
}

/// Same contract as [`scalar::weight_grad`].
pub(crate) fn weight_grad(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
) {
    weight_grad_cols(dz, x, out_dim, in_dim, n, dw, in_dim, 0);
}

/// [`weight_grad`] into columns `col0..col0 + in_dim` of a `dw` with rows of
/// `dw_stride` floats (a column range of a wider layer).
#[allow(clippy::too_many_arguments)]
pub(crate) fn weight_grad_cols(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
    dw_stride: usize,
    col0: usize,
) {
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    if crate::isa::active() == crate::isa::Isa::Avx512
        && super::avx512::weight_grad_cols(dz, x, out_dim, in_dim, n, dw, dw_stride, col0)
    {
        return;
    }
    let n8 = n - n % LANES;
    let mut o0 = 0;
    while o0 < out_dim {
        let rows = (out_dim - o0).min(4);
        let mut k0 = 0;
        while k0 < in_dim {
            let cols = (in_dim - k0).min(2);
            let t = WgTile {
                dz,
                x,
                n,
                n8,
                o0,
                k0,
                dw_stride,
                col0,
            };
            match (rows, cols) {
                (4, 2) => wg_tile::<4, 2>(&t, dw),
                (4, _) => wg_tile::<4, 1>(&t, dw),
                (3, 2) => wg_tile::<3, 2>(&t, dw),
                (3, _) => wg_tile::<3, 1>(&t, dw),
                (2, 2) => wg_tile::<2, 2>(&t, dw),
                (2, _) => wg_tile::<2, 1>(&t, dw),
                (_, 2) => wg_tile::<1, 2>(&t, dw),
                _ => wg_tile::<1, 1>(&t, dw),
            }
            k0 += cols;
        }
        o0 += rows;
    }
}

struct WgTile<'a> {
    dz: &'a [f32],
    x: &'a [f32],
    n: usize,
    n8: usize,
    o0: usize,
    k0: usize,
    dw_stride: usize,
    col0: usize,
}

#[inline(always)]
fn wg_tile<const MO: usize, const KO: usize>(t: &WgTile<'_>, dw: &mut [f32]) {
    let mut acc = [[f32x8::ZERO; KO]; MO];
    // Each row as exactly `blocks` 8-float blocks: indexed by `b < blocks`, the
    // loop needs no bounds checks (with one per load it ran about 60
    // instructions per 8 FMAs).
    let blocks = t.n8 / LANES;
    fn rows(m: &[f32], start: usize, blocks: usize) -> &[[f32; LANES]] {
        vectors(m.get(start..start + blocks * LANES).unwrap_or(&[]))
    }
    let d_rows: [&[[f32; LANES]]; MO] =
        core::array::from_fn(|r| rows(t.dz, (t.o0 + r) * t.n, blocks));
    let x_rows: [&[[f32; LANES]]; KO] =
        core::array::from_fn(|c| rows(t.x, (t.k0 + c) * t.n, blocks));
    if d_rows.iter().chain(&x_rows).all(|r| r.len() == blocks) {
        for b in 0..blocks {
            let d: [f32x8; MO] = core::array::from_fn(|r| f32x8::new(d_rows[r][b]));
            let xv: [f32x8; KO] = core::array::from_fn(|c| f32x8::new(x_rows[c][b]));
            for (row, d) in acc.iter_mut().zip(d.iter()) {
                for (a, xv) in row.iter_mut().zip(xv.iter()) {
                    *a = d.mul_add(*xv, *a);
                }
            }
        }
    }
    if t.n8 < t.n {
        // The ragged end, zero-padded: padded lanes add 0 * 0.
        let lanes = t.n - t.n8;
        let d: [f32x8; MO] =
            core::array::from_fn(|r| load_part(t.dz, (t.o0 + r) * t.n + t.n8, lanes));
        let xv: [f32x8; KO] =
            core::array::from_fn(|c| load_part(t.x, (t.k0 + c) * t.n + t.n8, lanes));
        for (row, d) in acc.iter_mut().zip(d.iter()) {
            for (a, xv) in row.iter_mut().zip(xv.iter()) {
                *a = d.mul_add(*xv, *a);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (c, a) in row.iter().enumerate() {
            dw[(t.o0 + r) * t.dw_stride + t.col0 + t.k0 + c] += a.reduce_add();
        }
    }
}

/// Applies `act` in place.
pub(crate) fn activate(act: Activation, y: &mut [f32]) {
    // Whole vectors as `[f32; 8]` chunks: nothing left to bound-check.
    let (vecs, tail) = vectors_mut(y);
    match act {
        Activation::Identity => return,
        Activation::Relu => {
            for v in vecs {
                // `fast_max`, not `max`: against a never-NaN zero both are one
                // vmaxps, but `max`'s NaN select made LLVM store through a masked
                // vmaskmovps (microcoded on AMD: 80% of this loop's time).
                *v = f32x8::new(*v).fast_max(f32x8::ZERO).to_array();
            }
        }
        Activation::Sigmoid => {
            for v in vecs {
                let x = f32x8::new(*v);
                *v = (f32x8::ONE / (f32x8::ONE + (-x).exp())).to_array();
            }
        }
    }
    scalar::activate(act, tail);
}

/// `dy *= act'(y)` in place (`dy` as long as `y`).
pub(crate) fn activation_backward(act: Activation, y: &[f32], dy: &mut [f32]) {
    let ys = vectors(y);
    let y_tail = &y[y.len() - y.len() % LANES..];
    let (ds, d_tail) = vectors_mut(dy);
    match act {
        Activation::Identity => return,
        Activation::Relu => {
            for (d, v) in ds.iter_mut().zip(ys) {
                // All-ones lanes where y > 0: `& 1.0` turns the mask into 1.0 / 0.0.
                let gate = f32x8::new(*v).simd_gt(f32x8::ZERO) & f32x8::ONE;
                *d = (f32x8::new(*d) * gate).to_array();
            }
        }
        Activation::Sigmoid => {
            for (d, v) in ds.iter_mut().zip(ys) {
                let v = f32x8::new(*v);
                *d = (f32x8::new(*d) * v * (f32x8::ONE - v)).to_array();
            }
        }
    }
    scalar::activation_backward(act, y_tail, d_tail);
}
