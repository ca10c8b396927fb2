//! `map.qqm` (the serialised map `qqslam run`/`reconstruct` write) and
//! `qqslam fixed-eval MAP DATASET`: how far the FPU-free fixed-point map
//! ([`qqslam_core::fixed_map`]) is from the f32 map it was exported from — SDF at
//! near-surface points, rendered depth, and the mesh of the fixed-point SDF.

use crate::dataset::{self, LoadOptions};
use crate::eval::compare::{evaluate, EvalRequest};
use crate::io::{write_bytes, Overwrite};
use crate::mesh::cull::{CullParams, DepthRule};
use crate::mesh::marching_cubes::McParams;
use crate::mesh::ply::{write_ply, PlyFormat};
use anyhow::{bail, Context, Result};
use glam::Vec3;
use qqslam_core::encoding::TsdfMode;
use qqslam_core::fixed_map::{
    from_q16, to_q16, FixedRay, FixedRender, FixedSceneMap, FixedScratch,
};
use qqslam_core::persist;
use qqslam_core::render::LossNormalizers;
use qqslam_core::scene::{ChunkScratch, Ray, SceneModel};
use qqslam_core::Arena;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// `qqslam fixed-eval` arguments.
#[derive(Debug, clap::Args)]
pub struct FixedEvalArgs {
    /// Serialised map (`map.qqm` in a `qqslam reconstruct` output folder).
    pub map: PathBuf,
    /// The dataset the map was trained on (ground-truth poses, depth, gt_mesh.ply).
    pub dataset: PathBuf,
    /// Dataset layout (auto-detected if omitted).
    #[arg(long, value_enum)]
    pub format: Option<dataset::Format>,
    /// Output folder for mesh_fixed.ply and fixed_metrics.json (default: the map's folder).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Near-surface points for the SDF comparison.
    #[arg(long, default_value_t = 100_000)]
    pub points: usize,
    /// Half-width of the near-surface band along the ray, metres.
    #[arg(long, default_value_t = 0.1)]
    pub band: f32,
    /// Views rendered for the depth comparison (evenly spaced frames).
    #[arg(long, default_value_t = 10)]
    pub views: usize,
    /// Marching-cubes voxel, metres.
    #[arg(long, default_value_t = 0.02)]
    pub voxel: f32,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Random seed of the point sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Keep the whole fixed-point mesh. By default it is culled as `run` /
    /// `reconstruct` cull `mesh.ply` (default `mesh.cull*` settings, every 5th
    /// ground-truth camera), so that it compares with the f32 `mesh.ply`; use
    /// this flag for a map whose run had `mesh.cull = false`.
    #[arg(long)]
    pub no_cull: bool,
    /// Overwrite existing outputs.
    #[arg(long)]
    pub force: bool,
}

/// The figures `qqslam fixed-eval` reports (also `fixed_metrics.json`).
#[derive(Debug, Serialize)]
pub struct FixedReport {
    /// Points compared.
    pub points: usize,
    /// max |SDF_fixed - SDF_f32| in metres (SDF times the truncation).
    pub sdf_max_m: f64,
    /// Mean |SDF_fixed - SDF_f32| in metres.
    pub sdf_mean_m: f64,
    /// 99th percentile of |SDF_fixed - SDF_f32| in metres.
    pub sdf_p99_m: f64,
    /// Share of points whose nearest code is the same in both.
    pub same_code_share: f64,
    /// max |SDF difference| (m) over the points with the same code.
    pub sdf_max_same_code_m: f64,
    /// Rays rendered (valid ground-truth depth).
    pub rays: usize,
    /// Mean |depth_fixed - depth_f32|, metres.
    pub depth_l1_fixed_vs_f32_m: f64,
    /// Mean |depth_f32 - depth_gt|, metres.
    pub depth_l1_f32_vs_gt_m: f64,
    /// Mean |depth_fixed - depth_gt|, metres.
    pub depth_l1_fixed_vs_gt_m: f64,
    /// Mesh of the fixed-point SDF (after culling): vertices, faces.
    pub fixed_mesh: (usize, usize),
    /// Faces kept by culling / total, unless `--no-cull`.
    pub fixed_mesh_culled_faces: Option<(usize, usize)>,
    /// Mesh metrics of the fixed-point mesh against the ground truth.
    pub fixed_mesh_metrics: Option<crate::eval::mesh_metrics::MeshMetrics>,
    /// The same for the f32 map's mesh (`mesh.ply` next to the map), if present.
    pub f32_mesh_metrics: Option<crate::eval::mesh_metrics::MeshMetrics>,
}

/// Splits `n` items over `threads` scoped threads, each with its own state.
fn par_chunks<T: Send, S>(
    items: &mut [T],
    threads: usize,
    make: impl Fn() -> Result<S> + Sync,
    work: impl Fn(&mut S, usize, &mut [T]) -> Result<()> + Sync,
) -> Result<()> {
    let per = items.len().div_ceil(threads.max(1)).max(1);
    std::thread::scope(|s| {
        let hs: Vec<_> = items
            .chunks_mut(per)
            .enumerate()
            .map(|(t, part)| {
                let (make, work) = (&make, &work);
                s.spawn(move || -> Result<()> {
                    let mut st = make()?;
                    work(&mut st, t * per, part)
                })
            })
            .collect();
        for h in hs {
            h.join()
                .map_err(|_| anyhow::anyhow!("worker thread panicked"))??;
        }
        Ok(())
    })
}

/// Per point: f32 SDF, fixed SDF (both truncation units), f32 and fixed code ids.
type PointResult = (Vec3, f32, f32, u32, u32);

/// `qqslam fixed-eval`.
pub fn run(a: &FixedEvalArgs, quiet: bool) -> Result<()> {
    let bytes = std::fs::read(&a.map).with_context(|| format!("reading {}", a.map.display()))?;
    let cfg =
        persist::read_config(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    let out_dir = a.out.clone().unwrap_or_else(|| {
        a.map
            .parent()
            .map_or_else(|| PathBuf::from("."), Path::to_path_buf)
    });
    let overwrite = Overwrite(a.force);
    for name in ["mesh_fixed.ply", "fixed_metrics.json"] {
        crate::io::check_writable(&out_dir.join(name), overwrite)?;
    }
    // Both outputs appear together or not at all (a failure or an interrupt
    // leaves the folder as it was); this also proves it writable up front.
    let staging = crate::io::Staging::new(&out_dir)?;
    let mut mmem = crate::engine::memory::arena_buffer(SceneModel::plan(&cfg)?.bytes());
    let mut model = SceneModel::new(cfg, &mut Arena::new(&mut mmem))?;
    persist::restore(&bytes, &mut model)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    let mut fmem = crate::engine::memory::arena_buffer(FixedSceneMap::plan(&cfg)?.bytes());
    let mut fixed = FixedSceneMap::new(cfg, &mut Arena::new(&mut fmem))?;
    if persist::inspect(&bytes).is_ok_and(|i| i.has_fixed) {
        persist::restore_fixed(&bytes, &mut fixed)
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.map.display()))?;
    } else {
        fixed.export(&model)?;
    }
    let (model, fixed) = (&model, &fixed);
    let ds = dataset::open(
        &a.dataset,
        LoadOptions {
            format: a.format,
            ..LoadOptions::default()
        },
    )?;
    if ds.is_empty() {
        bail!("{}: the dataset has no frames", a.dataset.display());
    }
    let k = ds.intrinsics();
    let frames: Vec<usize> = (0..ds.len()).filter(|&i| ds.gt_pose(i).is_some()).collect();
    if frames.is_empty() {
        bail!(
            "{}: this {} dataset has no ground-truth poses, which fixed-eval renders the map at",
            a.dataset.display(),
            ds.format()
        );
    }
    let cap = cfg.chunk_points();
    let threads = a.threads.max(1);

    // 1. Near-surface points: valid-depth pixels of random frames, moved along
    //    the ray by up to `band`.
    let mut rng = qqslam_core::rng::SplitMix64::new(a.seed ^ 0xF1CE);
    let per_frame = a.points.div_ceil(frames.len().min(50));
    let mut pts = Vec::with_capacity(a.points);
    for f in frames.iter().step_by(frames.len().div_ceil(50).max(1)) {
        let fr = ds.frame(*f)?;
        let pose = ds.gt_pose(*f).context("ground-truth pose")?;
        let mut tries = 0;
        let mut got = 0;
        while got < per_frame && tries < 20 * per_frame && pts.len() < a.points {
            tries += 1;
            let (u, v) = (rng.below(fr.width), rng.below(fr.height));
            let d = fr.depth[(v * fr.width + u) as usize];
            if !(d.is_finite() && d > 0.0) {
                continue;
            }
            let z = d + rng.uniform(-a.band, a.band);
            let p = pose.transform_point(k.unproject(u as f32, v as f32, z));
            // Exactly representable in Q16, so both paths see the same point.
            pts.push(Vec3::from(p.to_array().map(|x| from_q16(to_q16(x)))));
            got += 1;
        }
    }
    let mut results: Vec<PointResult> = pts.iter().map(|&p| (p, 0.0, 0.0, 0, 0)).collect();
    let (cb, xb) = (
        ChunkScratch::plan(&cfg)?.bytes(),
        FixedScratch::plan(&cfg, cap).bytes(),
    );
    par_chunks(
        &mut results,
        threads,
        || {
            Ok((
                crate::engine::memory::arena_buffer(cb),
                crate::engine::memory::arena_buffer(xb),
            ))
        },
        |(cm, xm), _, part| {
            let mut ca = Arena::new(cm);
            let mut chunk = ChunkScratch::new(&cfg, &mut ca)?;
            let mut xa = Arena::new(xm);
            let mut xs = FixedScratch::new(&cfg, cap, &mut xa)?;
            let (mut soa, mut q) = (vec![0.0f32; 3 * cap], vec![0i32; 3 * cap]);
            let (mut sf, mut sq) = (vec![0.0f32; cap], vec![0i32; cap]);
            for batch in part.chunks_mut(cap) {
                let n = batch.len();
                for (i, r) in batch.iter().enumerate() {
                    for d in 0..3 {
                        soa[d * n + i] = r.0[d];
                        q[d * n + i] = to_q16(r.0[d]);
                    }
                }
                model.query(&soa[..3 * n], n, &mut chunk, &mut sf[..n], None)?;
                fixed.query(&q[..3 * n], n, &mut xs, &mut sq[..n], None)?;
                let ids = chunk.code_ids();
                let xids = xs.code_ids(n);
                for (i, r) in batch.iter_mut().enumerate() {
                    *r = (r.0, sf[i], from_q16(sq[i]), ids[i], xids[i]);
                }
            }
            Ok(())
        },
    )?;
    let t = f64::from(cfg.truncation);
    let mut diffs: Vec<f64> = results
        .iter()
        .map(|r| f64::from((r.2 - r.1).abs()) * t)
        .collect();
    let same: Vec<f64> = results
        .iter()
        .filter(|r| r.3 == r.4)
        .map(|r| f64::from((r.2 - r.1).abs()) * t)
        .collect();
    diffs.sort_by(f64::total_cmp);
    let np = diffs.len().max(1);

    // 2. Depth at evenly spaced views, the same sample depths in both renderers.
    let views: Vec<usize> = (0..a.views.max(1))
        .map(|i| frames[i * frames.len() / a.views.max(1)])
        .collect();
    let per_ray = cfg.sampling.per_ray();
    let step = (k.width / 80).max(1);
    let (mut l_fx, mut l_fg, mut l_xg, mut nr) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for &f in &views {
        let fr = ds.frame(f)?;
        let pose = ds.gt_pose(f).context("ground-truth pose")?;
        let mut rays: Vec<(FixedRay, f32, f32)> = Vec::new();
        for v in (0..fr.height).step_by(step as usize) {
            for u in (0..fr.width).step_by(step as usize) {
                let gt = fr.depth[(v * fr.width + u) as usize];
                if !(gt.is_finite() && gt > 0.0) {
                    continue;
                }
                let d = pose.transform_vector(k.ray_direction(u as f32, v as f32));
                rays.push((
                    FixedRay {
                        origin: pose.translation.to_array().map(to_q16),
                        dir: d.to_array().map(to_q16),
                        depth: to_q16(gt),
                    },
                    gt,
                    0.0,
                ));
            }
        }
        let mut rendered = vec![(FixedRender::default(), 0.0f32); rays.len()];
        let rays_ref = &rays;
        par_chunks(
            &mut rendered,
            threads,
            || {
                Ok((
                    crate::engine::memory::arena_buffer(cb),
                    crate::engine::memory::arena_buffer(xb),
                ))
            },
            |(cm, xm), start, part| {
                let mut ca = Arena::new(cm);
                let mut chunk = ChunkScratch::new(&cfg, &mut ca)?;
                let mut xa = Arena::new(xm);
                let mut xs = FixedScratch::new(&cfg, cap, &mut xa)?;
                let mine = &rays_ref[start..start + part.len()];
                let xr: Vec<FixedRay> = mine.iter().map(|r| r.0).collect();
                let mut out = vec![FixedRender::default(); xr.len()];
                fixed.render(&xr, &mut xs, &mut out)?;
                let mut z = vec![0i32; per_ray];
                for ((c, o), dst) in xr
                    .chunks(cfg.chunk_rays)
                    .zip(out.chunks(cfg.chunk_rays))
                    .zip(part.chunks_mut(cfg.chunk_rays))
                {
                    let fr: Vec<Ray> = c
                        .iter()
                        .map(|x| Ray {
                            origin: x.origin.map(from_q16),
                            dir: x.dir.map(from_q16),
                            rgb: [0.0; 3],
                            depth: from_q16(x.depth),
                        })
                        .collect();
                    let mut zf = Vec::with_capacity(fr.len() * per_ray);
                    for x in c {
                        fixed.sample_ray(x.depth, &mut z);
                        zf.extend(z.iter().map(|&v| from_q16(v)));
                    }
                    let norm = LossNormalizers {
                        rays: fr.len() as u32,
                        ..LossNormalizers::default()
                    };
                    model.chunk_loss(&fr, &zf, &norm, zf.len(), &mut chunk, None, false)?;
                    let r = chunk.rendered();
                    let n = fr.len();
                    for i in 0..n {
                        dst[i] = (o[i], r[3 * n + i]);
                    }
                }
                Ok(())
            },
        )?;
        for ((_, gt, _), (x, f)) in rays.iter().zip(&rendered) {
            let (g, f, x) = (f64::from(*gt), f64::from(*f), f64::from(from_q16(x.depth)));
            l_fx += (f - x).abs();
            l_fg += (f - g).abs();
            l_xg += (x - g).abs();
            nr += 1;
        }
    }
    let nrf = nr.max(1) as f64;

    // 3. Marching cubes of the fixed-point SDF, coloured by the fixed-point colour.
    let b = cfg.query.bound;
    let params = McParams {
        min: Vec3::from(b.min),
        max: Vec3::from(b.max),
        voxel: a.voxel,
        chunk: 64,
    };
    let query_fixed = |p: &[Vec3], sdf: &mut [f32], rgb: Option<&mut [[f32; 3]]>| -> Result<()> {
        let mut items: Vec<(Vec3, f32, [f32; 3])> = p.iter().map(|&v| (v, 0.0, [0.0; 3])).collect();
        let want_rgb = rgb.is_some();
        par_chunks(
            &mut items,
            threads,
            || Ok(crate::engine::memory::arena_buffer(xb)),
            |xm, _, part| {
                let mut xa = Arena::new(xm);
                let mut xs = FixedScratch::new(&cfg, cap, &mut xa)?;
                let mut q = vec![0i32; 3 * cap];
                let mut s = vec![0i32; cap];
                let mut c = vec![0i16; 3 * cap];
                for batch in part.chunks_mut(cap) {
                    let n = batch.len();
                    for (i, it) in batch.iter().enumerate() {
                        for d in 0..3 {
                            q[d * n + i] = to_q16(it.0[d]);
                        }
                    }
                    let col = want_rgb.then_some(&mut c[..3 * n]);
                    fixed.query(&q[..3 * n], n, &mut xs, &mut s[..n], col)?;
                    for (i, it) in batch.iter_mut().enumerate() {
                        it.1 = from_q16(s[i]);
                        it.2 = [0, 1, 2].map(|ch| f32::from(c[ch * n + i]) / 32_767.0);
                    }
                }
                Ok(())
            },
        )?;
        for (o, it) in sdf.iter_mut().zip(&items) {
            *o = it.1;
        }
        if let Some(rgb) = rgb {
            for (o, it) in rgb.iter_mut().zip(&items) {
                *o = it.2;
            }
        }
        Ok(())
    };
    let (mut mesh, rgb) =
        crate::engine::extract::mesh_from_query(query_fixed, &params, "fixed mesh", quiet)?;
    mesh.colors = Some(crate::engine::extract::rgb8(&rgb));
    let mut culled_faces = None;
    if !a.no_cull {
        let defaults = crate::config::MeshConfig::default();
        let views: Vec<(usize, qqslam_core::camera::Pose)> = frames
            .iter()
            .step_by(defaults.cull_stride as usize)
            .map(|&f| Ok((f, ds.gt_pose(f).context("ground-truth pose")?)))
            .collect::<Result<_>>()?;
        let c = CullParams {
            intrinsics: k,
            near: cfg.sampling.near,
            far: cfg.sampling.far,
            rule: DepthRule::NearSurface {
                band: defaults.cull_band,
            },
        };
        let tsdf = (cfg.query.tsdf != TsdfMode::Off).then(|| model.tsdf());
        let total = mesh.faces.len();
        mesh = crate::engine::extract::cull_to_observed(
            &mesh,
            tsdf,
            ds.as_ref(),
            &views,
            &c,
            threads,
        )?;
        culled_faces = Some((mesh.faces.len(), total));
    }
    let mesh_path = staging.dir().join("mesh_fixed.ply");
    write_ply(&mesh_path, &mesh, PlyFormat::BinaryLittleEndian, overwrite)?;
    let gt_mesh = a.dataset.join("gt_mesh.ply");
    let metrics_of = |mesh: PathBuf| -> Result<Option<crate::eval::mesh_metrics::MeshMetrics>> {
        if !gt_mesh.is_file() || !mesh.is_file() {
            return Ok(None);
        }
        let request = EvalRequest {
            mesh: Some(mesh),
            gt_mesh: Some(gt_mesh.clone()),
            ..EvalRequest::default()
        };
        Ok(evaluate(&request, &mut |_, _| {})?.mesh)
    };
    let float_mesh = a
        .map
        .parent()
        .map(|p| p.join("mesh.ply"))
        .unwrap_or_default();
    let report = FixedReport {
        points: diffs.len(),
        sdf_max_m: diffs.last().copied().unwrap_or(0.0),
        sdf_mean_m: diffs.iter().sum::<f64>() / np as f64,
        sdf_p99_m: diffs.get(np * 99 / 100).copied().unwrap_or(0.0),
        same_code_share: same.len() as f64 / np as f64,
        sdf_max_same_code_m: same.iter().copied().fold(0.0, f64::max),
        rays: nr,
        depth_l1_fixed_vs_f32_m: l_fx / nrf,
        depth_l1_f32_vs_gt_m: l_fg / nrf,
        depth_l1_fixed_vs_gt_m: l_xg / nrf,
        fixed_mesh: (mesh.vertices.len(), mesh.faces.len()),
        fixed_mesh_culled_faces: culled_faces,
        fixed_mesh_metrics: metrics_of(mesh_path)?,
        f32_mesh_metrics: metrics_of(float_mesh)?,
    };
    write_bytes(
        &staging.dir().join("fixed_metrics.json"),
        overwrite,
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    staging.commit("fixed_metrics.json", || Ok(()))?;
    print_report(&report);
    Ok(())
}

fn print_report(r: &FixedReport) {
    println!("fixed point vs f32 over {} near-surface points:", r.points);
    println!(
        "  SDF |diff|: max {:.3} mm, mean {:.4} mm, p99 {:.4} mm; same code at {:.3}% of points (max {:.4} mm there)",
        1e3 * r.sdf_max_m,
        1e3 * r.sdf_mean_m,
        1e3 * r.sdf_p99_m,
        100.0 * r.same_code_share,
        1e3 * r.sdf_max_same_code_m
    );
    println!(
        "  depth L1 over {} rays: fixed vs f32 {:.3} mm, f32 vs GT {:.2} mm, fixed vs GT {:.2} mm",
        r.rays,
        1e3 * r.depth_l1_fixed_vs_f32_m,
        1e3 * r.depth_l1_f32_vs_gt_m,
        1e3 * r.depth_l1_fixed_vs_gt_m
    );
    if let Some((k, n)) = r.fixed_mesh_culled_faces {
        println!("  fixed-point mesh culled to the observed surface: {k} of {n} faces kept");
    }
    for (name, m) in [
        ("fixed", &r.fixed_mesh_metrics),
        ("f32", &r.f32_mesh_metrics),
    ] {
        if let Some(m) = m {
            println!(
                "  {name} mesh: accuracy {:.2} cm, completion {:.2} cm, precision {:.2}%, completion ratio {:.2}% (<{} m), F-score {:.4}",
                100.0 * m.accuracy,
                100.0 * m.completion,
                100.0 * m.precision_ratio,
                100.0 * m.completion_ratio,
                m.threshold,
                m.f_score
            );
        }
    }
}
