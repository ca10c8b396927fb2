//! A small map trained with known poses on the analytic room (room.rs), for the
//! persistence and fixed-point tests.
#![allow(dead_code)]

use crate::common::TestRng;
use crate::room;
use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::{Quat, Vec3};
use qqslam_core::render::SamplingConfig;
use qqslam_core::slam::{
    BundleConfig, KeyframeStoreConfig, SerialEvaluator, SlamConfig, SlamSystem,
};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

pub const W: u32 = 80;
pub const H: u32 = 60;

pub fn intrinsics() -> Intrinsics {
    Intrinsics::new(60.0, 60.0, 39.5, 29.5, W, H).unwrap()
}

pub fn config(init_iterations: usize) -> SlamConfig {
    let bound = SceneBound::new([-2.2, -1.7, -2.2], [2.2, 1.7, 2.7]);
    let mut query = QueryConfig::for_bound(bound, 0.05);
    query.grid.log2_table_size = 14;
    query.tsdf_volume = TsdfConfig {
        resolution: 64,
        ..TsdfConfig::default()
    };
    let mut c = SlamConfig::default();
    c.scene.query = query;
    c.scene.sampling = SamplingConfig {
        near: 0.1,
        far: 5.5,
        ..SamplingConfig::default()
    };
    c.bundle = BundleConfig {
        rays: 512,
        border: 4,
        iterations: 20,
        ..BundleConfig::default()
    };
    c.keyframes = KeyframeStoreConfig {
        max_rays: 1 << 16,
        max_keyframes: 16,
        pixel_fraction: 0.3,
    };
    c.init_iterations = init_iterations;
    c.keyframe_every = 1;
    c
}

/// Camera poses looking around the room from near its centre.
pub fn poses(n: usize) -> Vec<Pose> {
    (0..n)
        .map(|i| {
            let a = i as f32 * core::f32::consts::TAU / n as f32;
            Pose::from_quat_translation(
                Quat::from_rotation_y(a) * Quat::from_rotation_x(0.1 * (i as f32).sin()),
                Vec3::new(0.2 * a.cos(), 0.1, 0.2 + 0.2 * a.sin()),
            )
        })
        .collect()
}

/// A SLAM system (memory leaked: test only) mapped with `frames` known poses.
pub fn trained(init_iterations: usize, frames: usize) -> SlamSystem<'static> {
    let cfg = config(init_iterations);
    let plan = SlamSystem::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    let buf: &'static mut [u8] = Box::leak(vec![0u8; plan.bytes()].into_boxed_slice());
    let mut arena = Arena::new(buf);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let k = intrinsics();
    for pose in poses(frames) {
        let (rgb, depth) = room::render(&k, &pose);
        let frame = FrameView::new(
            RgbView::new(W, H, &rgb).unwrap(),
            DepthView::new(W, H, &depth).unwrap(),
        )
        .unwrap();
        slam.map_known_pose(&frame, &k, pose, &mut eval).unwrap();
    }
    slam
}

/// `n` points within `band` metres of the room's walls along camera rays of the
/// training views (SoA `3 x n`).
pub fn near_surface_points(n: usize, frames: usize, band: f32, seed: u64) -> Vec<f32> {
    let k = intrinsics();
    let ps = poses(frames);
    let mut rng = TestRng::new(seed);
    let mut out = vec![0.0f32; 3 * n];
    for i in 0..n {
        let pose = &ps[(rng.next_u64() % ps.len() as u64) as usize];
        let d = pose
            .transform_vector(k.ray_direction(rng.range(0.0, W as f32), rng.range(0.0, H as f32)));
        let t = room::hit(pose.translation, d) + rng.range(-band, band);
        let p = pose.translation + d * t;
        for a in 0..3 {
            out[a * n + i] = p[a];
        }
    }
    out
}
