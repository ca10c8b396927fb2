//! Vector quantization of the geometry feature (METHOD.md step 4): `B` learnable
//! unit-length codes, nearest-code search, straight-through estimator, the
//! commitment loss `L_g` (with stop-gradients) and the diversity loss `L_e`.
//!
//! Layout: codes are code-major, `codes[b * dim + f]` (the optimiser's flat
//! parameters; a gradient buffer has the same layout). Features `g` and
//! quantized features `e` are feature-major blocks `dim * n` (`[f * n + i]`);
//! chosen code ids are one `u32` per point.
// Index loops over lanes/corners read better than zipped iterators in these kernels.
#![allow(clippy::needless_range_loop)]

use super::{at, at_mut, batch_len, part, part_mut, EncodingError};
use crate::arena::{Arena, ArenaPlan};
use crate::error::{check_len, copy_exact, ShapeError};
use crate::math;
use crate::rng::SplitMix64;
use crate::simd::{load, store};
use wide::f32x8;

// Only beside a fused multiply-add build form: the wide form fuses too, and the
// two must agree bit for bit.
#[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
mod avx512;

/// Most codes a codebook may have.
pub const MAX_CODES: usize = 1024;
/// Widest code supported.
pub const MAX_CODE_DIM: usize = 64;

/// How codes are initialised.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub enum CodeInit {
    /// Entries Bernoulli(0.5) in {0, 1}, then unit length (the paper's choice).
    Bernoulli,
    /// Entries uniform in [-1, 1), then unit length (ablation "w/o Bernoulli").
    Uniform,
}

/// Codebook hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct CodebookConfig {
    /// Number of codes B (128; ablations 64, 256).
    pub codes: u32,
    /// Code width (must equal the hash grid's output width, 32).
    pub dim: u32,
    /// Initialisation.
    pub init: CodeInit,
    /// Weight of the code-update term of `L_g` (lambda = 0.1).
    pub lambda: f32,
}

impl Default for CodebookConfig {
    fn default() -> Self {
        Self {
            codes: 128,
            dim: 32,
            init: CodeInit::Bernoulli,
            lambda: 0.1,
        }
    }
}

impl CodebookConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<(), EncodingError> {
        if self.codes == 0
            || self.codes as usize > MAX_CODES
            || self.dim == 0
            || self.dim as usize > MAX_CODE_DIM
            || !(self.lambda.is_finite() && self.lambda >= 0.0)
        {
            return Err(EncodingError::BadCodebook);
        }
        Ok(())
    }

    /// Floats of the codes (and of a code-gradient buffer).
    #[must_use]
    pub const fn param_count(&self) -> usize {
        self.codes as usize * self.dim as usize
    }
}

/// Nearest code of `8 G` points (`gv[grp][f]` holds `-2 g_f` of lane group
/// `grp`) by `min_b ||e_b||^2 - 2 e_b . g`, `K` codes per block; returns the ids
/// as exact floats. Ties keep the lower id; NaN scores never win (id 0 stays).
#[inline(always)]
fn search<const G: usize, const K: usize>(
    codes: &[f32],
    sq: &[f32],
    dim: usize,
    gv: &[[f32x8; MAX_CODE_DIM]; G],
) -> [f32x8; G] {
    let dim = dim.clamp(1, MAX_CODE_DIM);
    let mut best = [f32x8::splat(f32::INFINITY); G];
    let mut best_id = [f32x8::ZERO; G];
    // Blocks of K codes with their squared norms, then the codes left over
    // (`codes` is `sq.len() * dim`).
    let (mut blocks, mut sqs) = (codes.chunks_exact(K * dim), sq.chunks_exact(K));
    let mut b = 0;
    for (blk, sqk) in (&mut blocks).zip(&mut sqs) {
        let c: [&[f32]; K] = core::array::from_fn(|k| &blk[k * dim..(k + 1) * dim]);
        let mut acc = [[f32x8::ZERO; K]; G];
        for row in acc.iter_mut() {
            for (a, &s) in row.iter_mut().zip(sqk) {
                *a = f32x8::splat(s);
            }
        }
        for f in 0..dim {
            for k in 0..K {
                let ck = f32x8::splat(c[k][f]);
                for grp in 0..G {
                    acc[grp][k] = gv[grp][f].mul_add(ck, acc[grp][k]);
                }
            }
        }
        for grp in 0..G {
            for k in 0..K {
                let a = acc[grp][k];
                let better = a.simd_lt(best[grp]);
                best[grp] = better.select(a, best[grp]);
                best_id[grp] = better.select(f32x8::splat((b + k) as f32), best_id[grp]);
            }
        }
        b += K;
    }
    for (c, &s) in blocks.remainder().chunks_exact(dim).zip(sqs.remainder()) {
        for grp in 0..G {
            let mut a = f32x8::splat(s);
            for (g, &cf) in gv[grp].iter().zip(c) {
                a = g.mul_add(f32x8::splat(cf), a);
            }
            let better = a.simd_lt(best[grp]);
            best[grp] = better.select(a, best[grp]);
            best_id[grp] = better.select(f32x8::splat(b as f32), best_id[grp]);
        }
        b += 1;
    }
    best_id
}

/// The codebook: codes and per-code usage counts, in arena memory.
#[derive(Debug)]
pub struct Codebook<'a> {
    config: CodebookConfig,
    codes: &'a mut [f32],
    usage: &'a mut [u32],
}

impl<'a> Codebook<'a> {
    /// Arena memory of the codes and usage counts.
    #[must_use]
    pub fn plan(config: &CodebookConfig) -> ArenaPlan {
        ArenaPlan::new()
            .with::<f32>(config.param_count())
            .with::<u32>(config.codes as usize)
    }

    /// A codebook initialised from `seed` (then renormalised).
    pub fn new(
        config: CodebookConfig,
        arena: &mut Arena<'a>,
        seed: u64,
    ) -> Result<Self, EncodingError> {
        config.validate()?;
        let codes = arena.alloc::<f32>(config.param_count())?;
        let usage = arena.alloc::<u32>(config.codes as usize)?;
        let mut cb = Self {
            config,
            codes,
            usage,
        };
        cb.reinit(seed);
        Ok(cb)
    }

    /// Re-draws the codes and clears the usage counts.
    pub fn reinit(&mut self, seed: u64) {
        let mut rng = SplitMix64::new(seed);
        for v in self.codes.iter_mut() {
            *v = match self.config.init {
                CodeInit::Bernoulli => f32::from(u8::from(rng.coin())),
                CodeInit::Uniform => rng.uniform(-1.0, 1.0),
            };
        }
        self.renormalize();
        self.usage.fill(0);
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &CodebookConfig {
        &self.config
    }

    /// The codes, `codes[b * dim + f]`.
    #[inline]
    #[must_use]
    pub fn codes(&self) -> &[f32] {
        self.codes
    }

    /// The codes, mutable (for the optimiser; call [`Self::renormalize`] after a step).
    #[inline]
    pub fn codes_mut(&mut self) -> &mut [f32] {
        self.codes
    }

    /// Scales every code to unit length (codes of norm below 1e-12 are left as they are).
    pub fn renormalize(&mut self) {
        // `dim >= 1` (validated in `new`); the max only drops the zero-size check.
        let dim = (self.config.dim as usize).max(1);
        for c in self.codes.chunks_exact_mut(dim) {
            let n = math::sqrt(c.iter().map(|x| x * x).sum::<f32>());
            if n > 1e-12 {
                let inv = 1.0 / n;
                c.iter_mut().for_each(|x| *x *= inv);
            }
        }
    }

    /// Per-code usage counts accumulated by [`Self::record_usage`].
    #[inline]
    #[must_use]
    pub fn usage(&self) -> &[u32] {
        self.usage
    }

    /// Usage counts, mutable (restoring a serialised map).
    #[inline]
    pub fn usage_mut(&mut self) -> &mut [u32] {
        self.usage
    }

    /// Adds one use per point to the chosen codes (saturating).
    pub fn record_usage(&mut self, ids: &[u32]) {
        for &id in ids {
            if let Some(u) = self.usage.get_mut(id as usize) {
                *u = u.saturating_add(1);
            }
        }
    }

    /// Overwrites codes and usage counts with `other`'s (same configuration).
    pub fn copy_from(&mut self, other: &Codebook<'_>) -> Result<(), EncodingError> {
        if self.config != other.config {
            return Err(EncodingError::BadCodebook);
        }
        copy_exact(self.codes, other.codes)?;
        Ok(copy_exact(self.usage, other.usage)?)
    }

    /// Clears the usage counts.
    pub fn reset_usage(&mut self) {
        self.usage.fill(0);
    }

    /// Nearest code (squared L2) of each point of `g` (`dim * n`): writes the
    /// code into `e` (`dim * n`) and its id into `ids` (`n`). Ties go to the lower id.
    pub fn forward(
        &self,
        g: &[f32],
        n: usize,
        e: &mut [f32],
        ids: &mut [u32],
    ) -> Result<(), EncodingError> {
        // `1 <= dim <= MAX_CODE_DIM` and `1 <= nc <= MAX_CODES` (validated in
        // `new`); the max and min only drop checks.
        let dim = (self.config.dim as usize).max(1);
        let nc = (self.config.codes as usize).min(MAX_CODES);
        let len = batch_len(dim, n)?;
        check_len(g, len)?;
        check_len(e, len)?;
        check_len(ids, n)?;
        // ||e_b||^2, so that argmin ||e_b - g||^2 = argmin ||e_b||^2 - 2 e_b . g.
        let mut sq = [0.0f32; MAX_CODES];
        for (s, c) in sq.iter_mut().zip(self.codes.chunks_exact(dim)) {
            *s = c.iter().map(|x| x * x).sum();
        }
        let codes: &[f32] = self.codes;
        let sq = &sq[..nc];
        // Row by row: `e` is feature-major, so each feature's `lanes` values go
        // to consecutive floats (point by point they would be `n` floats apart).
        let write = |i: usize, lanes: usize, id: [f32x8; 2], e: &mut [f32], ids: &mut [u32]| {
            let lanes = lanes.min(16);
            let mut start = [0usize; 16];
            for j in 0..lanes {
                let id = id[j / 8].as_array()[j % 8] as usize;
                ids[i + j] = id as u32;
                start[j] = id * dim;
            }
            for f in 0..dim {
                let Some(row) = e.get_mut(f * n + i..f * n + i + lanes) else {
                    continue;
                };
                for (d, &s) in row.iter_mut().zip(&start) {
                    *d = codes.get(s + f).copied().unwrap_or(0.0);
                }
            }
        };
        let mut gv = [[f32x8::ZERO; MAX_CODE_DIM]; 2];
        let mut i = 0;
        #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
        if crate::isa::active() == crate::isa::Isa::Avx512 {
            while i + avx512::POINTS <= n {
                let Some(id) = avx512::search(codes, sq, dim, g, n, i) else {
                    break;
                };
                let halves: [[f32; 8]; 4] =
                    core::array::from_fn(|h| core::array::from_fn(|l| id[8 * h + l]));
                write(
                    i,
                    16,
                    [f32x8::new(halves[0]), f32x8::new(halves[1])],
                    e,
                    ids,
                );
                write(
                    i + 16,
                    16,
                    [f32x8::new(halves[2]), f32x8::new(halves[3])],
                    e,
                    ids,
                );
                i += avx512::POINTS;
            }
        }
        // 16 points (two lane groups) x 4 codes per block: 8 accumulators share
        // each code broadcast, 0.75 loads per FMA.
        while i + 16 <= n {
            let [gv0, gv1] = &mut gv;
            for (f, (a, b)) in gv0.iter_mut().zip(gv1.iter_mut()).enumerate().take(dim) {
                *a = load(part(g, f * n + i, 8)?) * f32x8::splat(-2.0);
                *b = load(part(g, f * n + i + 8, 8)?) * f32x8::splat(-2.0);
            }
            let id = search::<2, 4>(codes, sq, dim, &gv);
            write(i, 16, id, e, ids);
            i += 16;
        }
        while i < n {
            let lanes = (n - i).min(8);
            for (f, gf) in gv[0].iter_mut().enumerate().take(dim) {
                *gf = load(part(g, f * n + i, lanes)?) * f32x8::splat(-2.0);
            }
            let gv1 = [gv[0]];
            let id = search::<1, 8>(codes, sq, dim, &gv1);
            write(i, lanes, [id[0], f32x8::ZERO], e, ids);
            i += lanes;
        }
        Ok(())
    }

    /// Straight-through backward: `d_g += d_e` (both `dim * n`).
    pub fn backward(&self, d_e: &[f32], n: usize, d_g: &mut [f32]) -> Result<(), EncodingError> {
        let len = self.config.dim as usize * n;
        check_len(d_e, len)?;
        check_len(d_g, len)?;
        for (a, &b) in d_g.iter_mut().zip(d_e) {
            *a += b;
        }
        Ok(())
    }

    /// Commitment loss `L_g = mean_i ( ||sg[e_i] - g_i||^2 + lambda ||e_i - sg[g_i]||^2 )`
    /// (mean over the `n` points, sum over features). Returns `L_g` unweighted and
    /// accumulates `weight * dL_g/dg` into `d_g` (`dim * n`) and
    /// `weight * dL_g/dcodes` into `d_codes` (code layout).
    pub fn commitment_loss(
        &self,
        g: &[f32],
        ids: &[u32],
        n: usize,
        weight: f32,
        d_g: Option<&mut [f32]>,
        d_codes: Option<&mut [f32]>,
    ) -> Result<f32, EncodingError> {
        // `dim >= 1` (validated in `new`); the max only drops the zero-size check.
        let dim = (self.config.dim as usize).max(1);
        let len = batch_len(dim, n)?;
        check_len(g, len)?;
        check_len(ids, n)?;
        if let Some(d) = d_g.as_deref() {
            check_len(d, len)?;
        }
        if let Some(d) = d_codes.as_deref() {
            check_len(d, self.codes.len())?;
        }
        if ids.iter().any(|&id| id >= self.config.codes) {
            return Err(EncodingError::BadCodeId);
        }
        if n == 0 {
            return Ok(0.0);
        }
        let lambda = self.config.lambda;
        let inv_n = 1.0 / n as f32;
        let kg = 2.0 * weight * inv_n;
        let kc = 2.0 * weight * lambda * inv_n;
        let (mut d_g, mut d_codes) = (d_g, d_codes);
        // One pass per feature row (each code entry gathered once); eight f64
        // partial sums, so that the loss is not one long chain of dependent adds.
        // Lengths are checked and every id is below the code count (above), so
        // that the gathers and scatters stay inside `codes`, `d_codes` (`nc * dim`)
        // and the rows of `g` and `d_g` (`n`): none of the errors is returned.
        let mut acc = [0.0f64; 8];
        let whole = n - n % 8;
        for (f, row) in g.chunks_exact(n).enumerate() {
            let mut d_row = match d_g.as_deref_mut() {
                Some(d) => Some(part_mut(d, f * n, n)?),
                None => None,
            };
            let (mut gc, mut ic) = (row.chunks_exact(8), ids.chunks_exact(8));
            // Eight points at a time (lane j is point i % 8 = j, as in the tail),
            // with the codes' entries gathered per lane.
            for (blk, (gs, is)) in (&mut gc).zip(&mut ic).enumerate() {
                let mut ev = [0.0f32; 8];
                for (e, &id) in ev.iter_mut().zip(is) {
                    *e = at(self.codes, id as usize * dim + f)?;
                }
                let (ev, gv) = (f32x8::new(ev), load(gs));
                let r = ev - gv;
                for (a, &rr) in acc.iter_mut().zip((r * r).as_array()) {
                    *a += f64::from(rr);
                }
                if let Some(d) = d_row.as_deref_mut() {
                    let dst = part_mut(d, 8 * blk, 8)?;
                    store(dst, load(dst) + f32x8::splat(kg) * (gv - ev));
                }
                if let Some(d) = d_codes.as_deref_mut() {
                    for (&id, &rj) in is.iter().zip(r.as_array()) {
                        *at_mut(d, id as usize * dim + f)? += kc * rj;
                    }
                }
            }
            let tail = acc.iter_mut().zip(gc.remainder()).zip(ic.remainder());
            for (k, ((a, &gv), &id)) in tail.enumerate() {
                let k_at = id as usize * dim + f;
                let ev = at(self.codes, k_at)?;
                let r = ev - gv;
                *a += f64::from(r * r);
                if let Some(d) = d_row.as_deref_mut() {
                    *at_mut(d, whole + k)? += kg * (gv - ev);
                }
                if let Some(d) = d_codes.as_deref_mut() {
                    *at_mut(d, k_at)? += kc * r;
                }
            }
        }
        let sum: f64 = acc.iter().sum();
        Ok((sum as f32) * inv_n * (1.0 + lambda))
    }

    /// Diversity `L_e = sum_b sum_b' ||e_b - e_b'||_2` over all ordered pairs.
    /// Returns `L_e` and accumulates `weight * dL_e/dcodes` into `d_codes`
    /// (pass `weight = -gamma` for the paper's `- gamma L_e`). Coincident codes
    /// contribute the zero subgradient.
    pub fn diversity_loss(
        &self,
        weight: f32,
        d_codes: Option<&mut [f32]>,
    ) -> Result<f32, EncodingError> {
        // `dim >= 1` (validated in `new`); the max only drops the zero-size check.
        let dim = (self.config.dim as usize).max(1);
        let mut d_codes = d_codes;
        if let Some(d) = d_codes.as_deref() {
            check_len(d, self.codes.len())?;
        }
        let mut total = 0.0f64;
        let mut diff = [0.0f32; MAX_CODE_DIM];
        for (a, ca) in self.codes.chunks_exact(dim).enumerate() {
            for (b, cb) in self.codes.chunks_exact(dim).enumerate().skip(a + 1) {
                let mut ss = 0.0f32;
                for ((df, &x), &y) in diff.iter_mut().zip(ca).zip(cb) {
                    *df = x - y;
                    ss += *df * *df;
                }
                let dist = math::sqrt(ss);
                total += 2.0 * f64::from(dist);
                if dist > 0.0 {
                    if let Some(d) = d_codes.as_deref_mut() {
                        // Both (a, b) and (b, a) appear in the sum: factor 2.
                        let k = 2.0 * weight / dist;
                        // Rows a < b of `d` (as long as the codes, checked above).
                        let got = d.len();
                        let short = ShapeError::Length {
                            expected: (b + 1) * dim,
                            got,
                        };
                        let (lo, hi) = d.split_at_mut_checked(b * dim).ok_or(short)?;
                        let (da, db) = (part_mut(lo, a * dim, dim)?, part_mut(hi, 0, dim)?);
                        for ((x, y), &df) in da.iter_mut().zip(db.iter_mut()).zip(&diff) {
                            *x += k * df;
                            *y -= k * df;
                        }
                    }
                }
            }
        }
        Ok(total as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bernoulli_codes_are_unit_and_binary_before_normalisation() {
        let cfg = CodebookConfig::default();
        let mut buf = [0u8; 32 * 1024];
        let mut arena = Arena::new(&mut buf);
        let cb = Codebook::new(cfg, &mut arena, 3).unwrap();
        for c in cb.codes().chunks_exact(32) {
            let n: f32 = c.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-5);
            let nz = c.iter().find(|&&x| x > 0.0).copied().unwrap();
            assert!(c.iter().all(|&x| x == 0.0 || (x - nz).abs() < 1e-7));
        }
    }
}
