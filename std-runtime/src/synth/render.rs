//! Sphere-tracing the analytic scene into RGB-D frames, and the depth noise model.

use super::scene::Scene;
use crate::rng::Rng;
use glam::Vec3;
use qqslam_core::camera::{Intrinsics, Pose};

/// Maximum ray length, metres.
pub const MAX_RANGE: f32 = 12.0;

/// Casts the ray `origin + t dir` (`dir` unit) and returns the hit distance `t`.
#[must_use]
pub fn sphere_trace(scene: &Scene, origin: Vec3, dir: Vec3) -> Option<f32> {
    let mut t = 0.0f32;
    for _ in 0..256 {
        let d = scene.sdf(origin + dir * t);
        if d < 1e-5 + 1e-6 * t {
            return Some(t);
        }
        t += d;
        if t > MAX_RANGE {
            return None;
        }
    }
    None
}

/// Renders colour (RGB8, Lambert shading under a fixed world light, so colours
/// are view-independent) and exact depth (metres along the optical axis, 0 where
/// nothing is hit) of `scene` seen from `pose` (camera-to-world, OpenCV axes).
#[must_use]
pub fn render(scene: &Scene, k: &Intrinsics, pose: &Pose) -> (Vec<u8>, Vec<f32>, Vec<f32>) {
    let (w, h) = (k.width as usize, k.height as usize);
    let mut rgb = vec![0u8; 3 * w * h];
    let mut depth = vec![0f32; w * h];
    // |cos| between ray and normal, used by the hole model.
    let mut incidence = vec![0f32; w * h];
    let light = Vec3::new(0.3, 0.5, 1.0).normalize();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(8);
    let rows_per = h.div_ceil(threads);
    std::thread::scope(|s| {
        let rgb_chunks = rgb.chunks_mut(3 * w * rows_per);
        let depth_chunks = depth.chunks_mut(w * rows_per);
        let inc_chunks = incidence.chunks_mut(w * rows_per);
        for (ci, ((rc, dc), ic)) in rgb_chunks.zip(depth_chunks).zip(inc_chunks).enumerate() {
            s.spawn(move || {
                for (j, d) in dc.iter_mut().enumerate() {
                    let (u, v) = (j % w, ci * rows_per + j / w);
                    let dc_cam = k.ray_direction(u as f32, v as f32);
                    let len = dc_cam.length();
                    let dir = pose.transform_vector(dc_cam / len);
                    if let Some(t) = sphere_trace(scene, pose.translation, dir) {
                        let p = pose.translation + dir * t;
                        *d = t / len;
                        let n = scene.normal(p);
                        ic[j] = n.dot(dir).abs();
                        let shade = 0.55 + 0.45 * n.dot(light).max(0.0);
                        let c = scene.color(p);
                        for ch in 0..3 {
                            rc[3 * j + ch] =
                                ((c[ch] * shade).clamp(0.0, 1.0) * 255.0).round() as u8;
                        }
                    }
                }
            });
        }
    });
    (rgb, depth, incidence)
}

/// Kinect-like depth corruption: axial Gaussian noise
/// `sigma(z) = 0.0012 + 0.0019 (z - 0.4)^2` m (Nguyen et al. 2012) when `noise`,
/// and holes: a `holes` fraction of pixels dropped at random plus pixels seen at
/// grazing incidence (|cos| < 0.15) when `holes > 0`.
pub fn corrupt_depth(depth: &mut [f32], incidence: &[f32], noise: bool, holes: f32, rng: &mut Rng) {
    for (d, &c) in depth.iter_mut().zip(incidence) {
        if *d <= 0.0 {
            continue;
        }
        if holes > 0.0 && (c < 0.15 || rng.uniform() < holes) {
            *d = 0.0;
            continue;
        }
        if noise {
            let z = *d;
            let sigma = 0.0012 + 0.0019 * (z - 0.4) * (z - 0.4);
            *d = (z + sigma * rng.normal()).max(0.0);
        }
    }
}
