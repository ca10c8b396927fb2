//! An analytic textured box room, ray-cast into RGB-D frames (for core tests).
#![allow(dead_code)]

use qqslam_core::camera::{Intrinsics, Pose};
use qqslam_core::glam::Vec3;

pub const ROOM_MIN: [f32; 3] = [-2.0, -1.5, -2.0];
pub const ROOM_MAX: [f32; 3] = [2.0, 1.5, 2.5];

/// Smooth procedural colour of a wall point.
pub fn texture(p: Vec3) -> [f32; 3] {
    let a = (3.0 * p.x).sin() * (2.0 * p.y).cos();
    let b = (2.5 * p.z + 1.0).sin() * (1.7 * p.x).cos();
    let c = (4.0 * p.y + 0.5).sin();
    [0.5 + 0.35 * a, 0.5 + 0.35 * b, 0.5 + 0.3 * c]
}

/// Distance along `d` from inside point `o` to the room's walls.
pub fn hit(o: Vec3, d: Vec3) -> f32 {
    let mut t = f32::INFINITY;
    for a in 0..3 {
        if d[a] > 1e-9 {
            t = t.min((ROOM_MAX[a] - o[a]) / d[a]);
        } else if d[a] < -1e-9 {
            t = t.min((ROOM_MIN[a] - o[a]) / d[a]);
        }
    }
    t
}

/// RGB8 and depth (metres along the optical axis) of the room seen from `pose`.
pub fn render(k: &Intrinsics, pose: &Pose) -> (Vec<u8>, Vec<f32>) {
    let n = k.pixel_count();
    let mut rgb = vec![0u8; 3 * n];
    let mut depth = vec![0.0f32; n];
    for v in 0..k.height {
        for u in 0..k.width {
            let dc = k.ray_direction(u as f32, v as f32);
            let d = pose.transform_vector(dc);
            let t = hit(pose.translation, d);
            let i = (v * k.width + u) as usize;
            depth[i] = t; // dc.z == 1, so t is the depth
            let c = texture(pose.translation + d * t);
            for ch in 0..3 {
                rgb[3 * i + ch] = (c[ch].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    (rgb, depth)
}
