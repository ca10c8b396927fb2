//! The nearest-code search of [`super::search`] on 32 points at a time in
//! 16-lane AVX-512F vectors. Each point sees the same operations in the same
//! order (`||e_b||^2`, then one fused multiply-add per feature, codes in id
//! order, strictly-lower wins), so ids equal the 8-lane search's bit for bit.
#![allow(unsafe_code)]

use super::MAX_CODE_DIM;
use core::arch::x86_64::{
    __m512, _mm512_cmp_ps_mask, _mm512_fmadd_ps, _mm512_loadu_ps, _mm512_mask_blend_ps,
    _mm512_set1_ps, _mm512_setzero_ps, _mm512_storeu_ps, _CMP_LT_OQ,
};

/// Points per call.
pub(super) const POINTS: usize = 32;

/// Ids (exact floats) of the nearest codes of the 32 points from `i` of the
/// feature-major `g` (`dim * n`), or `None` if `g` is shorter than that.
/// Only for [`crate::isa::Isa::Avx512`] (see [`crate::isa::active`]).
pub(super) fn search(
    codes: &[f32],
    sq: &[f32],
    dim: usize,
    g: &[f32],
    n: usize,
    i: usize,
) -> Option<[f32; POINTS]> {
    let dim = dim.clamp(1, MAX_CODE_DIM);
    let mut gv = [[0.0f32; POINTS]; MAX_CODE_DIM];
    for (f, row) in gv.iter_mut().enumerate().take(dim) {
        let start = f.checked_mul(n)?.checked_add(i)?;
        let src = g.get(start..start.checked_add(POINTS)?)?;
        for (d, &x) in row.iter_mut().zip(src) {
            *d = -2.0 * x;
        }
    }
    if crate::isa::detected() != crate::isa::Isa::Avx512 {
        return None;
    }
    // SAFETY: `detected` found AVX-512F on this processor with its register
    // state enabled by the operating system (CPUID and XGETBV).
    Some(unsafe { search_avx512(codes, sq, dim, &gv) })
}

#[target_feature(enable = "avx512f")]
unsafe fn search_avx512(
    codes: &[f32],
    sq: &[f32],
    dim: usize,
    gv: &[[f32; POINTS]; MAX_CODE_DIM],
) -> [f32; POINTS] {
    const K: usize = 8;
    let dim = dim.clamp(1, MAX_CODE_DIM);
    let mut best: [__m512; 2] = [_mm512_set1_ps(f32::INFINITY); 2];
    let mut best_id: [__m512; 2] = [_mm512_setzero_ps(); 2];
    let (mut blocks, mut sqs) = (codes.chunks_exact(K * dim), sq.chunks_exact(K));
    let mut b = 0;
    for (blk, sqk) in (&mut blocks).zip(&mut sqs) {
        let c: [&[f32]; K] = core::array::from_fn(|k| &blk[k * dim..(k + 1) * dim]);
        let mut acc = [[_mm512_setzero_ps(); K]; 2];
        for row in acc.iter_mut() {
            for (a, &s) in row.iter_mut().zip(sqk) {
                *a = _mm512_set1_ps(s);
            }
        }
        for f in 0..dim {
            let g = [load(&gv[f], Half::Low), load(&gv[f], Half::High)];
            for k in 0..K {
                let ck = _mm512_set1_ps(c[k][f]);
                for grp in 0..2 {
                    acc[grp][k] = _mm512_fmadd_ps(g[grp], ck, acc[grp][k]);
                }
            }
        }
        for grp in 0..2 {
            for k in 0..K {
                let a = acc[grp][k];
                let better = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, best[grp]);
                best[grp] = _mm512_mask_blend_ps(better, best[grp], a);
                let id = _mm512_set1_ps((b + k) as f32);
                best_id[grp] = _mm512_mask_blend_ps(better, best_id[grp], id);
            }
        }
        b += K;
    }
    for (c, &s) in blocks.remainder().chunks_exact(dim).zip(sqs.remainder()) {
        for (grp, half) in [Half::Low, Half::High].into_iter().enumerate() {
            let mut a = _mm512_set1_ps(s);
            for (row, &cf) in gv.iter().zip(c) {
                a = _mm512_fmadd_ps(load(row, half), _mm512_set1_ps(cf), a);
            }
            let better = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(a, best[grp]);
            best[grp] = _mm512_mask_blend_ps(better, best[grp], a);
            best_id[grp] = _mm512_mask_blend_ps(better, best_id[grp], _mm512_set1_ps(b as f32));
        }
        b += 1;
    }
    let mut out = [0.0f32; POINTS];
    for (grp, id) in best_id.iter().enumerate() {
        let mut half = [0.0f32; 16];
        // SAFETY: `half` is 16 floats.
        unsafe { _mm512_storeu_ps(half.as_mut_ptr(), *id) };
        out[16 * grp..16 * grp + 16].copy_from_slice(&half);
    }
    out
}

/// Which 16 of a row's 32 points.
#[derive(Clone, Copy)]
enum Half {
    Low,
    High,
}

#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn load(row: &[f32; POINTS], half: Half) -> __m512 {
    let at = match half {
        Half::Low => 0,
        Half::High => 16,
    };
    // SAFETY: 16 floats from offset 0 or 16 of a 32-float array stay inside it.
    unsafe { _mm512_loadu_ps(row.as_ptr().add(at)) }
}
