//! `fuse_every_frame`: every frame enters the TSDF prior, keyframes at the pose
//! their own bundle adjustment refined. The prior then equals a from-scratch
//! fusion of every frame at the pose the system reported for it; without the
//! switch, of the keyframes alone.

#[path = "common/room.rs"]
mod room;
#[path = "common/small_slam.rs"]
mod small_slam;

use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::glam::{Quat, Vec3};
use qqslam_core::slam::{SerialEvaluator, SlamConfig, SlamSystem};
use qqslam_core::tsdf::TsdfVolume;
use qqslam_core::Arena;

const W: u32 = 32;
/// Each frame's reported pose and whether it became a keyframe.
type Reports = Vec<(Pose, bool)>;
/// A volume's vertices (TSDF value, observation count).
type Vertices = Vec<(f32, u32)>;
const H: u32 = 24;

fn config(every_frame: bool) -> SlamConfig {
    SlamConfig {
        fuse_every_frame: every_frame,
        ..small_slam::config()
    }
}

/// Runs 6 frames; returns each frame's reported pose, whether it was a
/// keyframe, and the system's TSDF vertices.
fn run(
    cfg: SlamConfig,
    frames: &[(Vec<u8>, Vec<f32>)],
    k: &Intrinsics,
    first: Pose,
) -> (Reports, Vertices) {
    let plan = SlamSystem::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let mut reports = Vec::new();
    for (i, (rgb, depth)) in frames.iter().enumerate() {
        let view = FrameView::new(
            RgbView::new(W, H, rgb).unwrap(),
            DepthView::new(W, H, depth).unwrap(),
        )
        .unwrap();
        let r = slam
            .process_frame(&view, k, (i == 0).then_some(first), &mut eval)
            .unwrap();
        reports.push((r.pose, r.keyframe.is_some()));
    }
    (reports, vertices(slam.model().tsdf()))
}

fn vertices(v: &TsdfVolume<'_>) -> Vertices {
    let n = v.config().resolution;
    let mut out = Vec::new();
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                out.push(v.vertex(x, y, z).unwrap());
            }
        }
    }
    out
}

/// A fresh volume with the frames for which `take` holds fused at `poses`.
fn from_scratch(
    cfg: &SlamConfig,
    frames: &[(Vec<u8>, Vec<f32>)],
    k: &Intrinsics,
    poses: &[(Pose, bool)],
    take: impl Fn(usize, bool) -> bool,
) -> Vertices {
    let q = &cfg.scene.query;
    let mut buf = vec![0u8; TsdfVolume::plan(&q.tsdf_volume).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut v = TsdfVolume::new(q.tsdf_volume, q.bound, &mut arena).unwrap();
    for (i, ((_, depth), &(pose, keyframe))) in frames.iter().zip(poses).enumerate() {
        if take(i, keyframe) {
            v.fuse(&DepthView::new(W, H, depth).unwrap(), k, &pose)
                .unwrap();
        }
    }
    vertices(&v)
}

#[test]
fn every_frame_is_fused_at_its_reported_pose() {
    let k = Intrinsics::new(30.0, 30.0, 15.5, 11.5, W, H).unwrap();
    let poses: Vec<Pose> = (0..6)
        .map(|i| {
            Pose::from_quat_translation(
                Quat::from_rotation_y(0.02 * i as f32),
                Vec3::new(0.01 * i as f32, 0.0, 0.0),
            )
        })
        .collect();
    let frames: Vec<(Vec<u8>, Vec<f32>)> = poses.iter().map(|p| room::render(&k, p)).collect();

    let every = config(true);
    let (reports, fused) = run(every, &frames, &k, poses[0]);
    assert_eq!(
        reports.iter().filter(|r| r.1).count(),
        3,
        "keyframes 0, 2, 4"
    );
    let all = from_scratch(&every, &frames, &k, &reports, |_, _| true);
    assert!(
        fused == all,
        "the prior differs from every frame fused at its reported pose"
    );
    let keyframes_only = from_scratch(&every, &frames, &k, &reports, |_, kf| kf);
    assert!(fused != keyframes_only, "the other frames changed nothing");

    let (reports, fused) = run(config(false), &frames, &k, poses[0]);
    let keyframes_only = from_scratch(&every, &frames, &k, &reports, |_, kf| kf);
    assert!(
        fused == keyframes_only,
        "without the switch only keyframes are fused"
    );
}
