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

/// Bins per axis of [`OneBlobInput`]'s block.
pub const ONEBLOB_BINS: usize = 16;

/// The sparse first-layer kernels' test input: a one-blob block of
/// [`ONEBLOB_BINS`] bins per axis in rows `before..before + 3 * bins`
/// (encoded from `u`) and, in rows `0..code_dim`, code `ids[i]` of the
/// 128-code book `codes` for point `i`; the other rows of `x` as given.
pub struct OneBlobInput {
    pub x: Vec<f32>,
    pub starts: Vec<u8>,
    pub codes: Vec<f32>,
    pub ids: Vec<u32>,
    pub before: usize,
    pub code_dim: usize,
    pub window: usize,
}

impl OneBlobInput {
    /// `x` is the whole `in_dim x n` input, `codes` `128 x code_dim`.
    pub fn new(
        u: &[f32],
        n: usize,
        mut x: Vec<f32>,
        before: usize,
        codes: Vec<f32>,
        code_dim: usize,
    ) -> Self {
        let ob = qqslam_core::encoding::OneBlob::new(ONEBLOB_BINS as u32).unwrap();
        let block = before * n..(before + 3 * ONEBLOB_BINS) * n;
        ob.forward(u, n, &mut x[block]).unwrap();
        let mut starts = vec![0u8; 3 * n];
        ob.windows(u, n, &mut starts).unwrap();
        let ids: Vec<u32> = (0..n).map(|i| ((i * 37 + 5) % 128) as u32).collect();
        for f in 0..code_dim {
            for i in 0..n {
                x[f * n + i] = codes[ids[i] as usize * code_dim + f];
            }
        }
        Self {
            x,
            starts,
            codes,
            ids,
            before,
            code_dim,
            window: ob.window(),
        }
    }

    /// The block as the sparse kernels take it.
    pub fn rows(&self) -> qqslam_core::nn::kernels::sparse::SparseRows<'_> {
        use qqslam_core::nn::kernels::sparse::{CodeRows, SparseRows};
        SparseRows {
            start: self.before,
            bins: ONEBLOB_BINS,
            window: self.window,
            starts: &self.starts,
            codes: (self.code_dim > 0).then_some(CodeRows {
                dim: self.code_dim,
                codes: &self.codes,
                ids: &self.ids,
            }),
        }
    }
}
