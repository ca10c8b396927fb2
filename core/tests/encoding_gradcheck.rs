//! Finite-difference checks of every encoding's backward pass, w.r.t. its
//! parameters and w.r.t. the input point (away from cell boundaries), the
//! straight-through behaviour of the quantizers and the codebook losses.
#![allow(clippy::needless_range_loop)]

use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::hashgrid::{normalize_features, normalize_features_backward};
use qqslam_core::encoding::{
    CodeInit, Codebook, CodebookConfig, HashGrid, HashGridConfig, OneBlob, QueryConfig,
    QueryEncoder, QueryGrads, QueryScratch, SceneBound, TsdfMode,
};
use qqslam_core::rng::SplitMix64;
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage, TsdfVolume};
use qqslam_core::Arena;

fn rel_err(a: f64, b: f64) -> f64 {
    (a - b).abs() / a.abs().max(b.abs()).max(1e-2)
}

fn soa(pts: &[[f32; 3]]) -> Vec<f32> {
    let n = pts.len();
    let mut u = vec![0f32; 3 * n];
    for (i, p) in pts.iter().enumerate() {
        for d in 0..3 {
            u[d * n + i] = p[d];
        }
    }
    u
}

fn dot(a: &[f32], b: &[f32]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| f64::from(x) * f64::from(y))
        .sum()
}

/// Is `x * scale + 0.5` at least `margin` away from an integer?
fn off_boundary(x: f32, scale: f32, margin: f32) -> bool {
    let p = x * scale + 0.5;
    let f = p - p.floor();
    f > margin && f < 1.0 - margin
}

/// Largest step (at most 1e-2) that keeps `x * scale + 0.5` inside its cell
/// for every scale, with a safety factor.
fn step_inside_cells(x: f32, scales: impl Iterator<Item = f32>) -> f32 {
    let mut h = 1e-2f32;
    for s in scales {
        let p = x * s + 0.5;
        let f = p - p.floor();
        h = h.min(0.4 * f.min(1.0 - f) / s);
    }
    h
}

/// Richardson-extrapolated central difference `(4 D(h) - D(2h)) / 3` (O(h^4)),
/// with the exact f32 steps in the denominators.
fn richardson(x: &[f32], j: usize, h: f32, mut f: impl FnMut(&[f32]) -> f64) -> f64 {
    let mut d = |h: f32| {
        let (mut up, mut dn) = (x.to_vec(), x.to_vec());
        up[j] += h;
        dn[j] -= h;
        (f(&up) - f(&dn)) / (f64::from(up[j]) - f64::from(dn[j]))
    };
    let (d1, d2) = (d(h), d(2.0 * h));
    (4.0 * d1 - d2) / 3.0
}

fn grid_with_random_table(cfg: HashGridConfig, buf: &mut Vec<u8>) -> HashGrid<'_> {
    *buf = vec![0u8; HashGrid::plan(&cfg).bytes()];
    let mut arena = Arena::new(buf);
    let mut g = HashGrid::new(cfg, &mut arena, 5).unwrap();
    let mut rng = SplitMix64::new(17);
    for v in g.table_mut() {
        *v = rng.uniform(-0.5, 0.5);
    }
    g
}

#[test]
fn hashgrid_gradients_match_finite_differences() {
    let cfg = HashGridConfig::with_finest(8, 12, 4, 64.0);
    let mut buf = Vec::new();
    let grid = grid_with_random_table(cfg, &mut buf);
    let mut rng = SplitMix64::new(3);
    let mut pts = Vec::new();
    while pts.len() < 12 {
        let p = [rng.next_f32(), rng.next_f32(), rng.next_f32()];
        // Away from cell boundaries: at least 2% of a cell at every level.
        let ok = grid
            .levels()
            .iter()
            .all(|l| p.iter().all(|&x| off_boundary(x, l.scale, 0.02)));
        if ok {
            pts.push(p);
        }
    }
    let n = pts.len();
    let u = soa(&pts);
    let dim = grid.dim();
    let r: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut tg = vec![0f32; grid.table().len()];
    let mut du = vec![0f32; 3 * n];
    grid.backward(&u, n, &r, Some(&mut tg), Some(&mut du))
        .unwrap();
    // Table-only and input-only passes give the same numbers as the joint pass.
    let mut tg_only = vec![0f32; grid.table().len()];
    let mut du_only = vec![0f32; 3 * n];
    grid.backward(&u, n, &r, Some(&mut tg_only), None).unwrap();
    grid.backward(&u, n, &r, None, Some(&mut du_only)).unwrap();
    assert_eq!(tg_only, tg);
    assert_eq!(du_only, du);
    let loss = |g: &HashGrid, u: &[f32]| {
        let mut out = vec![0f32; dim * n];
        g.forward(u, n, &mut out).unwrap();
        dot(&out, &r)
    };
    // w.r.t. the input point. The grid is multilinear inside a cell, so a central
    // difference with the largest step that stays inside every level's cell is
    // exact up to rounding.
    for j in 0..3 * n {
        let h = step_inside_cells(u[j], grid.levels().iter().map(|l| l.scale));
        let (mut up, mut dn) = (u.clone(), u.clone());
        up[j] += h;
        dn[j] -= h;
        let step = f64::from(up[j]) - f64::from(dn[j]);
        let fd = (loss(&grid, &up) - loss(&grid, &dn)) / step;
        assert!(
            rel_err(fd, f64::from(du[j])) < 1e-3,
            "d/du[{j}]: fd {fd} vs {}",
            du[j]
        );
    }
    // w.r.t. the table: the entries the points touch, and a few they do not.
    let mut grid = grid;
    let touched: Vec<usize> = tg
        .iter()
        .enumerate()
        .filter(|(_, &v)| v != 0.0)
        .map(|(i, _)| i)
        .collect();
    assert!(touched.len() > 100);
    let mut checks: Vec<usize> = touched.iter().step_by(7).copied().collect();
    checks.extend([0usize, 1, tg.len() - 1]);
    for &k in &checks {
        let old = grid.table()[k];
        let hk = 1e-2f32;
        grid.table_mut()[k] = old + hk;
        let lp = loss(&grid, &u);
        grid.table_mut()[k] = old - hk;
        let lm = loss(&grid, &u);
        grid.table_mut()[k] = old;
        let step = f64::from(old + hk) - f64::from(old - hk);
        let fd = (lp - lm) / step;
        assert!(
            (fd - f64::from(tg[k])).abs() < 1e-3 * fd.abs().max(1e-1),
            "d/dtable[{k}]: fd {fd} vs {}",
            tg[k]
        );
    }
}

#[test]
fn normalisation_backward_matches_finite_differences() {
    let (dim, n) = (32usize, 11usize);
    let mut rng = SplitMix64::new(8);
    let x: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let r: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let f = |x: &[f32]| {
        let mut g = x.to_vec();
        let mut norms = vec![0f32; n];
        normalize_features(&mut g, dim, n, &mut norms).unwrap();
        (dot(&g, &r), g, norms)
    };
    let (_, g, norms) = f(&x);
    for i in 0..n {
        let s: f32 = (0..dim).map(|k| g[k * n + i] * g[k * n + i]).sum();
        assert!((s - 1.0).abs() < 1e-5);
    }
    let mut d = r.clone();
    normalize_features_backward(&g, dim, n, &norms, &mut d).unwrap();
    for j in (0..dim * n).step_by(3) {
        let fd = richardson(&x, j, 1e-2, |x| f(x).0);
        assert!(
            rel_err(fd, f64::from(d[j])) < 1e-3,
            "{j}: fd {fd} vs {}",
            d[j]
        );
    }
    // Tiny vectors (the 1e-4 table init) are normalised just as well.
    let tiny: Vec<f32> = x.iter().map(|v| v * 1e-4).collect();
    let (_, g2, _) = f(&tiny);
    for (a, b) in g2.iter().zip(&g) {
        assert!((a - b).abs() < 1e-5);
    }
}

#[test]
fn oneblob_gradient_matches_finite_differences() {
    let ob = OneBlob::new(16).unwrap();
    let mut rng = SplitMix64::new(4);
    let pts: Vec<[f32; 3]> = (0..10)
        .map(|_| [rng.next_f32(), rng.next_f32(), rng.next_f32()])
        .collect();
    let n = pts.len();
    let u = soa(&pts);
    let r: Vec<f32> = (0..48 * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut du = vec![0f32; 3 * n];
    ob.backward(&u, n, &r, &mut du).unwrap();
    let loss = |u: &[f32]| {
        let mut out = vec![0f32; 48 * n];
        ob.forward(u, n, &mut out).unwrap();
        dot(&out, &r)
    };
    for j in 0..3 * n {
        let fd = richardson(&u, j, 5e-4, loss);
        assert!(
            rel_err(fd, f64::from(du[j])) < 1e-3,
            "{j}: fd {fd} vs {}",
            du[j]
        );
    }
}

fn small_codebook(codes: u32, init: CodeInit, buf: &mut Vec<u8>) -> Codebook<'_> {
    let cfg = CodebookConfig {
        codes,
        dim: 32,
        init,
        lambda: 0.1,
    };
    *buf = vec![0u8; Codebook::plan(&cfg).bytes()];
    let mut arena = Arena::new(buf);
    Codebook::new(cfg, &mut arena, 21).unwrap()
}

#[test]
fn codebook_search_and_straight_through() {
    let mut buf = Vec::new();
    let cb = small_codebook(128, CodeInit::Bernoulli, &mut buf);
    let (dim, n) = (32usize, 37usize);
    let mut rng = SplitMix64::new(6);
    let mut g: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut norms = vec![0f32; n];
    normalize_features(&mut g, dim, n, &mut norms).unwrap();
    let mut e = vec![0f32; dim * n];
    let mut ids = vec![0u32; n];
    cb.forward(&g, n, &mut e, &mut ids).unwrap();
    for i in 0..n {
        // Brute-force nearest code in f64.
        let dist = |b: usize| -> f64 {
            (0..dim)
                .map(|f| f64::from(cb.codes()[b * dim + f] - g[f * n + i]).powi(2))
                .sum()
        };
        let best = (0..128)
            .min_by(|&a, &b| dist(a).total_cmp(&dist(b)))
            .unwrap();
        assert!(
            dist(ids[i] as usize) <= dist(best) + 1e-5,
            "point {i}: {} vs {best}",
            ids[i]
        );
        for f in 0..dim {
            assert_eq!(e[f * n + i], cb.codes()[ids[i] as usize * dim + f]);
        }
    }
    // Straight-through: dL/dg equals dL/de exactly.
    let d_e: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut d_g = vec![0f32; dim * n];
    cb.backward(&d_e, n, &mut d_g).unwrap();
    assert_eq!(d_g, d_e);
}

#[test]
fn commitment_loss_has_stop_gradient_structure() {
    let mut buf = Vec::new();
    let cb = small_codebook(16, CodeInit::Uniform, &mut buf);
    let (dim, n) = (32usize, 9usize);
    let mut rng = SplitMix64::new(7);
    let g: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-0.3, 0.3)).collect();
    let ids: Vec<u32> = (0..n).map(|_| rng.below(16)).collect();
    let w = 0.06f32;
    let mut dg = vec![0f32; dim * n];
    let mut dc = vec![0f32; 16 * dim];
    let l = cb
        .commitment_loss(&g, &ids, n, w, Some(&mut dg), Some(&mut dc))
        .unwrap();
    // Value: (1 + lambda) mean_i ||e_i - g_i||^2.
    let e = |i: usize, f: usize| f64::from(cb.codes()[ids[i] as usize * dim + f]);
    let sq: f64 = (0..n)
        .map(|i| {
            (0..dim)
                .map(|f| (e(i, f) - f64::from(g[f * n + i])).powi(2))
                .sum::<f64>()
        })
        .sum();
    assert!(rel_err(f64::from(l), 1.1 * sq / n as f64) < 1e-5);
    // The g-gradient is that of ||sg[e] - g||^2 only; the code gradient that of lambda ||e - sg[g]||^2.
    let term_g = |g: &[f32]| -> f64 {
        (0..n)
            .map(|i| {
                (0..dim)
                    .map(|f| (e(i, f) - f64::from(g[f * n + i])).powi(2))
                    .sum::<f64>()
            })
            .sum::<f64>()
            / n as f64
    };
    for j in (0..dim * n).step_by(5) {
        let h = 1e-3f32;
        let (mut up, mut dn) = (g.clone(), g.clone());
        up[j] += h;
        dn[j] -= h;
        let fd = f64::from(w) * (term_g(&up) - term_g(&dn)) / (f64::from(up[j]) - f64::from(dn[j]));
        assert!(
            rel_err(fd, f64::from(dg[j])) < 1e-3,
            "dg[{j}] fd {fd} vs {}",
            dg[j]
        );
    }
    let codes = cb.codes().to_vec();
    let term_e = |c: &[f32]| -> f64 {
        0.1 * (0..n)
            .map(|i| {
                (0..dim)
                    .map(|f| {
                        (f64::from(c[ids[i] as usize * dim + f]) - f64::from(g[f * n + i])).powi(2)
                    })
                    .sum::<f64>()
            })
            .sum::<f64>()
            / n as f64
    };
    for k in 0..16 * dim {
        let h = 1e-3f32;
        let (mut up, mut dn) = (codes.clone(), codes.clone());
        up[k] += h;
        dn[k] -= h;
        let fd = f64::from(w) * (term_e(&up) - term_e(&dn)) / (f64::from(up[k]) - f64::from(dn[k]));
        assert!(
            (fd - f64::from(dc[k])).abs() < 1e-3 * fd.abs().max(1e-3),
            "dc[{k}] fd {fd} vs {}",
            dc[k]
        );
    }
}

#[test]
fn diversity_loss_gradient_matches_finite_differences() {
    let mut buf = Vec::new();
    let mut cb = small_codebook(8, CodeInit::Bernoulli, &mut buf);
    let dim = 32;
    let weight = -1e-4f32;
    let mut dc = vec![0f32; 8 * dim];
    let l = cb.diversity_loss(weight, Some(&mut dc)).unwrap();
    // Value: all ordered pairs.
    let f = |c: &[f32]| -> f64 {
        let mut s = 0.0;
        for a in 0..8 {
            for b in 0..8 {
                s += (0..dim)
                    .map(|k| f64::from(c[a * dim + k] - c[b * dim + k]).powi(2))
                    .sum::<f64>()
                    .sqrt();
            }
        }
        s
    };
    let codes = cb.codes().to_vec();
    assert!(rel_err(f64::from(l), f(&codes)) < 1e-5);
    for k in 0..8 * dim {
        let fd = f64::from(weight) * richardson(&codes, k, 1e-2, f);
        assert!(
            (fd - f64::from(dc[k])).abs() < 1e-3 * fd.abs().max(1e-5),
            "dc[{k}] fd {fd} vs {}",
            dc[k]
        );
    }
    // Renormalisation restores unit length after a step.
    for v in cb.codes_mut() {
        *v *= 3.0;
    }
    cb.renormalize();
    for c in cb.codes().chunks_exact(dim) {
        assert!((c.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-5);
    }
}

/// A small volume with a fused fronto-parallel plane at z = 0.55 (bound [0, 1]^3).
fn plane_volume(buf: &mut Vec<u8>, bound: SceneBound, resolution: u32) -> TsdfVolume<'_> {
    let cfg = TsdfConfig {
        resolution,
        truncation_voxels: 6.0,
        storage: TsdfStorage::F32,
        empty_value: 1.0,
    };
    *buf = vec![0u8; TsdfVolume::plan(&cfg).bytes()];
    let mut arena = Arena::new(buf);
    let mut vol = TsdfVolume::new(cfg, bound, &mut arena).unwrap();
    let k = Intrinsics::new(40.0, 40.0, 31.5, 31.5, 64, 64).unwrap();
    // Camera at (0.5, 0.5, -0.2) looking along +z; a slanted plane z = 0.55 + 0.2 (x - 0.5).
    let pose = Pose {
        rotation: glam::Mat3::IDENTITY,
        translation: glam::Vec3::new(0.5, 0.5, -0.2),
    };
    let mut depth = vec![0f32; 64 * 64];
    for v in 0..64 {
        for u in 0..64 {
            let dx = (u as f32 - 31.5) / 40.0;
            // Ray x = 0.5 + dx z_c, plane z_w = z_c - 0.2 = 0.55 + 0.2 dx z_c.
            depth[v * 64 + u] = 0.75 / (1.0 - 0.2 * dx);
        }
    }
    let dv = DepthView::new(64, 64, &depth).unwrap();
    vol.fuse(&dv, &k, &pose).unwrap();
    vol
}

#[test]
fn tsdf_lookup_gradient_matches_finite_differences() {
    let mut buf = Vec::new();
    let vol = plane_volume(&mut buf, SceneBound::new([0.0; 3], [1.0; 3]), 48);
    let r1 = 47.0f32;
    let mut rng = SplitMix64::new(12);
    let mut pts = Vec::new();
    while pts.len() < 20 {
        let p = [
            0.3 + 0.4 * rng.next_f32(),
            0.3 + 0.4 * rng.next_f32(),
            0.45 + 0.2 * rng.next_f32(),
        ];
        if p.iter()
            .all(|&x| off_boundary(x, r1, 0.05) && off_boundary(x - 0.5 / r1, r1, 0.05))
        {
            pts.push(p);
        }
    }
    let n = pts.len();
    let u = soa(&pts);
    for tanh in [false, true] {
        let mut t = vec![0f32; n];
        let mut g = vec![0f32; 3 * n];
        vol.lookup(&u, n, tanh, &mut t, Some(&mut g)).unwrap();
        assert!(g.iter().any(|&x| x.abs() > 1.0), "the plane has a gradient");
        for j in 0..3 * n {
            let h = 1e-4f32;
            let (mut up, mut dn) = (u.clone(), u.clone());
            up[j] += h;
            dn[j] -= h;
            let (mut tp, mut tm) = (vec![0f32; n], vec![0f32; n]);
            vol.lookup(&up, n, tanh, &mut tp, None).unwrap();
            vol.lookup(&dn, n, tanh, &mut tm, None).unwrap();
            let i = j % n;
            let fd = (f64::from(tp[i]) - f64::from(tm[i])) / (f64::from(up[j]) - f64::from(dn[j]));
            assert!(
                rel_err(fd, f64::from(g[j])) < 1e-3 * 5.0,
                "tanh {tanh}, {j}: fd {fd} vs {}",
                g[j]
            );
        }
    }
}

/// The full query in continuous mode (no grid snapping, no codebook): d/dp of
/// `r . input` against central differences, through one-blob, hash grid,
/// normalisation and the TSDF prior.
#[test]
fn full_query_point_gradient_matches_finite_differences() {
    let bound = SceneBound::new([0.0; 3], [1.0; 3]);
    let mut tbuf = Vec::new();
    let vol = plane_volume(&mut tbuf, bound, 24);
    let mut cfg = QueryConfig::for_bound(bound, 1.0 / 64.0);
    cfg.grid = HashGridConfig::with_finest(16, 14, 8, 32.0);
    cfg.quantize_coords = false;
    cfg.use_codebook = false;
    cfg.tsdf = TsdfMode::Continuous;
    let mut buf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut enc = QueryEncoder::new(cfg, &mut arena).unwrap();
    let mut rng = SplitMix64::new(31);
    for v in enc.grid_mut().table_mut() {
        *v = rng.uniform(-0.5, 0.5);
    }
    let n = 32;
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, n).bytes()];
    let mut sarena = Arena::new(&mut sbuf);
    let mut scratch = QueryScratch::new(&cfg, n, &mut sarena).unwrap();
    let pts: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                0.3 + 0.4 * rng.next_f32(),
                0.3 + 0.4 * rng.next_f32(),
                0.45 + 0.2 * rng.next_f32(),
            ]
        })
        .collect();
    let p = soa(&pts);
    let dim = cfg.input_dim();
    let r: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut out = vec![0f32; dim * n];
    let loss = |p: &[f32], scratch: &mut QueryScratch, out: &mut Vec<f32>| {
        enc.forward(p, n, Some(&vol), scratch, out).unwrap();
        dot(out, &r)
    };
    loss(&p, &mut scratch, &mut out);
    let mut dp = vec![0f32; 3 * n];
    enc.backward(
        &r,
        &mut scratch,
        QueryGrads {
            table: None,
            points: Some(&mut dp),
        },
    )
    .unwrap();
    assert!(
        enc.backward(&r, &mut scratch, QueryGrads::default())
            .is_err(),
        "backward twice"
    );
    // Step: inside the cell of every hash level and of the TSDF grid (vertices at
    // k / 23, i.e. cells of scale 23 offset by half a cell relative to `x s + 0.5`).
    let scales: Vec<f32> = enc.grid().levels().iter().map(|l| l.scale).collect();
    let mut checked = 0;
    for j in 0..3 * n {
        let x = p[j];
        let h = step_inside_cells(x, scales.iter().copied())
            .min(step_inside_cells(x - 0.5 / 23.0, [23.0f32].into_iter()))
            / 2.0;
        if h < 4e-4 {
            // Too close to a cell boundary: the f32 outputs' rounding (~3e-8) would
            // dominate a shorter difference.
            continue;
        }
        checked += 1;
        let fd = richardson(&p, j, h, |q| loss(q, &mut scratch, &mut out));
        // Relative for entries above 1 (most are 10-100), absolute below: the f32
        // forward's rounding puts a ~1e-4 absolute floor under the difference.
        let err = (fd - f64::from(dp[j])).abs() / fd.abs().max(1.0);
        assert!(err < 1e-3, "dp[{j}]: fd {fd} vs {}", dp[j]);
    }
    assert!(checked >= 12, "only {checked} coordinates checked");
}

/// With snapping on, d/dp is the straight-through gradient: exactly what the
/// continuous query gives at the snapped point.
#[test]
fn coordinate_quantization_is_straight_through() {
    let bound = SceneBound::new([-1.0, -2.0, 0.0], [1.0, 2.0, 3.0]);
    let mut cfg = QueryConfig::for_bound(bound, 0.05);
    cfg.tsdf = TsdfMode::Off;
    cfg.coord_resolution = 101;
    let mut buf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut enc = QueryEncoder::new(cfg, &mut arena).unwrap();
    let mut rng = SplitMix64::new(2);
    for v in enc.grid_mut().table_mut() {
        *v = rng.uniform(-0.5, 0.5);
    }
    let n = 10;
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, n).bytes()];
    let mut sarena = Arena::new(&mut sbuf);
    let mut scratch = QueryScratch::new(&cfg, n, &mut sarena).unwrap();
    let ext = bound.extent();
    let pts: Vec<[f32; 3]> = (0..n)
        .map(|_| {
            [
                -1.0 + ext[0] * rng.next_f32(),
                -2.0 + ext[1] * rng.next_f32(),
                ext[2] * rng.next_f32(),
            ]
        })
        .collect();
    let p = soa(&pts);
    let dim = cfg.input_dim();
    let r: Vec<f32> = (0..dim * n).map(|_| rng.uniform(-1.0, 1.0)).collect();
    let mut out_q = vec![0f32; dim * n];
    enc.forward(&p, n, None, &mut scratch, &mut out_q).unwrap();
    let uq = scratch.quantized_coords().to_vec();
    // Snapped world points.
    let ps: Vec<f32> = (0..3 * n)
        .map(|j| bound.min[j / n] + uq[j] * ext[j / n])
        .collect();
    let mut dp_q = vec![0f32; 3 * n];
    let mut tg_q = vec![0f32; enc.grid().table().len()];
    enc.backward(
        &r,
        &mut scratch,
        QueryGrads {
            table: Some(&mut tg_q),
            points: Some(&mut dp_q),
        },
    )
    .unwrap();
    // Forward is piecewise constant: a small move of p changes nothing.
    let mut p2 = p.clone();
    for x in p2.iter_mut() {
        *x += 1e-5;
    }
    let mut out2 = vec![0f32; dim * n];
    enc.forward(&p2, n, None, &mut scratch, &mut out2).unwrap();
    assert_eq!(out_q, out2, "quantized forward ignores sub-vertex moves");
    // Same gradients as the unquantized query at the snapped point.
    let mut cfg_c = cfg;
    cfg_c.quantize_coords = false;
    let mut buf_c = vec![0u8; QueryEncoder::plan(&cfg_c).bytes()];
    let mut arena_c = Arena::new(&mut buf_c);
    let mut enc_c = QueryEncoder::new(cfg_c, &mut arena_c).unwrap();
    enc_c
        .grid_mut()
        .table_mut()
        .copy_from_slice(enc.grid().table());
    let mut out_c = vec![0f32; dim * n];
    enc_c
        .forward(&ps, n, None, &mut scratch, &mut out_c)
        .unwrap();
    let mut dp_c = vec![0f32; 3 * n];
    let mut tg_c = vec![0f32; enc.grid().table().len()];
    enc_c
        .backward(
            &r,
            &mut scratch,
            QueryGrads {
                table: Some(&mut tg_c),
                points: Some(&mut dp_c),
            },
        )
        .unwrap();
    for j in 0..3 * n {
        assert!(
            (dp_q[j] - dp_c[j]).abs() <= 1e-3 * dp_c[j].abs().max(1.0),
            "{j}: {} vs {}",
            dp_q[j],
            dp_c[j]
        );
    }
    for (a, b) in tg_q.iter().zip(&tg_c) {
        assert!((a - b).abs() <= 1e-4);
    }
    // Codebook on: the feature rows are codes, and the commitment loss adds its
    // gradient to the same hash-table path.
    enc.forward(&p, n, None, &mut scratch, &mut out_q).unwrap();
    let ids = scratch.code_ids().to_vec();
    for i in 0..n {
        for f in 0..32 {
            assert_eq!(
                out_q[f * n + i],
                enc.codebook().codes()[ids[i] as usize * 32 + f]
            );
        }
    }
    let mut dcodes = vec![0f32; enc.codebook().codes().len()];
    let lg = enc
        .commitment_loss(&mut scratch, 0.06, Some(&mut dcodes))
        .unwrap();
    assert!(lg > 0.0);
    let le = enc.diversity_loss(-1e-4, Some(&mut dcodes)).unwrap();
    assert!(le > 0.0);
    enc.record_usage(&scratch);
    assert_eq!(enc.codebook().usage().iter().sum::<u32>(), n as u32);
}
