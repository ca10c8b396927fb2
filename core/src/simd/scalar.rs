//! The portable forms of the helpers in [`super`]: what runs where the target
//! lacks the instructions of [`super::native`], and the reference the unit
//! tests compare the native forms against (so compiled for the tests too).

/// Lane by lane through the scalar fused operation.
#[cfg(any(
    test,
    not(any(
        all(
            any(target_arch = "x86", target_arch = "x86_64"),
            target_feature = "fma"
        ),
        all(target_arch = "aarch64", target_feature = "neon")
    ))
))]
#[inline(always)]
pub(super) fn fused_mul_add(a: wide::f32x8, b: wide::f32x8, c: wide::f32x8) -> wide::f32x8 {
    let (a, b, c) = (a.to_array(), b.to_array(), c.to_array());
    wide::f32x8::new(core::array::from_fn(|i| crate::math::fma(a[i], b[i], c[i])))
}

/// Entry by entry.
#[cfg(any(test, not(all(target_arch = "x86_64", target_feature = "avx"))))]
#[inline(always)]
pub(super) fn gather_pairs(lt: &[[f32; 2]], idx: &[u32; 8]) -> [wide::f32x8; 2] {
    let (mut f0, mut f1) = ([0.0f32; 8], [0.0f32; 8]);
    for j in 0..8 {
        let [x0, x1] = lt[idx[j] as usize];
        f0[j] = x0;
        f1[j] = x1;
    }
    [wide::f32x8::new(f0), wide::f32x8::new(f1)]
}

/// No prefetch instruction: nothing to do.
#[cfg(any(test, not(all(target_arch = "x86_64", target_feature = "sse"))))]
#[inline(always)]
pub(super) fn prefetch<T>(p: *const T) {
    let _ = p;
}
