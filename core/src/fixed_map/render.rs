//! Integer volume rendering of rays through a [`FixedSceneMap`]: the float
//! renderer ([`crate::render::sample_ray`] + [`crate::render::composite_ray`])
//! with deterministic midpoint stratification. **FPU-free.**
//!
//! Per ray: `N = stratified + surface` sample depths (stratum midpoints over
//! `[near, far]`, plus `surface` evenly spaced in `depth +- surface_range`, or
//! over `[near, far]` without depth), sorted; SDF and colour per sample by the
//! integer query; bell weight `sigmoid(s / t) sigmoid(-s / t)` from a Q30 table;
//! samples from the first sign change plus the truncation on get weight 0;
//! colour and depth are the weighted sums divided (integer division) by the
//! weight sum plus `1e-8` (the float renderer's epsilon, in Q30).

use super::query::FixedScratch;
use super::{FixedMapError, FixedSceneMap, BELL_LUT_LEN};
use crate::render::MAX_SAMPLES;

/// A camera ray in fixed point: origin (Q16 metres), direction (Q16; camera-frame
/// `z = 1`, so a sample at parameter `z` lies at depth `z`), observed depth
/// (Q16 metres; `<= 0`: none), which places the near-surface samples.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FixedRay {
    /// World origin, Q16 metres.
    pub origin: [i32; 3],
    /// World direction, Q16.
    pub dir: [i32; 3],
    /// Observed depth, Q16 metres (`<= 0`: none).
    pub depth: i32,
}

/// One rendered ray.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FixedRender {
    /// Colour, `1.0 = 32767`.
    pub rgb: [i16; 3],
    /// Depth, Q16 metres.
    pub depth: i32,
    /// Sum of the kept bell weights plus epsilon, Q30 (small: no surface crossed).
    pub weight_sum: u64,
    /// Samples before the first-surface cut.
    pub kept: u32,
}

/// Q30 of the float renderer's `1e-8` added to the weight sum.
const WEIGHT_EPS_Q30: u64 = 11;

impl FixedSceneMap<'_> {
    /// Samples per ray.
    #[inline]
    #[must_use]
    pub fn samples_per_ray(&self) -> usize {
        self.geo.stratified + self.geo.surface
    }

    /// Sorted sample depths (Q16) of a ray with observed depth `depth` (Q16,
    /// `<= 0`: none) into `z` (at least [`Self::samples_per_ray`]; shorter is left
    /// untouched). Stratum midpoints: the float [`crate::render::sample_ray`] with
    /// jitter 0.5. **FPU-free.**
    pub fn sample_ray(&self, depth: i32, z: &mut [i32]) {
        let g = &self.geo;
        let (ns, nd) = (g.stratified, g.surface);
        if z.len() < ns + nd || ns + nd > MAX_SAMPLES || ns == 0 {
            return;
        }
        let mut strat = [0i64; MAX_SAMPLES];
        let span = g.far - g.near;
        for (k, s) in strat.iter_mut().enumerate().take(ns) {
            *s = g.near + ((2 * k as i64 + 1) * span) / (2 * ns as i64);
        }
        let (lo, hi) = if depth > 0 {
            let d = i64::from(depth);
            ((d - g.surface_range).max(0), d + g.surface_range)
        } else {
            (g.near, g.far)
        };
        let mut surf = [0i64; MAX_SAMPLES];
        for (k, s) in surf.iter_mut().enumerate().take(nd) {
            *s = if nd > 1 {
                lo + (hi - lo) * k as i64 / (nd - 1) as i64
            } else {
                lo + (hi - lo) / 2
            };
        }
        let (mut a, mut b) = (0, 0);
        for out in z.iter_mut().take(ns + nd) {
            let v = if b >= nd || (a < ns && strat[a] <= surf[b]) {
                a += 1;
                strat[a - 1]
            } else {
                b += 1;
                surf[b - 1]
            };
            *out = v.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
        }
    }

    /// Bell weight of an SDF sample (Q16 truncation units) in Q30, by table.
    #[inline]
    fn bell(&self, s: i32) -> u64 {
        // a = |s| / t in Q16, table step 1/64 = 2^10 units.
        let a = i64::from(s).abs().saturating_mul(self.geo.inv_trunc) >> 16;
        let idx = (a >> 10) as usize;
        let frac = a & 1023;
        if idx + 1 >= BELL_LUT_LEN {
            return 0;
        }
        let lo = i64::from(self.lut_bell.get(idx).copied().unwrap_or(0));
        let hi = i64::from(self.lut_bell.get(idx + 1).copied().unwrap_or(0));
        (lo + (((hi - lo) * frac) >> 10)).max(0) as u64
    }

    /// Renders `rays` into `out` (same length), in batches of as many whole rays
    /// as the scratch holds. **FPU-free.**
    pub fn render(
        &self,
        rays: &[FixedRay],
        scratch: &mut FixedScratch<'_>,
        out: &mut [FixedRender],
    ) -> Result<(), FixedMapError> {
        crate::error::check_len(out, rays.len())?;
        let per_ray = self.samples_per_ray();
        let batch = scratch.capacity() / per_ray.max(1);
        if batch == 0 || per_ray == 0 {
            return Err(FixedMapError::BatchTooLarge {
                got: per_ray,
                max: scratch.capacity(),
            });
        }
        for (chunk, dst) in rays.chunks(batch).zip(out.chunks_mut(batch)) {
            let n = chunk.len() * per_ray;
            let z = &mut scratch.z[..n];
            let pts = &mut scratch.points[..3 * n];
            for (r, ray) in chunk.iter().enumerate() {
                let zr = &mut z[r * per_ray..(r + 1) * per_ray];
                self.sample_ray(ray.depth, zr);
                for (k, &zk) in zr.iter().enumerate() {
                    for d in 0..3 {
                        let step = (i64::from(ray.dir[d]) * i64::from(zk) + (1 << 15)) >> 16;
                        let p = i64::from(ray.origin[d]) + step;
                        pts[d * n + r * per_ray + k] =
                            p.clamp(i64::from(i32::MIN), i64::from(i32::MAX)) as i32;
                    }
                }
            }
            let sdf = &mut scratch.sdf[..n];
            let rgb = &mut scratch.rgb[..3 * n];
            self.run(pts, n, &mut scratch.work, sdf, Some(rgb))?;
            for (r, o) in dst.iter_mut().enumerate() {
                let span = r * per_ray..(r + 1) * per_ray;
                *o = self.composite(
                    &sdf[span.clone()],
                    [
                        &rgb[span.clone()],
                        &rgb[n + span.start..n + span.end],
                        &rgb[2 * n + span.start..2 * n + span.end],
                    ],
                    &z[span],
                );
            }
        }
        Ok(())
    }

    /// One ray's samples to colour and depth (the float `composite_ray`).
    fn composite(&self, s: &[i32], c: [&[i16]; 3], z: &[i32]) -> FixedRender {
        let n = s.len().min(z.len());
        // First sign change (both samples non-zero, as `s_k s_k+1 < 0`).
        let mut cut_z = i64::MAX;
        for k in 0..n.saturating_sub(1) {
            let (a, b) = (s[k], s[k + 1]);
            if (a > 0 && b < 0) || (a < 0 && b > 0) {
                cut_z = i64::from(z[k]) + self.geo.trunc;
                break;
            }
        }
        let kept = z[..n]
            .iter()
            .position(|&zk| i64::from(zk) >= cut_z)
            .unwrap_or(n);
        let mut sum = WEIGHT_EPS_Q30;
        let mut dz = 0i128;
        let mut dc = [0i128; 3];
        for k in 0..kept {
            let w = self.bell(s[k]);
            sum += w;
            dz += i128::from(w) * i128::from(z[k]);
            for ch in 0..3 {
                let v = c[ch].get(k).copied().unwrap_or(0).max(0);
                dc[ch] += i128::from(w) * i128::from(v);
            }
        }
        let den = i128::from(sum);
        let div = |x: i128| (x + den / 2).div_euclid(den);
        FixedRender {
            rgb: dc.map(|v| div(v).clamp(0, i128::from(super::COLOR_ONE)) as i16),
            depth: div(dz).clamp(i128::from(i32::MIN), i128::from(i32::MAX)) as i32,
            weight_sum: sum,
            kept: kept as u32,
        }
    }
}
