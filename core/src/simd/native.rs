//! The instruction-set specific forms of the helpers in [`super`], each
//! compiled only for the targets that have its instructions ([`super::scalar`]
//! holds the portable form of each).

/// `wide`'s `mul_add` is one fused instruction on these targets.
#[cfg(any(
    all(
        any(target_arch = "x86", target_arch = "x86_64"),
        target_feature = "fma"
    ),
    all(target_arch = "aarch64", target_feature = "neon")
))]
#[inline(always)]
pub(super) fn fused_mul_add(a: wide::f32x8, b: wide::f32x8, c: wide::f32x8) -> wide::f32x8 {
    a.mul_add(b, c)
}

/// With AVX each entry is one 64-bit load and two shuffles split the floats
/// (half the loads and shuffles of assembling 16 floats one by one); the
/// values and lane order are those of [`super::scalar::gather_pairs`].
#[cfg(all(target_arch = "x86_64", target_feature = "avx"))]
#[inline(always)]
pub(super) fn gather_pairs(lt: &[[f32; 2]], idx: &[u32; 8]) -> [wide::f32x8; 2] {
    use safe_arch::{cast_to_m256_from_m256d, set_m256d, shuffle_m256};
    let entry = |j: usize| f64::from_bits(bytemuck::cast(lt[idx[j] as usize]));
    // 128-bit halves hold entries (0, 1 | 4, 5) and (2, 3 | 6, 7), so the
    // in-half shuffles below leave every float in lane order.
    let a = cast_to_m256_from_m256d(set_m256d(entry(5), entry(4), entry(1), entry(0)));
    let b = cast_to_m256_from_m256d(set_m256d(entry(7), entry(6), entry(3), entry(2)));
    [
        bytemuck::cast(shuffle_m256::<0b10_00_10_00>(a, b).0),
        bytemuck::cast(shuffle_m256::<0b11_01_11_01>(a, b).0),
    ]
}

/// The SSE prefetch into all cache levels.
#[cfg(all(target_arch = "x86_64", target_feature = "sse"))]
#[inline(always)]
#[allow(unsafe_code)]
pub(super) fn prefetch<T>(p: *const T) {
    // SAFETY: `_mm_prefetch` is a hint: it does not fault on any address and
    // reads nothing into the program.
    unsafe {
        use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p.cast::<i8>());
    }
}
