//! The steady-state SLAM step (tracking a frame, then a keyframe with bundle
//! adjustment and TSDF re-fusion), the same step driven as separate tracking and
//! mapping halves with a map snapshot (the concurrent schedule), and a
//! single-thread mapping iteration perform zero heap allocations once the arena
//! exists.

mod common;
#[path = "common/room.rs"]
mod room;

use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::glam::Vec3;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{
    map_iteration, MapLearningRates, MapOptimizer, MapScratch, Ray, SceneModel,
};
use qqslam_core::slam::{KeyframeKind, Mapper, SerialEvaluator, SlamSystem, TrackingFrontEnd};
use qqslam_core::Arena;
#[path = "common/counting_alloc.rs"]
mod counting_alloc;
#[path = "common/small_slam.rs"]
mod small_slam;

use counting_alloc::counted;

use small_slam::config;

#[test]
fn counter_sees_allocations() {
    let ((), n) = counted(|| drop(std::hint::black_box(vec![1u8; 10])));
    assert_eq!(n, 1);
}

#[test]
fn slam_steps_allocate_nothing() {
    let cfg = config();
    let plan = SlamSystem::plan(&cfg)
        .unwrap()
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let k = Intrinsics::new(30.0, 30.0, 15.5, 11.5, 32, 24).unwrap();
    let poses: Vec<Pose> = (0..5)
        .map(|i| {
            Pose::from_quat_translation(
                qqslam_core::glam::Quat::from_rotation_y(0.02 * i as f32),
                Vec3::new(0.01 * i as f32, 0.0, 0.0),
            )
        })
        .collect();
    let frames: Vec<(Vec<u8>, Vec<f32>)> = poses.iter().map(|p| room::render(&k, p)).collect();
    let mut arena = Arena::new(&mut buf);
    let mut slam = SlamSystem::new(cfg, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let view = |i: usize| {
        FrameView::new(
            RgbView::new(32, 24, &frames[i].0).unwrap(),
            DepthView::new(32, 24, &frames[i].1).unwrap(),
        )
        .unwrap()
    };
    // Warm-up: the first frame initialises the map.
    slam.process_frame(&view(0), &k, Some(poses[0]), &mut eval)
        .unwrap();
    let mut keyframes = 0;
    for i in 1..5 {
        let (r, n) = counted(|| slam.process_frame(&view(i), &k, None, &mut eval).unwrap());
        keyframes += usize::from(r.keyframe.is_some());
        assert_eq!(n, 0, "frame {i} allocated {n} times");
        assert!(r.pose.is_finite());
    }
    assert_eq!(
        keyframes, 2,
        "the loop must have run bundle adjustment and re-fusion"
    );
}

#[test]
fn split_halves_with_snapshot_allocate_nothing_and_copy_exactly() {
    let cfg = config();
    let plan = Mapper::plan(&cfg)
        .unwrap()
        .then(SceneModel::plan(&cfg.scene).unwrap())
        .then(TrackingFrontEnd::plan(&cfg))
        .then(SerialEvaluator::plan(&cfg.scene).unwrap())
        .then(SerialEvaluator::plan(&cfg.scene).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let k = Intrinsics::new(30.0, 30.0, 15.5, 11.5, 32, 24).unwrap();
    let poses: Vec<Pose> = (0..5)
        .map(|i| {
            Pose::from_quat_translation(Default::default(), Vec3::new(0.01 * i as f32, 0.0, 0.0))
        })
        .collect();
    let frames: Vec<(Vec<u8>, Vec<f32>)> = poses.iter().map(|p| room::render(&k, p)).collect();
    let view = |i: usize| {
        FrameView::new(
            RgbView::new(32, 24, &frames[i].0).unwrap(),
            DepthView::new(32, 24, &frames[i].1).unwrap(),
        )
        .unwrap()
    };
    let mut arena = Arena::new(&mut buf);
    let mut mapper = Mapper::new(cfg, &mut arena).unwrap();
    let mut snapshot = SceneModel::new(cfg.scene, &mut arena).unwrap();
    let mut front = TrackingFrontEnd::new(cfg, &mut arena).unwrap();
    let mut track_eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let mut map_eval = SerialEvaluator::new(&cfg.scene, &mut arena).unwrap();
    let (mut track_rng, mut map_rng) = (SplitMix64::new(3), SplitMix64::new(4));
    // Tracking before the first frame has a pose is refused.
    assert!(front
        .track(&snapshot, &view(1), &k, &mut track_rng, &mut track_eval)
        .is_err());
    let o = mapper
        .add_keyframe(
            &view(0),
            &k,
            poses[0],
            0,
            KeyframeKind::Initial,
            &mut map_rng,
            &mut map_eval,
        )
        .unwrap();
    assert_eq!(o.slot, 0);
    snapshot.copy_from(mapper.model()).unwrap();
    front.finish(o.pose);
    // The snapshot answers queries exactly like the map it was copied from.
    let mut scratch_mem = vec![
        0u8;
        qqslam_core::scene::ChunkScratch::plan(&cfg.scene)
            .unwrap()
            .bytes()
    ];
    let mut sa = Arena::new(&mut scratch_mem);
    let mut scratch = qqslam_core::scene::ChunkScratch::new(&cfg.scene, &mut sa).unwrap();
    let n = 16;
    let pts: Vec<f32> = (0..3 * n).map(|i| 0.37 * (i as f32 * 0.71).sin()).collect();
    let (mut a, mut b) = (vec![0.0f32; n], vec![0.0f32; n]);
    let (mut ca, mut cb) = (vec![0.0f32; 3 * n], vec![0.0f32; 3 * n]);
    mapper
        .model()
        .query(&pts, n, &mut scratch, &mut a, Some(&mut ca))
        .unwrap();
    snapshot
        .query(&pts, n, &mut scratch, &mut b, Some(&mut cb))
        .unwrap();
    assert_eq!((a, ca), (b, cb));
    assert_eq!(
        mapper.model().tsdf().sample([0.5, 0.5, 0.6]),
        snapshot.tsdf().sample([0.5, 0.5, 0.6])
    );
    let mut keyframes = 0;
    for i in 1..5 {
        let (r, allocs) = counted(|| {
            let t = front
                .track(&snapshot, &view(i), &k, &mut track_rng, &mut track_eval)
                .unwrap();
            front.finish(t.pose);
            if front.is_keyframe(i as u32) {
                mapper
                    .add_keyframe(
                        &view(i),
                        &k,
                        t.pose,
                        i as u32,
                        KeyframeKind::Tracked,
                        &mut map_rng,
                        &mut map_eval,
                    )
                    .unwrap();
                snapshot.copy_from(mapper.model()).unwrap();
                keyframes += 1;
            }
            t
        });
        assert_eq!(allocs, 0, "frame {i} allocated {allocs} times");
        assert!(r.pose.is_finite());
    }
    assert_eq!(keyframes, 2);
    assert_eq!(front.frames(), 5);
}

#[test]
fn snapshot_of_another_configuration_is_refused() {
    let cfg = config().scene;
    let mut other = cfg;
    other.query.grid.log2_table_size = 11;
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(SceneModel::plan(&other).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut a = SceneModel::new(cfg, &mut arena).unwrap();
    let b = SceneModel::new(other, &mut arena).unwrap();
    assert!(a.copy_from(&b).is_err());
}

#[test]
fn mapping_iteration_allocates_nothing() {
    let cfg = config().scene;
    let rays = 40;
    let plan = SceneModel::plan(&cfg)
        .unwrap()
        .then(MapOptimizer::plan(&cfg).unwrap())
        .then(MapScratch::plan(&cfg, rays).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut rng = SplitMix64::new(2);
    let batch: Vec<Ray> = (0..rays)
        .map(|_| Ray {
            origin: [0.0; 3],
            dir: [rng.uniform(-0.5, 0.5), 0.1, 1.0],
            rgb: [0.5; 3],
            depth: rng.uniform(0.5, 2.0),
        })
        .collect();
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(cfg, &mut arena).unwrap();
    let mut opt = MapOptimizer::new(&cfg, MapLearningRates::default(), &mut arena).unwrap();
    let mut scratch = MapScratch::new(&cfg, rays, &mut arena).unwrap();
    map_iteration(&mut model, &mut opt, &batch, &mut scratch, &mut rng).unwrap();
    let (_, n) = counted(|| {
        for _ in 0..3 {
            map_iteration(&mut model, &mut opt, &batch, &mut scratch, &mut rng).unwrap();
        }
    });
    assert_eq!(n, 0);
}
