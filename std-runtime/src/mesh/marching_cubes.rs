//! Marching cubes over a sampled signed distance function.
//!
//! Table-free formulation: in every cell the zero crossings on the 12 edges are
//! joined face by face into oriented segments (positive side on a fixed side),
//! the segments close into loops and each loop is triangulated as a fan. On faces
//! with four crossings (the classic ambiguous case) the decision uses the mean of
//! the face's four corner values, which both neighbouring cells compute alike, so
//! the mesh is watertight. The grid is processed in cubic chunks: at most
//! `(chunk + 1)^3` SDF values are held at a time, plus the output mesh.
//! Vertices shared between cells (and chunks) are merged by global edge id.
//!
//! Sign convention: positive outside (free space), negative inside; triangles
//! are wound counter-clockwise seen from the positive side.

use super::Mesh;
use glam::{UVec3, Vec3};
use std::collections::HashMap;

/// Cell corner `i` has offset `(i & 1, (i >> 1) & 1, (i >> 2) & 1)`.
const fn corner(i: usize) -> [usize; 3] {
    [i & 1, (i >> 1) & 1, (i >> 2) & 1]
}

/// The six cell faces, corners in counter-clockwise order seen from outside the cell.
const FACES: [[usize; 4]; 6] = [
    [0, 4, 6, 2], // -x
    [1, 3, 7, 5], // +x
    [0, 1, 5, 4], // -y
    [2, 6, 7, 3], // +y
    [0, 2, 3, 1], // -z
    [4, 5, 7, 6], // +z
];

/// Settings of [`marching_cubes`].
#[derive(Clone, Copy, Debug)]
pub struct McParams {
    /// Lower corner of the sampled box, metres.
    pub min: Vec3,
    /// Upper corner of the sampled box, metres.
    pub max: Vec3,
    /// Grid spacing, metres.
    pub voxel: f32,
    /// Cells per chunk edge (memory bound: `(chunk + 1)^3` samples).
    pub chunk: u32,
}

impl McParams {
    /// Number of grid points per axis.
    #[must_use]
    pub fn grid_points(&self) -> UVec3 {
        let n = ((self.max - self.min) / self.voxel).ceil().max(Vec3::ONE);
        n.as_uvec3() + UVec3::ONE
    }

    fn point(&self, i: UVec3) -> Vec3 {
        self.min + i.as_vec3() * self.voxel
    }
}

/// Extracts the zero level set of `sdf` over the box of `params`. Non-finite
/// samples are treated as "no surface here" (cells touching them are skipped).
/// `progress(done, total)` is called after every chunk.
pub fn marching_cubes<F>(sdf: F, params: &McParams, progress: impl FnMut(u64, u64)) -> Mesh
where
    F: Fn(Vec3) -> f32,
{
    marching_cubes_batched(
        |pts, out| {
            for (o, &p) in out.iter_mut().zip(pts) {
                *o = sdf(p);
            }
        },
        params,
        progress,
    )
}

/// [`marching_cubes`] evaluating `sdf` on all available cores.
pub fn marching_cubes_par<F>(sdf: F, params: &McParams, progress: impl FnMut(u64, u64)) -> Mesh
where
    F: Fn(Vec3) -> f32 + Sync,
{
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    marching_cubes_batched(
        |pts, out| {
            let per = pts.len().div_ceil(threads).max(1);
            std::thread::scope(|s| {
                for (p, o) in pts.chunks(per).zip(out.chunks_mut(per)) {
                    let sdf = &sdf;
                    s.spawn(move || {
                        for (o, &q) in o.iter_mut().zip(p) {
                            *o = sdf(q);
                        }
                    });
                }
            });
        },
        params,
        progress,
    )
}

/// Marching cubes with a batched SDF: `sdf(points, values)` fills `values[i]`
/// for `points[i]`, one call per chunk of at most `(chunk + 1)^3` points (for
/// network evaluation in batches).
pub fn marching_cubes_batched<F>(
    mut sdf: F,
    params: &McParams,
    mut progress: impl FnMut(u64, u64),
) -> Mesh
where
    F: FnMut(&[Vec3], &mut [f32]),
{
    let n = params.grid_points();
    let cells = n - UVec3::ONE;
    let c = params.chunk.max(1);
    let chunks = (cells + UVec3::splat(c - 1)) / c;
    let total = chunks.x as u64 * chunks.y as u64 * chunks.z as u64;
    let mut mesh = Mesh::default();
    let mut edge_vertex: HashMap<u64, u32> = HashMap::new();
    let mut values = Vec::new();
    let mut points = Vec::new();
    let mut done = 0;
    for cz in 0..chunks.z {
        for cy in 0..chunks.y {
            for cx in 0..chunks.x {
                let lo = UVec3::new(cx, cy, cz) * c;
                let hi = (lo + UVec3::splat(c)).min(cells); // cells lo..hi, points lo..=hi
                let d = hi - lo + UVec3::ONE;
                points.clear();
                for z in 0..d.z {
                    for y in 0..d.y {
                        for x in 0..d.x {
                            points.push(params.point(lo + UVec3::new(x, y, z)));
                        }
                    }
                }
                values.clear();
                values.resize(points.len(), 0.0);
                sdf(&points, &mut values);
                let at = |p: UVec3| values[((p.z * d.y + p.y) * d.x + p.x) as usize];
                for z in 0..d.z - 1 {
                    for y in 0..d.y - 1 {
                        for x in 0..d.x - 1 {
                            let local = UVec3::new(x, y, z);
                            let mut v = [0.0f32; 8];
                            for (i, vi) in v.iter_mut().enumerate() {
                                let o = corner(i);
                                *vi = at(local + UVec3::new(o[0] as u32, o[1] as u32, o[2] as u32));
                            }
                            polygonise(&v, lo + local, n, params, &mut mesh, &mut edge_vertex);
                        }
                    }
                }
                done += 1;
                progress(done, total);
            }
        }
    }
    mesh
}

fn polygonise(
    v: &[f32; 8],
    cell: UVec3,
    n: UVec3,
    params: &McParams,
    mesh: &mut Mesh,
    edge_vertex: &mut HashMap<u64, u32>,
) {
    if v.iter().any(|x| !x.is_finite()) {
        return;
    }
    let inside = |i: usize| v[i] < 0.0;
    let first = inside(0);
    if (1..8).all(|i| inside(i) == first) {
        return;
    }
    // Vertex id on the edge between corners a and b (global, shared with neighbours).
    let mut vertex = |a: usize, b: usize| -> u32 {
        let (a, b) = if a < b { (a, b) } else { (b, a) };
        let oa = corner(a);
        let axis = (0..3).find(|&k| corner(b)[k] != oa[k]).unwrap();
        let g = cell + UVec3::new(oa[0] as u32, oa[1] as u32, oa[2] as u32);
        let key =
            ((g.z as u64 * n.y as u64 + g.y as u64) * n.x as u64 + g.x as u64) * 3 + axis as u64;
        *edge_vertex.entry(key).or_insert_with(|| {
            let pa = params.point(g);
            let ob = corner(b);
            let pb = params.point(cell + UVec3::new(ob[0] as u32, ob[1] as u32, ob[2] as u32));
            let t = (v[a] / (v[a] - v[b])).clamp(0.0, 1.0);
            mesh.vertices.push(pa + (pb - pa) * t);
            (mesh.vertices.len() - 1) as u32
        })
    };
    // next[vertex] along the oriented loops.
    let mut next: Vec<(u32, u32)> = Vec::with_capacity(12);
    for face in FACES {
        // Crossings in CCW order: (edge start corner index in face, rising = - to +).
        let mut cross: [(usize, bool); 4] = [(0, false); 4];
        let mut k = 0;
        for i in 0..4 {
            let (a, b) = (face[i], face[(i + 1) % 4]);
            if inside(a) != inside(b) {
                cross[k] = (i, inside(a));
                k += 1;
            }
        }
        let edge_id = |i: usize| (face[i], face[(i + 1) % 4]);
        let mut link = |from: usize, to: usize| {
            let (a, b) = edge_id(from);
            let (c, d) = edge_id(to);
            let va = vertex(a, b);
            let vb = vertex(c, d);
            next.push((va, vb));
        };
        match k {
            2 => {
                let (r, f) = if cross[0].1 { (0, 1) } else { (1, 0) };
                link(cross[r].0, cross[f].0);
            }
            4 => {
                let centre: f32 = face.iter().map(|&i| v[i]).sum::<f32>() * 0.25;
                for j in 0..4 {
                    if cross[j].1 {
                        // rising crossing: pair with the next falling one (isolating the
                        // positive corner) when negatives are connected, else the previous.
                        let to = if centre < 0.0 {
                            (j + 1) % 4
                        } else {
                            (j + 3) % 4
                        };
                        link(cross[j].0, cross[to].0);
                    }
                }
            }
            _ => {}
        }
    }
    // Close loops and fan-triangulate them.
    let mut used = vec![false; next.len()];
    for s in 0..next.len() {
        if used[s] {
            continue;
        }
        let mut lp = Vec::with_capacity(8);
        let mut cur = s;
        loop {
            used[cur] = true;
            lp.push(next[cur].0);
            let to = next[cur].1;
            match (0..next.len()).find(|&j| !used[j] && next[j].0 == to) {
                Some(j) => cur = j,
                None => break,
            }
        }
        for i in 1..lp.len().saturating_sub(1) {
            // Loops run with the positive side on their right seen from outside the
            // cell; this winding makes normals point to the positive side.
            mesh.faces.push([lp[0], lp[i + 1], lp[i]]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn faces_are_counter_clockwise_from_outside() {
        for (fi, f) in FACES.iter().enumerate() {
            let p = |i: usize| {
                let c = corner(f[i]);
                Vec3::new(c[0] as f32, c[1] as f32, c[2] as f32)
            };
            let nrm = (p(1) - p(0)).cross(p(2) - p(1));
            let mut out = Vec3::ZERO;
            out[fi / 2] = if fi % 2 == 0 { -1.0 } else { 1.0 };
            assert_eq!(nrm, out, "face {fi}");
        }
    }

    #[test]
    fn sphere_is_closed_outward_and_on_the_surface() {
        let r = 0.37;
        let params = McParams {
            min: Vec3::splat(-0.5),
            max: Vec3::splat(0.5),
            voxel: 0.05,
            chunk: 7,
        };
        let m = marching_cubes(|p| p.length() - r, &params, |_, _| {});
        assert!(!m.faces.is_empty());
        for v in &m.vertices {
            assert!((v.length() - r).abs() < 0.01);
        }
        // Closed 2-manifold: every directed edge appears once, its reverse once.
        let mut edges = std::collections::HashMap::new();
        for f in &m.faces {
            for i in 0..3 {
                *edges.entry((f[i], f[(i + 1) % 3])).or_insert(0) += 1;
            }
            let [a, b, c] = f.map(|i| m.vertices[i as usize]);
            let nrm = (b - a).cross(c - a);
            assert!(nrm.dot(a + b + c) > 0.0, "normal must point outwards");
        }
        for (&(a, b), &k) in &edges {
            assert_eq!(k, 1);
            assert_eq!(edges.get(&(b, a)), Some(&1));
        }
        let area = m.area();
        let exact = 4.0 * std::f64::consts::PI * (r as f64).powi(2);
        assert!((area - exact).abs() / exact < 0.02, "{area} vs {exact}");
        // Volume-ish check: Euler characteristic of a sphere.
        let chi = m.vertices.len() as i64 - edges.len() as i64 / 2 + m.faces.len() as i64;
        assert_eq!(chi, 2);
    }
}
