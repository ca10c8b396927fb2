//! Triangle meshes: marching cubes over any SDF callback, PLY input/output,
//! area-weighted surface sampling.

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
        let mut rng = crate::synth::rng::Rng::new(seed);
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
