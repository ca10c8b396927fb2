//! One level of the forward pass ([`super::HashGrid::forward`] and
//! [`super::HashGrid::forward_with_jacobian`]) and of the backward pass
//! ([`super::HashGrid::backward`]) on 16 points at a time in AVX-512F vectors,
//! the table entries fetched by the processor's gathers (two per corner)
//! instead of 8 loads and shuffles per 8 points. Every lane sees the 8-lane
//! form's operations in the same order (positions, floors, integer hashing,
//! weights as `(wx wy) wz`, one fused multiply-add per corner in corner order,
//! the Jacobian's differences and lerps), and the scatter into the table
//! gradient adds in the 8-lane form's order (8 points corner by corner, then
//! the next 8), so the bits are the same. Only in builds with FMA, whose fused
//! arithmetic it repeats.
#![allow(unsafe_code)]

use super::backward::scatter_add_pairs;
use super::hash::PRIMES;
use super::Level;
use crate::isa::{detected, Isa};
use core::arch::x86_64::{
    __m256i, __m512, __m512i, __mmask16, _mm512_add_epi32, _mm512_and_si512, _mm512_castpd_ps,
    _mm512_castps_si512, _mm512_castsi512_ps, _mm512_castsi512_si256, _mm512_cmp_ps_mask,
    _mm512_cmpge_epu32_mask, _mm512_cvttps_epi32, _mm512_extracti64x4_epi64, _mm512_fmadd_ps,
    _mm512_i32gather_pd, _mm512_loadu_si512, _mm512_mask_storeu_ps, _mm512_mask_xor_epi32,
    _mm512_maskz_loadu_ps, _mm512_maskz_mov_ps, _mm512_mul_ps, _mm512_mullo_epi32,
    _mm512_permutex2var_ps, _mm512_roundscale_ps, _mm512_set1_epi32, _mm512_set1_ps,
    _mm512_setr_epi32, _mm512_setzero_ps, _mm512_storeu_ps, _mm512_storeu_si512, _mm512_sub_ps,
    _mm512_xor_si512, _mm_prefetch, _CMP_EQ_OQ, _CMP_GE_OQ, _MM_FROUND_NO_EXC,
    _MM_FROUND_TO_NEG_INF, _MM_HINT_T0,
};

/// Points per vector.
const LANES: usize = 16;

/// [`super::HashGrid`]'s forward at one `level` (its entries `lt`): features
/// into `o0`, `o1` (`n` each) and, with `JAC`, `d feature_f / d u_d` times
/// the level scale into row `3 f + d` of `jac` (`6 n`). `false`, with nothing
/// written, when this processor lacks AVX-512F or a length does not fit (then
/// the 8-lane form runs, with its own checks).
pub(super) fn forward_level<const JAC: bool>(
    level: &Level,
    lt: &[[f32; 2]],
    u: &[f32],
    n: usize,
    o0: &mut [f32],
    o1: &mut [f32],
    jac: &mut [f32],
) -> bool {
    if level_and_points_fit(level, lt, u, n).is_none() {
        return false;
    }
    let jac_len = if JAC { n.checked_mul(6) } else { Some(0) };
    let Some(jac_len) = jac_len else {
        return false;
    };
    if o0.len() < n || o1.len() < n || jac.len() < jac_len {
        return false;
    }
    if detected() != Isa::Avx512 {
        return false;
    }
    let out = Out {
        o0: o0.as_mut_ptr(),
        o1: o1.as_mut_ptr(),
        jac: jac.as_mut_ptr(),
    };
    // SAFETY: `detected` found AVX-512F with its register state enabled by the
    // operating system; `u` holds `3 n` floats, `o0` and `o1` `n`, `jac` `6 n`
    // with `JAC` (checked above), and every index gathered is below
    // `level.size <= lt.len()` (`corners` keeps them there), which is all the
    // function touches.
    unsafe { forward_level_avx512::<JAC>(level, lt, u.as_ptr(), n, &out) };
    true
}

/// The checks both passes make: a non-empty batch with `3 n` positions in
/// `u`, and a level whose entries are all in `lt` and within reach of a
/// gather's signed 32-bit offsets. `Some(3 n)` when they hold.
fn level_and_points_fit(level: &Level, lt: &[[f32; 2]], u: &[f32], n: usize) -> Option<usize> {
    let size = level.size as usize;
    if n == 0 || size == 0 || lt.len() < size || level.size > i32::MAX as u32 {
        return None;
    }
    let u_len = n.checked_mul(3)?;
    (u.len() >= u_len).then_some(u_len)
}

/// Where one level's results go (lengths checked by [`forward_level`]).
struct Out {
    o0: *mut f32,
    o1: *mut f32,
    jac: *mut f32,
}

/// Corner entry indices (bit 0 = x, bit 1 = y, bit 2 = z) and fractional
/// positions of 16 points.
#[derive(Clone, Copy)]
struct Corners16 {
    idx: [__m512i; 8],
    frac: [__m512; 3],
}

/// Lanes `i..n` of a block, at most 16.
#[inline]
#[target_feature(enable = "avx512f")]
fn lane_mask(n: usize, i: usize) -> __mmask16 {
    let lanes = (n - i).min(LANES);
    if lanes == LANES {
        0xffff
    } else {
        ((1u32 << lanes) - 1) as __mmask16
    }
}

/// The corners of the points `i..` of `u` (`3 n`, axis-major; lanes past `n`
/// are the point at the origin, whose corners are in the level as well).
/// Not a `target_feature` function, so that it can be inlined (always) into
/// its one caller, which has the feature.
///
/// # Safety
/// AVX-512F is available; `u` holds `3 n` floats and `i < n`.
#[inline(always)]
unsafe fn corners(level: &Level, u: *const f32, n: usize, i: usize) -> Corners16 {
    // SAFETY: the caller's contract: the processor runs AVX-512F, and lanes
    // `i..min(n, i + 16)` of each row of `u` exist (the masked loads read no
    // other); `a` below is one vector's 64 bytes, stored and loaded unaligned.
    unsafe {
        let m = lane_mask(n, i);
        let s = _mm512_set1_ps(level.scale);
        let half = _mm512_set1_ps(0.5);
        let mut frac = [_mm512_setzero_ps(); 3];
        let mut base = [_mm512_set1_epi32(0); 3];
        for d in 0..3 {
            let ud = _mm512_maskz_loadu_ps(m, u.add(d * n + i));
            let p = _mm512_fmadd_ps(ud, s, half);
            let f = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC }>(p);
            frac[d] = _mm512_sub_ps(p, f);
            base[d] = trunc_int(f);
        }
        let one = _mm512_set1_epi32(1);
        let xs = [base[0], _mm512_add_epi32(base[0], one)];
        let (fy, fz) = if level.dense {
            let r = level.resolution;
            (r, r.wrapping_mul(r))
        } else {
            (PRIMES[1], PRIMES[2])
        };
        let (fy, fz) = (_mm512_set1_epi32(fy as i32), _mm512_set1_epi32(fz as i32));
        let ys = [
            _mm512_mullo_epi32(base[1], fy),
            _mm512_mullo_epi32(_mm512_add_epi32(base[1], one), fy),
        ];
        let zs = [
            _mm512_mullo_epi32(base[2], fz),
            _mm512_mullo_epi32(_mm512_add_epi32(base[2], one), fz),
        ];
        let size = level.size.max(1);
        let pow2 = size.is_power_of_two();
        let mask = _mm512_set1_epi32((size - 1) as i32);
        let limit = _mm512_set1_epi32(size as i32);
        let mut idx = [_mm512_set1_epi32(0); 8];
        for (c, row) in idx.iter_mut().enumerate() {
            let (x, y, z) = (xs[c & 1], ys[(c >> 1) & 1], zs[(c >> 2) & 1]);
            let v = if level.dense {
                _mm512_add_epi32(_mm512_add_epi32(x, y), z)
            } else {
                _mm512_xor_si512(_mm512_xor_si512(x, y), z)
            };
            *row = if pow2 {
                _mm512_and_si512(v, mask)
            } else if _mm512_cmpge_epu32_mask(v, limit) == 0 {
                v
            } else {
                // Past the level (dense levels: corners beyond the far face):
                // wrapped as the 8-lane form wraps them.
                let mut a = [0u32; LANES];
                _mm512_storeu_si512(a.as_mut_ptr().cast(), v);
                for e in a.iter_mut() {
                    if *e >= size {
                        *e %= size;
                    }
                }
                _mm512_loadu_si512(a.as_ptr().cast())
            };
        }
        Corners16 { idx, frac }
    }
}

/// `wide`'s `f32x8::trunc_int`, which the 8-lane form uses: toward zero,
/// NaN to 0, at or above 2^31 to `i32::MAX` (below -2^31 the conversion's own
/// `i32::MIN`).
#[inline]
#[target_feature(enable = "avx512f")]
fn trunc_int(f: __m512) -> __m512i {
    let finite_or_inf = _mm512_cmp_ps_mask::<_CMP_EQ_OQ>(f, f);
    let t = _mm512_cvttps_epi32(_mm512_maskz_mov_ps(finite_or_inf, f));
    let too_big = _mm512_cmp_ps_mask::<_CMP_GE_OQ>(f, _mm512_set1_ps(2_147_483_648.0));
    _mm512_mask_xor_epi32(t, too_big, t, _mm512_set1_epi32(-1))
}

/// Requests the entries `c` will gather (hashed levels: their gathers miss
/// the cache, and asking a block ahead overlaps that with this block's work).
/// Inlined always, as [`corners`].
///
/// # Safety
/// AVX-512F is available.
#[inline(always)]
unsafe fn prefetch(c: &Corners16, lt: &[[f32; 2]]) {
    for row in &c.idx {
        let mut a = [0u32; LANES];
        // SAFETY: AVX-512F (the caller's contract); `a` is one vector's 64
        // bytes, stored unaligned.
        unsafe { _mm512_storeu_si512(a.as_mut_ptr().cast(), *row) };
        for &e in &a {
            // A hint: it reads nothing into the program and never faults,
            // whatever the address.
            let p = lt.as_ptr().wrapping_add(e as usize);
            // SAFETY: SSE, which every x86-64 has; a prefetch touches nothing.
            unsafe { _mm_prefetch::<_MM_HINT_T0>(p.cast::<i8>()) };
        }
    }
}

/// The corners of the block of points from `i` on, with the entries of `lt`
/// they will touch requested from memory at hashed levels (dense levels are
/// coarse, and their blocks share cache lines: see the 8-lane form).
///
/// # Safety
/// As [`corners`].
#[inline(always)]
unsafe fn block(level: &Level, u: *const f32, n: usize, i: usize, lt: &[[f32; 2]]) -> Corners16 {
    // SAFETY: the caller's contract.
    let c = unsafe { corners(level, u, n, i) };
    if !level.dense {
        // SAFETY: AVX-512F, the caller's contract.
        unsafe { prefetch(&c, lt) };
    }
    c
}

/// Both features of the 16 entries `idx`, lane order kept.
///
/// # Safety
/// Every lane of `idx` is below `lt.len()`.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn gather_pairs16(lt: &[[f32; 2]], idx: __m512i) -> [__m512; 2] {
    let base = lt.as_ptr().cast::<f64>();
    let lo: __m256i = _mm512_castsi512_si256(idx);
    let hi: __m256i = _mm512_extracti64x4_epi64::<1>(idx);
    // SAFETY: an entry is 8 bytes, read as one f64 at `base + 8 idx`; every
    // index is in `lt` (the caller's contract).
    let (a, b) = unsafe {
        (
            _mm512_castpd_ps(_mm512_i32gather_pd::<8>(lo, base)),
            _mm512_castpd_ps(_mm512_i32gather_pd::<8>(hi, base)),
        )
    };
    let even = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let odd = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    [
        _mm512_permutex2var_ps(a, even, b),
        _mm512_permutex2var_ps(a, odd, b),
    ]
}

/// Per axis, the weights `1 - frac` and `frac` of the lower and upper corner.
#[inline]
#[target_feature(enable = "avx512f")]
fn axis_weights(frac: &[__m512; 3]) -> [[__m512; 2]; 3] {
    let one = _mm512_set1_ps(1.0);
    let [x, y, z] = *frac;
    [
        [_mm512_sub_ps(one, x), x],
        [_mm512_sub_ps(one, y), y],
        [_mm512_sub_ps(one, z), z],
    ]
}

/// The trilinear weight of each corner (bit 0 = x, bit 1 = y, bit 2 = z),
/// `(wx wy) wz` as the 8-lane form's `weights`.
#[inline]
#[target_feature(enable = "avx512f")]
fn corner_weights(aw: &[[__m512; 2]; 3]) -> [__m512; 8] {
    let [wx, wy, wz] = aw;
    let mut w = [_mm512_setzero_ps(); 8];
    for (k, wk) in w.iter_mut().enumerate() {
        *wk = _mm512_mul_ps(_mm512_mul_ps(wx[k & 1], wy[(k >> 1) & 1]), wz[(k >> 2) & 1]);
    }
    w
}

/// `-x` as `wide` negates: the sign bit flipped (so `-(+0) = -0`).
#[inline]
#[target_feature(enable = "avx512f")]
fn flip_sign(x: __m512) -> __m512 {
    let sign = _mm512_set1_epi32(i32::MIN);
    _mm512_castsi512_ps(_mm512_xor_si512(_mm512_castps_si512(x), sign))
}

/// `t (b - a) + a`, fused as the 8-lane form's lerp.
#[inline]
#[target_feature(enable = "avx512f")]
fn lerp(a: __m512, b: __m512, t: __m512) -> __m512 {
    _mm512_fmadd_ps(t, _mm512_sub_ps(b, a), a)
}

/// The 8-lane form's `trilinear_jacobian`, operation for operation.
#[inline]
#[target_feature(enable = "avx512f")]
fn trilinear_jacobian(c: &[__m512; 8], frac: &[__m512; 3]) -> [__m512; 3] {
    let [fx, fy, fz] = *frac;
    let mut dx = [_mm512_setzero_ps(); 4];
    let mut ex = [_mm512_setzero_ps(); 4];
    for yz in 0..4 {
        dx[yz] = _mm512_sub_ps(c[2 * yz + 1], c[2 * yz]);
        ex[yz] = _mm512_fmadd_ps(fx, dx[yz], c[2 * yz]);
    }
    let jx = lerp(lerp(dx[0], dx[1], fy), lerp(dx[2], dx[3], fy), fz);
    let dy = [_mm512_sub_ps(ex[1], ex[0]), _mm512_sub_ps(ex[3], ex[2])];
    let jy = lerp(dy[0], dy[1], fz);
    let g0 = _mm512_fmadd_ps(fy, dy[0], ex[0]);
    let g1 = _mm512_fmadd_ps(fy, dy[1], ex[2]);
    [jx, jy, _mm512_sub_ps(g1, g0)]
}

/// # Safety
/// AVX-512F is available; the lengths [`forward_level`] checks hold.
#[target_feature(enable = "avx512f")]
unsafe fn forward_level_avx512<const JAC: bool>(
    level: &Level,
    lt: &[[f32; 2]],
    u: *const f32,
    n: usize,
    out: &Out,
) {
    let s = _mm512_set1_ps(level.scale);
    // SAFETY (every `block` call): this function runs with AVX-512F; `u`
    // holds `3 n` floats and `i < n`.
    let mut next = unsafe { block(level, u, n, 0, lt) };
    let mut i = 0;
    while i < n {
        let c = next;
        if i + LANES < n {
            next = unsafe { block(level, u, n, i + LANES, lt) };
        }
        let m = lane_mask(n, i);
        let fr = &c.frac;
        let w = corner_weights(&axis_weights(fr));
        let (mut a0, mut a1) = (_mm512_setzero_ps(), _mm512_setzero_ps());
        let mut feats = [[_mm512_setzero_ps(); 8]; 2];
        for k in 0..8 {
            let w = w[k];
            // SAFETY: `corners` keeps every index below `level.size <= lt.len()`.
            let [f0, f1] = unsafe { gather_pairs16(lt, c.idx[k]) };
            a0 = _mm512_fmadd_ps(w, f0, a0);
            a1 = _mm512_fmadd_ps(w, f1, a1);
            feats[0][k] = f0;
            feats[1][k] = f1;
        }
        // SAFETY (the stores): lanes `i..min(n, i + 16)` of rows of `n`, the
        // mask writes no other.
        unsafe {
            _mm512_mask_storeu_ps(out.o0.add(i), m, a0);
            _mm512_mask_storeu_ps(out.o1.add(i), m, a1);
        }
        if JAC {
            for (f, feat) in feats.iter().enumerate() {
                let j = trilinear_jacobian(feat, fr);
                for (d, jd) in j.iter().enumerate() {
                    // SAFETY: lanes `i..min(n, i + 16)` of row `3 f + d < 6`
                    // of `jac` (`6 n`); the mask writes no other.
                    unsafe {
                        _mm512_mask_storeu_ps(
                            out.jac.add((3 * f + d) * n + i),
                            m,
                            _mm512_mul_ps(*jd, s),
                        );
                    }
                }
            }
        }
        i += LANES;
    }
}

/// Where one level's gradients go (lengths checked by [`backward_level`]).
struct Grads<'g> {
    /// The level's part of the table gradient, when asked for.
    table: Option<&'g mut [[f32; 2]]>,
    /// `3 n` input gradients (added to), when asked for.
    du: Option<*mut f32>,
}

/// [`super::HashGrid::backward`] at one `level` (its entries `lt`): adds
/// `w_c d_out` into the entries of `table_grad` (the level's part) the points'
/// corners name, in the 8-lane form's order (8 points at a time, corner by
/// corner), and `J^T d_out` times the level scale into `d_u` (`3 n`).
/// `d0`, `d1`: the output gradients of the level's two features (`n` each).
/// `false`, with nothing written, when this processor lacks AVX-512F or a
/// length does not fit (then the 8-lane form runs, with its own checks).
#[allow(clippy::too_many_arguments)]
pub(super) fn backward_level(
    level: &Level,
    lt: &[[f32; 2]],
    u: &[f32],
    n: usize,
    d0: &[f32],
    d1: &[f32],
    table_grad: Option<&mut [[f32; 2]]>,
    d_u: Option<&mut [f32]>,
) -> bool {
    let Some(u_len) = level_and_points_fit(level, lt, u, n) else {
        return false;
    };
    let size = level.size as usize;
    if d0.len() < n
        || d1.len() < n
        || table_grad.as_deref().is_some_and(|g| g.len() < size)
        || d_u.as_deref().is_some_and(|g| g.len() < u_len)
    {
        return false;
    }
    if detected() != Isa::Avx512 {
        return false;
    }
    let mut grads = Grads {
        table: table_grad,
        du: d_u.map(<[f32]>::as_mut_ptr),
    };
    // SAFETY: `detected` found AVX-512F with its register state enabled by the
    // operating system; `u` holds `3 n` floats, `d0` and `d1` `n`, `d_u` `3 n`
    // (checked above); every index gathered is below `level.size <= lt.len()`
    // (`corners` keeps them there), and the table gradient is written through
    // checked indices.
    unsafe {
        backward_level_avx512(
            level,
            lt,
            u.as_ptr(),
            n,
            d0.as_ptr(),
            d1.as_ptr(),
            &mut grads,
        )
    };
    true
}

/// # Safety
/// AVX-512F is available; the lengths [`backward_level`] checks hold.
#[target_feature(enable = "avx512f")]
unsafe fn backward_level_avx512(
    level: &Level,
    lt: &[[f32; 2]],
    u: *const f32,
    n: usize,
    d0: *const f32,
    d1: *const f32,
    grads: &mut Grads<'_>,
) {
    let s = _mm512_set1_ps(level.scale);
    // Output lanes 0-7 and 8-15 of (a0, a1), as entry pairs in lane order.
    let pairs_lo = _mm512_setr_epi32(0, 16, 1, 17, 2, 18, 3, 19, 4, 20, 5, 21, 6, 22, 7, 23);
    let pairs_hi = _mm512_setr_epi32(8, 24, 9, 25, 10, 26, 11, 27, 12, 28, 13, 29, 14, 30, 15, 31);
    // SAFETY (every `block` call): this function runs with AVX-512F; `u`
    // holds `3 n` floats and `i < n`. The prefetched entries are the
    // scatter's when there is one, else the gather's (as the 8-lane form).
    let mut next = unsafe { block(level, u, n, 0, grads.table.as_deref().unwrap_or(lt)) };
    let mut i = 0;
    while i < n {
        let c = next;
        if i + LANES < n {
            let touched = grads.table.as_deref().unwrap_or(lt);
            next = unsafe { block(level, u, n, i + LANES, touched) };
        }
        let m = lane_mask(n, i);
        let lanes = (n - i).min(LANES);
        // SAFETY: lanes `i..i + lanes` of `d0` and `d1` (`n` each); the masked
        // loads read no other.
        let (g0, g1) = unsafe {
            (
                _mm512_maskz_loadu_ps(m, d0.add(i)),
                _mm512_maskz_loadu_ps(m, d1.add(i)),
            )
        };
        let [wx, wy, wz] = axis_weights(&c.frac);
        let w = corner_weights(&[wx, wy, wz]);
        if let Some(lg) = grads.table.as_deref_mut() {
            let mut pairs = [[[0.0f32; 2]; LANES]; 8];
            let mut idx = [[0u32; LANES]; 8];
            for k in 0..8 {
                let a0 = _mm512_mul_ps(w[k], g0);
                let a1 = _mm512_mul_ps(w[k], g1);
                // SAFETY: `pairs[k]` is 32 floats (two vectors) and `idx[k]`
                // 16 integers (one), stored unaligned.
                unsafe {
                    let p = pairs[k].as_mut_ptr().cast::<f32>();
                    _mm512_storeu_ps(p, _mm512_permutex2var_ps(a0, pairs_lo, a1));
                    _mm512_storeu_ps(p.add(LANES), _mm512_permutex2var_ps(a0, pairs_hi, a1));
                    _mm512_storeu_si512(idx[k].as_mut_ptr().cast(), c.idx[k]);
                }
            }
            // The 8-lane form's order: its first block of 8 points corner by
            // corner, then its second, so that every entry's sum is the same.
            for half in 0..2 {
                let (lo, hi) = (half * 8, (half * 8 + 8).min(lanes));
                for k in 0..8 {
                    if let (Some(ik), Some(pk)) = (idx[k].get(lo..hi), pairs[k].get(lo..hi)) {
                        scatter_add_pairs(lg, ik, pk);
                    }
                }
            }
        }
        if let Some(du) = grads.du {
            let mut acc = [_mm512_setzero_ps(); 3];
            for k in 0..8 {
                // dL/dfrac_d = sum_c (d w_c / d frac_d) (g . feat_c).
                // SAFETY: `corners` keeps every index below `level.size <= lt.len()`.
                let [f0, f1] = unsafe { gather_pairs16(lt, c.idx[k]) };
                let dot = _mm512_fmadd_ps(g0, f0, _mm512_mul_ps(g1, f1));
                let neg = flip_sign(dot);
                let (bx, by, bz) = (k & 1, (k >> 1) & 1, (k >> 2) & 1);
                let sx = if bx == 1 { dot } else { neg };
                let sy = if by == 1 { dot } else { neg };
                let sz = if bz == 1 { dot } else { neg };
                acc[0] = _mm512_fmadd_ps(_mm512_mul_ps(wy[by], wz[bz]), sx, acc[0]);
                acc[1] = _mm512_fmadd_ps(_mm512_mul_ps(wx[bx], wz[bz]), sy, acc[1]);
                acc[2] = _mm512_fmadd_ps(_mm512_mul_ps(wx[bx], wy[by]), sz, acc[2]);
            }
            for (d, a) in acc.iter().enumerate() {
                // SAFETY: lanes `i..i + lanes` of row `d < 3` of `d_u`
                // (`3 n`); the masked load and store touch no other.
                unsafe {
                    let dst = du.add(d * n + i);
                    let prev = _mm512_maskz_loadu_ps(m, dst);
                    _mm512_mask_storeu_ps(dst, m, _mm512_fmadd_ps(*a, s, prev));
                }
            }
        }
        i += LANES;
    }
}
