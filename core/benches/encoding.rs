//! Throughput of the quantized query for one tracking batch (1024 rays x 43
//! samples = 44 032 points): forward, forward + backward, per-stage times and
//! the share spent in hash-grid gather/scatter.
//!
//! Run: `cargo bench -p qqslam-core --bench encoding`

use glam::{Quat, Vec3};
use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::hashgrid::{normalize_features, normalize_features_backward};
use qqslam_core::encoding::{QueryConfig, QueryEncoder, QueryGrads, QueryScratch, SceneBound};
use qqslam_core::rng::SplitMix64;
use qqslam_core::tsdf::{TsdfConfig, TsdfVolume};
use qqslam_core::Arena;
use std::hint::black_box;
use std::time::Instant;

const N: usize = 1024 * 43;

/// (busy seconds of the whole machine, CPU seconds of this process) from /proc.
fn cpu_counters() -> Option<(f64, f64)> {
    let hz = 100.0; // USER_HZ on Linux
    let stat = std::fs::read_to_string("/proc/stat").ok()?;
    let v: Vec<f64> = stat
        .lines()
        .next()?
        .split_whitespace()
        .skip(1)
        .filter_map(|x| x.parse().ok())
        .collect();
    // user nice system irq softirq steal
    let busy =
        (v.first()? + v.get(1)? + v.get(2)? + v.get(5)? + v.get(6)? + v.get(7).unwrap_or(&0.0))
            / hz;
    let me = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = me.rsplit(')').next()?;
    let f: Vec<f64> = rest
        .split_whitespace()
        .filter_map(|x| x.parse().ok())
        .collect();
    // Fields after the command: state is not numeric, so utime/stime are f[10], f[11].
    Some((busy, (f.get(10)? + f.get(11)?) / hz))
}

/// Wall time (seconds) of `reps` runs after 2 warm-ups: the minimum, which is
/// the figure least disturbed by other processes on a shared machine (set
/// `QQ_BENCH_MEDIAN=1` for the median).
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    for _ in 0..2 {
        f();
    }
    let mut ts: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .collect();
    ts.sort_by(f64::total_cmp);
    if std::env::var("QQ_BENCH_MEDIAN").is_ok() {
        ts[reps / 2]
    } else {
        ts[0]
    }
}

fn main() {
    let t_start = Instant::now();
    let c_start = cpu_counters();
    let reps: usize = std::env::var("QQ_BENCH_REPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(15);
    // Replica-like room bound, 2 cm finest hash voxels, TSDF 256^3 fixed-point.
    // The camera sits at the origin looking along +z; rays reach 4 m.
    let bound = SceneBound::new([-4.0, -3.0, -1.0], [4.0, 3.0, 5.0]);
    let cfg = QueryConfig::for_bound(bound, 0.02);
    let tcfg = TsdfConfig::default();
    let mut mbuf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut sbuf = vec![0u8; QueryScratch::plan(&cfg, N).bytes()];
    let mut tbuf = vec![0u8; TsdfVolume::plan(&tcfg).bytes()];
    let mut marena = Arena::new(&mut mbuf);
    let mut sarena = Arena::new(&mut sbuf);
    let mut tarena = Arena::new(&mut tbuf);
    let mut enc = QueryEncoder::new(cfg, &mut marena).unwrap();
    let mut scratch = QueryScratch::new(&cfg, N, &mut sarena).unwrap();
    let mut vol = TsdfVolume::new(tcfg, bound, &mut tarena).unwrap();

    // Some structure in the table, as after a few mapping iterations.
    let mut rng = SplitMix64::new(7);
    for v in enc.grid_mut().table_mut() {
        *v = rng.uniform(-0.1, 0.1);
    }

    // A 640x480 frame of a wall 2.5 m away, fused once (also timed).
    let k = Intrinsics::new(600.0, 600.0, 319.5, 239.5, 640, 480).unwrap();
    let depth: Vec<f32> = (0..640 * 480)
        .map(|i| 2.5 + 0.3 * ((i % 640) as f32 / 640.0))
        .collect();
    let dv = DepthView::new(640, 480, &depth).unwrap();
    let pose = Pose::IDENTITY;
    let t_fuse = time(3, || {
        vol.fuse(&dv, &k, &pose).unwrap();
    });
    // The same frame from a camera turned 35 degrees about y and 25 about x,
    // as a hand-held camera usually is: its frustum fills less of its
    // axis-aligned box. Unfused again so the stages below see one volume.
    let tilted = Pose::from_quat_translation(
        Quat::from_rotation_y(35f32.to_radians()) * Quat::from_rotation_x(25f32.to_radians()),
        Vec3::new(-1.0, 1.0, 0.0),
    );
    let t_fuse_tilted = time(3, || {
        vol.fuse(&dv, &k, &tilted).unwrap();
        vol.unfuse(&dv, &k, &tilted).unwrap();
    }) / 2.0;

    // Ray samples: 1024 rays from the camera, 32 stratified in [0.1, 4] + 11 around the depth.
    let mut pts = vec![0f32; 3 * N];
    for r in 0..1024 {
        let (u, v) = (rng.uniform(20.0, 620.0), rng.uniform(20.0, 460.0));
        let dir = k.ray_direction(u, v);
        let d = 2.5 + 0.3 * (u / 640.0);
        for s in 0..43 {
            let z = if s < 32 {
                0.1 + (s as f32 + rng.next_f32()) * (3.9 / 32.0)
            } else {
                d - 0.1 + 0.2 * (s - 32) as f32 / 10.0
            };
            let p = pose.transform_point(dir * z);
            let i = r * 43 + s;
            pts[i] = p.x;
            pts[N + i] = p.y;
            pts[2 * N + i] = p.z;
        }
    }
    let dim = cfg.input_dim();
    let mut out = vec![0f32; dim * N];
    let d_in: Vec<f32> = (0..dim * N).map(|_| rng.uniform(-1e-3, 1e-3)).collect();
    let mut table_grad = vec![0f32; enc.grid().table().len()];
    let mut code_grad = vec![0f32; enc.codebook().codes().len()];
    let mut d_points = vec![0f32; 3 * N];

    let t_fwd = time(reps, || {
        enc.forward(&pts, N, Some(&vol), &mut scratch, &mut out)
            .unwrap();
        black_box(&out);
    });
    let t_map = time(reps, || {
        enc.forward(&pts, N, Some(&vol), &mut scratch, &mut out)
            .unwrap();
        enc.commitment_loss(&mut scratch, 0.06, Some(&mut code_grad))
            .unwrap();
        enc.backward(
            &d_in,
            &mut scratch,
            QueryGrads {
                table: Some(&mut table_grad),
                points: Some(&mut d_points),
            },
        )
        .unwrap();
        black_box(&table_grad);
    });
    let t_track = time(reps, || {
        enc.forward(&pts, N, Some(&vol), &mut scratch, &mut out)
            .unwrap();
        enc.backward(
            &d_in,
            &mut scratch,
            QueryGrads {
                table: None,
                points: Some(&mut d_points),
            },
        )
        .unwrap();
        black_box(&d_points);
    });
    let t_div = time(reps, || {
        black_box(enc.diversity_loss(-1e-4, Some(&mut code_grad)).unwrap());
    });

    // Stages on the same batch.
    enc.forward(&pts, N, Some(&vol), &mut scratch, &mut out)
        .unwrap();
    let t_commit = time(reps, || {
        black_box(
            enc.commitment_loss(&mut scratch, 0.06, Some(&mut code_grad))
                .unwrap(),
        );
    });
    let uq = scratch.quantized_coords().to_vec();
    let fd = cfg.feature_dim();
    let mut u = vec![0f32; 3 * N];
    let mut uq2 = vec![0f32; 3 * N];
    let mut g = vec![0f32; fd * N];
    let mut norms = vec![0f32; N];
    let mut e = vec![0f32; fd * N];
    let mut ids = vec![0u32; N];
    let mut ob = vec![0f32; enc.oneblob().dim() * N];
    let mut t = vec![0f32; N];
    let mut tg = vec![0f32; 3 * N];
    let mut du = vec![0f32; 3 * N];
    let t_quant = time(reps, || {
        enc.quantizer().forward(&pts, N, &mut u, &mut uq2).unwrap()
    });
    let t_hash_f = time(reps, || enc.grid().forward(&uq, N, &mut g).unwrap());
    // The hash grid in a run's 516-point chunks (each chunk's positions
    // axis-major on their own): the forward with and without the Jacobian
    // tracking asks for, the backward to the table (mapping) and to the table
    // and the points (bundle adjustment's pose steps), in both kernel forms
    // alternating.
    let grid = enc.grid();
    let hash_chunk = 12 * 43;
    let u_chunks: Vec<Vec<f32>> = (0..N / hash_chunk)
        .map(|c| {
            (0..3)
                .flat_map(|d| uq[d * N + c * hash_chunk..d * N + (c + 1) * hash_chunk].to_vec())
                .collect()
        })
        .collect();
    let d_out_c: Vec<f32> = (0..grid.dim() * hash_chunk)
        .map(|_| rng.uniform(-1e-3, 1e-3))
        .collect();
    let mut out_c = vec![0f32; grid.dim() * hash_chunk];
    let mut jac_c = vec![0f32; grid.jacobian_len(hash_chunk)];
    let mut du_c = vec![0f32; 3 * hash_chunk];
    let mut grad_c = vec![0f32; grid.table().len()];
    #[derive(Clone, Copy)]
    enum HashPass {
        Features,
        Jacobian,
        Table,
        TableAndPoints,
    }
    let mut hash_forms = |pass: HashPass| {
        let mut run = || {
            for uc in &u_chunks {
                let n = hash_chunk;
                match pass {
                    HashPass::Features => grid.forward(uc, n, &mut out_c).unwrap(),
                    HashPass::Jacobian => grid
                        .forward_with_jacobian(uc, n, &mut out_c, &mut jac_c)
                        .unwrap(),
                    HashPass::Table => grid
                        .backward(uc, n, &d_out_c, Some(&mut grad_c), None)
                        .unwrap(),
                    HashPass::TableAndPoints => grid
                        .backward(uc, n, &d_out_c, Some(&mut grad_c), Some(&mut du_c))
                        .unwrap(),
                }
            }
            black_box((&out_c, &grad_c));
        };
        let (mut wide, mut build) = (f64::INFINITY, f64::INFINITY);
        for _ in 0..5 {
            wide = wide.min(time(reps.div_ceil(5), &mut run));
            qqslam_core::isa::limit(qqslam_core::isa::Isa::Build);
            build = build.min(time(reps.div_ceil(5), &mut run));
            qqslam_core::isa::limit(qqslam_core::isa::Isa::Avx512);
        }
        (wide, build)
    };
    let t_hash_forms = [
        ("features", hash_forms(HashPass::Features)),
        ("+ Jacobian", hash_forms(HashPass::Jacobian)),
        ("to table", hash_forms(HashPass::Table)),
        ("+ points", hash_forms(HashPass::TableAndPoints)),
    ];
    // Re-normalising already unit vectors is the same work as the first pass.
    let t_norm = time(reps, || {
        normalize_features(&mut g, fd, N, &mut norms).unwrap()
    });
    let t_cb = time(reps, || {
        enc.codebook().forward(&g, N, &mut e, &mut ids).unwrap()
    });
    // The same points in the chunks a run evaluates (the 7scenes preset's 12
    // rays x 43 samples), each chunk's features feature-major on their own.
    let chunk = 12 * 43;
    let chunks: Vec<Vec<f32>> = (0..N / chunk)
        .map(|c| {
            (0..fd)
                .flat_map(|f| {
                    g[f * N + c * chunk..f * N + (c + 1) * chunk]
                        .iter()
                        .copied()
                })
                .collect()
        })
        .collect();
    let mut time_chunks = || {
        time(reps, || {
            for gc in &chunks {
                let (e, ids) = (&mut e[..fd * chunk], &mut ids[..chunk]);
                enc.codebook().forward(gc, chunk, e, ids).unwrap();
            }
        })
    };
    let t_cb_chunks = time_chunks();
    // The same searches in the build's own form, timed beside the run-time one.
    qqslam_core::isa::limit(qqslam_core::isa::Isa::Build);
    let t_cb_chunks_build = time_chunks();
    let t_cb_build = time(reps, || {
        enc.codebook().forward(&g, N, &mut e, &mut ids).unwrap()
    });
    qqslam_core::isa::limit(qqslam_core::isa::Isa::Avx512);
    let t_ob_f = time(reps, || enc.oneblob().forward(&uq, N, &mut ob).unwrap());
    let t_tsdf = time(reps, || {
        vol.lookup(&uq, N, true, &mut t, Some(&mut tg)).unwrap()
    });
    let d_g: Vec<f32> = d_in[..fd * N].to_vec();
    let t_hash_b_table = time(reps, || {
        enc.grid()
            .backward(&uq, N, &d_g, Some(&mut table_grad), None)
            .unwrap();
    });
    let t_hash_b_both = time(reps, || {
        enc.grid()
            .backward(&uq, N, &d_g, Some(&mut table_grad), Some(&mut du))
            .unwrap();
    });
    let t_hash_b_du = time(reps, || {
        enc.grid()
            .backward(&uq, N, &d_g, None, Some(&mut du))
            .unwrap();
    });
    let mut dgn = d_g.clone();
    let t_norm_b = time(reps, || {
        dgn.copy_from_slice(&d_g);
        normalize_features_backward(&g, fd, N, &norms, &mut dgn).unwrap();
    });
    let t_ob_b = time(reps, || {
        enc.oneblob()
            .backward(&uq, N, &d_in[fd * N..(fd + 48) * N], &mut du)
            .unwrap();
    });

    let mp = |s: f64| N as f64 / s / 1e6;
    println!(
        "qqslam-core encoding benchmark: {N} points (1024 rays x 43), {} of {reps} runs, 1 thread",
        if std::env::var("QQ_BENCH_MEDIAN").is_ok() {
            "median"
        } else {
            "minimum"
        }
    );
    println!(
        "config: bound 8x6x6 m, hash 16 levels x 2, T=2^{}, finest {:.0}, {} codes, TSDF {}^3 {:?}",
        cfg.grid.log2_table_size,
        cfg.bound.max_extent() / 0.02,
        cfg.codebook.codes,
        tcfg.resolution,
        tcfg.storage
    );
    println!(
        "full query forward            {:8.2} ms  {:7.2} Mpoints/s",
        t_fwd * 1e3,
        mp(t_fwd)
    );
    println!(
        "forward+backward (mapping)    {:8.2} ms  {:7.2} Mpoints/s  (table + point grads, L_g)",
        t_map * 1e3,
        mp(t_map)
    );
    println!(
        "forward+backward (tracking)   {:8.2} ms  {:7.2} Mpoints/s  (point grads only)",
        t_track * 1e3,
        mp(t_track)
    );
    println!("stages (forward):");
    println!("  quantize                    {:8.3} ms", t_quant * 1e3);
    println!("  hash grid gather            {:8.3} ms", t_hash_f * 1e3);
    for (what, (wide, build)) in t_hash_forms {
        println!(
            "    {:<10} in {}-point chunks {:7.3} ms  ({}; the build form {:.3} ms, {:.2}x)",
            what,
            hash_chunk,
            wide * 1e3,
            qqslam_core::isa::active().name(),
            build * 1e3,
            build / wide
        );
    }
    println!("  normalise                   {:8.3} ms", t_norm * 1e3);
    println!(
        "  codebook search (128 codes) {:8.3} ms  ({}; the build form {:.3} ms, {:.2}x)",
        t_cb * 1e3,
        qqslam_core::isa::active().name(),
        t_cb_build * 1e3,
        t_cb_build / t_cb
    );
    println!(
        "    in {}-point chunks          {:8.3} ms  (the build form {:.3} ms, {:.2}x)",
        chunk,
        t_cb_chunks * 1e3,
        t_cb_chunks_build * 1e3,
        t_cb_chunks_build / t_cb_chunks
    );
    println!("  one-blob                    {:8.3} ms", t_ob_f * 1e3);
    println!("  TSDF lookup + tanh + grad   {:8.3} ms", t_tsdf * 1e3);
    println!("stages (backward):");
    println!(
        "  hash scatter (table only)   {:8.3} ms",
        t_hash_b_table * 1e3
    );
    println!("  hash backward (d_u only)    {:8.3} ms", t_hash_b_du * 1e3);
    println!(
        "  hash backward (table + d_u) {:8.3} ms",
        t_hash_b_both * 1e3
    );
    println!("  normalise backward          {:8.3} ms", t_norm_b * 1e3);
    println!("  one-blob backward           {:8.3} ms", t_ob_b * 1e3);
    println!("commitment loss + grads       {:8.3} ms", t_commit * 1e3);
    println!("diversity loss + grad (B=128) {:8.3} ms", t_div * 1e3);
    println!("TSDF fusion 640x480 into 256^3 {:7.2} ms", t_fuse * 1e3);
    println!(
        "  the same, tilted camera       {:7.2} ms",
        t_fuse_tilted * 1e3
    );
    if let (Some(a), Some(b)) = (c_start, cpu_counters()) {
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get()) as f64;
        let wall = t_start.elapsed().as_secs_f64();
        let other = ((b.0 - a.0) - (b.1 - a.1)).max(0.0) / (wall * cpus);
        println!(
            "other processes used {:.0}% of the {cpus} CPUs during the run",
            100.0 * other
        );
    }
    println!(
        "hash gather share of forward: {:.0}%; hash gather+scatter share of mapping fwd+bwd: {:.0}%; of tracking: {:.0}%",
        100.0 * t_hash_f / t_fwd,
        100.0 * (t_hash_f + t_hash_b_both) / t_map,
        100.0 * (t_hash_f + t_hash_b_du) / t_track
    );
}
