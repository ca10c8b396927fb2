//! Tracking against a map trained on one view recovers a perturbed pose of a
//! nearby view (synthetic textured room, analytic ground truth).

mod common;
#[path = "common/room.rs"]
mod room;

use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::glam::Vec3;
use qqslam_core::render::SamplingConfig;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::Ray;
use qqslam_core::slam::{
    sample_frame_rays, BundleConfig, FrameReport, KeyframeStoreConfig, SerialEvaluator, SlamConfig,
    SlamSystem, TrackingConfig,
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

/// The intrinsics of every test view (80 x 60).
fn intrinsics() -> Intrinsics {
    Intrinsics::new(60.0, 60.0, 39.5, 29.5, 80, 60).unwrap()
}

/// The room rendered from `pose` (colour, depth).
fn render(pose: &Pose) -> (Vec<u8>, Vec<f32>) {
    room::render(&intrinsics(), pose)
}

/// A frame over rendered buffers.
fn view<'a>(rgb: &'a [u8], depth: &'a [f32]) -> FrameView<'a> {
    FrameView::new(
        RgbView::new(80, 60, rgb).unwrap(),
        DepthView::new(80, 60, depth).unwrap(),
    )
    .unwrap()
}

/// A system and its evaluator in `buf` (sized here) with frame 0 mapped at
/// `pose0`: what both tests start from.
fn initialised(
    buf: &mut Vec<u8>,
    pose0: Pose,
) -> (SlamSystem<'_>, SerialEvaluator<'_>, FrameReport) {
    let cfg = config();
    let plan = SlamSystem::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    *buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(buf);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let (rgb0, depth0) = render(&pose0);
    let r0 = slam
        .process_frame(&view(&rgb0, &depth0), &intrinsics(), Some(pose0), &mut eval)
        .unwrap();
    (slam, eval, r0)
}

fn pose0() -> Pose {
    Pose::from_quat_translation(
        qqslam_core::glam::Quat::from_rotation_y(0.3),
        Vec3::new(0.2, 0.1, -0.5),
    )
}

/// The room seen from `pose0` moved by (2, -1, 1) cm: the frame the
/// tracker tests start from `pose0`.
fn shifted_view(pose0: &Pose) -> (Vec<u8>, Vec<f32>) {
    render(&Pose {
        translation: pose0.translation + Vec3::new(0.02, -0.01, 0.01),
        ..*pose0
    })
}

/// One `track` of `frame` from `start` by a fresh tracker with `tracking`.
fn track_once(
    tracking: TrackingConfig,
    scene: &qqslam_core::scene::SceneConfig,
    model: &qqslam_core::scene::SceneModel<'_>,
    frame: &FrameView<'_>,
    start: Pose,
    eval: &mut SerialEvaluator<'_>,
) -> qqslam_core::slam::TrackResult {
    use qqslam_core::slam::Tracker;
    let mut mem = vec![0u8; Tracker::plan(&tracking, scene).bytes()];
    let mut tracker = Tracker::new(tracking, scene, &mut Arena::new(&mut mem)).unwrap();
    let mut rng = SplitMix64::new(7);
    tracker
        .track(model, frame, &intrinsics(), start, &mut rng, eval)
        .unwrap()
}

#[test]
fn tracking_recovers_a_perturbed_pose() {
    let cfg = config();
    let mut buf = Vec::new();
    let pose0 = pose0();
    let (mut slam, mut eval, r0) = initialised(&mut buf, pose0);
    let k = intrinsics();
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
    let (rgb1, depth1) = render(&pose1);
    let frame1 = view(&rgb1, &depth1);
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
    let frame2 = view(&rgb1, &bad_depth);
    let r2 = slam.process_frame(&frame2, &k, None, &mut eval).unwrap();
    assert!(r2.fell_back, "a depth-less frame must be flagged");
    assert!(r2.pose.is_finite());
    let expected = qqslam_core::slam::constant_velocity(&r1.pose, &r0.pose);
    assert!((r2.pose.translation - expected.translation).length() < 1e-5);
}

#[test]
fn tracking_rays_land_on_surfaces_the_map_observed() {
    let mut buf = Vec::new();
    let pose0 = pose0();
    let (slam, _, _) = initialised(&mut buf, pose0);
    let k = intrinsics();
    // Turned 0.6 rad away: about half of this view was never seen.
    let pose1 = Pose::from_quat_translation(
        qqslam_core::glam::Quat::from_rotation_y(0.9),
        pose0.translation,
    );
    let (rgb1, depth1) = render(&pose1);
    let frame1 = view(&rgb1, &depth1);
    let tsdf = slam.model().tsdf();
    let share_observed = |observed| {
        let mut rng = SplitMix64::new(7);
        let mut rays = vec![Ray::default(); 400];
        sample_frame_rays(&frame1, &k, &pose1, 4, observed, &mut rng, &mut rays);
        let seen = rays
            .iter()
            .filter(|r| {
                let p = Vec3::from(r.origin) + Vec3::from(r.dir) * r.depth;
                r.depth > 0.0 && tsdf.observed(p)
            })
            .count();
        seen as f32 / rays.len() as f32
    };
    let plain = share_observed(None);
    let masked = share_observed(Some(tsdf));
    eprintln!("rays on observed surfaces: {plain:.3} uniform, {masked:.3} masked");
    assert!(
        plain < 0.8,
        "the test view must reach unobserved space ({plain})"
    );
    assert!(
        masked > 0.97,
        "masked sampling kept unobserved rays ({masked})"
    );
}

#[test]
fn a_longer_frame_interval_scales_the_tracking_steps_for_that_frame_only() {
    let pose0 = pose0();
    let k = intrinsics();
    // 10 cm of motion the guess (frame 0's pose) does not predict: more than
    // the warm-up's iterations at the configured rate can travel.
    let pose1 = Pose {
        translation: pose0.translation + Vec3::new(0.08, -0.03, 0.05),
        ..pose0
    };
    let (rgb1, depth1) = render(&pose1);
    let error = |p: &Pose| (p.translation - pose1.translation).length();

    let mut buf_a = Vec::new();
    let (mut a, mut eval_a, _) = initialised(&mut buf_a, pose0);
    let ra = a
        .process_frame(&view(&rgb1, &depth1), &k, None, &mut eval_a)
        .unwrap();
    let mut buf_b = Vec::new();
    let (mut b, mut eval_b, _) = initialised(&mut buf_b, pose0);
    b.set_frame_interval(2.0 / 30.0);
    let rb = b
        .process_frame(&view(&rgb1, &depth1), &k, None, &mut eval_b)
        .unwrap();
    let (ta, tb) = (ra.tracking.unwrap(), rb.tracking.unwrap());
    eprintln!(
        "error {:.4} m at scale {}, {:.4} m at scale {}",
        error(&ra.pose),
        ta.lr_scale,
        error(&rb.pose),
        tb.lr_scale
    );
    assert_eq!(ta.lr_scale, 1.0);
    assert!((tb.lr_scale - 4.0).abs() < 1e-4, "{}", tb.lr_scale);
    // The warm-up frame: its 30 iterations, or twice the 20 if that is more.
    assert_eq!((ta.iterations, tb.iterations), (30, 40));
    // How much further varies between machines with the same build (2.62 cm
    // on one AMD EPYC, 5.34 cm on another, against 6.05 cm at scale 1); without
    // the scaling both frames would end at the same pose.
    assert!(
        error(&rb.pose) < 0.95 * error(&ra.pose),
        "twice the interval should track the unpredicted motion further: {} vs {}",
        error(&rb.pose),
        error(&ra.pose)
    );
    // The interval holds for one frame.
    let rb2 = b
        .process_frame(&view(&rgb1, &depth1), &k, None, &mut eval_b)
        .unwrap();
    let t2 = rb2.tracking.unwrap();
    assert_eq!((t2.lr_scale, t2.iterations), (1.0, 20));
}

/// `stop_patience`: a frame ends once its lowest loss has stalled, and up to
/// there it is the same run as without the rule (same rays, same steps), so it
/// returns the lowest-loss pose of those iterations. The stopping iteration is
/// recomputed here from the full run's losses.
#[test]
fn tracking_stops_when_the_loss_stalls_and_keeps_the_best_pose_so_far() {
    let cfg = config();
    let mut buf = Vec::new();
    let pose0 = pose0();
    let (slam, mut eval, _) = initialised(&mut buf, pose0);
    let (rgb1, depth1) = shifted_view(&pose0);
    let frame1 = view(&rgb1, &depth1);
    let (patience, tolerance) = (2usize, 0.01f32);
    let mut results = Vec::new();
    for stop_patience in [0, patience] {
        let tracking = TrackingConfig {
            stop_patience,
            stop_tolerance: tolerance,
            ..cfg.tracking
        };
        results.push(track_once(
            tracking,
            &cfg.scene,
            slam.model(),
            &frame1,
            pose0,
            &mut eval,
        ));
    }
    let (full, stopped) = (results[0], results[1]);
    assert_eq!(full.iterations, cfg.tracking.iterations);
    // Where the rule ends the full run's sequence of losses.
    let (mut best, mut progress_at, mut expected) = (f64::INFINITY, 0, full.iterations);
    for (it, &l) in full.losses[..full.iterations].iter().enumerate() {
        let l = f64::from(l);
        if l < best * (1.0 - f64::from(tolerance)) {
            progress_at = it;
        }
        best = best.min(l);
        if it - progress_at >= patience {
            expected = it + 1;
            break;
        }
    }
    eprintln!(
        "losses {:?}: stopped after {} of {} iterations (best {:.5} at {})",
        &full.losses[..full.iterations],
        stopped.iterations,
        full.iterations,
        stopped.best_loss,
        stopped.best_iteration
    );
    assert!(expected < full.iterations, "the loss never stalled here");
    assert_eq!(stopped.iterations, expected);
    assert_eq!(
        &stopped.losses[..expected],
        &full.losses[..expected],
        "the same run up to the stop"
    );
    let (arg, _) = full.losses[..expected]
        .iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    assert_eq!(stopped.best_iteration, arg);
    assert!(stopped.pose.is_finite());
}

/// `tracking.stratified_samples`: tracking with fewer stratified samples than
/// the scene's is, bit for bit, tracking on a copy of the map whose scene
/// samples that many for every ray: the same rays, sample depths, losses and
/// pose, through chunk buffers planned for the larger count.
#[test]
fn tracking_with_fewer_stratified_samples_equals_a_scene_sampled_that_way() {
    use qqslam_core::persist;
    use qqslam_core::scene::SceneModel;
    let cfg = config();
    let mut buf = Vec::new();
    let pose0 = pose0();
    let (slam, mut eval, _) = initialised(&mut buf, pose0);
    let (rgb1, depth1) = shifted_view(&pose0);
    let frame1 = view(&rgb1, &depth1);
    let fewer = cfg.scene.sampling.stratified / 2;
    let track = |tracking, scene, model: &SceneModel<'_>, eval: &mut SerialEvaluator<'_>| {
        track_once(tracking, scene, model, &frame1, pose0, eval)
    };
    let reduced = TrackingConfig {
        stratified_samples: fewer,
        ..cfg.tracking
    };
    let own = track(reduced, &cfg.scene, slam.model(), &mut eval);

    let mut scene = cfg.scene;
    scene.sampling.stratified = fewer;
    let mut bytes = vec![0u8; persist::serialized_len(slam.model(), None)];
    let n = persist::serialize(slam.model(), None, &mut bytes).unwrap();
    let plan = SceneModel::plan(&scene)
        .unwrap()
        .then(SerialEvaluator::plan(&scene).unwrap());
    let mut mem = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut mem);
    let mut copy = SceneModel::new(scene, &mut arena).unwrap();
    persist::restore(&bytes[..n], &mut copy).unwrap();
    let mut eval_copy = SerialEvaluator::new(&scene, &mut arena).unwrap();
    let reference = track(cfg.tracking, &scene, &copy, &mut eval_copy);

    assert_eq!(own.iterations, cfg.tracking.iterations);
    assert_eq!(own.losses, reference.losses);
    assert_eq!(own.pose, reference.pose);
    // And it is not the full sampling under another name.
    let full = track(cfg.tracking, &cfg.scene, slam.model(), &mut eval);
    assert_ne!(own.losses, full.losses);
    // More than the scene's is refused by the configuration check.
    let mut too_many = cfg;
    too_many.tracking.stratified_samples = cfg.scene.sampling.stratified + 1;
    let e = too_many.validate().unwrap_err();
    assert_eq!(
        e.field().map(|f| f.path()),
        Some("tracking.stratified_samples")
    );
}
