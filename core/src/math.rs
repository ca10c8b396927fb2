//! The one place that picks the floating-point backend: the core is `no_std`, so
//! transcendental functions come from `libm` (as glam does with its `libm` feature).
#![allow(dead_code)]

/// e^x.
#[inline]
#[must_use]
pub fn exp(x: f32) -> f32 {
    libm::expf(x)
}

/// Natural logarithm.
#[inline]
#[must_use]
pub fn ln(x: f32) -> f32 {
    libm::logf(x)
}

/// Square root.
#[inline]
#[must_use]
pub fn sqrt(x: f32) -> f32 {
    libm::sqrtf(x)
}

/// Hyperbolic tangent.
#[inline]
#[must_use]
pub fn tanh(x: f32) -> f32 {
    libm::tanhf(x)
}

/// Largest integer value not greater than `x`.
#[inline]
#[must_use]
pub fn floor(x: f32) -> f32 {
    libm::floorf(x)
}

/// Smallest integer value not less than `x`.
#[inline]
#[must_use]
pub fn ceil(x: f32) -> f32 {
    libm::ceilf(x)
}

/// Nearest integer, ties away from zero.
#[inline]
#[must_use]
pub fn round(x: f32) -> f32 {
    libm::roundf(x)
}

/// Sine.
#[inline]
#[must_use]
pub fn sin(x: f32) -> f32 {
    libm::sinf(x)
}

/// Cosine.
#[inline]
#[must_use]
pub fn cos(x: f32) -> f32 {
    libm::cosf(x)
}

/// 2^x.
#[inline]
#[must_use]
pub fn exp2(x: f32) -> f32 {
    libm::exp2f(x)
}

/// Logistic sigmoid 1 / (1 + e^-x), stable for large |x|.
#[inline]
#[must_use]
pub fn sigmoid(x: f32) -> f32 {
    if x >= 0.0 {
        1.0 / (1.0 + exp(-x))
    } else {
        let e = exp(x);
        e / (1.0 + e)
    }
}

// --- Added for the encodings (issue 3). ---

/// Base-2 logarithm.
#[inline]
#[must_use]
pub fn log2(x: f32) -> f32 {
    libm::log2f(x)
}

/// Fused multiply-add `a * b + c` with one rounding (tiny-cuda-nn's `fmaf`).
#[inline]
#[must_use]
pub fn fma(a: f32, b: f32, c: f32) -> f32 {
    libm::fmaf(a, b, c)
}

/// e^x in double precision.
#[inline]
#[must_use]
pub fn exp_f64(x: f64) -> f64 {
    libm::exp(x)
}

/// Natural logarithm in double precision.
#[inline]
#[must_use]
pub fn ln_f64(x: f64) -> f64 {
    libm::log(x)
}

/// Asks the CPU to bring the cache line holding `v` closer (a hint: no effect on
/// any result, and a no-op where the target has no prefetch instruction).
#[inline(always)]
#[allow(unsafe_code)]
pub fn prefetch<T>(v: &T) {
    #[cfg(all(target_arch = "x86_64", target_feature = "sse"))]
    // SAFETY: `_mm_prefetch` only hints the cache; it never faults and reads
    // nothing into the program, and `v` is a valid reference anyway.
    unsafe {
        use core::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>((v as *const T).cast::<i8>());
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "sse")))]
    let _ = v;
}
