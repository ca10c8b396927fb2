//! 16-lane AVX-512F forms of two [`super::simd`] kernels, run when
//! [`crate::isa::active`] is [`Isa::Avx512`]. Every result sees the 8-lane
//! form's operations in the same order, so the bits are the same:
//! - [`gemm`] keeps each point's chain (bias, `+ y` when accumulating, then
//!   one fused multiply-add per reduction index in order) and puts 16 points
//!   in a vector instead of 8;
//! - [`weight_grad_cols`] keeps, per weight, the 8-lane form's 8 partial sums
//!   over blocks of 8 points and its final horizontal sum, and runs two
//!   weights in the two halves of a vector.
//!
//! Only in builds with FMA: without it the 8-lane form rounds the product and
//! the sum separately, and a fused form would give other bits.
#![allow(unsafe_code)]

use super::WeightView;
use crate::isa::{detected, Isa};
use core::arch::x86_64::{
    __m256, __m512, __mmask16, _mm256_castpd_ps, _mm256_castps_pd, _mm256_loadu_ps, _mm512_add_ps,
    _mm512_broadcast_f64x4, _mm512_castpd256_pd512, _mm512_castpd_ps, _mm512_castps_pd,
    _mm512_extractf64x4_pd, _mm512_fmadd_ps, _mm512_insertf64x4, _mm512_mask_storeu_ps,
    _mm512_maskz_loadu_ps, _mm512_set1_ps, _mm512_setzero_ps,
};
use wide::f32x8;

/// Floats per vector.
const LANES: usize = 16;

/// Widest reduction dimension [`gemm`] packs on the stack (wider layers run
/// the 8-lane form).
const PANEL_K: usize = 128;

/// [`super::simd::gemm`] in 16-lane vectors. `false`, with nothing written,
/// when this processor lacks AVX-512F or the arguments fail the length checks
/// the 8-lane form's callers make (then that form runs, and its own contract
/// applies).
#[allow(clippy::too_many_arguments)]
pub(super) fn gemm(
    a: WeightView<'_>,
    bias: Option<&[f32]>,
    m_dim: usize,
    k_dim: usize,
    x: &[f32],
    y: &mut [f32],
    n: usize,
    accumulate: bool,
) -> bool {
    if m_dim == 0 || k_dim == 0 || n == 0 || k_dim > PANEL_K {
        return false;
    }
    let (Some(x_len), Some(y_len)) = (k_dim.checked_mul(n), m_dim.checked_mul(n)) else {
        return false;
    };
    // The view's indices grow with both coordinates: the far corner in range
    // means every element is.
    if x.len() < x_len
        || y.len() < y_len
        || bias.is_some_and(|b| b.len() < m_dim)
        || a.try_get(m_dim - 1, k_dim - 1).is_none()
    {
        return false;
    }
    if detected() != Isa::Avx512 {
        return false;
    }
    let g = Gemm {
        a,
        bias,
        k_dim,
        x: x.as_ptr(),
        y: y.as_mut_ptr(),
        n,
        accumulate,
    };
    // SAFETY: `detected` found AVX-512F with its register state enabled by the
    // operating system; `x` holds `k_dim * n` floats and `y` `m_dim * n`
    // (checked above), which is all `gemm_avx512` touches.
    unsafe { gemm_avx512(&g, m_dim) };
    true
}

/// [`gemm`]'s arguments, its slices as the pointers the vector loads take.
struct Gemm<'a> {
    a: WeightView<'a>,
    bias: Option<&'a [f32]>,
    k_dim: usize,
    /// `k_dim * n` floats.
    x: *const f32,
    /// `m_dim * n` floats.
    y: *mut f32,
    n: usize,
    accumulate: bool,
}

/// # Safety
/// AVX-512F is available, `g.x` points to `g.k_dim * g.n` floats and `g.y`
/// to `m_dim * g.n` floats not otherwise borrowed.
#[target_feature(enable = "avx512f")]
unsafe fn gemm_avx512(g: &Gemm<'_>, m_dim: usize) {
    let mut m0 = 0;
    while m0 < m_dim {
        let rows = (m_dim - m0).min(4);
        // SAFETY: rows `m0..m0 + rows` are below `m_dim` (the caller's contract).
        unsafe {
            match rows {
                4 => gemm_rows::<4>(g, m0),
                3 => gemm_rows::<3>(g, m0),
                2 => gemm_rows::<2>(g, m0),
                _ => gemm_rows::<1>(g, m0),
            }
        }
        m0 += rows;
    }
}

/// Rows `m0..m0 + MO` of `y` over all points: tiles of 4 vectors, then of
/// one, then one masked vector for the last `n % 16` points.
///
/// # Safety
/// As [`gemm_avx512`], with `m0 + MO <= m_dim`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn gemm_rows<const MO: usize>(g: &Gemm<'_>, m0: usize) {
    // The rows' weights, k-major and contiguous (as the 8-lane form packs them).
    let mut panel = [[0.0f32; MO]; PANEL_K];
    for (k, wk) in panel.iter_mut().take(g.k_dim).enumerate() {
        for (r, w) in wk.iter_mut().enumerate() {
            *w = g.a.try_get(m0 + r, k).unwrap_or(0.0);
        }
    }
    let mut bias = [0.0f32; MO];
    for (r, b) in bias.iter_mut().enumerate() {
        *b = g.bias.and_then(|b| b.get(m0 + r)).copied().unwrap_or(0.0);
    }
    let all: __mmask16 = 0xffff;
    let mut i = 0;
    // SAFETY (all three): every tile reads and writes points `i..i + 16 V`
    // (or the masked lanes below `n`) of rows below `k_dim` of `x` and rows
    // `m0..m0 + MO` of `y`.
    while i + 4 * LANES <= g.n {
        unsafe { gemm_tile::<MO, 4>(g, &panel, &bias, m0, i, all) };
        i += 4 * LANES;
    }
    while i + LANES <= g.n {
        unsafe { gemm_tile::<MO, 1>(g, &panel, &bias, m0, i, all) };
        i += LANES;
    }
    if i < g.n {
        let tail: __mmask16 = (1u16 << (g.n - i)) - 1;
        unsafe { gemm_tile::<MO, 1>(g, &panel, &bias, m0, i, tail) };
    }
}

/// One register tile: rows `m0..m0 + MO` of `y` for the `16 V` points from
/// `i0`, of which only the lanes in `mask` are read or written (every vector
/// of the tile shares it; a partial mask goes with `V = 1`).
///
/// # Safety
/// As [`gemm_rows`], with the masked lanes of points `i0..i0 + 16 V` below `n`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn gemm_tile<const MO: usize, const V: usize>(
    g: &Gemm<'_>,
    panel: &[[f32; MO]; PANEL_K],
    bias: &[f32; MO],
    m0: usize,
    i0: usize,
    mask: __mmask16,
) {
    let n = g.n;
    let mut acc = [[_mm512_setzero_ps(); V]; MO];
    for (r, row) in acc.iter_mut().enumerate() {
        let b = _mm512_set1_ps(bias[r]);
        for (v, a) in row.iter_mut().enumerate() {
            *a = if g.accumulate {
                // SAFETY: row m0 + r < m_dim of `y`, masked lanes below `n`.
                let yv =
                    unsafe { _mm512_maskz_loadu_ps(mask, g.y.add((m0 + r) * n + i0 + v * LANES)) };
                _mm512_add_ps(b, yv)
            } else {
                b
            };
        }
    }
    for (k, w) in panel.iter().take(g.k_dim).enumerate() {
        let mut xv = [_mm512_setzero_ps(); V];
        for (v, xv) in xv.iter_mut().enumerate() {
            // SAFETY: row k < k_dim of `x`, masked lanes below `n`.
            *xv = unsafe { _mm512_maskz_loadu_ps(mask, g.x.add(k * n + i0 + v * LANES)) };
        }
        for (row, &w) in acc.iter_mut().zip(w) {
            let w = _mm512_set1_ps(w);
            for (a, &xv) in row.iter_mut().zip(&xv) {
                *a = _mm512_fmadd_ps(w, xv, *a);
            }
        }
    }
    for (r, row) in acc.iter().enumerate() {
        for (v, &a) in row.iter().enumerate() {
            // SAFETY: as the loads.
            unsafe { _mm512_mask_storeu_ps(g.y.add((m0 + r) * n + i0 + v * LANES), mask, a) };
        }
    }
}

/// [`super::simd::weight_grad_cols`] with two weights per vector. `false`,
/// with nothing written, when this processor lacks AVX-512F or the arguments
/// fail the checks the 8-lane form's callers make.
#[allow(clippy::too_many_arguments)]
pub(super) fn weight_grad_cols(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
    dw_stride: usize,
    col0: usize,
) -> bool {
    if out_dim == 0 || in_dim == 0 || n == 0 {
        return false;
    }
    let fits = |rows: usize, cols: usize, len: usize| {
        rows.checked_mul(cols).is_some_and(|need| need <= len)
    };
    let dw_end = col0
        .checked_add(in_dim)
        .filter(|&end| end <= dw_stride)
        .and_then(|_| (out_dim - 1).checked_mul(dw_stride))
        .and_then(|last_row| last_row.checked_add(col0 + in_dim));
    if !fits(out_dim, n, dz.len())
        || !fits(in_dim, n, x.len())
        || dw_end.is_none_or(|e| e > dw.len())
    {
        return false;
    }
    if detected() != Isa::Avx512 {
        return false;
    }
    let t = WeightGrad {
        dz,
        x,
        n,
        blocks: n / 8,
    };
    let mut o0 = 0;
    while o0 < out_dim {
        let rows = (out_dim - o0).min(4);
        let mut k0 = 0;
        while k0 < in_dim {
            let cols = (in_dim - k0).min(6);
            let mut sums = [[0.0f32; 6]; 4];
            // SAFETY: `detected` found AVX-512F with its register state enabled
            // by the operating system; the tile reads rows `o0..o0 + rows` of
            // `dz` and `k0..k0 + cols` of `x`, all inside (checked above).
            // As many column pairs as `cols` needs: a narrow column range (the
            // few dense columns beside a sparse block) must not pay for six.
            macro_rules! tile {
                ($mo:literal) => {
                    match cols.div_ceil(2) {
                        3 => wg_tile::<$mo, 3>(&t, o0, k0, cols, &mut sums),
                        2 => wg_tile::<$mo, 2>(&t, o0, k0, cols, &mut sums),
                        _ => wg_tile::<$mo, 1>(&t, o0, k0, cols, &mut sums),
                    }
                };
            }
            unsafe {
                match rows {
                    4 => tile!(4),
                    3 => tile!(3),
                    2 => tile!(2),
                    _ => tile!(1),
                }
            }
            for (r, row) in sums.iter().enumerate().take(rows) {
                let at = (o0 + r) * dw_stride + col0 + k0;
                if let Some(d) = dw.get_mut(at..at + cols) {
                    for (d, &s) in d.iter_mut().zip(row) {
                        *d += s;
                    }
                }
            }
            k0 += cols;
        }
        o0 += rows;
    }
    true
}

/// [`weight_grad_cols`]' inputs: `dz` is `out_dim x n`, `x` is `in_dim x n`.
struct WeightGrad<'a> {
    dz: &'a [f32],
    x: &'a [f32],
    n: usize,
    /// Whole 8-point blocks per row.
    blocks: usize,
}

/// The ragged end of row `row` (its last `n % 8` points), zero-padded, as the
/// 8-lane form reads it.
#[inline(always)]
fn ragged_end(m: &[f32], row: usize, n: usize) -> [f32; 8] {
    let start = row * n + n - n % 8;
    let mut v = [0.0f32; 8];
    if let Some(s) = m.get(start..row * n + n) {
        v[..s.len()].copy_from_slice(s);
    }
    v
}

/// The sums of `dz[o0 + r] . x[k0 + c]` for `r < MO`, `c < cols <= 2 P`, into
/// `sums[r][c]`: `P <= 3` vectors of column pairs per row, low half column
/// `2 p`, high half `2 p + 1`, so each half is the 8-lane form's accumulator
/// of its weight. A column past `cols` repeats the last one, and its sum is
/// not used.
///
/// # Safety
/// AVX-512F is available; `t.dz` holds `out_dim * n` floats with
/// `o0 + MO <= out_dim`, and `t.x` holds `in_dim * n` with
/// `k0 + cols <= in_dim`, `cols >= 1`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn wg_tile<const MO: usize, const P: usize>(
    t: &WeightGrad<'_>,
    o0: usize,
    k0: usize,
    cols: usize,
    sums: &mut [[f32; 6]; 4],
) {
    let (n, blocks) = (t.n, t.blocks);
    let column = |c: usize| k0 + c.min(cols - 1);
    // Row starts as pointers: the block loop then has no bounds checks, whose
    // branches made LLVM keep an accumulator in memory.
    let d_rows: [*const f32; MO] =
        core::array::from_fn(|r| t.dz.as_ptr().wrapping_add((o0 + r) * n));
    let x_rows: [[*const f32; 2]; P] = core::array::from_fn(|p| {
        [2 * p, 2 * p + 1].map(|c| t.x.as_ptr().wrapping_add(column(c) * n))
    });
    let mut acc = [[_mm512_setzero_ps(); P]; MO];
    for b in 0..blocks {
        let at = 8 * b;
        let mut xv = [_mm512_setzero_ps(); P];
        for (p, xv) in xv.iter_mut().enumerate() {
            // SAFETY: rows `column(c) < in_dim` of `x` hold `n >= 8 * blocks`
            // floats (the caller's checks), so the 8 from `at` are inside.
            let [lo, hi] = x_rows[p];
            *xv = unsafe { pair(lo.add(at), hi.add(at)) };
        }
        for (row, d) in acc.iter_mut().zip(&d_rows) {
            // SAFETY: as for `x`, rows `o0 + r < out_dim` of `dz`.
            let dv = unsafe { both(d.add(at)) };
            for (a, &xv) in row.iter_mut().zip(&xv) {
                *a = _mm512_fmadd_ps(dv, xv, *a);
            }
        }
    }
    if n % 8 != 0 {
        let mut xv = [_mm512_setzero_ps(); P];
        for (p, xv) in xv.iter_mut().enumerate() {
            let lo = ragged_end(t.x, column(2 * p), n);
            let hi = ragged_end(t.x, column(2 * p + 1), n);
            // SAFETY: two 8-float arrays.
            *xv = unsafe { pair(lo.as_ptr(), hi.as_ptr()) };
        }
        for (r, row) in acc.iter_mut().enumerate() {
            let d = ragged_end(t.dz, o0 + r, n);
            // SAFETY: an 8-float array.
            let dv = unsafe { both(d.as_ptr()) };
            for (a, &xv) in row.iter_mut().zip(&xv) {
                *a = _mm512_fmadd_ps(dv, xv, *a);
            }
        }
    }
    for (row, sums) in acc.iter().zip(sums.iter_mut()) {
        for (&a, s) in row.iter().zip(sums.as_chunks_mut::<2>().0) {
            let (lo, hi) = halves(a);
            *s = [lo.reduce_add(), hi.reduce_add()];
        }
    }
}

/// The 8 floats at `lo` in lanes 0-7 and those at `hi` in lanes 8-15.
///
/// # Safety
/// AVX-512F is available; `lo` and `hi` point to 8 readable floats each.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn pair(lo: *const f32, hi: *const f32) -> __m512 {
    // SAFETY: the caller's.
    let (l, h): (__m256, __m256) = unsafe { (_mm256_loadu_ps(lo), _mm256_loadu_ps(hi)) };
    _mm512_castpd_ps(_mm512_insertf64x4::<1>(
        _mm512_castpd256_pd512(_mm256_castps_pd(l)),
        _mm256_castps_pd(h),
    ))
}

/// The 8 floats at `v` in both halves.
///
/// # Safety
/// AVX-512F is available; `v` points to 8 readable floats.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn both(v: *const f32) -> __m512 {
    // SAFETY: the caller's.
    let l = unsafe { _mm256_loadu_ps(v) };
    _mm512_castpd_ps(_mm512_broadcast_f64x4(_mm256_castps_pd(l)))
}

/// Lanes 0-7 and 8-15 of `v` as 8-lane vectors.
#[inline]
#[target_feature(enable = "avx512f")]
fn halves(v: __m512) -> (f32x8, f32x8) {
    let pd = _mm512_castps_pd(v);
    let lo = _mm256_castpd_ps(_mm512_extractf64x4_pd::<0>(pd));
    let hi = _mm256_castpd_ps(_mm512_extractf64x4_pd::<1>(pd));
    let (mut a, mut b) = ([0.0f32; 8], [0.0f32; 8]);
    // SAFETY: each store writes the 8 floats of an 8-float array.
    unsafe {
        core::arch::x86_64::_mm256_storeu_ps(a.as_mut_ptr(), lo);
        core::arch::x86_64::_mm256_storeu_ps(b.as_mut_ptr(), hi);
    }
    (f32x8::new(a), f32x8::new(b))
}
