//! The integer query: world point (Q16 metres) to SDF (Q16 truncation units)
//! and colour (`i16`, `1.0 = 32767`). **FPU-free**: every function here uses
//! integer arithmetic only (`i128` for the few products that need 80 bits).
//!
//! Steps (the float counterpart in brackets):
//! 1. normalised coordinate `u` in Q32 and the snapped vertex index
//!    `k = round(u (R - 1))` ([`crate::encoding::CoordQuantizer::forward`]); the
//!    snapped coordinate is kept as the exact rational `k / (R - 1)`, and every
//!    consumer multiplies the numerator by its own precomputed `scale / (R - 1)`;
//! 2. per hash level: `pos = u scale_l + 1/2` in Q32, corner indices by
//!    [`crate::encoding::Level::index`], trilinear weights in Q20, features
//!    brought to one scale by the level's Q24 multiplier
//!    ([`crate::encoding::HashGrid::forward`]);
//! 3. unit length: shift to 24 significant bits, integer square root, one
//!    reciprocal ([`crate::encoding::hashgrid::normalize_features`]);
//! 4. nearest code by `||c_b||^2 - 2 c_b . g` with `i64` dot products
//!    ([`crate::encoding::Codebook::forward`]);
//! 5. one-blob: tiny-cuda-nn's quartic CDF as an integer polynomial in Q30
//!    ([`crate::encoding::OneBlob::forward`]);
//! 6. TSDF trilinear on the `i16` averages (nested lerps as the float code) and
//!    tanh by table ([`crate::tsdf::TsdfVolume::lookup`]);
//! 7. `f_s`, `f_c` by [`FixedDense`] with ReLU and [`crate::nn::fixed::Requantize`]
//!    between layers, sigmoid by table ([`crate::scene::SceneModel::query`]).

use super::{FixedMapError, FixedSceneMap, INPUT_ONE, SIGMOID_LUT_LEN, TANH_LUT_LEN};
use crate::arena::{Arena, ArenaPlan};
use crate::error::check_len;
use crate::nn::fixed::FixedDense;
use crate::scene::SceneConfig;

/// Working memory of the integer query and renderer for batches of up to
/// `capacity` points (one per thread).
#[derive(Debug)]
pub struct FixedScratch<'a> {
    capacity: usize,
    pub(crate) work: Work<'a>,
    /// Sample points of a render batch (SoA `3 x P`, Q16).
    pub(crate) points: &'a mut [i32],
    /// Sample depths of a render batch (Q16).
    pub(crate) z: &'a mut [i32],
    /// SDF per sample (Q16).
    pub(crate) sdf: &'a mut [i32],
    /// Colour rows per sample.
    pub(crate) rgb: &'a mut [i16],
}

/// The network activations of one batch.
#[derive(Debug)]
pub(crate) struct Work<'a> {
    input: &'a mut [i16],
    acc: &'a mut [i32],
    hidden: &'a mut [i16],
    hidden2: &'a mut [i16],
    rgb_in: &'a mut [i16],
    ids: &'a mut [u32],
}

fn widths(config: &SceneConfig) -> (usize, usize, usize, usize) {
    let q = &config.query;
    let input = q.input_dim();
    let rgb_in = config.geo_features + 3 * q.oneblob_bins as usize;
    let hidden = config.sdf_hidden.max(config.rgb_hidden);
    let acc = hidden.max(1 + config.geo_features).max(3);
    (input, rgb_in, hidden, acc)
}

impl<'a> FixedScratch<'a> {
    /// Arena memory for batches of up to `max_points` points.
    #[must_use]
    pub fn plan(config: &SceneConfig, max_points: usize) -> ArenaPlan {
        let (input, rgb_in, hidden, acc) = widths(config);
        let p = max_points;
        ArenaPlan::new()
            .with::<i16>(input.saturating_mul(p))
            .with::<i32>(acc.saturating_mul(p))
            .with::<i16>(hidden.saturating_mul(p))
            .with::<i16>(config.rgb_hidden.saturating_mul(p))
            .with::<i16>(rgb_in.saturating_mul(p))
            .with::<u32>(p)
            .with::<i32>(p.saturating_mul(3))
            .with::<i32>(p)
            .with::<i32>(p)
            .with::<i16>(p.saturating_mul(3))
    }

    /// Scratch carved from `arena` in the order of [`Self::plan`].
    pub fn new(
        config: &SceneConfig,
        max_points: usize,
        arena: &mut Arena<'a>,
    ) -> Result<Self, FixedMapError> {
        let (input, rgb_in, hidden, acc) = widths(config);
        let p = max_points;
        Ok(Self {
            capacity: p,
            work: Work {
                input: arena.alloc(input.saturating_mul(p))?,
                acc: arena.alloc(acc.saturating_mul(p))?,
                hidden: arena.alloc(hidden.saturating_mul(p))?,
                hidden2: arena.alloc(config.rgb_hidden.saturating_mul(p))?,
                rgb_in: arena.alloc(rgb_in.saturating_mul(p))?,
                ids: arena.alloc(p)?,
            },
            points: arena.alloc(p.saturating_mul(3))?,
            z: arena.alloc(p)?,
            sdf: arena.alloc(p)?,
            rgb: arena.alloc(p.saturating_mul(3))?,
        })
    }

    /// Points per batch.
    #[inline]
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Code chosen per point of the last batch (meaningful with the codebook on).
    #[must_use]
    pub fn code_ids(&self, n: usize) -> &[u32] {
        &self.work.ids[..n.min(self.work.ids.len())]
    }
}

/// `(a * b) >> shift` in `i128`, clamped to `+-2^62`.
#[inline]
fn mul_shift(a: i64, b: i64, shift: u32) -> i64 {
    let p = (i128::from(a) * i128::from(b)) >> shift;
    p.clamp(-(1i128 << 62), 1i128 << 62) as i64
}

/// tiny-cuda-nn's quartic CDF `F(w)` (`w` in Q32 bin units) in Q30.
#[inline]
fn quartic_cdf_q30(w: i64) -> i64 {
    const ONE: i64 = 1 << 30;
    if w <= -(1i64 << 32) {
        return 0;
    }
    if w >= 1i64 << 32 {
        return ONE;
    }
    let w = w >> 2; // Q30, |w| < 2^30
    let w2 = (w * w) >> 30;
    let w4 = (w2 * w2) >> 30;
    let poly = ONE - 2 * w2 / 3 + w4 / 5;
    let f = (((15 * w / 16) * poly) >> 30) + ONE / 2;
    f.clamp(0, ONE)
}

/// Linear interpolation in a table of `len` entries at position `num / den`
/// (in entries, clamped to the table).
#[inline]
fn lut_lerp(lut: &[i16], num: i64, den: i64) -> i64 {
    let den = den.max(1);
    let last = lut.len().saturating_sub(1) as i64;
    let num = num.clamp(0, last.saturating_mul(den));
    let idx = num / den;
    let rem = num % den;
    let a = i64::from(lut.get(idx as usize).copied().unwrap_or(0));
    if idx >= last {
        return a;
    }
    let b = i64::from(lut.get(idx as usize + 1).copied().unwrap_or(0));
    a + (b - a) * rem / den
}

/// `sigmoid` of a logit with [`super::LOGIT_FRAC_BITS`] by table, as colour `i16`.
#[inline]
pub(crate) fn sigmoid_q(lut: &[i16], x: i16) -> i16 {
    // Table step 1/32 = 2^5 logit units; position = (x + 16) * 32.
    let pos = i64::from(x) + 16 * 1024;
    lut_lerp(lut, pos, 32).clamp(0, i64::from(super::COLOR_ONE)) as i16
}

impl FixedSceneMap<'_> {
    /// Normalised coordinates of a Q16 world point: continuous `u` in Q32 and
    /// the numerator of the snapped coordinate (vertex index `k`, or `u` itself
    /// when snapping is off). Clamped to `u` in `[-1, 2]`.
    #[inline]
    pub(crate) fn coords(&self, p: [i32; 3]) -> ([i64; 3], [i64; 3]) {
        let g = &self.geo;
        let mut cn = [0i64; 3];
        let mut qn = [0i64; 3];
        for d in 0..3 {
            let dp = i64::from(p[d]) - g.bmin[d];
            cn[d] = mul_shift(dp, g.ustep[d], 32).clamp(-(1i64 << 32), 1i64 << 33);
            qn[d] = if g.quantize {
                // round(u (R - 1)): Q64 plus one half, then the integer part.
                let k = (i128::from(dp) * i128::from(g.kstep[d]) + (1i128 << 63)) >> 64;
                k.clamp(-i128::from(g.r1), 2 * i128::from(g.r1)) as i64
            } else {
                cn[d]
            };
        }
        (cn, qn)
    }

    /// Unit-length hash feature of one point in Q24 (`feature` values).
    fn feature(&self, qn: &[i64; 3], g24: &mut [i64]) {
        let lv_count = self.dims.levels;
        let mut big = [0i64; 2 * crate::encoding::hashgrid::MAX_LEVELS];
        for l in 0..lv_count.min(crate::encoding::hashgrid::MAX_LEVELS) {
            let lv = &self.geo.levels[l];
            let step = self.geo.grid_step[l];
            let mut base = [0u32; 3];
            let mut frac = [0i64; 3];
            for d in 0..3 {
                let pos = mul_shift(qn[d], step, 14) + (1i64 << 31);
                // tiny-cuda-nn: (uint32_t)(int)floorf(pos).
                base[d] = (pos >> 32) as i32 as u32;
                frac[d] = (pos & 0xFFFF_FFFF) >> 12; // Q20
            }
            let (mut a0, mut a1) = (0i64, 0i64);
            for c in 0..8 {
                let mut w = 1i64 << 20;
                let mut v = base;
                for d in 0..3 {
                    let f = if (c >> d) & 1 == 1 {
                        v[d] = v[d].wrapping_add(1);
                        frac[d]
                    } else {
                        (1i64 << 20) - frac[d]
                    };
                    w = (w * f) >> 20;
                }
                let entry = lv.offset as usize + lv.index(v[0], v[1], v[2]) as usize;
                let q0 = self.table.get(2 * entry).copied().unwrap_or(0);
                let q1 = self.table.get(2 * entry + 1).copied().unwrap_or(0);
                a0 += w * i64::from(q0);
                a1 += w * i64::from(q1);
            }
            let m = i64::from(self.params.level_mul[l]);
            big[2 * l] = (a0 * m) >> 24;
            big[2 * l + 1] = (a1 * m) >> 24;
        }
        let dim = g24.len().min(big.len());
        let big = &mut big[..dim];
        let maxabs = big.iter().map(|v| v.unsigned_abs()).max().unwrap_or(0);
        if maxabs == 0 {
            g24.fill(0);
            return;
        }
        // Bring the largest component to 24 significant bits (either way), so the
        // sum of squares fits a u64 and the reciprocal keeps 24 bits.
        let bits = 64 - maxabs.leading_zeros();
        for v in big.iter_mut() {
            *v = if bits > 24 {
                *v >> (bits - 24)
            } else {
                *v << (24 - bits)
            };
        }
        let ss: u64 = big.iter().map(|&v| (v * v) as u64).sum();
        let norm = ss.isqrt().max(1) as i64;
        let inv = (1i64 << 48) / norm;
        for (o, &v) in g24.iter_mut().zip(big.iter()) {
            *o = (v * inv + (1 << 23)) >> 24;
        }
    }

    /// Nearest code of a Q24 unit feature (ties to the lower id).
    fn nearest_code(&self, g24: &[i64]) -> usize {
        let dim = self.dims.feature.max(1);
        let mut best = i64::MAX;
        let mut id = 0;
        for (b, (c, &sq)) in self
            .codes
            .chunks_exact(dim)
            .zip(self.code_sq.iter())
            .enumerate()
        {
            let dot: i64 = c.iter().zip(g24).map(|(&x, &y)| i64::from(x) * y).sum();
            // Both terms in 2^-39 units: codes 2^-15, features 2^-24.
            let score = (sq << 9) - 2 * dot;
            if score < best {
                best = score;
                id = b;
            }
        }
        id
    }

    /// The TSDF prior (tanh applied if configured) in [`INPUT_ONE`] units.
    fn tsdf_input(&self, cn: &[i64; 3], qn: &[i64; 3]) -> i16 {
        use crate::encoding::TsdfMode;
        if self.geo.tsdf_mode == TsdfMode::Off || self.tsdf.is_empty() {
            return 0;
        }
        let num = if self.geo.tsdf_continuous { cn } else { qn };
        let r = self.dims.tsdf_resolution as i64;
        let top = (r - 1) << 32;
        let mut base = [0i64; 3];
        let mut f = [0i64; 3];
        for d in 0..3 {
            let pos = mul_shift(num[d], self.geo.tsdf_step, 14).clamp(0, top);
            base[d] = (pos >> 32).min(r - 2).max(0);
            f[d] = (pos - (base[d] << 32)) >> 16; // Q16 in [0, 1]
        }
        let ru = r as usize;
        let i0 = base[0] as usize + ru * (base[1] as usize + ru * base[2] as usize);
        let mut v = [0i64; 8];
        for (c, vc) in v.iter_mut().enumerate() {
            let idx = i0 + (c & 1) + ru * (((c >> 1) & 1) + ru * ((c >> 2) & 1));
            // 8 extra fractional bits through the three lerps.
            *vc = i64::from(self.tsdf.get(idx).copied().unwrap_or(0)) << 8;
        }
        let lerp = |a: i64, b: i64, t: i64| a + (((b - a) * t) >> 16);
        // The float code's nesting (x, then y, then z).
        let c00 = lerp(v[0], v[1], f[0]);
        let c01 = lerp(v[4], v[5], f[0]);
        let c10 = lerp(v[2], v[3], f[0]);
        let c11 = lerp(v[6], v[7], f[0]);
        let c0 = lerp(c00, c10, f[1]);
        let c1 = lerp(c01, c11, f[1]);
        let t = lerp(c0, c1, f[2]);
        const T1: i64 = 32_767 * 256;
        let t = t.clamp(-T1, T1);
        let one = i64::from(INPUT_ONE);
        let out = if self.geo.tsdf_tanh {
            // Table over [-1, 1] in TANH_LUT_LEN - 1 steps.
            let steps = (TANH_LUT_LEN - 1) as i64;
            lut_lerp(self.lut_tanh, (t + T1) * steps, 2 * T1)
        } else {
            (t * one + T1 / 2).div_euclid(T1)
        };
        out.clamp(-one, one) as i16
    }

    /// Writes the first-layer input column of point `i` (of `n`) and its code id.
    fn encode_point(&self, p: [i32; 3], i: usize, n: usize, input: &mut [i16], ids: &mut [u32]) {
        let d = &self.dims;
        let (cn, qn) = self.coords(p);
        let mut g24 = [0i64; 2 * crate::encoding::hashgrid::MAX_LEVELS];
        let fd = d.feature.min(g24.len());
        self.feature(&qn, &mut g24[..fd]);
        let one = i64::from(INPUT_ONE);
        let mut put = |row: usize, v: i16| {
            if let Some(x) = input.get_mut(row * n + i) {
                *x = v;
            }
        };
        if self.geo.use_codebook {
            let id = self.nearest_code(&g24[..fd]);
            if let Some(x) = ids.get_mut(i) {
                *x = id as u32;
            }
            let code = self.codes.get(id * fd..(id + 1) * fd).unwrap_or(&[]);
            for (f, &c) in code.iter().enumerate() {
                // Q15 to Q14, rounding half up.
                put(f, ((i32::from(c) + 1) >> 1) as i16);
            }
        } else {
            for (f, &g) in g24[..fd].iter().enumerate() {
                put(f, ((g + (1 << 9)) >> 10).clamp(-one, one) as i16);
            }
        }
        let bins = d.bins as i64;
        for (axis, &num) in qn.iter().enumerate() {
            let xn = mul_shift(num, self.geo.ob_step, 14); // x * bins in Q32
            let c = |j: i64| {
                let w = (j << 32) - xn;
                quartic_cdf_q30(w)
                    + quartic_cdf_q30(w - (bins << 32))
                    + quartic_cdf_q30(w + (bins << 32))
            };
            let mut left = c(0);
            for k in 0..d.bins {
                let right = c(k as i64 + 1);
                let bin = ((right - left + (1 << 15)) >> 16).clamp(-one, one);
                put(fd + axis * d.bins + k, bin as i16);
                left = right;
            }
        }
        put(fd + 3 * d.bins, self.tsdf_input(&cn, &qn));
    }

    /// SDF (Q16 truncation units) and, with `rgb`, colour (`3 x n` rows, `1.0 =
    /// 32767`) at `n` world points (SoA `3 x n`, Q16 metres). **FPU-free.**
    pub fn query(
        &self,
        points: &[i32],
        n: usize,
        scratch: &mut FixedScratch<'_>,
        sdf: &mut [i32],
        rgb: Option<&mut [i16]>,
    ) -> Result<(), FixedMapError> {
        if n > scratch.capacity {
            return Err(FixedMapError::BatchTooLarge {
                got: n,
                max: scratch.capacity,
            });
        }
        self.run(points, n, &mut scratch.work, sdf, rgb)
    }

    /// [`Self::query`] on explicit work buffers (the renderer's entry point).
    pub(crate) fn run(
        &self,
        points: &[i32],
        n: usize,
        work: &mut Work<'_>,
        sdf: &mut [i32],
        rgb: Option<&mut [i16]>,
    ) -> Result<(), FixedMapError> {
        let d = self.dims;
        check_len(points, 3 * n)?;
        check_len(sdf, n)?;
        // Every work buffer holds `width x capacity` values, `ids` exactly `capacity`.
        if n > work.ids.len() {
            return Err(FixedMapError::BatchTooLarge {
                got: n,
                max: work.ids.len(),
            });
        }
        let input = &mut work.input[..d.input * n];
        let ids = &mut work.ids[..n];
        for i in 0..n {
            let p = [points[i], points[n + i], points[2 * n + i]];
            self.encode_point(p, i, n, input, ids);
        }
        let x_max = d.layer_x_max();
        let shapes = d.layer_shapes();
        let p = &self.params;
        // f_s layer 1, ReLU.
        let l1 = FixedDense::with_bound(self.layer(0), shapes[0].0, shapes[0].1, x_max[0])?;
        let acc = &mut work.acc[..d.sdf_hidden * n];
        l1.forward_i32(input, n, acc)?;
        let hidden = &mut work.hidden[..d.sdf_hidden * n];
        for (h, &a) in hidden.iter_mut().zip(acc.iter()) {
            *h = p.rq_sdf_hidden.apply(a.max(0));
        }
        // f_s layer 2: SDF and geometry features.
        let l2 = FixedDense::with_bound(self.layer(1), shapes[1].0, shapes[1].1, x_max[1])?;
        let acc = &mut work.acc[..(1 + d.geo) * n];
        l2.forward_i32(hidden, n, acc)?;
        for (s, &a) in sdf.iter_mut().zip(acc[..n].iter()) {
            *s = p.rq_sdf.apply_i32(a);
        }
        let Some(rgb) = rgb else {
            return Ok(());
        };
        check_len(rgb, 3 * n)?;
        let rgb_in = &mut work.rgb_in[..d.rgb_in() * n];
        for (dst, &a) in rgb_in[..d.geo * n].iter_mut().zip(acc[n..].iter()) {
            *dst = p.rq_geo.apply(a);
        }
        let ob = &input[d.feature * n..(d.feature + 3 * d.bins) * n];
        for (dst, &h) in rgb_in[d.geo * n..].iter_mut().zip(ob) {
            *dst = p.rq_oneblob.apply(i32::from(h));
        }
        let l3 = FixedDense::with_bound(self.layer(2), shapes[2].0, shapes[2].1, x_max[2])?;
        let acc = &mut work.acc[..d.rgb_hidden * n];
        l3.forward_i32(rgb_in, n, acc)?;
        let h1 = &mut work.hidden[..d.rgb_hidden * n];
        for (h, &a) in h1.iter_mut().zip(acc.iter()) {
            *h = p.rq_rgb_hidden1.apply(a.max(0));
        }
        let l4 = FixedDense::with_bound(self.layer(3), shapes[3].0, shapes[3].1, x_max[3])?;
        l4.forward_i32(h1, n, acc)?;
        let h2 = &mut work.hidden2[..d.rgb_hidden * n];
        for (h, &a) in h2.iter_mut().zip(acc.iter()) {
            *h = p.rq_rgb_hidden2.apply(a.max(0));
        }
        let l5 = FixedDense::with_bound(self.layer(4), shapes[4].0, shapes[4].1, x_max[4])?;
        let acc = &mut work.acc[..3 * n];
        l5.forward_i32(h2, n, acc)?;
        let lut = &self.lut_sigmoid[..SIGMOID_LUT_LEN.min(self.lut_sigmoid.len())];
        for (c, &a) in rgb.iter_mut().zip(acc.iter()) {
            *c = sigmoid_q(lut, p.rq_logit.apply(a));
        }
        Ok(())
    }
}
