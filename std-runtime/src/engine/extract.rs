//! Meshes from the model: batched queries on the worker threads, marching
//! cubes, culling to the observed space, colours.

use crate::dataset::Dataset;
use crate::mesh::cull::{keep_faces, observed_streaming, CullParams};
use crate::mesh::marching_cubes::{marching_cubes_batched, McParams};
use crate::mesh::Mesh;
use anyhow::{bail, Context, Result};
use glam::Vec3;
use qqslam_core::camera::Pose;
use qqslam_core::encoding::SceneBound;
use qqslam_core::scene::{ChunkScratch, SceneConfig, SceneModel};
use qqslam_core::tsdf::TsdfVolume;
use qqslam_core::Arena;

/// Rays per chunk of the desktop's own queries of a finished map (depth
/// evaluation, meshing) when the map's configuration has fewer than
/// [`SMALL_CHUNK_RAYS`]: one made for a small device (one ray per chunk) would
/// pay its per-chunk overhead millions of times over.
const QUERY_CHUNK_RAYS: usize = 32;
const SMALL_CHUNK_RAYS: usize = 8;

/// A copy of `model` in `memory` whose chunks hold [`QUERY_CHUNK_RAYS`] rays,
/// when its own hold fewer than [`SMALL_CHUNK_RAYS`] (small maps: the copy
/// costs little): the same parameters and TSDF (the chunk size is not part of
/// a map), for queries on the desktop only. `None` otherwise (use `model`).
pub(crate) fn wide_chunk_copy<'m>(
    model: &SceneModel<'_>,
    memory: &'m mut Vec<u8>,
) -> Result<Option<SceneModel<'m>>> {
    let mut wide = *model.config();
    if wide.chunk_rays >= SMALL_CHUNK_RAYS {
        return Ok(None);
    }
    wide.chunk_rays = QUERY_CHUNK_RAYS;
    let mut bytes = vec![0u8; qqslam_core::persist::serialized_len(model, None)];
    let n = qqslam_core::persist::serialize(model, None, &mut bytes)
        .map_err(|e| anyhow::anyhow!("copying the map for queries: {e}"))?;
    *memory = crate::engine::memory::arena_buffer(SceneModel::plan(&wide)?.bytes());
    let mut copy = SceneModel::new(wide, &mut Arena::new(memory))?;
    qqslam_core::persist::restore(&bytes[..n], &mut copy)
        .map_err(|e| anyhow::anyhow!("copying the map for queries: {e}"))?;
    Ok(Some(copy))
}

/// Per-thread memory for model queries.
pub(crate) struct QueryWorkers {
    memory: Vec<Vec<u8>>,
}

impl QueryWorkers {
    pub(crate) fn new(config: &SceneConfig, threads: usize) -> Result<Self> {
        let bytes = ChunkScratch::plan(config)?.bytes();
        Ok(Self {
            memory: (0..threads.max(1))
                .map(|_| crate::engine::memory::arena_buffer(bytes))
                .collect(),
        })
    }

    /// SDF (and colour when `rgb`) at `points`, split over the threads.
    pub(crate) fn query(
        &mut self,
        model: &SceneModel<'_>,
        points: &[Vec3],
        sdf: &mut [f32],
        rgb: Option<&mut [[f32; 3]]>,
    ) -> Result<()> {
        let threads = self.memory.len();
        let per = points.len().div_ceil(threads).max(1);
        let cfg = *model.config();
        let rgb_parts: Vec<Option<&mut [[f32; 3]]>> = match rgb {
            Some(r) => r.chunks_mut(per).map(Some).collect(),
            None => (0..threads).map(|_| None).collect(),
        };
        std::thread::scope(|s| -> Result<()> {
            let mut handles = Vec::new();
            for (((mem, pts), out), col) in self
                .memory
                .iter_mut()
                .zip(points.chunks(per))
                .zip(sdf.chunks_mut(per))
                .zip(rgb_parts)
            {
                handles.push(s.spawn(move || -> Result<()> {
                    let mut arena = Arena::new(mem);
                    let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
                    let cap = cfg.chunk_points();
                    let mut soa = vec![0.0f32; 3 * cap];
                    let mut c = vec![0.0f32; 3 * cap];
                    let mut col = col;
                    for (b, batch) in pts.chunks(cap).enumerate() {
                        let n = batch.len();
                        for (i, p) in batch.iter().enumerate() {
                            soa[i] = p.x;
                            soa[n + i] = p.y;
                            soa[2 * n + i] = p.z;
                        }
                        let o = &mut out[b * cap..b * cap + n];
                        match col.as_deref_mut() {
                            Some(cc) => {
                                model.query(
                                    &soa[..3 * n],
                                    n,
                                    &mut scratch,
                                    o,
                                    Some(&mut c[..3 * n]),
                                )?;
                                for i in 0..n {
                                    cc[b * cap + i] = [c[i], c[n + i], c[2 * n + i]];
                                }
                            }
                            None => model.query(&soa[..3 * n], n, &mut scratch, o, None)?,
                        }
                    }
                    Ok(())
                }));
            }
            for h in handles {
                h.join()
                    .map_err(|_| anyhow::anyhow!("query thread panicked"))??;
            }
            Ok(())
        })
    }
}

/// Marching cubes over `params` of the SDF that `query(points, sdf, rgb)` answers
/// (the first failed query aborts the mesh with its error), with a progress bar
/// labelled `label`; returns the mesh and the colour `query` gives each vertex.
pub fn mesh_from_query(
    mut query: impl FnMut(&[Vec3], &mut [f32], Option<&mut [[f32; 3]]>) -> Result<()>,
    params: &McParams,
    label: &str,
    quiet: bool,
) -> Result<(Mesh, Vec<[f32; 3]>)> {
    let pb = crate::report::progress::progress_bar(1, label, quiet);
    let mut failure = None;
    let mesh = marching_cubes_batched(
        |pts, vals| {
            if let Err(e) = query(pts, vals, None) {
                vals.fill(f32::NAN);
                failure.get_or_insert(e);
            }
        },
        params,
        |done, total| {
            pb.set_length(total);
            pb.set_position(done);
        },
    );
    pb.finish_and_clear();
    if let Some(e) = failure {
        return Err(e);
    }
    let mut sdf = vec![0.0f32; mesh.vertices.len()];
    let mut rgb = vec![[0.0f32; 3]; mesh.vertices.len()];
    query(&mesh.vertices, &mut sdf, Some(&mut rgb))?;
    Ok((mesh, rgb))
}

/// Colours in `[0, 1]` as 8-bit vertex colours.
#[must_use]
pub fn rgb8(colors: &[[f32; 3]]) -> Vec<[u8; 3]> {
    colors
        .iter()
        .map(|c| c.map(|v| (v.clamp(0.0, 1.0) * 255.0).round() as u8))
        .collect()
}

/// The faces of `mesh` on surface the cameras measured: a vertex is kept when
/// `tsdf` (if given) observed it ([`TsdfVolume::observed`]: some fused keyframe
/// saw it, in front of its surface or within the truncation behind) and one of
/// `views` (dataset frame index, camera-to-world pose; its depth image is read
/// again) observes it under `c` ([`crate::mesh::cull`]); a face is kept when its
/// three vertices are. Vertex colours stay with their vertices.
pub fn cull_to_observed(
    mesh: &Mesh,
    tsdf: Option<&TsdfVolume<'_>>,
    dataset: &dyn Dataset,
    views: &[(usize, Pose)],
    c: &CullParams,
    threads: usize,
) -> Result<Mesh> {
    // Only the vertices the TSDF observed are tested against the views.
    let candidates: Vec<u32> = (0..mesh.vertices.len() as u32)
        .filter(|&i| tsdf.is_none_or(|t| t.observed(mesh.vertices[i as usize])))
        .collect();
    let points: Vec<Vec3> = candidates
        .iter()
        .map(|&i| mesh.vertices[i as usize])
        .collect();
    let seen = observed_streaming(
        &points,
        views.len(),
        |j| -> Result<(Pose, Option<Vec<f32>>)> {
            let (index, pose) = views[j];
            if index >= dataset.len() {
                bail!(
                    "{}: culling view {index} is not a frame (the dataset has {})",
                    dataset.root().display(),
                    dataset.len()
                );
            }
            let frame = dataset
                .frame(index)
                .with_context(|| format!("reading frame {index} again to cull the mesh"))?;
            Ok((pose, Some(frame.depth)))
        },
        c,
        threads,
    )?;
    let mut keep = vec![false; mesh.vertices.len()];
    for (&i, &s) in candidates.iter().zip(&seen) {
        keep[i as usize] = s;
    }
    Ok(keep_faces(mesh, &keep))
}

/// Marching cubes of the model's SDF over `bound`, coloured by the colour network
/// (or by code id).
pub fn extract_mesh(
    model: &SceneModel<'_>,
    bound: SceneBound,
    voxel: f32,
    threads: usize,
    by_code: bool,
    quiet: bool,
) -> Result<Mesh> {
    let mut workers = QueryWorkers::new(model.config(), threads)?;
    let params = McParams {
        min: Vec3::from(bound.min),
        max: Vec3::from(bound.max),
        voxel,
        chunk: 64,
    };
    let (mut mesh, mut rgb) = mesh_from_query(
        |pts, sdf, rgb| workers.query(model, pts, sdf, rgb),
        &params,
        "mesh",
        quiet,
    )?;
    // Colouring by code id needs codes: without the codebook, network colours stay.
    if by_code && model.config().query.use_codebook {
        rgb = code_colors(model, &mesh.vertices)?;
    }
    mesh.colors = Some(rgb8(&rgb));
    Ok(mesh)
}

/// A colour per point from a hash of the code its query chose.
pub(crate) fn code_colors(model: &SceneModel<'_>, points: &[Vec3]) -> Result<Vec<[f32; 3]>> {
    let cfg = *model.config();
    let mut mem = crate::engine::memory::arena_buffer(ChunkScratch::plan(&cfg)?.bytes());
    let mut arena = Arena::new(&mut mem);
    let mut scratch = ChunkScratch::new(&cfg, &mut arena)?;
    let cap = cfg.chunk_points();
    let mut soa = vec![0.0f32; 3 * cap];
    let mut sdf = vec![0.0f32; cap];
    let mut out = Vec::with_capacity(points.len());
    for batch in points.chunks(cap) {
        let n = batch.len();
        for (i, p) in batch.iter().enumerate() {
            soa[i] = p.x;
            soa[n + i] = p.y;
            soa[2 * n + i] = p.z;
        }
        model.query(&soa[..3 * n], n, &mut scratch, &mut sdf[..n], None)?;
        for &id in scratch.code_ids().iter().take(n) {
            let h = (id as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            out.push([
                ((h >> 8) & 255) as f32 / 255.0,
                ((h >> 24) & 255) as f32 / 255.0,
                ((h >> 40) & 255) as f32 / 255.0,
            ]);
        }
    }
    Ok(out)
}
