//! The fixed-point map reproduces the f32 map: SDF at points near the surface
//! and rendered depth of the training views, on a map trained with known poses.

mod common;
#[path = "common/room.rs"]
mod room;
#[path = "common/trained.rs"]
mod trained;

use qqslam_core::fixed_map::{
    from_q16, to_q16, FixedRay, FixedRender, FixedSceneMap, FixedScratch,
};
use qqslam_core::render::LossNormalizers;
use qqslam_core::scene::{ChunkScratch, Ray};
use qqslam_core::Arena;

#[test]
fn fixed_point_sdf_and_depth_match_f32() {
    let frames = 6;
    let slam = trained::trained(150, frames);
    let model = slam.model();
    let cfg = *model.config();
    let mut fbuf = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut fa = Arena::new(&mut fbuf);
    let mut fixed = FixedSceneMap::new(cfg, &mut fa).unwrap();
    fixed.export(model).unwrap();

    let cap = cfg.chunk_points();
    let mut cbuf = vec![0u8; ChunkScratch::plan(&cfg).unwrap().bytes()];
    let mut ca = Arena::new(&mut cbuf);
    let mut chunk = ChunkScratch::new(&cfg, &mut ca).unwrap();
    let mut xbuf = vec![0u8; FixedScratch::plan(&cfg, cap).bytes()];
    let mut xa = Arena::new(&mut xbuf);
    let mut xs = FixedScratch::new(&cfg, cap, &mut xa).unwrap();

    // SDF at points within 10 cm of the walls (the float path sees the same,
    // exactly representable, points).
    let n = 20_000;
    let pts = trained::near_surface_points(n, frames, 0.1, 7);
    let (mut max_d, mut sum_d) = (0.0f64, 0.0f64);
    let mut diffs = Vec::with_capacity(n);
    let mut soa = vec![0.0f32; 3 * cap];
    let mut q = vec![0i32; 3 * cap];
    let mut s_f = vec![0.0f32; cap];
    let mut s_q = vec![0i32; cap];
    let (mut same, mut max_same) = (0usize, 0.0f64);
    let mut start = 0;
    while start < n {
        let m = (n - start).min(cap);
        for a in 0..3 {
            for i in 0..m {
                let v = to_q16(pts[a * n + start + i]);
                q[a * m + i] = v;
                soa[a * m + i] = from_q16(v);
            }
        }
        model
            .query(&soa[..3 * m], m, &mut chunk, &mut s_f[..m], None)
            .unwrap();
        fixed
            .query(&q[..3 * m], m, &mut xs, &mut s_q[..m], None)
            .unwrap();
        for i in 0..m {
            let d = f64::from((from_q16(s_q[i]) - s_f[i]).abs());
            if chunk.code_ids()[i] == xs.code_ids(m)[i] {
                same += 1;
                max_same = max_same.max(d);
            }
            max_d = max_d.max(d);
            sum_d += d;
            diffs.push(d);
        }
        start += m;
    }
    diffs.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let mean_d = sum_d / n as f64;
    let p99 = diffs[n * 99 / 100];
    let t = f64::from(cfg.truncation);
    let same_share = same as f64 / n as f64;
    eprintln!(
        "SDF |fixed - f32| over {n} near-surface points: max {max_d:.5} mean {mean_d:.6} p99 {p99:.5} (truncation units; x{t} m); same code {:.3}%, max there {max_same:.5}",
        100.0 * same_share
    );
    // Bounds (measured: mean 1.1e-4, p99 3.8e-4, same code 99.9+%, see the report):
    // the chain of i16 quantizations (inputs 2^-14, weights ~12 bits of their
    // range, hidden activations 1/32767 of a guaranteed bound) gives ~1e-4 per
    // layer; a code chosen differently (near-ties of the nearest-code search,
    // shifted by the ~1e-5 feature and code rounding) changes the network input
    // discontinuously, which alone makes the maximum large.
    assert!(same_share > 0.99, "same code at only {same_share}");
    assert!(mean_d < 1e-3, "mean SDF difference {mean_d}");
    assert!(p99 < 3e-3, "p99 SDF difference {p99}");
    assert!(
        max_same < 2e-2,
        "max SDF difference with the same code {max_same}"
    );

    // Depth of every 2nd pixel of each training view, same sample depths in both.
    let k = trained::intrinsics();
    let per_ray = cfg.sampling.per_ray();
    let mut z = vec![0i32; per_ray];
    let (mut l1_fx, mut l1_fg, mut l1_xg, mut rays_n) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for pose in trained::poses(frames) {
        let (_, gt) = room::render(&k, &pose);
        let mut frays = Vec::new();
        let mut xrays = Vec::new();
        for v in (0..trained::H).step_by(2) {
            for u in (0..trained::W).step_by(2) {
                let d = pose.transform_vector(k.ray_direction(u as f32, v as f32));
                let x = FixedRay {
                    origin: pose.translation.to_array().map(to_q16),
                    dir: d.to_array().map(to_q16),
                    depth: to_q16(gt[(v * trained::W + u) as usize]),
                };
                frays.push((
                    Ray {
                        origin: x.origin.map(from_q16),
                        dir: x.dir.map(from_q16),
                        rgb: [0.0; 3],
                        depth: from_q16(x.depth),
                    },
                    gt[(v * trained::W + u) as usize],
                ));
                xrays.push(x);
            }
        }
        let mut out = vec![FixedRender::default(); xrays.len()];
        fixed.render(&xrays, &mut xs, &mut out).unwrap();
        for (chunk_rays, outs) in frays.chunks(cfg.chunk_rays).zip(out.chunks(cfg.chunk_rays)) {
            let rays: Vec<Ray> = chunk_rays.iter().map(|r| r.0).collect();
            let mut zf = Vec::with_capacity(rays.len() * per_ray);
            for r in &rays {
                fixed.sample_ray(to_q16(r.depth), &mut z);
                zf.extend(z.iter().map(|&v| from_q16(v)));
            }
            let norm = LossNormalizers {
                rays: rays.len() as u32,
                ..LossNormalizers::default()
            };
            model
                .chunk_loss(&rays, &zf, &norm, zf.len(), &mut chunk, None, false)
                .unwrap();
            let r = chunk.rendered();
            let nr = rays.len();
            for i in 0..nr {
                let df = f64::from(r[3 * nr + i]);
                let dx = f64::from(from_q16(outs[i].depth));
                let g = f64::from(chunk_rays[i].1);
                l1_fx += (df - dx).abs();
                l1_fg += (df - g).abs();
                l1_xg += (dx - g).abs();
                rays_n += 1;
            }
        }
    }
    let (l1_fx, l1_fg, l1_xg) = (
        l1_fx / rays_n as f64,
        l1_fg / rays_n as f64,
        l1_xg / rays_n as f64,
    );
    eprintln!(
        "depth L1 over {rays_n} rays: fixed vs f32 {:.3} mm, f32 vs GT {:.2} mm, fixed vs GT {:.2} mm",
        1e3 * l1_fx,
        1e3 * l1_fg,
        1e3 * l1_xg
    );
    // Rendering sums 43 bell weights (Q30 table, 3e-5 relative) of depths that
    // agree to 2^-16 m: sub-millimetre agreement, and the same error to GT.
    assert!(l1_fx < 5e-4, "depth L1 fixed vs f32 {l1_fx}");
    assert!(
        (l1_xg - l1_fg).abs() < 5e-4,
        "GT errors differ: {l1_xg} vs {l1_fg}"
    );
}
