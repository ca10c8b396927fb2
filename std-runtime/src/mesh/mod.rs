//! Triangle meshes: marching cubes over any SDF callback, PLY input/output,
//! area-weighted surface sampling, culling to what cameras observed.

pub mod cull;
pub mod marching_cubes;
pub mod ply;

use glam::Vec3;

/// An indexed triangle mesh with optional per-vertex colours.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Mesh {
    /// Vertex positions, metres.
    pub vertices: Vec<Vec3>,
    /// Triangles as vertex indices, counter-clockwise seen from outside (the SDF's positive side).
    pub faces: Vec<[u32; 3]>,
    /// Per-vertex RGB colours, if any (same length as `vertices`).
    pub colors: Option<Vec<[u8; 3]>>,
}

impl Mesh {
    /// Colours every vertex with `color(position)` (components in [0, 1]).
    pub fn colorize(&mut self, color: impl Fn(Vec3) -> [f32; 3]) {
        self.colors = Some(
            self.vertices
                .iter()
                .map(|&p| color(p).map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8))
                .collect(),
        );
    }

    /// Total surface area, square metres.
    #[must_use]
    pub fn area(&self) -> f64 {
        self.faces.iter().map(|f| self.triangle_area(f)).sum()
    }

    fn triangle_area(&self, f: &[u32; 3]) -> f64 {
        let [a, b, c] = f.map(|i| self.vertices[i as usize].as_dvec3());
        0.5 * (b - a).cross(c - a).length()
    }

    /// `n` points sampled uniformly on the surface (area-weighted triangle choice,
    /// uniform barycentric coordinates), deterministic for a given `seed`.
    #[must_use]
    pub fn sample_surface(&self, n: usize, seed: u64) -> Vec<Vec3> {
        let mut cdf = Vec::with_capacity(self.faces.len());
        let mut acc = 0.0f64;
        for f in &self.faces {
            acc += self.triangle_area(f);
            cdf.push(acc);
        }
        if self.faces.is_empty() || acc <= 0.0 {
            return Vec::new();
        }
        let mut rng = crate::rng::Rng::new(seed);
        (0..n)
            .map(|_| {
                let x = rng.uniform_f64() * acc;
                let i = cdf.partition_point(|&c| c < x).min(self.faces.len() - 1);
                let [a, b, c] = self.faces[i].map(|k| self.vertices[k as usize]);
                let (mut r1, mut r2) = (rng.uniform(), rng.uniform());
                if r1 + r2 > 1.0 {
                    r1 = 1.0 - r1;
                    r2 = 1.0 - r2;
                }
                a + (b - a) * r1 + (c - a) * r2
            })
            .collect()
    }

    /// Keeps only the faces for which `keep(face)` is true and drops unused vertices.
    #[must_use]
    pub fn filter_faces(&self, keep: impl Fn(&[u32; 3]) -> bool) -> Mesh {
        let mut remap = vec![u32::MAX; self.vertices.len()];
        let mut out = Mesh {
            colors: self.colors.as_ref().map(|_| Vec::new()),
            ..Default::default()
        };
        for f in self.faces.iter().filter(|f| keep(f)) {
            let nf = f.map(|i| {
                let i = i as usize;
                if remap[i] == u32::MAX {
                    remap[i] = out.vertices.len() as u32;
                    out.vertices.push(self.vertices[i]);
                    if let (Some(oc), Some(c)) = (out.colors.as_mut(), self.colors.as_ref()) {
                        oc.push(c[i]);
                    }
                }
                remap[i]
            });
            out.faces.push(nf);
        }
        out
    }
}

/// Z-buffered rasterisation of `mesh` seen from `pose` (camera-to-world, OpenCV
/// axes) with intrinsics `k`: calls `shade(pixel, face, camera-space corners)`
/// whenever a face is nearer at a pixel than what that pixel showed so far, and
/// returns the depth map (camera z, perspective-correct; infinity where no face
/// projects).
fn rasterize(
    mesh: &Mesh,
    k: &qqslam_core::camera::Intrinsics,
    pose: &qqslam_core::camera::Pose,
    mut shade: impl FnMut(usize, &[u32; 3], [Vec3; 3]),
) -> Vec<f32> {
    let (w, h) = (k.width, k.height);
    let mut zbuf = vec![f32::INFINITY; (w * h) as usize];
    let inv = pose.inverse();
    let cam: Vec<Vec3> = mesh
        .vertices
        .iter()
        .map(|&p| inv.transform_point(p))
        .collect();
    for f in &mesh.faces {
        let Some(corners) = f
            .iter()
            .map(|&i| cam.get(i as usize).copied())
            .collect::<Option<Vec<Vec3>>>()
        else {
            continue;
        };
        let [a, b, c] = [corners[0], corners[1], corners[2]];
        if a.z <= 0.05 || b.z <= 0.05 || c.z <= 0.05 {
            continue;
        }
        let px = |p: Vec3| Vec3::new(k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy, p.z);
        let (pa, pb, pc) = (px(a), px(b), px(c));
        let area = (pb.x - pa.x) * (pc.y - pa.y) - (pb.y - pa.y) * (pc.x - pa.x);
        if area.abs() < 1e-9 {
            continue;
        }
        let (x0, x1) = (
            pa.x.min(pb.x).min(pc.x).floor().max(0.0) as i64,
            pa.x.max(pb.x).max(pc.x).ceil().min(w as f32 - 1.0) as i64,
        );
        let (y0, y1) = (
            pa.y.min(pb.y).min(pc.y).floor().max(0.0) as i64,
            pa.y.max(pb.y).max(pc.y).ceil().min(h as f32 - 1.0) as i64,
        );
        for y in y0..=y1 {
            for x in x0..=x1 {
                let (fx, fy) = (x as f32, y as f32);
                let l0 = ((pb.x - fx) * (pc.y - fy) - (pb.y - fy) * (pc.x - fx)) / area;
                let l1 = ((pc.x - fx) * (pa.y - fy) - (pc.y - fy) * (pa.x - fx)) / area;
                let l2 = 1.0 - l0 - l1;
                if l0 < 0.0 || l1 < 0.0 || l2 < 0.0 {
                    continue;
                }
                // 1/z, not z, is affine in screen space.
                let z = 1.0 / (l0 / pa.z + l1 / pb.z + l2 / pc.z);
                let zi = (y as u32 * w + x as u32) as usize;
                if z < zbuf[zi] {
                    zbuf[zi] = z;
                    shade(zi, f, [a, b, c]);
                }
            }
        }
    }
    zbuf
}

/// Depth map (camera z, metres, row-major `k.width x k.height`) of `mesh` seen
/// from `pose`; infinity where no face projects.
#[must_use]
pub fn depth_map(
    mesh: &Mesh,
    k: &qqslam_core::camera::Intrinsics,
    pose: &qqslam_core::camera::Pose,
) -> Vec<f32> {
    rasterize(mesh, k, pose, |_, _, _| {})
}

/// Renders `mesh` seen from `pose` (camera-to-world, OpenCV axes) with
/// intrinsics `k` into an RGB image by z-buffered triangle rasterisation:
/// vertex colours (grey without) times a head-light Lambert term, background
/// white. With `normals`, faces are coloured by their world normal instead
/// (`0.5 + 0.5 n`), the usual normal view.
#[must_use]
pub fn render_view(
    mesh: &Mesh,
    k: &qqslam_core::camera::Intrinsics,
    pose: &qqslam_core::camera::Pose,
    normals: bool,
) -> image::RgbImage {
    let (w, h) = (k.width, k.height);
    let mut img = image::RgbImage::from_pixel(w, h, image::Rgb([255, 255, 255]));
    rasterize(mesh, k, pose, |pixel, f, [a, b, c]| {
        let n_cam = (b - a).cross(c - a).normalize_or_zero();
        // Head light from the camera; both sides lit (meshes of partial scans are open).
        let lambert = n_cam.dot(-(a + b + c).normalize_or_zero()).abs() * 0.8 + 0.2;
        let base = if normals {
            let n = pose.transform_vector(n_cam);
            [0.5 + 0.5 * n.x, 0.5 + 0.5 * n.y, 0.5 + 0.5 * n.z]
        } else {
            match &mesh.colors {
                Some(cols) => {
                    let m = f.map(|i| cols.get(i as usize).copied().unwrap_or([204; 3]));
                    let avg = |ch: usize| {
                        (m[0][ch] as f32 + m[1][ch] as f32 + m[2][ch] as f32) / (3.0 * 255.0)
                    };
                    [avg(0) * lambert, avg(1) * lambert, avg(2) * lambert]
                }
                None => [0.8 * lambert; 3],
            }
        };
        img.put_pixel(
            pixel as u32 % w,
            pixel as u32 / w,
            image::Rgb(base.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)),
        );
    });
    img
}
