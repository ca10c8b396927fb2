//! The analytic scene: a room (world z up, metres) with a table, boxes and
//! spheres, given as an exact signed distance function (positive in free space)
//! with procedural, view-independent colours, plus exact surface samples.

use crate::rng::Rng;
use glam::{Mat3, Vec3};

/// One solid primitive.
#[derive(Clone, Copy, Debug)]
pub enum Shape {
    /// The inside of an axis-aligned room: the walls, floor and ceiling are the
    /// surface, the free space is inside the box.
    Room {
        /// Lower corner.
        min: Vec3,
        /// Upper corner.
        max: Vec3,
    },
    /// A solid box rotated by `yaw` radians about the world z axis.
    Cuboid {
        /// Centre.
        center: Vec3,
        /// Half extents in the box frame.
        half: Vec3,
        /// Rotation about z, radians.
        yaw: f32,
    },
    /// A solid sphere.
    Sphere {
        /// Centre.
        center: Vec3,
        /// Radius.
        radius: f32,
    },
}

/// A primitive and its base colour.
#[derive(Clone, Copy, Debug)]
pub struct Object {
    /// The geometry.
    pub shape: Shape,
    /// Base colour, RGB in [0, 1].
    pub color: [f32; 3],
}

fn box_sdf(q: Vec3, half: Vec3) -> f32 {
    let d = q.abs() - half;
    d.max(Vec3::ZERO).length() + d.max_element().min(0.0)
}

impl Shape {
    /// Exact signed distance (positive outside the solid).
    #[must_use]
    pub fn sdf(&self, p: Vec3) -> f32 {
        match *self {
            Shape::Room { min, max } => {
                let c = (min + max) * 0.5;
                -box_sdf(p - c, (max - min) * 0.5)
            }
            Shape::Cuboid { center, half, yaw } => {
                box_sdf(Mat3::from_rotation_z(-yaw) * (p - center), half)
            }
            Shape::Sphere { center, radius } => (p - center).length() - radius,
        }
    }

    /// A point uniformly distributed on the primitive's surface and the outward
    /// (towards free space) normal there.
    fn sample(&self, rng: &mut Rng) -> (Vec3, Vec3) {
        match *self {
            Shape::Sphere { center, radius } => {
                let z = 2.0 * rng.uniform() - 1.0;
                let a = std::f32::consts::TAU * rng.uniform();
                let r = (1.0 - z * z).max(0.0).sqrt();
                let n = Vec3::new(r * a.cos(), r * a.sin(), z);
                (center + n * radius, n)
            }
            Shape::Cuboid { center, half, yaw } => {
                let (p, n) = sample_box_surface(half, rng);
                let r = Mat3::from_rotation_z(yaw);
                (center + r * p, r * n)
            }
            Shape::Room { min, max } => {
                let (p, n) = sample_box_surface((max - min) * 0.5, rng);
                ((min + max) * 0.5 + p, -n)
            }
        }
    }

    /// Surface area.
    fn area(&self) -> f32 {
        match *self {
            Shape::Sphere { radius, .. } => 4.0 * std::f32::consts::PI * radius * radius,
            Shape::Cuboid { half, .. } => box_area(half),
            Shape::Room { min, max } => box_area((max - min) * 0.5),
        }
    }
}

fn box_area(h: Vec3) -> f32 {
    8.0 * (h.x * h.y + h.y * h.z + h.x * h.z)
}

fn sample_box_surface(h: Vec3, rng: &mut Rng) -> (Vec3, Vec3) {
    let areas = [h.y * h.z, h.x * h.z, h.x * h.y];
    let total: f32 = areas.iter().sum();
    let mut x = rng.uniform() * total;
    let mut axis = 2;
    for (k, a) in areas.iter().enumerate() {
        if x < *a {
            axis = k;
            break;
        }
        x -= a;
    }
    let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
    let mut p = Vec3::new(
        (2.0 * rng.uniform() - 1.0) * h.x,
        (2.0 * rng.uniform() - 1.0) * h.y,
        (2.0 * rng.uniform() - 1.0) * h.z,
    );
    p[axis] = sign * h[axis];
    let mut n = Vec3::ZERO;
    n[axis] = sign;
    (p, n)
}

/// An analytic scene.
#[derive(Clone, Debug)]
pub struct Scene {
    /// The primitives; the scene is their union.
    pub objects: Vec<Object>,
    /// Axis-aligned box enclosing every surface, metres.
    pub bound_min: Vec3,
    /// Upper corner of the bound.
    pub bound_max: Vec3,
}

impl Scene {
    /// The standard room: 3.2 x 3.0 x 2.5 m, a table with four legs, three
    /// boxes (one rotated, one on the table) and two spheres.
    #[must_use]
    pub fn room() -> Self {
        let cuboid = |c: [f32; 3], h: [f32; 3], yaw: f32, color: [f32; 3]| Object {
            shape: Shape::Cuboid {
                center: Vec3::from(c),
                half: Vec3::from(h),
                yaw,
            },
            color,
        };
        let sphere = |c: [f32; 3], r: f32, color: [f32; 3]| Object {
            shape: Shape::Sphere {
                center: Vec3::from(c),
                radius: r,
            },
            color,
        };
        let (rmin, rmax) = (Vec3::new(-1.6, -1.5, 0.0), Vec3::new(1.6, 1.5, 2.5));
        let mut objects = vec![Object {
            shape: Shape::Room {
                min: rmin,
                max: rmax,
            },
            color: [0.85, 0.8, 0.7],
        }];
        let wood = [0.55, 0.35, 0.2];
        objects.push(cuboid([0.3, 0.2, 0.72], [0.55, 0.35, 0.03], 0.0, wood));
        for (sx, sy) in [(-1.0, -1.0), (1.0, -1.0), (-1.0, 1.0), (1.0, 1.0)] {
            objects.push(cuboid(
                [0.3 + sx * 0.5, 0.2 + sy * 0.3, 0.345],
                [0.03, 0.03, 0.345],
                0.0,
                wood,
            ));
        }
        objects.push(cuboid(
            [-1.0, 0.9, 0.25],
            [0.25, 0.25, 0.25],
            0.0,
            [0.2, 0.4, 0.8],
        ));
        objects.push(cuboid(
            [1.05, -0.9, 0.3],
            [0.25, 0.35, 0.3],
            0.5,
            [0.8, 0.3, 0.25],
        ));
        objects.push(cuboid(
            [0.05, 0.1, 0.83],
            [0.08, 0.08, 0.08],
            0.6,
            [0.3, 0.75, 0.35],
        ));
        objects.push(sphere([0.5, 0.3, 0.87], 0.12, [0.9, 0.75, 0.2]));
        objects.push(sphere([-0.9, -0.8, 0.3], 0.3, [0.7, 0.3, 0.7]));
        Self {
            objects,
            bound_min: rmin,
            bound_max: rmax,
        }
    }

    /// Signed distance of the union (exact outside the solids).
    #[must_use]
    pub fn sdf(&self, p: Vec3) -> f32 {
        self.objects
            .iter()
            .map(|o| o.shape.sdf(p))
            .fold(f32::INFINITY, f32::min)
    }

    /// Surface normal (normalised central-difference gradient).
    #[must_use]
    pub fn normal(&self, p: Vec3) -> Vec3 {
        let e = 1e-4;
        let d = |o: Vec3| self.sdf(p + o) - self.sdf(p - o);
        Vec3::new(d(Vec3::X * e), d(Vec3::Y * e), d(Vec3::Z * e)).normalize_or_zero()
    }

    /// Procedural colour at a surface point: the nearest primitive's base colour
    /// modulated by a pattern (floor tiles, wall stripes, object bands) so that
    /// images carry texture; independent of the viewpoint.
    #[must_use]
    pub fn color(&self, p: Vec3) -> [f32; 3] {
        let (i, _) = self
            .objects
            .iter()
            .enumerate()
            .map(|(i, o)| (i, o.shape.sdf(p).abs()))
            .fold((0, f32::INFINITY), |a, b| if b.1 < a.1 { b } else { a });
        let o = &self.objects[i];
        let m = match o.shape {
            Shape::Room { min, .. } => {
                if p.z < min.z + 0.01 {
                    // floor: 0.4 m checkerboard
                    let c = ((p.x / 0.4).floor() + (p.y / 0.4).floor()) as i32;
                    if c.rem_euclid(2) == 0 {
                        [0.45, 0.42, 0.4]
                    } else {
                        [0.9, 0.88, 0.85]
                    }
                } else {
                    // walls and ceiling: soft stripes and a colour ramp
                    let s = 0.5 + 0.5 * (7.0 * (p.x + p.y) + 3.0 * p.z).sin();
                    let base = o.color;
                    [
                        base[0] * (0.6 + 0.4 * s),
                        base[1] * (0.6 + 0.4 * (0.5 + 0.5 * (2.0 * p.z).sin())),
                        base[2] * (0.7 + 0.3 * s),
                    ]
                }
            }
            _ => {
                let s = 0.5 + 0.5 * (18.0 * p.z + 6.0 * p.x).sin() * (11.0 * p.y).cos();
                o.color.map(|c| c * (0.55 + 0.45 * s))
            }
        };
        m.map(|c| c.clamp(0.0, 1.0))
    }

    /// `n` exact surface samples of the visible union surface, area-weighted over
    /// the primitives; samples lying inside or on a face hidden by another
    /// primitive are rejected. Deterministic for `seed`.
    #[must_use]
    pub fn surface_samples(&self, n: usize, seed: u64) -> Vec<Vec3> {
        let mut rng = Rng::new(seed);
        let areas: Vec<f32> = self.objects.iter().map(|o| o.shape.area()).collect();
        let total: f32 = areas.iter().sum();
        let mut out = Vec::with_capacity(n);
        let eps = 1e-3;
        while out.len() < n {
            let mut x = rng.uniform() * total;
            let mut k = areas.len() - 1;
            for (i, a) in areas.iter().enumerate() {
                if x < *a {
                    k = i;
                    break;
                }
                x -= a;
            }
            let (p, nrm) = self.objects[k].shape.sample(&mut rng);
            if self.sdf(p) > -1e-5 && self.sdf(p + nrm * eps) > 0.5 * eps {
                out.push(p);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_lie_on_the_surface_and_sdf_is_signed() {
        let s = Scene::room();
        for p in s.surface_samples(2000, 1) {
            assert!(s.sdf(p).abs() < 1e-4, "{p}: {}", s.sdf(p));
        }
        assert!(s.sdf(Vec3::new(0.0, 0.0, 1.5)) > 0.5);
        assert!(s.sdf(Vec3::new(0.3, 0.2, 0.72)) < 0.0);
        assert_eq!(s.surface_samples(10, 3), s.surface_samples(10, 3));
    }
}
