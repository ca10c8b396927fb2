//! Tracking against a map trained on one view recovers a perturbed pose of a
//! nearby view (synthetic textured room, analytic ground truth).

mod common;
#[path = "common/room.rs"]
mod room;

use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::Vec3;
use qqslam_core::render::SamplingConfig;
use qqslam_core::slam::{
    BundleConfig, KeyframeStoreConfig, SerialEvaluator, SlamConfig, SlamSystem, TrackingConfig,
};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

fn config() -> SlamConfig {
    let bound = SceneBound::new([-2.2, -1.7, -2.2], [2.2, 1.7, 2.7]);
    let mut query = QueryConfig::for_bound(bound, 0.05);
    query.grid.log2_table_size = 14;
    let mut c = SlamConfig::default();
    c.scene.query = query;
    c.scene.query.tsdf_volume = TsdfConfig {
        resolution: 64,
        ..TsdfConfig::default()
    };
    c.scene.sampling = SamplingConfig {
        near: 0.1,
        far: 5.5,
        ..SamplingConfig::default()
    };
    c.tracking = TrackingConfig {
        iterations: 20,
        rays: 384,
        border: 4,
        ..TrackingConfig::default()
    };
    c.tracking.adam.lr_rotation = 2e-3;
    c.tracking.adam.lr_translation = 2e-3;
    c.bundle = BundleConfig {
        rays: 512,
        border: 4,
        ..BundleConfig::default()
    };
    c.keyframes = KeyframeStoreConfig {
        max_rays: 1 << 16,
        max_keyframes: 16,
        pixel_fraction: 0.2,
    };
    c.init_iterations = 80;
    c
}

#[test]
fn tracking_recovers_a_perturbed_pose() {
    let cfg = config();
    let plan = SlamSystem::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let k = Intrinsics::new(60.0, 60.0, 39.5, 29.5, 80, 60).unwrap();

    let pose0 = Pose::from_quat_translation(
        qqslam_core::glam::Quat::from_rotation_y(0.3),
        Vec3::new(0.2, 0.1, -0.5),
    );
    let (rgb0, depth0) = room::render(&k, &pose0);
    let frame0 = FrameView::new(
        RgbView::new(80, 60, &rgb0).unwrap(),
        DepthView::new(80, 60, &depth0).unwrap(),
    )
    .unwrap();
    let r0 = slam
        .process_frame(&frame0, &k, Some(pose0), &mut eval)
        .unwrap();
    let b = r0.bundle.unwrap();
    eprintln!(
        "init: loss {:.4} -> {:.4}",
        b.first.total(&cfg.scene.loss),
        b.last.total(&cfg.scene.loss)
    );
    assert!(b.last.total(&cfg.scene.loss) < 0.5 * b.first.total(&cfg.scene.loss));

    // Second frame: 3 cm and ~1 degree away; tracking starts from frame 0's pose.
    let pose1 = Pose::exp([0.03, -0.01, 0.02, 0.0, 0.015, 0.005]).compose(&pose0);
    let pose1 = Pose {
        translation: pose0.translation + Vec3::new(0.03, -0.01, 0.02),
        ..pose1
    };
    let (rgb1, depth1) = room::render(&k, &pose1);
    let frame1 = FrameView::new(
        RgbView::new(80, 60, &rgb1).unwrap(),
        DepthView::new(80, 60, &depth1).unwrap(),
    )
    .unwrap();
    let r1 = slam.process_frame(&frame1, &k, None, &mut eval).unwrap();
    let t = r1.tracking.unwrap();
    let before = (pose0.translation - pose1.translation).length();
    let after = (r1.pose.translation - pose1.translation).length();
    let rot_before = pose0.rotation_angle_to(&pose1);
    let rot_after = r1.pose.rotation_angle_to(&pose1);
    eprintln!(
        "tracking: loss {:.4} -> best {:.4} at {}; translation error {before:.4} -> {after:.4} m, rotation {rot_before:.4} -> {rot_after:.4} rad",
        t.losses[0], t.best_loss, t.best_iteration
    );
    assert!(!r1.fell_back);
    assert!(
        after < 0.5 * before,
        "translation error {before} -> {after}"
    );
    assert!(
        rot_after < rot_before,
        "rotation error {rot_before} -> {rot_after}"
    );

    // A frame without usable depth (zeros and NaNs): reported as diverged, the
    // constant-velocity pose is used, nothing non-finite comes out.
    let bad_depth: Vec<f32> = (0..80 * 60)
        .map(|i| if i % 2 == 0 { 0.0 } else { f32::NAN })
        .collect();
    let frame2 = FrameView::new(
        RgbView::new(80, 60, &rgb1).unwrap(),
        DepthView::new(80, 60, &bad_depth).unwrap(),
    )
    .unwrap();
    let r2 = slam.process_frame(&frame2, &k, None, &mut eval).unwrap();
    assert!(r2.fell_back, "a depth-less frame must be flagged");
    assert!(r2.pose.is_finite());
    let expected = qqslam_core::slam::constant_velocity(&r1.pose, &r0.pose);
    assert!((r2.pose.translation - expected.translation).length() < 1e-5);
}
