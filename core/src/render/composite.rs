//! SDF samples to a rendered colour and depth (QQ-SLAM Eq. 5-6):
//! `w_n = sigmoid(s_n / t) * sigmoid(-s_n / t)` with `s` in units of the
//! truncation distance and `t` the truncation (0.1), samples beyond the first
//! sign change of `s` plus `t` (metres along the ray) zeroed, weights normalised.
//!
//! Unlike Co-SLAM's `argmax` (which, on a ray with no sign change, cuts at the
//! *first* sample), a ray whose SDF never changes sign keeps all its samples.

use crate::math;

/// Per-ray output of [`composite_ray`], with what the backward pass needs.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RayRender {
    /// Rendered colour.
    pub color: [f32; 3],
    /// Rendered depth, metres.
    pub depth: f32,
    /// Sum of the masked, unnormalised weights (plus 1e-8): small where the ray
    /// crosses no surface.
    pub weight_sum: f32,
    /// Samples kept by the first-surface cut (the rest have zero weight).
    pub kept: usize,
}

const WEIGHT_EPS: f32 = 1e-8;

/// Index of the first sample past the first-surface cut.
pub(crate) fn cut_index(s: &[f32], z: &[f32], truncation: f32) -> usize {
    let n = s.len().min(z.len());
    let cut_z = s
        .windows(2)
        .zip(z)
        .take(n.saturating_sub(1))
        .find(|(w, _)| matches!(w, [a, b] if a * b < 0.0))
        .map_or(f32::INFINITY, |(_, &zk)| zk + truncation);
    // z is sorted, so the kept samples are a prefix.
    z.iter().take(n).position(|&zk| zk >= cut_z).unwrap_or(n)
}

/// Renders one ray. `s`, `z` and each colour channel `c[ch]` hold the ray's `N`
/// samples; `weights` (`N`) receives the normalised weights for the backward pass.
pub fn composite_ray(
    truncation: f32,
    s: &[f32],
    c: [&[f32]; 3],
    z: &[f32],
    weights: &mut [f32],
) -> RayRender {
    let n = s
        .len()
        .min(z.len())
        .min(weights.len())
        .min(c[0].len())
        .min(c[1].len())
        .min(c[2].len());
    let kept = cut_index(&s[..n], &z[..n], truncation);
    let inv_t = 1.0 / truncation;
    let mut sum = WEIGHT_EPS;
    for (k, (wk, &sk)) in weights.iter_mut().zip(s).take(n).enumerate() {
        let w = if k < kept {
            let sp = math::sigmoid(sk * inv_t);
            sp * (1.0 - sp)
        } else {
            0.0
        };
        *wk = w;
        sum += w;
    }
    let inv = 1.0 / sum;
    let mut out = RayRender {
        weight_sum: sum,
        kept,
        ..RayRender::default()
    };
    let [c0, c1, c2] = c;
    let samples = weights.iter_mut().zip(c0).zip(c1).zip(c2).zip(z);
    for ((((wk, &r), &g), &b), &zk) in samples.take(n) {
        let w = *wk * inv;
        *wk = w;
        out.color[0] += w * r;
        out.color[1] += w * g;
        out.color[2] += w * b;
        out.depth += w * zk;
    }
    out
}

/// Backward of [`composite_ray`]: given dL/d(colour) and dL/d(depth), *adds*
/// dL/ds into `ds` and dL/dc into `dc` (each `N`). `weights` and `render` are what
/// the forward returned.
#[allow(clippy::too_many_arguments)]
pub fn composite_ray_backward(
    truncation: f32,
    s: &[f32],
    c: [&[f32]; 3],
    z: &[f32],
    weights: &[f32],
    render: &RayRender,
    grad_color: [f32; 3],
    grad_depth: f32,
    ds: &mut [f32],
    dc: [&mut [f32]; 3],
) {
    let [dc0, dc1, dc2] = dc;
    let n = s
        .len()
        .min(z.len())
        .min(weights.len())
        .min(ds.len())
        .min(dc0.len())
        .min(dc1.len())
        .min(dc2.len());
    let n = n.min(c[0].len()).min(c[1].len()).min(c[2].len());
    let kept = render.kept.min(n);
    // g_k = dL/d(normalised weight k), from sample k's colour and depth.
    let [c0, c1, c2] = c;
    let samples = || c0.iter().zip(c1).zip(c2).zip(z).take(n);
    let g = |(((&r, &gr), &b), &zk): (((&f32, &f32), &f32), &f32)| {
        grad_color[0] * r + grad_color[1] * gr + grad_color[2] * b + grad_depth * zk
    };
    let mut dot = 0.0;
    for (sample, &w) in samples().zip(weights).take(kept) {
        dot += g(sample) * w;
    }
    let inv_t = 1.0 / truncation;
    let inv_sum = 1.0 / render.weight_sum;
    let outs = ds.iter_mut().zip(dc0).zip(dc1).zip(dc2);
    let ins = samples().zip(weights).zip(s);
    for (k, (((sample, &w_norm), &sk), (((dsk, d0), d1), d2))) in ins.zip(outs).enumerate() {
        *d0 += w_norm * grad_color[0];
        *d1 += w_norm * grad_color[1];
        *d2 += w_norm * grad_color[2];
        if k < kept {
            let sp = math::sigmoid(sk * inv_t);
            let w = sp * (1.0 - sp);
            let dl_dw = (g(sample) - dot) * inv_sum;
            *dsk += dl_dw * w * (1.0 - 2.0 * sp) * inv_t;
        }
    }
}
