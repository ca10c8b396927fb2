//! The 8-lane (`wide::f32x8`) helpers the kernels share: loads and stores
//! between slices and vectors, the two-float table gather, the fused
//! multiply-add and the prefetch hint. Each helper with an instruction-set
//! specific form has it in [`native`] and the portable form in [`scalar`]
//! beside it; the unit tests hold the two to the same bits.
//!
//! Two kinds of loads and stores: [`load`] and [`store`] take a slice of at
//! most 8 floats and never panic (a shorter slice is zero-padded or partly
//! written), for kernels that cut their blocks with checked slices;
//! [`load_at`], [`store_at`], [`load_part`] and [`store_part`] index a longer
//! slice like a slice index does, for the dense layer kernels whose lengths
//! are checked at their entry (docs/PANICS.md).
//!
//! Nothing here depends on another module of the crate but [`crate::math`].

use wide::f32x8;

mod native;
mod scalar;

/// Floats per vector.
pub(crate) const LANES: usize = 8;

/// Loads up to 8 floats, zero-padding.
#[inline(always)]
pub(crate) fn load(s: &[f32]) -> f32x8 {
    if let Ok(a) = <[f32; LANES]>::try_from(s) {
        return f32x8::new(a);
    }
    let mut a = [0.0f32; LANES];
    for (d, &x) in a.iter_mut().zip(s) {
        *d = x;
    }
    f32x8::new(a)
}

/// Stores the first `s.len()` (at most 8) lanes.
#[inline(always)]
pub(crate) fn store(s: &mut [f32], v: f32x8) {
    if let Ok(d) = <&mut [f32; LANES]>::try_from(&mut *s) {
        *d = v.to_array();
        return;
    }
    for (d, &x) in s.iter_mut().zip(v.as_array()) {
        *d = x;
    }
}

/// The 8 floats of `s` from `at`.
#[inline(always)]
pub(crate) fn load_at(s: &[f32], at: usize) -> f32x8 {
    // The slice bound is checked once; the array conversion then cannot fail.
    let a: [f32; LANES] = s[at..at + LANES].try_into().unwrap_or([0.0; LANES]);
    f32x8::new(a)
}

/// `v` to the 8 floats of `s` from `at`.
#[inline(always)]
pub(crate) fn store_at(s: &mut [f32], at: usize, v: f32x8) {
    s[at..at + LANES].copy_from_slice(v.as_array());
}

/// `lanes <= 8` floats from `at`, zero-padded (the ragged end of a batch).
#[inline(always)]
pub(crate) fn load_part(s: &[f32], at: usize, lanes: usize) -> f32x8 {
    let mut a = [0.0f32; LANES];
    a[..lanes].copy_from_slice(&s[at..at + lanes]);
    f32x8::new(a)
}

/// The first `lanes <= 8` lanes of `v` to `at`.
#[inline(always)]
pub(crate) fn store_part(s: &mut [f32], at: usize, lanes: usize, v: f32x8) {
    s[at..at + lanes].copy_from_slice(&v.as_array()[..lanes]);
}

/// `s` as whole 8-float vectors (a ragged end is left out): a run of them is
/// then one checked slice instead of one checked load per vector.
#[inline(always)]
pub(crate) fn vectors(s: &[f32]) -> &[[f32; LANES]] {
    let whole = s.len() - s.len() % LANES;
    bytemuck::try_cast_slice(&s[..whole]).unwrap_or(&[])
}

/// [`vectors`] of a mutable slice, with the ragged end (`len % 8` floats).
#[inline(always)]
pub(crate) fn vectors_mut(s: &mut [f32]) -> (&mut [[f32; LANES]], &mut [f32]) {
    // `len - len % 8 <= len`: the split cannot fail (LLVM folds the check).
    let (whole, tail) = s.split_at_mut(s.len() - s.len() % LANES);
    (bytemuck::try_cast_slice_mut(whole).unwrap_or(&mut []), tail)
}

/// `a * b + c` with one rounding in every lane, as [`crate::math::fma`]: the
/// hash grid position decides the cell, and a second rounding moves points
/// across cell boundaries at the fine levels. `wide` fuses only where the
/// target has the instruction (x86 FMA, AArch64 NEON); elsewhere each lane
/// goes through the scalar fused operation.
#[inline(always)]
pub(crate) fn fused_mul_add(a: f32x8, b: f32x8, c: f32x8) -> f32x8 {
    #[cfg(any(
        all(
            any(target_arch = "x86", target_arch = "x86_64"),
            target_feature = "fma"
        ),
        all(target_arch = "aarch64", target_feature = "neon")
    ))]
    {
        native::fused_mul_add(a, b, c)
    }
    #[cfg(not(any(
        all(
            any(target_arch = "x86", target_arch = "x86_64"),
            target_feature = "fma"
        ),
        all(target_arch = "aarch64", target_feature = "neon")
    )))]
    {
        scalar::fused_mul_add(a, b, c)
    }
}

/// Both floats of the 8 entries `lt[idx[j]]`, as one vector per float (the
/// two features of 8 hash grid corners). Panics past the end of `lt`, as
/// `lt[i]` does.
#[inline(always)]
pub(crate) fn gather_pairs(lt: &[[f32; 2]], idx: &[u32; 8]) -> [f32x8; 2] {
    #[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
    {
        native::gather_pairs(lt, idx)
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx")))]
    {
        scalar::gather_pairs(lt, idx)
    }
}

/// Asks the CPU to bring the cache line holding element `i` of `s` closer (a
/// hint: no effect on any result, and a no-op where the target has no prefetch
/// instruction). No bounds check: an index past the end only names an address,
/// which a prefetch may (it never faults).
#[inline(always)]
pub(crate) fn prefetch_at<T>(s: &[T], i: usize) {
    let p = s.as_ptr().wrapping_add(i);
    #[cfg(all(target_arch = "x86_64", target_feature = "sse"))]
    native::prefetch(p);
    #[cfg(not(all(target_arch = "x86_64", target_feature = "sse")))]
    scalar::prefetch(p);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    fn bits(v: f32x8) -> [u32; 8] {
        v.to_array().map(f32::to_bits)
    }

    /// 20 floats with a NaN, infinities, signed zeros and subnormals among them.
    fn data(rng: &mut SplitMix64) -> [f32; 20] {
        let mut s: [f32; 20] = core::array::from_fn(|_| rng.uniform(-3.0, 3.0));
        s[3] = f32::NAN;
        s[5] = -0.0;
        s[7] = f32::INFINITY;
        s[11] = f32::NEG_INFINITY;
        s[13] = 1e-45;
        s
    }

    #[test]
    fn slice_loads_and_stores_match_a_lane_loop() {
        let mut rng = SplitMix64::new(3);
        let s = data(&mut rng);
        for at in 0..=12 {
            for lanes in 0..=8 {
                let want: [f32; 8] =
                    core::array::from_fn(|j| if j < lanes { s[at + j] } else { 0.0 });
                let want = f32x8::new(want);
                let part = &s[at..at + lanes];
                assert_eq!(bits(load(part)), bits(want), "load {at} {lanes}");
                assert_eq!(bits(load_part(&s, at, lanes)), bits(want), "load_part");
                if lanes == 8 {
                    assert_eq!(bits(load_at(&s, at)), bits(want), "load_at");
                }
                let v = f32x8::new(core::array::from_fn(|_| rng.uniform(-1.0, 1.0)));
                let mut reference = s;
                for (j, &x) in v.as_array()[..lanes].iter().enumerate() {
                    reference[at + j] = x;
                }
                let mut a = s;
                store(&mut a[at..at + lanes], v);
                let mut b = s;
                store_part(&mut b, at, lanes, v);
                for (k, (&x, &y)) in a.iter().zip(&b).enumerate() {
                    assert_eq!(x.to_bits(), reference[k].to_bits(), "store {at} {lanes}");
                    assert_eq!(y.to_bits(), reference[k].to_bits(), "store_part");
                }
                if lanes == 8 {
                    let mut c = s;
                    store_at(&mut c, at, v);
                    assert_eq!(c.map(f32::to_bits), reference.map(f32::to_bits), "store_at");
                }
            }
        }
        // Longer than 8: the first 8 lanes.
        assert_eq!(bits(load(&s)), bits(load_at(&s, 0)));
    }

    #[test]
    fn vector_views_hold_the_whole_vectors_and_the_ragged_end() {
        let mut rng = SplitMix64::new(4);
        let mut s = data(&mut rng);
        let v = vectors(&s[..19]);
        assert_eq!(v.len(), 2);
        for (k, c) in v.iter().enumerate() {
            assert_eq!(c.map(f32::to_bits), bits(load_at(&s, 8 * k)));
        }
        let copy = s;
        let (whole, tail) = vectors_mut(&mut s[..19]);
        assert_eq!((whole.len(), tail.len()), (2, 3));
        assert_eq!(tail[2].to_bits(), copy[18].to_bits());
        whole[1][0] = 9.0;
        assert_eq!(s[8], 9.0);
        assert!(vectors(&s[..7]).is_empty());
    }

    #[test]
    fn fused_mul_add_rounds_once_as_the_scalar_form() {
        let mut rng = SplitMix64::new(5);
        for _ in 0..2000 {
            let [a, b, c] = [0; 3].map(|_| {
                f32x8::new(core::array::from_fn(|_| {
                    rng.uniform(-1.0, 1.0) * f32::from_bits(0x3f80_0000 ^ (rng.below(64) << 23))
                }))
            });
            assert_eq!(
                bits(fused_mul_add(a, b, c)),
                bits(scalar::fused_mul_add(a, b, c))
            );
        }
        // A product whose exact sum differs from the doubly rounded one.
        let a = f32x8::splat(1.0 + f32::EPSILON);
        let c = f32x8::splat(-1.0 - 2.0 * f32::EPSILON);
        let want = crate::math::fma(
            1.0 + f32::EPSILON,
            1.0 + f32::EPSILON,
            -1.0 - 2.0 * f32::EPSILON,
        );
        assert_ne!(want, 0.0);
        assert_eq!(
            fused_mul_add(a, a, c).to_array()[0].to_bits(),
            want.to_bits()
        );
    }

    #[test]
    fn pair_gather_returns_each_lanes_floats_in_lane_order() {
        let mut rng = SplitMix64::new(7);
        let lt: [[f32; 2]; 97] = core::array::from_fn(|_| [rng.next_f32(), -rng.next_f32()]);
        for _ in 0..200 {
            let idx: [u32; 8] = core::array::from_fn(|_| rng.below(97));
            let [f0, f1] = gather_pairs(&lt, &idx);
            let [s0, s1] = scalar::gather_pairs(&lt, &idx);
            let want0: [f32; 8] = core::array::from_fn(|j| lt[idx[j] as usize][0]);
            let want1: [f32; 8] = core::array::from_fn(|j| lt[idx[j] as usize][1]);
            assert_eq!(f0.to_array(), want0);
            assert_eq!(f1.to_array(), want1);
            assert_eq!((bits(s0), bits(s1)), (bits(f0), bits(f1)));
        }
    }

    #[test]
    fn prefetch_past_the_end_does_not_fault() {
        let s = [1.0f32; 4];
        prefetch_at(&s, 3);
        prefetch_at(&s, 1 << 20);
        prefetch_at(&s[..0], 0);
        scalar::prefetch(s.as_ptr());
        assert_eq!(s, [1.0; 4]);
    }
}
