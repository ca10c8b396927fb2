//! The QQ-SLAM loss over rendered rays (Eq. 9 of the paper, METHOD.md weights):
//! `L = L_I + 0.02 L_D + 0.06 L_g - 1e-4 L_e + 200 L_s + 2 L_s'`.
//!
//! `L_I` is the colour MSE over all rays and channels, `L_D` the depth MSE over
//! rays with valid depth, `L_s` the SDF error inside the band
//! `d - t <= z <= d + t` (the network's `s` is in truncation units, its target
//! `(d - z) / t`) and `L_s'` the free-space error for `z < d - t` (target 1), each
//! averaged over its own sample count.
//!
//! **Units.** `L_s` is measured in metres, `(s t - (d - z))^2`, and `L_s'` in
//! truncation units, `(s - 1)^2`, exactly as Co-SLAM's `get_sdf_loss`: the paper's
//! weights are Co-SLAM's (rgb 5, depth 0.1, sdf 1000, free space 10) divided by its
//! colour weight 5, which only balances if `L_s` is in metres. (Measuring `L_s` in
//! truncation units instead makes it 1/t^2 = 100 times stronger, which starves the
//! free-space term and leaves floaters in front of surfaces.) The codebook
//! terms `L_g`, `L_e` are computed by the encoder; their weights live here so one
//! struct holds them all.
//!
//! All means are over the whole batch, so the normalisers are counted once from
//! the sample depths before any network runs ([`LossNormalizers::count`]), and a
//! batch can be processed in chunks whose losses and gradients simply add up.

use super::composite::{composite_ray, composite_ray_backward};
use super::rays::{soa_rows, soa_rows_mut};
use crate::error::ShapeError;

/// Weights of the loss terms.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct LossWeights {
    /// Colour MSE `L_I` (1).
    pub rgb: f32,
    /// Depth MSE `L_D` (alpha = 0.02).
    pub depth: f32,
    /// Codebook commitment `L_g` (beta = 0.06).
    pub commitment: f32,
    /// Code diversity `L_e`, subtracted (gamma = 1e-4).
    pub diversity: f32,
    /// Near-surface SDF `L_s` (zeta = 200).
    pub sdf: f32,
    /// Free-space SDF `L_s'` (eta = 2).
    pub free_space: f32,
}

impl Default for LossWeights {
    fn default() -> Self {
        Self {
            rgb: 1.0,
            depth: 0.02,
            commitment: 0.06,
            diversity: 1e-4,
            sdf: 200.0,
            free_space: 2.0,
        }
    }
}

/// The loss terms of one batch, unweighted (accumulated in f64 so that sums over
/// tens of thousands of samples stay exact enough to compare runs and to take
/// finite differences).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LossTerms {
    /// `L_I`.
    pub rgb: f64,
    /// `L_D`.
    pub depth: f64,
    /// `L_s`.
    pub sdf: f64,
    /// `L_s'`.
    pub free_space: f64,
    /// `L_g`.
    pub commitment: f64,
    /// `L_e`.
    pub diversity: f64,
}

impl LossTerms {
    /// The weighted sum.
    #[must_use]
    pub fn total(&self, w: &LossWeights) -> f64 {
        f64::from(w.rgb) * self.rgb
            + f64::from(w.depth) * self.depth
            + f64::from(w.commitment) * self.commitment
            - f64::from(w.diversity) * self.diversity
            + f64::from(w.sdf) * self.sdf
            + f64::from(w.free_space) * self.free_space
    }

    /// Adds another chunk's terms.
    pub fn add(&mut self, o: &Self) {
        self.rgb += o.rgb;
        self.depth += o.depth;
        self.sdf += o.sdf;
        self.free_space += o.free_space;
        self.commitment += o.commitment;
        self.diversity += o.diversity;
    }
}

/// Counts that the batch means divide by.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LossNormalizers {
    /// Rays in the batch.
    pub rays: u32,
    /// Rays with valid depth.
    pub depth_rays: u32,
    /// Samples inside the band `|d - z| < t`.
    pub band_samples: u32,
    /// Samples in free space `z < d - t`.
    pub free_samples: u32,
}

/// Where a sample lies relative to the observed surface.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SampleZone {
    /// `z < d - t`: free space, SDF target 1.
    Free,
    /// `d - t <= z <= d + t` (inclusive, as Co-SLAM): SDF target `(d - z) / t`
    /// (error measured in metres).
    Band,
    /// `z > d + t`: behind the surface, unsupervised.
    Behind,
}

/// Classifies sample depth `z` against observed depth `d` and truncation `t`.
#[inline]
#[must_use]
pub fn classify(z: f32, d: f32, t: f32) -> SampleZone {
    if z < d - t {
        SampleZone::Free
    } else if z > d + t {
        SampleZone::Behind
    } else {
        SampleZone::Band
    }
}

#[inline]
fn valid_depth(d: f32) -> bool {
    d.is_finite() && d > 0.0
}

impl LossNormalizers {
    /// Counts over a batch: `z` is `rays * per_ray` sample depths, `depth` one
    /// target depth per ray.
    pub fn count(z: &[f32], depth: &[f32], per_ray: usize, truncation: f32) -> Self {
        let mut n = Self::default();
        for (r, &d) in depth.iter().enumerate() {
            n.rays += 1;
            if !valid_depth(d) {
                continue;
            }
            n.depth_rays += 1;
            let Some(zr) = z.get(r * per_ray..(r + 1) * per_ray) else {
                break;
            };
            for &zk in zr {
                match classify(zk, d, truncation) {
                    SampleZone::Free => n.free_samples += 1,
                    SampleZone::Band => n.band_samples += 1,
                    SampleZone::Behind => {}
                }
            }
        }
        n
    }

    /// Adds another chunk's counts.
    pub fn add(&mut self, o: &Self) {
        self.rays += o.rays;
        self.depth_rays += o.depth_rays;
        self.band_samples += o.band_samples;
        self.free_samples += o.free_samples;
    }
}

/// Observed colour and depth per ray of a chunk (SoA).
#[derive(Clone, Copy, Debug)]
pub struct RayTargets<'a> {
    /// Target colour, `3 x R` (channel rows), in [0, 1].
    pub rgb: &'a [f32],
    /// Target depth per ray, metres; `<= 0` or non-finite: none.
    pub depth: &'a [f32],
}

/// Renders a chunk of `R` rays, accumulates the loss terms into `terms`, and
/// *overwrites* `d_sdf` (`R*N`) and `d_rgb` (`3 x R*N`) with dL/d(sdf) and
/// dL/d(colour) of every sample. `sdf` is the network's SDF row, `rgb` its three
/// colour rows, `z` the sample depths; `weights` (`R*N`) is scratch. When
/// `rendered` is given, it receives colour rows and depth per ray (`4 x R`).
#[allow(clippy::too_many_arguments)]
pub fn render_loss_chunk(
    truncation: f32,
    per_ray: usize,
    w: &LossWeights,
    norm: &LossNormalizers,
    sdf: &[f32],
    rgb: &[f32],
    z: &[f32],
    targets: RayTargets<'_>,
    weights: &mut [f32],
    d_sdf: &mut [f32],
    d_rgb: &mut [f32],
    terms: &mut LossTerms,
    rendered: Option<&mut [f32]>,
) -> Result<(), ShapeError> {
    let rays = targets.depth.len();
    // Checked: a wrapped product would pass the length checks with short buffers.
    let pts = rays
        .checked_mul(per_ray)
        .filter(|p| p.checked_mul(3).is_some())
        .ok_or(ShapeError::TooLarge {
            got: per_ray,
            max: usize::MAX / 3 / rays.max(1),
        })?;
    crate::error::check_len(targets.rgb, 3 * rays)?;
    crate::error::check_len(sdf, pts)?;
    crate::error::check_len(rgb, 3 * pts)?;
    crate::error::check_len(z, pts)?;
    crate::error::check_len(weights, pts)?;
    crate::error::check_len(d_sdf, pts)?;
    crate::error::check_len(d_rgb, 3 * pts)?;
    if let Some(r) = rendered.as_deref() {
        crate::error::check_len(r, 4 * rays)?;
    }
    d_sdf.fill(0.0);
    d_rgb.fill(0.0);
    let inv = |c: u32| if c > 0 { 1.0 / c as f32 } else { 0.0 };
    let rgb_scale = inv(norm.rays * 3);
    let depth_scale = inv(norm.depth_rays);
    let band_scale = inv(norm.band_samples);
    let free_scale = inv(norm.free_samples);
    // The length checks above make every row and span below exist: the
    // checked forms only keep the loop free of panic paths.
    let short = ShapeError::Length {
        expected: 3 * pts,
        got: d_rgb.len(),
    };
    let [dr0, dr1, dr2] = soa_rows_mut(d_rgb, pts).ok_or(short)?;
    let [c0, c1, c2] = soa_rows(rgb, pts).ok_or(short)?;
    let target_rgb = soa_rows(targets.rgb, rays).ok_or(short)?;
    let mut rendered = rendered.and_then(|b| {
        let (rgb_rows, depth) = b.split_at_mut_checked(3 * rays)?;
        Some((soa_rows_mut(rgb_rows, rays)?, depth))
    });
    for (r, &d) in targets.depth.iter().enumerate() {
        let span = r * per_ray..(r + 1) * per_ray;
        let (Some(s), Some(zr), Some(c), Some(wr)) = (
            sdf.get(span.clone()),
            z.get(span.clone()),
            c0.get(span.clone())
                .zip(c1.get(span.clone()))
                .zip(c2.get(span.clone())),
            weights.get_mut(span.clone()),
        ) else {
            continue;
        };
        let ((c0, c1), c2) = c;
        let c = [c0, c1, c2];
        let out = composite_ray(truncation, s, c, zr, wr);
        let mut grad_color = [0.0f32; 3];
        for ch in 0..3 {
            let t = target_rgb[ch].get(r).copied().unwrap_or(0.0);
            let e = out.color[ch] - t;
            terms.rgb += f64::from(e * e) * f64::from(rgb_scale);
            grad_color[ch] = w.rgb * 2.0 * e * rgb_scale;
        }
        let mut grad_depth = 0.0;
        if valid_depth(d) {
            let e = out.depth - d;
            terms.depth += f64::from(e * e) * f64::from(depth_scale);
            grad_depth = w.depth * 2.0 * e * depth_scale;
        }
        if let Some(([b0, b1, b2], bd)) = rendered.as_mut() {
            let rows = [&mut **b0, &mut **b1, &mut **b2, &mut **bd];
            let vals = [out.color[0], out.color[1], out.color[2], out.depth];
            for (row, v) in rows.into_iter().zip(vals) {
                if let Some(x) = row.get_mut(r) {
                    *x = v;
                }
            }
        }
        let (Some(ds), Some(d0), Some(d1), Some(d2)) = (
            d_sdf.get_mut(span.clone()),
            dr0.get_mut(span.clone()),
            dr1.get_mut(span.clone()),
            dr2.get_mut(span.clone()),
        ) else {
            continue;
        };
        composite_ray_backward(
            truncation,
            s,
            c,
            zr,
            wr,
            &out,
            grad_color,
            grad_depth,
            ds,
            [d0, d1, d2],
        );
        if valid_depth(d) {
            for ((&zk, &sk), dsk) in zr.iter().zip(s).zip(ds.iter_mut()) {
                match classify(zk, d, truncation) {
                    SampleZone::Free => {
                        let e = sk - 1.0;
                        terms.free_space += f64::from(e * e) * f64::from(free_scale);
                        *dsk += w.free_space * 2.0 * e * free_scale;
                    }
                    SampleZone::Band => {
                        // Metres: (s t - (d - z)), d/ds = t.
                        let e = sk * truncation - (d - zk);
                        terms.sdf += f64::from(e * e) * f64::from(band_scale);
                        *dsk += w.sdf * 2.0 * e * truncation * band_scale;
                    }
                    SampleZone::Behind => {}
                }
            }
        }
    }
    Ok(())
}
