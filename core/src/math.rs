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

/// Largest integer value not greater than `x`: the same bits as `libm::floorf`
/// for every input, by truncation (libm's is a function call per value, and the
/// TSDF and one-blob lookups floor three coordinates per sample).
#[inline]
#[must_use]
pub fn floor(x: f32) -> f32 {
    // From 2^23 on (and for NaN and infinities) every f32 is already integral.
    let small = libm::fabsf(x) < 8_388_608.0;
    if !small {
        return x;
    }
    let t = x as i32 as f32;
    let r = if t > x { t - 1.0 } else { t };
    // Truncation loses the sign of -0.0 (and of no other input whose floor is 0).
    if r == 0.0 {
        libm::copysignf(0.0, x)
    } else {
        r
    }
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

#[cfg(test)]
mod tests {
    fn same(v: f32) {
        assert_eq!(super::floor(v).to_bits(), libm::floorf(v).to_bits(), "{v}");
    }

    #[test]
    fn floor_matches_libm_bit_for_bit() {
        for v in [
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.0,
            -1.0,
            0.999_999_94,
            -0.999_999_94,
            8_388_607.5,
            -8_388_607.5,
            8_388_608.0,
            -8_388_609.0,
            3.0e9,
            -3.0e9,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            -f32::MIN_POSITIVE,
            1e-45,
            -1e-45,
            f32::INFINITY,
            f32::NEG_INFINITY,
        ] {
            same(v);
        }
        // A sweep over many magnitudes and fractions, both signs.
        let mut x = 1e-7f32;
        while x < 1e10 {
            for v in [x, -x, x + 0.25, -x - 0.25, x - 0.5, 0.5 - x] {
                same(v);
            }
            x *= 1.013;
        }
        assert!(super::floor(f32::NAN).is_nan());
    }
}
