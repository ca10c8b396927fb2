//! One-blob encoding (Müller et al. 2019) with tiny-cuda-nn's quartic kernel
//! (METHOD.md step 2): bin `k` of a coordinate `x` is
//! `C((k+1)/n - x) - C(k/n - x)` with `C(v) = F(v) + F(v - 1) + F(v + 1)`
//! (wrap-around) and `F(v) = clamp(15/16 w (1 - 2/3 w^2 + 1/5 w^4) + 1/2, 0, 1)`,
//! `w = v n`. `F' = 15/16 n (1 - w^2)^2` on `|w| < 1`, so the encoding is C^1
//! in `x`, which pose tracking needs.
//!
//! Layout: input `u` SoA `3 * n`; output `3 * bins` rows of `n`, row `d * bins + k`
//! is bin `k` of axis `d` (tiny-cuda-nn's order).
// Index loops over lanes/corners read better than zipped iterators in these kernels.
#![allow(clippy::needless_range_loop)]

use super::{batch_len, part, part_mut, EncodingError};
use crate::error::check_len;
use crate::simd::{load, store};
use wide::f32x8;

/// Largest supported bin count.
pub const MAX_BINS: usize = 64;

/// One-blob encoder of 3D coordinates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct OneBlob {
    bins: u32,
}

impl Default for OneBlob {
    fn default() -> Self {
        Self { bins: 16 }
    }
}

/// Quartic CDF of tiny-cuda-nn (`quartic_cdf(v, inv_radius = n)`), 8 lanes.
#[inline(always)]
fn cdf8(v: f32x8, n: f32x8) -> f32x8 {
    let w = v * n;
    let w2 = w * w;
    let poly = f32x8::splat(0.2).mul_add(w2 * w2, f32x8::splat(-2.0 / 3.0).mul_add(w2, f32x8::ONE));
    (f32x8::splat(15.0 / 16.0) * w)
        .mul_add(poly, f32x8::splat(0.5))
        .fast_max(f32x8::ZERO)
        .fast_min(f32x8::ONE)
}

/// Derivative of [`cdf8`] w.r.t. `v`.
#[inline(always)]
fn pdf8(v: f32x8, n: f32x8) -> f32x8 {
    let w = v * n;
    // (1 - w^2)^2 on |w| < 1, exactly 0 outside (the clamp of F).
    let t = (f32x8::ONE - w * w).fast_max(f32x8::ZERO);
    f32x8::splat(15.0 / 16.0) * n * t * t
}

/// Scalar quartic CDF (tiny-cuda-nn's formula, for references and tests).
#[must_use]
pub fn quartic_cdf(v: f32, n: f32) -> f32 {
    let w = v * n;
    let w2 = w * w;
    (15.0 / 16.0 * w * (1.0 - 2.0 / 3.0 * w2 + 0.2 * w2 * w2) + 0.5).clamp(0.0, 1.0)
}

/// The first bin of the window of coordinate `x` ([`OneBlob::windows`], `nb`
/// bins): `floor(x nb) - 2`, one more from the bin's middle on, mod `nb`.
#[inline]
fn window_start(x: f32, nb: i64) -> u8 {
    let t = x * nb as f32;
    let f = crate::math::floor(t);
    // Saturating cast: `f` of -inf (or below -2^63) casts to i64::MIN; far
    // outside [0, 1] every bin is 0 anyway (and a NaN compares false).
    wrap_window(f as i64, t - f >= 0.5, nb)
}

/// [`window_start`] from the floor `f` of `x nb` and whether `x nb` lies in
/// the upper half of its bin (saturating, so that any `f` is in range).
#[inline(always)]
fn wrap_window(f: i64, upper_half: bool, nb: i64) -> u8 {
    f.saturating_sub(2)
        .saturating_add(i64::from(upper_half))
        .rem_euclid(nb) as u8
}

/// `k / nb` for `k` in `0..=nb` (the bins' edges; past `nb`: 0).
#[inline(always)]
fn bin_edges(nb: usize) -> [f32; MAX_BINS + 1] {
    let mut edges = [0.0f32; MAX_BINS + 1];
    for (k, e) in edges.iter_mut().enumerate().take(nb.min(MAX_BINS) + 1) {
        *e = k as f32 / nb as f32;
    }
    edges
}

/// Edge `k` of [`bin_edges`] in every lane.
#[inline(always)]
fn edge(edges: &[f32; MAX_BINS + 1], k: usize) -> f32x8 {
    f32x8::splat(edges.get(k).copied().unwrap_or(1.0))
}

/// `sum_k g(k) (C'(k/n - x) - C'((k+1)/n - x))` over the `nb` bins, bin by
/// bin (`d bin_k / dx`, with `pdf` the density `C'`).
#[inline(always)]
fn pdf_chain(
    x: f32x8,
    nf: f32x8,
    edges: &[f32; MAX_BINS + 1],
    nb: usize,
    pdf: impl Fn(f32x8, f32x8) -> f32x8,
    g: impl Fn(usize) -> f32x8,
) -> f32x8 {
    let mut left = pdf(edge(edges, 0) - x, nf);
    let mut acc = f32x8::ZERO;
    for k in 0..nb {
        let right = pdf(edge(edges, k + 1) - x, nf);
        acc = g(k).mul_add(left - right, acc);
        left = right;
    }
    acc
}

impl OneBlob {
    /// An encoder with `bins` bins per axis (`1..=MAX_BINS`; METHOD.md: 16).
    pub fn new(bins: u32) -> Result<Self, EncodingError> {
        if bins == 0 || bins as usize > MAX_BINS {
            return Err(EncodingError::BadResolution);
        }
        Ok(Self { bins })
    }

    /// Bins per axis.
    #[inline]
    #[must_use]
    pub fn bins(&self) -> u32 {
        self.bins
    }

    /// Output rows (`3 * bins`).
    #[inline]
    #[must_use]
    pub fn dim(&self) -> usize {
        3 * self.bins as usize
    }

    /// Width of the per-axis windows of [`Self::windows`] (`min(4, bins)`).
    #[inline]
    #[must_use]
    pub fn window(&self) -> usize {
        (self.bins as usize).min(4)
    }

    /// First bin of each point's window per axis into `starts` (`3 * n`): bins
    /// `(start + j) % bins`, `j < window()`, hold every non-zero value and
    /// every non-zero derivative of that axis. A bin's kernel terms are
    /// non-zero only within one bin width of `t = x n` (mod `bins`, with the
    /// wrap-around), i.e. in bins `m - 1 ..= m + 1` for `m = floor(t)`. Rounding
    /// can leave a value of about 1e-8 in the next bin on the side `t` is
    /// close to (where a kernel boundary lies within rounding of `t`), so the
    /// window adds that bin: `m - 2 ..= m + 1` below the bin's middle,
    /// `m - 1 ..= m + 2` from it on. The bin on the far side is at least 1.5
    /// bin widths away, where the clamps give exact zeros.
    pub fn windows(&self, u: &[f32], n: usize, starts: &mut [u8]) -> Result<(), EncodingError> {
        let len = batch_len(3, n)?;
        check_len(u, len)?;
        check_len(starts, len)?;
        let nb = self.bins as i64;
        if self.window() >= self.bins as usize {
            starts.fill(0);
            return Ok(());
        }
        let nbf = f32x8::splat(nb as f32);
        let (mut xs, mut ss) = (u.chunks_exact(8), starts.chunks_exact_mut(8));
        for (x8, s8) in (&mut xs).zip(&mut ss) {
            let t = load(x8) * nbf;
            // Below 2^23 in magnitude (so no NaN either), `floor` here and
            // `math::floor` agree and the floor fits an i32.
            if !t.abs().simd_lt(f32x8::splat(8_388_608.0)).all() {
                for (s, &x) in s8.iter_mut().zip(x8) {
                    *s = window_start(x, nb);
                }
                continue;
            }
            let f = t.floor();
            let upper = (t - f).simd_ge(f32x8::splat(0.5)).to_bitmask();
            for (j, (s, fj)) in s8.iter_mut().zip(f.trunc_int().to_array()).enumerate() {
                *s = wrap_window(i64::from(fj), (upper >> j) & 1 == 1, nb);
            }
        }
        for (s, &x) in ss.into_remainder().iter_mut().zip(xs.remainder()) {
            *s = window_start(x, nb);
        }
        Ok(())
    }

    /// Whether every coordinate lies in `[2/n, 1 - 2/n]`, where the wrapped
    /// kernel terms `F(v - 1)` and `F(v + 1)` are exactly 0 and 1 (their
    /// arguments are at least two bin widths outside the kernel support).
    #[inline(always)]
    fn interior(&self, xs: &[f32]) -> bool {
        let m = 2.0 / self.bins as f32;
        xs.iter().all(|&x| x >= m && x <= 1.0 - m)
    }

    /// Encodes `u` (SoA `3 * n`) into `out` (`3 * bins * n`, row `d * bins + k`).
    pub fn forward(&self, u: &[f32], n: usize, out: &mut [f32]) -> Result<(), EncodingError> {
        check_len(u, batch_len(3, n)?)?;
        check_len(out, batch_len(self.dim(), n)?)?;
        let nb = self.bins as usize;
        let nf = f32x8::splat(nb as f32);
        let edges = bin_edges(nb);
        let mut i = 0;
        while i < n {
            let lanes = (n - i).min(8);
            for d in 0..3 {
                let xs = part(u, d * n + i, lanes)?;
                let x = load(xs);
                if self.interior(xs) {
                    // Wrap terms are exactly 0 and 1 here: same result, a third of the work.
                    let mut left = cdf8(edge(&edges, 0) - x, nf) + f32x8::ONE;
                    for k in 0..nb {
                        let right = cdf8(edge(&edges, k + 1) - x, nf) + f32x8::ONE;
                        let row = (d * nb + k) * n + i;
                        store(part_mut(out, row, lanes)?, right - left);
                        left = right;
                    }
                    continue;
                }
                let mut left = wrapped(edge(&edges, 0) - x, nf, cdf8);
                for k in 0..nb {
                    let right = wrapped(edge(&edges, k + 1) - x, nf, cdf8);
                    let row = (d * nb + k) * n + i;
                    store(part_mut(out, row, lanes)?, right - left);
                    left = right;
                }
            }
            i += lanes;
        }
        Ok(())
    }

    /// Accumulates `d_u += (d out / d u)^T d_out`; `d_out` has the layout of the output.
    pub fn backward(
        &self,
        u: &[f32],
        n: usize,
        d_out: &[f32],
        d_u: &mut [f32],
    ) -> Result<(), EncodingError> {
        let len = batch_len(3, n)?;
        check_len(u, len)?;
        check_len(d_out, batch_len(self.dim(), n)?)?;
        check_len(d_u, len)?;
        let nb = self.bins as usize;
        let nf = f32x8::splat(nb as f32);
        let edges = bin_edges(nb);
        let mut i = 0;
        while i < n {
            let lanes = (n - i).min(8);
            for d in 0..3 {
                let xs = part(u, d * n + i, lanes)?;
                let x = load(xs);
                let g = |k: usize| {
                    let row = (d * nb + k) * n + i;
                    // In bounds: `row + lanes <= 3 nb n`, the length checked above.
                    load(&d_out[row..row + lanes])
                };
                // Interior points: the wrapped densities are exactly 0.
                let acc = if self.interior(xs) {
                    pdf_chain(x, nf, &edges, nb, pdf8, g)
                } else {
                    pdf_chain(x, nf, &edges, nb, wrapped_pdf8, g)
                };
                let dst = part_mut(d_u, d * n + i, lanes)?;
                let prev = load(dst);
                store(dst, prev + acc);
            }
            i += lanes;
        }
        Ok(())
    }
}

#[inline(always)]
fn wrapped_pdf8(v: f32x8, n: f32x8) -> f32x8 {
    wrapped(v, n, pdf8)
}

#[inline(always)]
fn wrapped(v: f32x8, n: f32x8, f: fn(f32x8, f32x8) -> f32x8) -> f32x8 {
    f(v, n) + f(v - f32x8::ONE, n) + f(v + f32x8::ONE, n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference(x: f32, k: usize, nb: usize) -> f32 {
        let n = nb as f32;
        let c = |b: f32| {
            let d = b - x;
            quartic_cdf(d, n) + quartic_cdf(d - 1.0, n) + quartic_cdf(d + 1.0, n)
        };
        c((k + 1) as f32 / n) - c(k as f32 / n)
    }

    const ADVERSARIAL: usize = 21 * 8 + 33 + 3000;

    /// Coordinates where a kernel boundary lies within rounding of `x n`:
    /// bin edges and their f32 neighbours, bin middles, quantized coordinates
    /// `q / 12800` on bin edges, faces, a little outside [0, 1], and a spread.
    fn adversarial_coordinates() -> [f32; ADVERSARIAL] {
        let mut xs = [0.0f32; ADVERSARIAL];
        let mut at = 0;
        let mut push = |v: f32| {
            xs[at] = v;
            at += 1;
        };
        for k in -2..=18 {
            let e = k as f32 / 16.0;
            push(e);
            push(f32::from_bits(e.to_bits().wrapping_add(1)));
            push(f32::from_bits(e.to_bits().wrapping_sub(1)));
            push(e + 1e-7);
            push(e - 1e-7);
            push(e + 0.5 / 16.0);
            push(e + 0.4999 / 16.0);
            push(e + 0.5001 / 16.0);
        }
        for q in (0..=12_800u32).step_by(400) {
            push(q as f32 / 12_800.0);
        }
        let mut state = 0x1234_5678u32;
        for _ in 0..3000 {
            state = state.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
            push((state >> 8) as f32 / (1u32 << 24) as f32 * 1.4 - 0.2);
        }
        xs
    }

    #[test]
    fn every_value_and_derivative_outside_the_window_is_exactly_zero() {
        const N: usize = ADVERSARIAL;
        let ob = OneBlob::new(16).unwrap();
        let xs = adversarial_coordinates();
        // The same coordinates on all three axes.
        let mut u = [0.0f32; 3 * N];
        for d in 0..3 {
            u[d * N..(d + 1) * N].copy_from_slice(&xs);
        }
        let mut out = [0.0f32; 48 * N];
        ob.forward(&u, N, &mut out).unwrap();
        let mut starts = [0u8; 3 * N];
        ob.windows(&u, N, &mut starts).unwrap();
        let w = ob.window();
        let inside = |d: usize, i: usize, k: usize| {
            let s = starts[d * N + i] as usize;
            (0..w).any(|j| (s + j) % 16 == k)
        };
        let mut d_out = [0.0f32; 48 * N];
        for d in 0..3 {
            for i in 0..N {
                for k in 0..16 {
                    if !inside(d, i, k) {
                        let v = out[(d * 16 + k) * N + i];
                        assert_eq!(
                            v,
                            0.0,
                            "x = {:e}, bin {k}, window from {}",
                            xs[i],
                            starts[d * N + i]
                        );
                        // Positive weights of different sizes: no cancellation to 0.
                        d_out[(d * 16 + k) * N + i] = 1.0 + k as f32 * 0.37;
                    }
                }
            }
        }
        let mut d_u = [0.0f32; 3 * N];
        ob.backward(&u, N, &d_out, &mut d_u).unwrap();
        for (j, &g) in d_u.iter().enumerate() {
            assert_eq!(
                g,
                0.0,
                "derivative outside the window at x = {:e}",
                xs[j % N]
            );
        }
    }

    #[test]
    fn matches_tcnn_formula_and_sums_to_one() {
        let ob = OneBlob::new(16).unwrap();
        let n = 13;
        let mut u = [0.0f32; 39];
        for (j, v) in u.iter_mut().enumerate() {
            *v = (j as f32 * 0.0771).fract();
        }
        u[0] = 0.0;
        u[1] = 1.0;
        let mut out = [0.0f32; 48 * 13];
        ob.forward(&u, n, &mut out).unwrap();
        for d in 0..3 {
            for i in 0..n {
                let mut s = 0.0;
                for k in 0..16 {
                    let v = out[(d * 16 + k) * n + i];
                    assert!((v - reference(u[d * n + i], k, 16)).abs() < 1e-6);
                    s += v;
                }
                assert!((s - 1.0).abs() < 1e-5, "bins sum to {s}");
            }
        }
    }

    #[test]
    fn interior_fast_path_is_bitwise_the_general_formula() {
        let ob = OneBlob::new(16).unwrap();
        let n = 8;
        let nf = f32x8::splat(16.0);
        for start in [0.125f32, 0.3, 0.5, 0.8, 0.874] {
            let mut u = [0.0f32; 24];
            for (j, v) in u.iter_mut().enumerate() {
                *v = (start + 0.0003 * j as f32).min(0.875);
            }
            assert!(ob.interior(&u));
            let mut out = [0.0f32; 48 * 8];
            ob.forward(&u, n, &mut out).unwrap();
            let mut d_out = [0.0f32; 48 * 8];
            for (j, g) in d_out.iter_mut().enumerate() {
                *g = ((j * 13 % 7) as f32 - 3.0) * 0.25;
            }
            let mut d_u = [0.0f32; 24];
            ob.backward(&u, n, &d_out, &mut d_u).unwrap();
            for d in 0..3 {
                let x = load(&u[d * n..d * n + 8]);
                let mut acc = f32x8::ZERO;
                let mut left = wrapped(f32x8::ZERO - x, nf, cdf8);
                let mut lp = wrapped(f32x8::ZERO - x, nf, pdf8);
                for k in 0..16 {
                    let b = f32x8::splat((k + 1) as f32 / 16.0);
                    let right = wrapped(b - x, nf, cdf8);
                    let rp = wrapped(b - x, nf, pdf8);
                    let want = (right - left).to_array();
                    let g = load(&d_out[(d * 16 + k) * n..(d * 16 + k) * n + 8]);
                    acc = g.mul_add(lp - rp, acc);
                    for j in 0..8 {
                        assert_eq!(out[(d * 16 + k) * n + j].to_bits(), want[j].to_bits());
                    }
                    left = right;
                    lp = rp;
                }
                for j in 0..8 {
                    assert_eq!(d_u[d * n + j].to_bits(), acc.to_array()[j].to_bits());
                }
            }
        }
    }

    #[test]
    fn interior_fast_path_gives_the_general_formulas_bits_for_any_spread_and_bin_count() {
        // Blocks of 8 interior coordinates spread from one bin to all of them,
        // the adversarial ones among them, for several bin counts (the bin
        // edges come from a table); the last block of each batch is partial.
        let mut rng = crate::rng::SplitMix64::new(17);
        let adversarial = adversarial_coordinates();
        for bins in [16u32, 5, 8, 32, 64] {
            let ob = OneBlob::new(bins).unwrap();
            let nb = bins as usize;
            let (lo, hi) = (2.0 / nb as f32, 1.0 - 2.0 / nb as f32);
            let mut interior = adversarial
                .iter()
                .copied()
                .filter(|x| (lo..=hi).contains(x));
            for spread in [0.0f32, 0.01, 0.1, 0.3, 1.0] {
                const N: usize = 8 * 6 + 5;
                let n = N;
                let mut u = [0.0f32; 3 * N];
                for block in u.chunks_mut(8) {
                    let centre = rng.uniform(lo, hi);
                    for v in block.iter_mut() {
                        let x = centre + spread * rng.uniform(-0.5, 0.5) * (hi - lo);
                        *v = interior.next().unwrap_or(x).clamp(lo, hi);
                    }
                }
                let mut out_buf = [0.5f32; 3 * MAX_BINS * N];
                let out = &mut out_buf[..3 * nb * n];
                ob.forward(&u, n, out).unwrap();
                let nf = f32x8::splat(nb as f32);
                for d in 0..3 {
                    for i in (0..n).step_by(8) {
                        let lanes = (n - i).min(8);
                        let x = load(&u[d * n + i..d * n + i + lanes]);
                        let mut left = wrapped(f32x8::ZERO - x, nf, cdf8);
                        for k in 0..nb {
                            let b = f32x8::splat((k + 1) as f32 / nb as f32);
                            let right = wrapped(b - x, nf, cdf8);
                            let want = (right - left).to_array();
                            for j in 0..lanes {
                                let got = out[(d * nb + k) * n + i + j];
                                assert_eq!(
                                    got.to_bits(),
                                    want[j].to_bits(),
                                    "{bins} bins, spread {spread}, axis {d}, point {}, bin {k}",
                                    i + j
                                );
                            }
                            left = right;
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn derivative_matches_finite_differences() {
        let ob = OneBlob::new(16).unwrap();
        let n = 5;
        let xs = [0.013f32, 0.2468, 0.5, 0.77, 0.981];
        let mut u = [0.0f32; 15];
        for d in 0..3 {
            for i in 0..n {
                u[d * n + i] = (xs[i] + 0.1 * d as f32).fract();
            }
        }
        // Random-ish upstream gradient.
        let mut d_out = [0.0f32; 48 * 5];
        for (j, g) in d_out.iter_mut().enumerate() {
            *g = ((j * 37 % 11) as f32 - 5.0) * 0.1;
        }
        let mut d_u = [0.0f32; 15];
        ob.backward(&u, n, &d_out, &mut d_u).unwrap();
        let h = 1e-3f32;
        for j in 0..15 {
            let (mut up, mut dn) = (u, u);
            up[j] += h;
            dn[j] -= h;
            let (mut op, mut om) = ([0.0f32; 240], [0.0f32; 240]);
            ob.forward(&up, n, &mut op).unwrap();
            ob.forward(&dn, n, &mut om).unwrap();
            let fd: f32 = (0..240).map(|k| d_out[k] * (op[k] - om[k])).sum::<f32>() / (2.0 * h);
            assert!(
                (fd - d_u[j]).abs() <= 1e-2 * fd.abs().max(1.0),
                "{j}: fd {fd} vs {}",
                d_u[j]
            );
        }
    }

    #[test]
    fn windows_eight_at_a_time_equal_the_scalar_rule() {
        const LEN: usize = 3 * 1400;
        let mut u = [0f32; LEN];
        let special = [
            f32::NAN,
            0.0,
            -0.0,
            1.0,
            0.5,
            1e-9,
            -1e-9,
            1e6,
            -1e6,
            3e38,
            f32::INFINITY,
            f32::NEG_INFINITY,
            524_288.0,
            524_287.9,
        ];
        let mut len = 0;
        for x in special {
            u[len] = x;
            len += 1;
        }
        // Bin middles and boundaries exactly, and their neighbours.
        for k in 0..=32 {
            let x = k as f32 / 32.0;
            for v in [
                x,
                f32::from_bits(x.to_bits() + 1),
                f32::from_bits(x.to_bits().max(1) - 1),
            ] {
                u[len] = v;
                len += 1;
            }
        }
        for (i, v) in u.iter_mut().enumerate().skip(len) {
            *v = i as f32 / LEN as f32 * 1.4 - 0.2;
        }
        for bins in [16u32, 5, 7] {
            let ob = OneBlob::new(bins).unwrap();
            for n in [LEN / 3, 1, 5, 8, 9] {
                let mut starts = [99u8; LEN];
                ob.windows(&u[..3 * n], n, &mut starts[..3 * n]).unwrap();
                for (i, (&s, &x)) in starts[..3 * n].iter().zip(&u).enumerate() {
                    assert_eq!(
                        s,
                        window_start(x, i64::from(bins)),
                        "bins {bins}, n {n}, u[{i}] = {x}"
                    );
                }
            }
        }
    }

    /// Found by the `capi` fuzz target: a coordinate of -inf (a point far
    /// outside the bound) overflowed the window arithmetic.
    #[test]
    fn windows_of_extreme_coordinates_are_in_range() {
        let ob = OneBlob::new(16).unwrap();
        let u = [f32::NEG_INFINITY, -1e30, f32::NAN, 1e30, f32::INFINITY, 0.5];
        let mut starts = [99u8; 6];
        ob.windows(&u, 2, &mut starts).unwrap();
        assert!(starts.iter().all(|&s| s < 16), "{starts:?}");
    }
}
