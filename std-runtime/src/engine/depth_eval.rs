//! Held-out depth evaluation and previews: depth rendered from the model
//! against frames it was not trained on.

use crate::dataset::trajectory::Trajectory;
use crate::dataset::Frame;
use crate::engine::extract::QueryWorkers;
use crate::io::{write_bytes, Overwrite};
use crate::report::summary::{DepthErrors, FrameRecord};
use anyhow::{Context, Result};
use glam::Vec3;
use qqslam_core::camera::Intrinsics;
use qqslam_core::scene::{ChunkScratch, Ray, SceneModel};
use qqslam_core::Arena;
use std::path::Path;

/// Depth L1 of volume rendering, and of the SDF's zero crossing with its hit rate.
pub(crate) type PreviewDepth = (Option<DepthErrors>, Option<(DepthErrors, f64)>);

/// Number of held-out views the depth L1 is measured at.
pub(crate) const DEPTH_VIEWS: usize = 12;

/// Processed frames the depth L1 is measured at: up to [`DEPTH_VIEWS`] frames
/// spread evenly over the sequence that are *not* keyframes (keyframes are frames
/// `r` with `r % keyframe_every == 0`, whose rays the map was trained on), so the
/// views are held out. Falls back to any frame for sequences too short for that.
pub(crate) fn depth_view_picks(frames: usize, keyframe_every: usize) -> Vec<usize> {
    let ke = keyframe_every.max(1);
    let held_out: Vec<usize> = (0..frames).filter(|r| ke == 1 || r % ke != 0).collect();
    let pool = if held_out.is_empty() {
        (0..frames).collect()
    } else {
        held_out
    };
    let n = pool.len().min(DEPTH_VIEWS);
    let mut v: Vec<usize> = (0..n)
        .map(|i| pool[(2 * i + 1) * pool.len() / (2 * n)])
        .collect();
    v.dedup();
    v
}

/// Which depth views also get a preview PNG: first, middle, last.
pub(crate) fn preview_picks(views: &[usize]) -> Vec<usize> {
    let mut v: Vec<usize> = match views {
        [] => vec![],
        [a] => vec![*a],
        _ => vec![views[0], views[views.len() / 2], views[views.len() - 1]],
    };
    v.dedup();
    v
}

/// Renders colour and depth at the held-out `views` using the frame's depth to
/// place the near-surface samples (as Co-SLAM's evaluation does), writes
/// side-by-side PNGs (observed | rendered) for three of them, and returns the
/// depth errors over valid pixels.
#[allow(clippy::too_many_arguments)]
pub(crate) fn previews(
    model: &SceneModel<'_>,
    frames: &[Frame],
    records: &[FrameRecord],
    views: &[usize],
    est: &Trajectory,
    k: &Intrinsics,
    threads: usize,
    out: &Path,
    overwrite: Overwrite,
) -> Result<PreviewDepth> {
    let pngs = preview_picks(views);
    let mut workers = QueryWorkers::new(model.config(), threads)?;
    let (mut surface_errors, mut s_total) = (Vec::new(), 0usize);
    let step = (k.width / 160).max(1);
    let mut volume_errors = Vec::new();
    let cfg = *model.config();
    let mut mem: Vec<Vec<u8>> = (0..threads.max(1))
        .map(|_| {
            crate::engine::memory::arena_buffer(
                ChunkScratch::plan(&cfg).map(|p| p.bytes()).unwrap_or(0),
            )
        })
        .collect();
    for (&r, frame) in views.iter().zip(frames) {
        let rec = &records[r];
        let pose = est.poses[r].to_pose();
        let (w, h) = (k.width / step, k.height / step);
        let mut rays = Vec::with_capacity((w * h) as usize);
        for v in 0..h {
            for u in 0..w {
                let (pu, pv) = (u * step, v * step);
                let d = frame.depth[(pv * frame.width + pu) as usize];
                let dir = pose.transform_vector(k.ray_direction(pu as f32, pv as f32));
                rays.push(Ray {
                    origin: pose.translation.into(),
                    dir: dir.into(),
                    rgb: [0.0; 3],
                    depth: if d > 0.0 { d } else { 0.0 },
                });
            }
        }
        let rendered = render_rays(model, &rays, &mut mem)?;
        let surface = surface_depths(
            model,
            &mut workers,
            &rays,
            cfg.sampling.near.max(0.05),
            cfg.sampling.far,
            256,
        )?;
        for (ray, s) in rays.iter().zip(&surface) {
            if ray.depth > 0.0 {
                s_total += 1;
                if let Some(d) = s {
                    surface_errors.push((d - ray.depth).abs());
                }
            }
        }
        // observed | rendered | volume-depth error (top); depths | zero-crossing error.
        let mut img = image::RgbImage::new(3 * w, 2 * h);
        let dmax = cfg.sampling.far;
        for v in 0..h {
            for u in 0..w {
                let i = (v * w + u) as usize;
                let (pu, pv) = (u * step, v * step);
                let src = 3 * (pv * frame.width + pu) as usize;
                img.put_pixel(
                    u,
                    v,
                    image::Rgb([frame.rgb[src], frame.rgb[src + 1], frame.rgb[src + 2]]),
                );
                let c = rendered[i];
                img.put_pixel(
                    w + u,
                    v,
                    image::Rgb([c[0], c[1], c[2]].map(|x| (x.clamp(0.0, 1.0) * 255.0) as u8)),
                );
                let d_obs = rays[i].depth;
                let shade = |d: f32| (255.0 * (1.0 - (d / dmax).clamp(0.0, 1.0))) as u8;
                img.put_pixel(u, h + v, image::Rgb([shade(d_obs); 3]));
                img.put_pixel(w + u, h + v, image::Rgb([shade(c[3]); 3]));
                let (e_volume, e_surface) = if d_obs > 0.0 {
                    volume_errors.push((c[3] - d_obs).abs());
                    (
                        Some((c[3] - d_obs).abs()),
                        Some(surface[i].map_or(f32::INFINITY, |d| (d - d_obs).abs())),
                    )
                } else {
                    (None, None)
                };
                img.put_pixel(2 * w + u, v, error_colour(e_volume));
                img.put_pixel(2 * w + u, h + v, error_colour(e_surface));
            }
        }
        if !pngs.contains(&r) {
            continue;
        }
        let mut png = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .context("encoding a preview")?;
        write_bytes(
            &out.join(format!("preview_{:06}.png", rec.dataset_index)),
            overwrite,
            &png,
        )?;
    }
    let hit_rate = surface_errors.len() as f64 / s_total.max(1) as f64;
    let volume = DepthErrors::of(&mut volume_errors);
    let surface = DepthErrors::of(&mut surface_errors).map(|e| (e, hit_rate));
    Ok((volume, surface))
}

/// Depth errors of `mesh` rasterised at the held-out `views` (their decoded
/// `frames`) against their depth images, and the share of valid pixels it covers.
pub(crate) fn mesh_depth_errors(
    mesh: &crate::mesh::Mesh,
    frames: &[Frame],
    views: &[usize],
    est: &Trajectory,
    k: &Intrinsics,
) -> Option<(DepthErrors, f64)> {
    let (mut errors, mut valid) = (Vec::new(), 0usize);
    for (&r, frame) in views.iter().zip(frames) {
        let rendered = crate::mesh::depth_map(mesh, k, &est.poses[r].to_pose());
        for (&d, &m) in frame.depth.iter().zip(&rendered) {
            if d > 0.0 && d.is_finite() {
                valid += 1;
                if m.is_finite() {
                    errors.push((m - d).abs());
                }
            }
        }
    }
    let coverage = errors.len() as f64 / valid.max(1) as f64;
    DepthErrors::of(&mut errors).map(|e| (e, coverage))
}

/// Colour of an absolute depth error: black 0, through red to yellow at 10 cm and
/// beyond; blue for pixels without valid depth; white where no surface was hit.
pub(crate) fn error_colour(error: Option<f32>) -> image::Rgb<u8> {
    match error {
        None => image::Rgb([0, 0, 96]),
        Some(e) if !e.is_finite() => image::Rgb([255, 255, 255]),
        Some(e) => {
            let t = (e / 0.1).clamp(0.0, 1.0);
            let red = (255.0 * (2.0 * t).min(1.0)) as u8;
            let green = (255.0 * (2.0 * t - 1.0).max(0.0)) as u8;
            image::Rgb([red, green, 0])
        }
    }
}

/// Depth of the first zero crossing (+ to -) of the SDF network along each ray,
/// from `steps` evenly spaced samples in `[near, far]` and linear interpolation
/// between the two samples around the crossing; `None` where the ray crosses no
/// surface.
pub(crate) fn surface_depths(
    model: &SceneModel<'_>,
    workers: &mut QueryWorkers,
    rays: &[Ray],
    near: f32,
    far: f32,
    steps: usize,
) -> Result<Vec<Option<f32>>> {
    // The first + -> - crossing of `steps` samples, searched a segment of
    // samples at a time: a ray leaves the search at its crossing, so most of
    // the samples behind the surfaces are never queried.
    const SEGMENT: usize = 32;
    let z: Vec<f32> = (0..steps)
        .map(|k| near + (far - near) * (k as f32 + 0.5) / steps as f32)
        .collect();
    let mut out = vec![None; rays.len()];
    let mut pts = Vec::new();
    let mut sdf = Vec::new();
    for (b, batch) in rays.chunks(256).enumerate() {
        let base = b * 256;
        // Rays still searching, with the SDF of their last sample.
        let mut pending: Vec<(usize, Option<f32>)> = (0..batch.len()).map(|i| (i, None)).collect();
        for start in (0..steps).step_by(SEGMENT) {
            if pending.is_empty() {
                break;
            }
            let seg = &z[start..(start + SEGMENT).min(steps)];
            pts.clear();
            for &(i, _) in &pending {
                let (o, d) = (Vec3::from(batch[i].origin), Vec3::from(batch[i].dir));
                pts.extend(seg.iter().map(|&zk| o + d * zk));
            }
            sdf.resize(pts.len(), 0.0);
            workers.query(model, &pts, &mut sdf, None)?;
            let mut still = Vec::with_capacity(pending.len());
            for (&(i, last), s) in pending.iter().zip(sdf.chunks(seg.len())) {
                let mut prev = last;
                let mut hit = None;
                for (j, &cur) in s.iter().enumerate() {
                    if let Some(p) = prev {
                        if p > 0.0 && cur <= 0.0 {
                            let k = start + j - 1;
                            let t = p / (p - cur);
                            hit = Some(z[k] + (z[k + 1] - z[k]) * t);
                            break;
                        }
                    }
                    prev = Some(cur);
                }
                match hit {
                    Some(d) => out[base + i] = Some(d),
                    None => still.push((i, prev)),
                }
            }
            pending = still;
        }
    }
    Ok(out)
}

/// Rendered `[r, g, b, depth]` per ray, over threads.
pub(crate) fn render_rays(
    model: &SceneModel<'_>,
    rays: &[Ray],
    memory: &mut [Vec<u8>],
) -> Result<Vec<[f32; 4]>> {
    let cfg = *model.config();
    let per_ray = cfg.sampling.per_ray();
    let mut out = vec![[0.0f32; 4]; rays.len()];
    let per = rays.len().div_ceil(memory.len()).max(1);
    std::thread::scope(|s| -> Result<()> {
        let mut handles = Vec::new();
        for (t, (mem, (part, dst))) in memory
            .iter_mut()
            .zip(rays.chunks(per).zip(out.chunks_mut(per)))
            .enumerate()
        {
            handles.push(s.spawn(move || -> Result<()> {
                let mut arena = Arena::new(mem);
                let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
                let mut rng = qqslam_core::rng::SplitMix64::new(0xBEEF ^ t as u64);
                let mut z = vec![0.0f32; cfg.chunk_rays * per_ray];
                for (c, d) in part
                    .chunks(cfg.chunk_rays)
                    .zip(dst.chunks_mut(cfg.chunk_rays))
                {
                    let zc = &mut z[..c.len() * per_ray];
                    let norm = qqslam_core::scene::sample_batch(&cfg, c, zc, &mut rng)?;
                    model.chunk_loss(c, zc, &norm, zc.len(), &mut scratch, None, false)?;
                    let r = scratch.rendered();
                    let n = c.len();
                    for i in 0..n {
                        d[i] = [r[i], r[n + i], r[2 * n + i], r[3 * n + i]];
                    }
                }
                Ok(())
            }));
        }
        for h in handles {
            h.join()
                .map_err(|_| anyhow::anyhow!("render thread panicked"))??;
        }
        Ok(())
    })?;
    Ok(out)
}
