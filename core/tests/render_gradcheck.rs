//! Finite-difference checks of the volume renderer + loss backward (to every
//! sample's SDF and colour) and of the pose gradient.

mod common;

use common::TestRng;
use qqslam_core::camera::Pose;
use qqslam_core::glam::Vec3;
use qqslam_core::render::{
    pose_gradient_left, render_loss_chunk, sample_ray, LossNormalizers, LossTerms, LossWeights,
    RayTargets, SamplingConfig,
};

struct Chunk {
    per_ray: usize,
    z: Vec<f32>,
    depth: Vec<f32>,
    target_rgb: Vec<f32>,
    sdf: Vec<f32>,
    rgb: Vec<f32>,
}

fn make_chunk(rays: usize, seed: u64) -> Chunk {
    let cfg = SamplingConfig {
        near: 0.2,
        far: 3.0,
        ..SamplingConfig::default()
    };
    let per_ray = cfg.per_ray();
    let mut rng = TestRng::new(seed);
    let mut z = vec![0.0; rays * per_ray];
    let mut depth = vec![0.0; rays];
    for r in 0..rays {
        // Every fourth ray has no depth.
        depth[r] = if r % 4 == 3 { 0.0 } else { rng.range(0.5, 2.5) };
        sample_ray(
            &cfg,
            depth[r],
            &mut || rng.uniform(),
            &mut z[r * per_ray..(r + 1) * per_ray],
        );
    }
    // A plausible SDF: (depth - z) / t with noise, clamped, so rays cross a surface.
    let mut sdf = vec![0.0; rays * per_ray];
    for r in 0..rays {
        let d = if depth[r] > 0.0 { depth[r] } else { 1.5 };
        for k in 0..per_ray {
            let i = r * per_ray + k;
            sdf[i] = ((d - z[i]) / 0.1).clamp(-1.0, 1.0) * 0.8 + rng.range(-0.2, 0.2);
        }
    }
    let rgb = rng.vec(3 * rays * per_ray, 0.05, 0.95);
    let target_rgb = rng.vec(3 * rays, 0.0, 1.0);
    Chunk {
        per_ray,
        z,
        depth,
        target_rgb,
        sdf,
        rgb,
    }
}

fn loss(
    c: &Chunk,
    sdf: &[f32],
    rgb: &[f32],
    norm: &LossNormalizers,
    w: &LossWeights,
) -> (f32, Vec<f32>, Vec<f32>) {
    let pts = c.z.len();
    let mut weights = vec![0.0; pts];
    let mut d_sdf = vec![0.0; pts];
    let mut d_rgb = vec![0.0; 3 * pts];
    let mut terms = LossTerms::default();
    let targets = RayTargets {
        rgb: &c.target_rgb,
        depth: &c.depth,
    };
    render_loss_chunk(
        0.1,
        c.per_ray,
        w,
        norm,
        sdf,
        rgb,
        &c.z,
        targets,
        &mut weights,
        &mut d_sdf,
        &mut d_rgb,
        &mut terms,
        None,
    )
    .unwrap();
    (terms.total(w) as f32, d_sdf, d_rgb)
}

/// Independent f64 restatement of the chunk loss (METHOD.md "Rendering" and "Losses").
fn loss64(c: &Chunk, sdf: &[f64], rgb: &[f64], norm: &LossNormalizers, w: &LossWeights) -> f64 {
    let t = 0.1f64;
    let n = c.per_ray;
    let rays = c.depth.len();
    let pts = rays * n;
    let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
    let (mut li, mut ld, mut ls, mut lf) = (0.0, 0.0, 0.0, 0.0);
    for r in 0..rays {
        let s = &sdf[r * n..(r + 1) * n];
        let z: Vec<f64> = c.z[r * n..(r + 1) * n].iter().map(|&v| v as f64).collect();
        let mut cut = f64::INFINITY;
        for k in 0..n - 1 {
            if s[k] * s[k + 1] < 0.0 {
                cut = (c.z[r * n + k] + 0.1f32) as f64;
                break;
            }
        }
        let wts: Vec<f64> = (0..n)
            .map(|k| {
                if z[k] < cut {
                    sig(s[k] / t) * sig(-s[k] / t)
                } else {
                    0.0
                }
            })
            .collect();
        let sum: f64 = wts.iter().sum::<f64>() + 1e-8;
        for ch in 0..3 {
            let col: f64 = (0..n)
                .map(|k| wts[k] / sum * rgb[ch * pts + r * n + k])
                .sum();
            li += (col - c.target_rgb[ch * rays + r] as f64).powi(2);
        }
        let d = c.depth[r] as f64;
        if d > 0.0 {
            let dep: f64 = (0..n).map(|k| wts[k] / sum * z[k]).sum();
            ld += (dep - d).powi(2);
            for k in 0..n {
                // The zone is a discrete mask: decide it with the same f32 arithmetic.
                let (zf, df) = (c.z[r * n + k], c.depth[r]);
                if zf < df - 0.1 {
                    lf += (s[k] - 1.0).powi(2);
                } else if zf <= df + 0.1 {
                    ls += (s[k] * t - (d - z[k])).powi(2);
                }
            }
        }
    }
    w.rgb as f64 * li / (3.0 * norm.rays as f64)
        + w.depth as f64 * ld / norm.depth_rays as f64
        + w.sdf as f64 * ls / norm.band_samples as f64
        + w.free_space as f64 * lf / norm.free_samples as f64
}

#[test]
fn render_loss_backward_matches_finite_differences() {
    let c = make_chunk(12, 5);
    let w = LossWeights::default();
    let norm = LossNormalizers::count(&c.z, &c.depth, c.per_ray, 0.1);
    assert!(norm.band_samples > 0 && norm.free_samples > 0 && norm.depth_rays == 9);
    let (total, d_sdf, d_rgb) = loss(&c, &c.sdf, &c.rgb, &norm, &w);
    let s64: Vec<f64> = c.sdf.iter().map(|&v| v as f64).collect();
    let c64: Vec<f64> = c.rgb.iter().map(|&v| v as f64).collect();
    let l0 = loss64(&c, &s64, &c64, &norm, &w);
    assert!(
        (l0 - total as f64).abs() < 1e-5 * l0.abs(),
        "forward: {l0} vs {total}"
    );
    let h = 1e-6;
    let mut num = Vec::new();
    let mut ana = Vec::new();
    for i in 0..c.sdf.len() {
        // Stay away from the first-surface cut, which is piecewise constant in s.
        if c.sdf[i].abs() < 1e-4 {
            continue;
        }
        let mut a = s64.clone();
        let mut b = s64.clone();
        a[i] += h;
        b[i] -= h;
        num.push((loss64(&c, &a, &c64, &norm, &w) - loss64(&c, &b, &c64, &norm, &w)) / (2.0 * h));
        ana.push(d_sdf[i] as f64);
    }
    for i in (0..c.rgb.len()).step_by(3) {
        let mut a = c64.clone();
        let mut b = c64.clone();
        a[i] += h;
        b[i] -= h;
        num.push((loss64(&c, &s64, &a, &norm, &w) - loss64(&c, &s64, &b, &norm, &w)) / (2.0 * h));
        ana.push(d_rgb[i] as f64);
    }
    let scale = num.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // Relative error, with an absolute floor of 1% of the largest gradient: the f32
    // backward is exact to ~1e-5 of the largest gradient (summing 43 weighted terms
    // that partly cancel), which bounds the relative error of small ones near 1e-3.
    let worst = common::max_rel_err(&num, &ana, 1e-2 * scale);
    assert!(
        worst < 2e-3,
        "worst relative error {worst:.3e} over {} gradients",
        num.len()
    );
}

#[test]
fn chunks_add_up_to_the_whole_batch() {
    let c = make_chunk(16, 9);
    let w = LossWeights::default();
    let norm = LossNormalizers::count(&c.z, &c.depth, c.per_ray, 0.1);
    let (whole, ds_whole, _) = loss(&c, &c.sdf, &c.rgb, &norm, &w);
    // Same batch as two chunks of 8 rays with the batch normalisers.
    let n = c.per_ray;
    let half = |lo: usize, hi: usize| Chunk {
        per_ray: n,
        z: c.z[lo * n..hi * n].to_vec(),
        depth: c.depth[lo..hi].to_vec(),
        target_rgb: (0..3)
            .flat_map(|ch| c.target_rgb[ch * 16 + lo..ch * 16 + hi].to_vec())
            .collect(),
        sdf: c.sdf[lo * n..hi * n].to_vec(),
        rgb: (0..3)
            .flat_map(|ch| c.rgb[ch * 16 * n + lo * n..ch * 16 * n + hi * n].to_vec())
            .collect(),
    };
    let (a, b) = (half(0, 8), half(8, 16));
    let (la, dsa, _) = loss(&a, &a.sdf, &a.rgb, &norm, &w);
    let (lb, dsb, _) = loss(&b, &b.sdf, &b.rgb, &norm, &w);
    assert!((la + lb - whole).abs() < 1e-5 * whole.abs().max(1.0));
    let joined: Vec<f32> = dsa.into_iter().chain(dsb).collect();
    for (x, y) in joined.iter().zip(&ds_whole) {
        assert!((x - y).abs() <= 1e-6 * y.abs().max(1.0));
    }
}

#[test]
fn pose_gradient_matches_finite_differences() {
    let mut rng = TestRng::new(3);
    let n = 50;
    let pts: Vec<Vec3> = (0..n)
        .map(|_| {
            Vec3::new(
                rng.range(-1.0, 1.0),
                rng.range(-1.0, 1.0),
                rng.range(0.5, 3.0),
            )
        })
        .collect();
    let a = Vec3::new(0.3, -0.7, 0.2);
    // L(xi) = sum a.p + 0.5 |p|^2 over p = exp(xi) p0.
    let l = |xi: [f32; 6]| -> f64 {
        let t = Pose::exp(xi);
        pts.iter()
            .map(|&p| {
                let q = t.transform_point(p);
                (a.dot(q) + 0.5 * q.length_squared()) as f64
            })
            .sum()
    };
    let mut soa = vec![0.0; 3 * n];
    let mut g = vec![0.0; 3 * n];
    for (i, p) in pts.iter().enumerate() {
        let gi = a + *p;
        for d in 0..3 {
            soa[d * n + i] = p[d];
            g[d * n + i] = gi[d];
        }
    }
    let ana = pose_gradient_left(&soa, &g, n);
    for j in 0..6 {
        let h = 1e-3;
        let mut xp = [0.0; 6];
        let mut xm = [0.0; 6];
        xp[j] = h;
        xm[j] = -h;
        let num = (l(xp) - l(xm)) / (2.0 * h as f64);
        let err = (num - ana[j] as f64).abs() / num.abs().max(1.0);
        assert!(
            err < 2e-3,
            "component {j}: numeric {num} analytic {}",
            ana[j]
        );
    }
}
