//! Helpers shared by the core's integration tests.
#![allow(dead_code)]

/// The core's SplitMix64 with the helpers tests use.
pub struct TestRng(qqslam_core::rng::SplitMix64);

impl TestRng {
    pub fn new(seed: u64) -> Self {
        Self(qqslam_core::rng::SplitMix64::new(seed))
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f32 {
        self.0.next_f32()
    }

    /// Uniform in [lo, hi).
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.uniform()
    }

    pub fn vec(&mut self, n: usize, lo: f32, hi: f32) -> Vec<f32> {
        (0..n).map(|_| self.range(lo, hi)).collect()
    }
}

/// A `Vec<u8>` big enough for `bytes`.
pub fn buffer(bytes: usize) -> Vec<u8> {
    vec![0u8; bytes]
}

/// max_i |a_i - b_i| / max(|a_i|, |b_i|, floor).
pub fn max_rel_err(a: &[f64], b: &[f64], floor: f64) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(y.abs()).max(floor))
        .fold(0.0, f64::max)
}
