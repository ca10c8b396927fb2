//! First-layer kernels for an input block that is zero outside a small window
//! per point and axis (the one-blob rows: about 9 of 48 entries are non-zero).
//! Only the window entries are multiplied; the other rows go through the dense
//! SIMD kernels. Exactly the dense products up to summation order, because the
//! skipped entries are exactly zero (and, for the input gradient, so is the
//! derivative of the block there; see [`SparseRows`]).

use super::{check_dims, simd, WeightView};
use crate::error::{check_len, sub_slice, sub_slice_mut, ShapeError};
use crate::simd::{load_at, load_part, store_at, vectors};
use wide::f32x8;

/// Widest layer output the sparse kernels handle (wider layers fall back to dense).
pub const MAX_SPARSE_OUT: usize = 64;

/// A block of `3 * bins` input rows starting at row `start`: rows
/// `start + d * bins + k` for axis `d < 3` and bin `k`. For point `i` and axis
/// `d`, only bins `(starts[d * n + i] + j) % bins`, `j < window`, may be
/// non-zero (and carry a non-zero derivative); `window >= bins` means every bin.
#[derive(Clone, Copy, Debug)]
pub struct SparseRows<'a> {
    /// First row of the block.
    pub start: usize,
    /// Bins per axis.
    pub bins: usize,
    /// Window width in bins.
    pub window: usize,
    /// First bin of each point's window per axis (`3 * n`, axis-major).
    pub starts: &'a [u8],
    /// Rows `0..codes.dim` are codebook codes (the quantized feature), if given.
    pub codes: Option<CodeRows<'a>>,
}

/// Input rows `0..dim` that hold, for point `i`, code `ids[i]` of a codebook:
/// the first layer's product with them is a lookup in a table of `W_e code_b`
/// (one per code, made once per call), and their weight gradient is
/// `sum_b (sum of dz over the points that chose b) code_b^T`.
#[derive(Clone, Copy, Debug)]
pub struct CodeRows<'a> {
    /// Code width (the rows `0..dim`).
    pub dim: usize,
    /// The codes, code-major (`count * dim`).
    pub codes: &'a [f32],
    /// Chosen code per point (`n`).
    pub ids: &'a [u32],
}

impl CodeRows<'_> {
    fn count(&self) -> usize {
        self.codes.len() / self.dim.max(1)
    }
}

impl SparseRows<'_> {
    fn check(&self, in_dim: usize, n: usize) -> Result<(), ShapeError> {
        check_len(self.starts, 3 * n)?;
        if let Some(c) = &self.codes {
            check_len(c.ids, n)?;
            if c.dim == 0 || c.dim > self.start || c.codes.len() != c.count() * c.dim {
                return Err(ShapeError::TooLarge {
                    got: c.dim,
                    max: self.start,
                });
            }
            if let Some(&id) = c.ids.iter().find(|&&id| id as usize >= c.count()) {
                return Err(ShapeError::TooLarge {
                    got: id as usize,
                    max: c.count(),
                });
            }
        }
        // `start` is the caller's: a sum that wrapped would pass as in range.
        if self.bins == 0 || self.bins > 255 || self.window == 0 || self.end() > in_dim {
            return Err(ShapeError::TooLarge {
                got: self.end(),
                max: in_dim,
            });
        }
        if let Some(&s) = self.starts.iter().find(|&&s| usize::from(s) >= self.bins) {
            return Err(ShapeError::TooLarge {
                got: usize::from(s),
                max: self.bins - 1,
            });
        }
        Ok(())
    }

    /// One past the block's last row.
    #[must_use]
    pub fn end(&self) -> usize {
        self.start.saturating_add(self.bins.saturating_mul(3))
    }

    /// The block rows of point `i` that may be non-zero, relative to `start`
    /// (starts are checked to be below `bins`).
    #[inline(always)]
    pub(crate) fn rows(&self, i: usize, n: usize, mut f: impl FnMut(usize)) {
        for d in 0..3 {
            self.axis_rows(d, i, n, &mut f);
        }
    }

    /// [`Self::rows`] of axis `d` alone. A window that does not wrap (most
    /// of them) is a run of consecutive rows.
    #[inline(always)]
    fn axis_rows(&self, d: usize, i: usize, n: usize, mut f: impl FnMut(usize)) {
        for run in self.axis_runs(d, i, n) {
            for r in run {
                f(r);
            }
        }
    }

    /// [`Self::axis_rows`] as two runs of rows, in order (the second empty
    /// unless the window wraps), for loops without a closure.
    #[inline(always)]
    fn axis_runs(&self, d: usize, i: usize, n: usize) -> [core::ops::Range<usize>; 2] {
        let w = self.window.min(self.bins);
        let s = usize::from(self.starts[d * n + i]);
        let base = d * self.bins;
        if s + w <= self.bins {
            [base + s..base + s + w, 0..0]
        } else {
            [base + s..base + self.bins, base..base + s + w - self.bins]
        }
    }

    /// Scratch floats of [`forward`] / [`backward_input`] / [`weight_grad`]
    /// for a layer of `out_dim` outputs.
    #[must_use]
    pub const fn scratch_len(bins: usize, out_dim: usize) -> usize {
        Self::scratch_len_with_codes(bins, out_dim, 0, 0)
    }

    /// [`Self::scratch_len`] with [`CodeRows`] of `count` codes of width `dim`.
    #[must_use]
    pub const fn scratch_len_with_codes(
        bins: usize,
        out_dim: usize,
        count: usize,
        dim: usize,
    ) -> usize {
        // Saturating: a huge codebook must make a length no buffer has
        // (`scratch_block` then refuses it), not a wrapped small one.
        let rows = bins
            .saturating_mul(3)
            .saturating_add(dim)
            .saturating_add(count);
        rows.saturating_mul(out_dim.div_ceil(8).saturating_mul(8))
    }

    fn scratch_need(&self, out_dim: usize) -> usize {
        match &self.codes {
            Some(c) => Self::scratch_len_with_codes(self.bins, out_dim, c.count(), c.dim),
            None => Self::scratch_len(self.bins, out_dim),
        }
    }
}

/// Columns of the block, transposed into `wt` (row `j` = column `start + j`,
/// `8 C` floats, zero-padded).
fn transpose_block<const C: usize>(
    w: &[f32],
    in_dim: usize,
    out_dim: usize,
    blk: &SparseRows<'_>,
    wt: &mut [f32],
) {
    let cols = 3 * blk.bins;
    let ps = 8 * C;
    wt[..cols * ps].fill(0.0);
    for j in 0..cols {
        for o in 0..out_dim {
            wt[j * ps + o] = w[o * in_dim + blk.start + j];
        }
    }
}

fn scratch_block<'s>(
    s: &'s mut [f32],
    blk: &SparseRows<'_>,
    out_dim: usize,
) -> Result<&'s mut [f32], ShapeError> {
    let len = blk.scratch_need(out_dim);
    let have = s.len();
    s.get_mut(..len).ok_or(ShapeError::TooLarge {
        got: len,
        max: have,
    })
}

fn check_out(out_dim: usize) -> Result<(), ShapeError> {
    if out_dim > MAX_SPARSE_OUT {
        return Err(ShapeError::TooLarge {
            got: out_dim,
            max: MAX_SPARSE_OUT,
        });
    }
    Ok(())
}

/// `W_e code_b` for every code (`count x 8 C` in `rest`, after `dim x 8 C`
/// of transposed code columns of `W`).
fn code_table<'s, const C: usize>(
    w: &[f32],
    in_dim: usize,
    out_dim: usize,
    c: &CodeRows<'_>,
    rest: &'s mut [f32],
) -> &'s [f32] {
    let ps = 8 * C;
    let (we, table) = rest.split_at_mut(c.dim * ps);
    we.fill(0.0);
    for f in 0..c.dim {
        for o in 0..out_dim {
            we[f * ps + o] = w[o * in_dim + f];
        }
    }
    let table = &mut table[..c.count() * ps];
    for (b, code) in c.codes.chunks_exact(c.dim).enumerate() {
        let mut acc = [f32x8::ZERO; C];
        for (f, &v) in code.iter().enumerate() {
            let vv = f32x8::splat(v);
            for (k, a) in acc.iter_mut().enumerate() {
                *a = vv.mul_add(load_at(we, f * ps + 8 * k), *a);
            }
        }
        for (k, a) in acc.iter().enumerate() {
            store_at(table, b * ps + 8 * k, *a);
        }
    }
    table
}

/// Calls `$f::<C>(args)` with `C = ceil(out_dim / 8)` (at most 8).
macro_rules! dispatch {
    ($out:expr, $f:ident($($a:expr),*)) => {
        match $out.div_ceil(8) {
            1 => $f::<1>($($a),*),
            2 => $f::<2>($($a),*),
            3 => $f::<3>($($a),*),
            4 => $f::<4>($($a),*),
            5 => $f::<5>($($a),*),
            6 => $f::<6>($($a),*),
            7 => $f::<7>($($a),*),
            _ => $f::<8>($($a),*),
        }
    };
}

/// `dz[:, i0 + p]` of 8 points as `C` vectors each (outputs `8 c ..`), by 8x8
/// transposes; rows past `out_dim` and points past `lanes` are 0.
#[inline(always)]
fn columns<const C: usize>(
    dz: &[f32],
    out_dim: usize,
    n: usize,
    i0: usize,
    lanes: usize,
) -> [[f32x8; C]; 8] {
    let mut g = [[f32x8::ZERO; C]; 8];
    for c in 0..C {
        // A loop, not `array::from_fn`: its closure was left out of line, a
        // call per load.
        let mut rows = [f32x8::ZERO; 8];
        for (l, row) in rows.iter_mut().enumerate() {
            let o = 8 * c + l;
            if o >= out_dim {
                break;
            }
            *row = if lanes == 8 {
                load_at(dz, o * n + i0)
            } else {
                load_part(dz, o * n + i0, lanes)
            };
        }
        let t = f32x8::transpose(rows);
        for p in 0..8 {
            g[p][c] = t[p];
        }
    }
    g
}

/// `y = W x` (no activation, no bias) with the block's window entries only.
/// `scratch` holds at least [`SparseRows::scratch_len`] floats.
#[allow(clippy::too_many_arguments)]
pub fn forward(
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    x: &[f32],
    y: &mut [f32],
    n: usize,
    blk: &SparseRows<'_>,
    scratch: &mut [f32],
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(w, out_dim * in_dim)?;
    check_len(x, in_dim * n)?;
    check_len(y, out_dim * n)?;
    blk.check(in_dim, n)?;
    check_out(out_dim)?;
    let wt = scratch_block(scratch, blk, out_dim)?;
    // Dense rows before and after the block (the code rows by table lookup).
    y.fill(0.0);
    let first = blk.codes.map_or(0, |c| c.dim);
    for (c0, c1) in [(first, blk.start), (blk.end(), in_dim)] {
        if c1 > c0 {
            let a = WeightView::normal(sub_slice(w, c0..w.len())?, in_dim);
            let xr = sub_slice(x, c0 * n..c1 * n)?;
            simd::gemm(a, None, out_dim, c1 - c0, xr, y, n, true);
        }
    }
    dispatch!(out_dim, forward_block(w, out_dim, in_dim, x, y, n, blk, wt));
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn forward_block<const C: usize>(
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    x: &[f32],
    y: &mut [f32],
    n: usize,
    blk: &SparseRows<'_>,
    wt: &mut [f32],
) {
    transpose_block::<C>(w, in_dim, out_dim, blk, wt);
    let ps = 8 * C;
    let (wt, rest) = wt.split_at_mut(3 * blk.bins * ps);
    // Row `r` of the transposed block is its `C` vectors from float `8 C r`; as
    // vectors it is one checked slice `[C r, C (r + 1))` instead of `C` loads.
    let wt = vectors(wt);
    let table = match &blk.codes {
        Some(c) => code_table::<C>(w, in_dim, out_dim, c, rest),
        None => &[][..],
    };
    let ids = blk.codes.map_or(&[][..], |c| c.ids);
    let xb = &x[blk.start * n..blk.end() * n];
    let mut i0 = 0;
    while i0 < n {
        let lanes = (n - i0).min(8);
        // Per point, all outputs as C vectors; then 8x8 transposes back to rows.
        let mut acc = [[f32x8::ZERO; C]; 8];
        for (p, a) in acc.iter_mut().enumerate().take(lanes) {
            let i = i0 + p;
            // Accumulate in registers; no test for zero (a mispredicted branch
            // costs more than the FMAs).
            // One accumulator set per axis: three independent FMA chains. Each
            // set is its own local, not a row of an array indexed by the axis:
            // that kept the accumulators on the stack, every FMA a load-modify-
            // store chained through memory.
            let axis = |d: usize| {
                let mut acc = [f32x8::ZERO; C];
                blk.axis_rows(d, i, n, |r| {
                    let vv = f32x8::splat(xb[r * n + i]);
                    for (l, wv) in acc.iter_mut().zip(&wt[r * C..(r + 1) * C]) {
                        *l = vv.mul_add(f32x8::new(*wv), *l);
                    }
                });
                acc
            };
            let (l0, l1, l2) = (axis(0), axis(1), axis(2));
            *a = core::array::from_fn(|c| l0[c] + l1[c] + l2[c]);
            if let Some(&id) = ids.get(i) {
                for (c, a) in a.iter_mut().enumerate() {
                    *a += load_at(table, id as usize * ps + 8 * c);
                }
            }
        }
        for c in 0..C {
            let t = f32x8::transpose(core::array::from_fn(|p| acc[p][c]));
            for (l, tv) in t.iter().enumerate() {
                let o = 8 * c + l;
                if o >= out_dim {
                    break;
                }
                let at = o * n + i0;
                if lanes == 8 {
                    let sum = load_at(y, at) + *tv;
                    store_at(y, at, sum);
                } else {
                    for (dst, &v) in y[at..at + lanes].iter_mut().zip(tv.as_array()) {
                        *dst += v;
                    }
                }
            }
        }
        i0 += lanes;
    }
}

/// `dx = W^T dz` for the first `rows` input rows (`rows` at least the block's
/// end), the block through its windows only (its other entries set to 0).
#[allow(clippy::too_many_arguments)]
pub fn backward_input(
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    rows: usize,
    dz: &[f32],
    dx: &mut [f32],
    n: usize,
    blk: &SparseRows<'_>,
    scratch: &mut [f32],
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(w, out_dim * in_dim)?;
    check_len(dz, out_dim * n)?;
    check_len(dx, in_dim * n)?;
    blk.check(in_dim, n)?;
    check_out(out_dim)?;
    if rows < blk.end() || rows > in_dim {
        return Err(ShapeError::TooLarge {
            got: rows,
            max: in_dim,
        });
    }
    let wt = scratch_block(scratch, blk, out_dim)?;
    for (r0, r1) in [(0, blk.start), (blk.end(), rows)] {
        if r1 > r0 {
            // Rows r0..r1 of W^T: element (m, k) = W[k][r0 + m].
            let a = WeightView::transposed(sub_slice(w, r0..w.len())?, in_dim);
            simd::gemm(
                a,
                None,
                r1 - r0,
                out_dim,
                dz,
                sub_slice_mut(dx, r0 * n..r1 * n)?,
                n,
                false,
            );
        }
    }
    let dxb = sub_slice_mut(dx, blk.start * n..blk.end() * n)?;
    dxb.fill(0.0);
    dispatch!(
        out_dim,
        backward_block(w, out_dim, in_dim, dz, dxb, n, blk, wt)
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn backward_block<const C: usize>(
    w: &[f32],
    out_dim: usize,
    in_dim: usize,
    dz: &[f32],
    dxb: &mut [f32],
    n: usize,
    blk: &SparseRows<'_>,
    wt: &mut [f32],
) {
    transpose_block::<C>(w, in_dim, out_dim, blk, wt);
    // Row `r` of the transposed block is its `C` vectors from float `8 C r`; as
    // vectors it is one checked slice `[C r, C (r + 1))` instead of `C` loads.
    let wt = vectors(wt);
    let mut i0 = 0;
    while i0 < n {
        let lanes = (n - i0).min(8);
        let g = columns::<C>(dz, out_dim, n, i0, lanes);
        for (p, gp) in g.iter().enumerate().take(lanes) {
            let i = i0 + p;
            blk.rows(i, n, |r| {
                let mut s = f32x8::ZERO;
                for (gv, wv) in gp.iter().zip(&wt[r * C..(r + 1) * C]) {
                    s = gv.mul_add(f32x8::new(*wv), s);
                }
                dxb[r * n + i] = s.reduce_add();
            });
        }
        i0 += lanes;
    }
}

/// `dW += dz x^T` with the block's window entries only.
#[allow(clippy::too_many_arguments)]
pub fn weight_grad(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
    blk: &SparseRows<'_>,
    scratch: &mut [f32],
) -> Result<(), ShapeError> {
    check_dims(out_dim, in_dim, n)?;
    check_len(dz, out_dim * n)?;
    check_len(x, in_dim * n)?;
    check_len(dw, out_dim * in_dim)?;
    blk.check(in_dim, n)?;
    check_out(out_dim)?;
    let dwt = scratch_block(scratch, blk, out_dim)?;
    let first = blk.codes.map_or(0, |c| c.dim);
    for (c0, c1) in [(first, blk.start), (blk.end(), in_dim)] {
        if c1 > c0 {
            let xr = sub_slice(x, c0 * n..c1 * n)?;
            simd::weight_grad_cols(dz, xr, out_dim, c1 - c0, n, dw, in_dim, c0);
        }
    }
    dispatch!(
        out_dim,
        weight_grad_block(dz, x, out_dim, in_dim, n, dw, blk, dwt)
    );
    Ok(())
}

#[allow(clippy::too_many_arguments)]
fn weight_grad_block<const C: usize>(
    dz: &[f32],
    x: &[f32],
    out_dim: usize,
    in_dim: usize,
    n: usize,
    dw: &mut [f32],
    blk: &SparseRows<'_>,
    dwt: &mut [f32],
) {
    let ps = 8 * C;
    let cols = 3 * blk.bins;
    let (dwt, rest) = dwt.split_at_mut(cols * ps);
    dwt.fill(0.0);
    // Per-code sums of dz (after the code columns' slot in `rest`).
    let (count, dim) = blk.codes.map_or((0, 0), |c| (c.count(), c.dim));
    let (dwe, sums) = rest.split_at_mut(dim * ps);
    let sums = &mut sums[..count * ps];
    sums.fill(0.0);
    let ids = blk.codes.map_or(&[][..], |c| c.ids);
    let xb = &x[blk.start * n..blk.end() * n];
    {
        // Rows of `C` 8-float vectors (`cols * ps` and `count * ps` are
        // multiples of 8): a row's update is one checked row of fixed length,
        // not a checked slice or C checked loads and stores, and the window
        // rows are plain loops (this block ran 1.3-1.5x slower with either).
        let dwt8: &mut [[f32; 8]] = bytemuck::try_cast_slice_mut(&mut *dwt).unwrap_or(&mut []);
        let (dwt_rows, _) = dwt8.as_chunks_mut::<C>();
        let sums8: &mut [[f32; 8]] = bytemuck::try_cast_slice_mut(&mut *sums).unwrap_or(&mut []);
        let (sum_rows, _) = sums8.as_chunks_mut::<C>();
        let mut i0 = 0;
        while i0 < n {
            let lanes = (n - i0).min(8);
            let g = columns::<C>(dz, out_dim, n, i0, lanes);
            for (p, gp) in g.iter().enumerate().take(lanes) {
                let i = i0 + p;
                for d in 0..3 {
                    for r in blk.axis_runs(d, i, n).into_iter().flatten() {
                        if let (Some(row), Some(&x)) = (dwt_rows.get_mut(r), xb.get(r * n + i)) {
                            let vv = f32x8::splat(x);
                            for (acc, gv) in row.iter_mut().zip(gp) {
                                *acc = vv.mul_add(*gv, f32x8::new(*acc)).to_array();
                            }
                        }
                    }
                }
                if let Some(row) = ids.get(i).and_then(|&id| sum_rows.get_mut(id as usize)) {
                    for (sum, gv) in row.iter_mut().zip(gp) {
                        *sum = (f32x8::new(*sum) + *gv).to_array();
                    }
                }
            }
            i0 += lanes;
        }
    }
    for j in 0..cols {
        for o in 0..out_dim {
            dw[o * in_dim + blk.start + j] += dwt[j * ps + o];
        }
    }
    if let Some(c) = &blk.codes {
        // dW_e^T = sum_b code_b (sum of dz over b's points)^T.
        dwe.fill(0.0);
        for (b, code) in c.codes.chunks_exact(c.dim).enumerate() {
            let s: [f32x8; C] = core::array::from_fn(|k| load_at(sums, b * ps + 8 * k));
            for (f, &v) in code.iter().enumerate() {
                let vv = f32x8::splat(v);
                for (k, sv) in s.iter().enumerate() {
                    let at = f * ps + 8 * k;
                    let upd = vv.mul_add(*sv, load_at(dwe, at));
                    store_at(dwe, at, upd);
                }
            }
        }
        for f in 0..c.dim {
            for o in 0..out_dim {
                dw[o * in_dim + f] += dwe[f * ps + o];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn block_start_past_the_end_of_usize_is_an_error_not_a_panic() {
        // `start + 3 * bins` wraps to 0: it must not pass as a block inside the input.
        let (out_dim, in_dim, n, bins) = (4, 48, 2, 16);
        let starts = [0u8; 6];
        let blk = SparseRows {
            start: 0usize.wrapping_sub(3 * bins),
            bins,
            window: 5,
            starts: &starts,
            codes: None,
        };
        let mut buf = [0f32; SparseRows::scratch_len(16, 4)];
        let w = [0f32; 4 * 48];
        let x = [0f32; 48 * 2];
        let mut y = [0f32; 4 * 2];
        let mut dx = [0f32; 48 * 2];
        let mut dw = [0f32; 4 * 48];
        let e = |r: Result<(), ShapeError>| matches!(r, Err(ShapeError::TooLarge { .. }));
        assert!(e(forward(
            &w, out_dim, in_dim, &x, &mut y, n, &blk, &mut buf
        )));
        assert!(e(backward_input(
            &w, out_dim, in_dim, in_dim, &y, &mut dx, n, &blk, &mut buf
        )));
        assert!(e(weight_grad(
            &y, &x, out_dim, in_dim, n, &mut dw, &blk, &mut buf
        )));
    }

    #[test]
    fn scratch_len_of_a_huge_codebook_saturates() {
        // A length no buffer has, so scratch_block refuses it, not a wrapped one.
        let len = SparseRows::scratch_len_with_codes(16, 64, usize::MAX / 8, 4);
        assert_eq!(len, usize::MAX);
    }

    #[test]
    fn short_scratch_wide_layer_and_bad_starts_are_errors_not_panics() {
        let (in_dim, n, bins) = (48, 3, 16);
        let good = [0u8; 9];
        let blk = |starts| SparseRows {
            start: 0,
            bins,
            window: 5,
            starts,
            codes: None,
        };
        let x = [0f32; 48 * 3];
        let mut dx = [0f32; 48 * 3];
        // The same call with the exact scratch succeeds: each case below
        // fails for its one defect.
        let mut buf = [0f32; SparseRows::scratch_len(16, 4)];
        let mut y = [0f32; 4 * 3];
        assert!(forward(
            &[0f32; 4 * 48],
            4,
            in_dim,
            &x,
            &mut y,
            n,
            &blk(&good),
            &mut buf
        )
        .is_ok());
        for (out_dim, starts, scratch) in [
            // One float short of the transposed block.
            (4, &good[..], SparseRows::scratch_len(bins, 4) - 1),
            // Wider than MAX_SPARSE_OUT.
            (MAX_SPARSE_OUT + 1, &good[..], 1 << 14),
            // Window starts for 2 points, not 3.
            (4, &good[..6], 1 << 14),
        ] {
            let blk = blk(starts);
            let mut buf = [0f32; 1 << 14];
            let buf = &mut buf[..scratch];
            let w = [0f32; (MAX_SPARSE_OUT + 1) * 48];
            let w = &w[..out_dim * in_dim];
            let mut y = [0f32; (MAX_SPARSE_OUT + 1) * 3];
            let y = &mut y[..out_dim * n];
            let mut dw = [0f32; (MAX_SPARSE_OUT + 1) * 48];
            let dw = &mut dw[..out_dim * in_dim];
            assert!(forward(w, out_dim, in_dim, &x, y, n, &blk, buf).is_err());
            assert!(backward_input(w, out_dim, in_dim, in_dim, y, &mut dx, n, &blk, buf).is_err());
            assert!(weight_grad(y, &x, out_dim, in_dim, n, dw, &blk, buf).is_err());
        }
    }
}
