//! Depth frames of a slanted wall fused into a TSDF volume over `[-1, 1]^3`,
//! so that a test map has observed and unobserved vertices.
#![allow(dead_code)]

use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::glam::{Quat, Vec3};
use qqslam_core::tsdf::TsdfVolume;

pub const W: u32 = 32;
pub const H: u32 = 24;

/// Fuses `frames` views of a wall 0.6 to 1.2 m in front of cameras near
/// `(0, 0, -0.8)` looking along +z.
pub fn fuse_wall(vol: &mut TsdfVolume<'_>, frames: usize) {
    let k = Intrinsics::new(20.0, 20.0, 15.5, 11.5, W, H).unwrap();
    let depth: Vec<f32> = (0..W * H)
        .map(|i| 0.6 + 0.6 * (i % W) as f32 / W as f32 + 0.01 * (i / W) as f32)
        .collect();
    let view = DepthView::new(W, H, &depth).unwrap();
    for f in 0..frames {
        let a = 0.05 * f as f32;
        let pose = Pose::from_quat_translation(
            Quat::from_rotation_y(a),
            Vec3::new(0.03 * f as f32, 0.02, -0.8),
        );
        vol.fuse(&view, &k, &pose).unwrap();
    }
}
