//! Entry points driven with the inputs their panic-freedom argument rests on
//! (docs: capi/check_no_panic.sh): mismatched configurations, extreme poses
//! and depths, and boundaries of the TSDF grid. Each must return an error or a
//! finite result, never panic.

use qqslam_core::camera::{DepthView, FrameView, Intrinsics, Pose, RgbView};
use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::render::SamplingConfig;
use qqslam_core::rng::SplitMix64;
use qqslam_core::scene::{MapLearningRates, MapOptimizer, SceneConfig, SceneError, SceneModel};
use qqslam_core::slam::{
    BundleAdjuster, BundleConfig, KeyframeStore, KeyframeStoreConfig, SerialEvaluator,
};
use qqslam_core::tsdf::{TsdfConfig, TsdfVolume};
use qqslam_core::Arena;

fn scene(stratified: usize) -> SceneConfig {
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let mut query = QueryConfig::for_bound(bound, 0.1);
    query.grid.log2_table_size = 10;
    query.tsdf_volume = TsdfConfig {
        resolution: 8,
        ..TsdfConfig::default()
    };
    SceneConfig {
        query,
        sampling: SamplingConfig {
            stratified,
            surface: 2,
            ..SamplingConfig::default()
        },
        chunk_rays: 4,
        ..SceneConfig::default()
    }
}

#[test]
fn bundle_adjuster_sized_for_fewer_samples_than_the_model_is_an_error() {
    let (small, model_cfg) = (scene(2), scene(8));
    let bundle = BundleConfig {
        rays: 16,
        min_current_rays: 4,
        border: 0,
        ..BundleConfig::default()
    };
    let store_cfg = KeyframeStoreConfig {
        max_rays: 64,
        max_keyframes: 4,
        pixel_fraction: 1.0,
    };
    let plan = SceneModel::plan(&model_cfg)
        .unwrap()
        .then(MapOptimizer::plan(&model_cfg).unwrap())
        .then(KeyframeStore::plan(&store_cfg))
        .then(BundleAdjuster::plan(&bundle, &small, 4).unwrap())
        .then(SerialEvaluator::plan(&model_cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut model = SceneModel::new(model_cfg, &mut arena).unwrap();
    let rates = MapLearningRates::default();
    let mut opt = MapOptimizer::new(&model_cfg, rates, &mut arena).unwrap();
    let mut store = KeyframeStore::new(store_cfg, &mut arena).unwrap();
    // Sized for 4 samples per ray; the model takes 10.
    let mut ba = BundleAdjuster::new(bundle, &small, 4, &mut arena).unwrap();
    let mut eval = SerialEvaluator::new(&model_cfg, &mut arena).unwrap();
    let k = Intrinsics::new(4.0, 4.0, 3.5, 3.5, 8, 8).unwrap();
    let (rgb, depth) = (vec![128u8; 3 * 64], vec![1.0f32; 64]);
    let frame = FrameView::new(
        RgbView::new(8, 8, &rgb).unwrap(),
        DepthView::new(8, 8, &depth).unwrap(),
    )
    .unwrap();
    let mut rng = SplitMix64::new(3);
    let slot = store.add(&frame, &k, &Pose::IDENTITY, 0, &mut rng).unwrap();
    let r = ba.run(
        &mut model,
        &mut opt,
        &mut store,
        Some((&frame, &k, slot)),
        1,
        0,
        false,
        &mut rng,
        &mut eval,
    );
    assert!(matches!(r, Err(SceneError::Shape(_))), "{r:?}");
}

#[test]
fn tsdf_fusion_with_extreme_depth_and_poses_stays_finite() {
    let cfg = TsdfConfig {
        resolution: 8,
        ..TsdfConfig::default()
    };
    let mut buf = vec![0u8; TsdfVolume::plan(&cfg).bytes()];
    let mut arena = Arena::new(&mut buf);
    let bound = SceneBound::new([-1.0; 3], [1.0; 3]);
    let mut vol = TsdfVolume::new(cfg, bound, &mut arena).unwrap();
    let k = Intrinsics::new(1.0, 1.0, 0.5, 0.5, 2, 2).unwrap();
    let depth = [f32::NAN, f32::INFINITY, f32::MAX, 1e-30];
    let view = DepthView::new(2, 2, &depth).unwrap();
    let far = Pose {
        translation: qqslam_core::glam::Vec3::splat(3e38),
        ..Pose::IDENTITY
    };
    let mut nan = Pose::IDENTITY;
    nan.rotation.x_axis.y = f32::NAN;
    assert!(vol.fuse(&view, &k, &nan).is_err());
    let wrong = Intrinsics::new(1.0, 1.0, 0.5, 0.5, 3, 2).unwrap();
    assert!(vol.fuse(&view, &wrong, &Pose::IDENTITY).is_err());
    for pose in [Pose::IDENTITY, far] {
        vol.fuse(&view, &k, &pose).unwrap();
        vol.unfuse(&view, &k, &pose).unwrap();
    }
    // Lookups at, past and between the grid's faces, NaN and infinities.
    let u = [
        0.0,
        1.0,
        f32::NAN,
        f32::INFINITY,
        -f32::INFINITY,
        0.999_999,
        -1e30,
        1e30,
    ];
    let n = u.len();
    let us: Vec<f32> = u.iter().chain(&u).chain(&u).copied().collect();
    let (mut out, mut grad) = (vec![0.0f32; n], vec![0.0f32; 3 * n]);
    vol.lookup(&us, n, true, &mut out, Some(&mut grad)).unwrap();
    assert!(out.iter().chain(&grad).all(|v| v.is_finite()));
}

#[test]
fn render_loss_with_an_overflowing_sample_count_is_an_error() {
    use qqslam_core::render::{
        render_loss_chunk, LossNormalizers, LossTerms, LossWeights, RayTargets,
    };
    // 2 rays x 2^63 samples wraps to 0: empty buffers passed the length checks.
    let per_ray = 1usize << (usize::BITS - 1);
    let (rgb, depth) = ([0.5f32; 6], [1.0f32; 2]);
    let mut terms = LossTerms::default();
    let r = render_loss_chunk(
        0.1,
        per_ray,
        &LossWeights::default(),
        &LossNormalizers::default(),
        &[],
        &[],
        &[],
        RayTargets {
            rgb: &rgb,
            depth: &depth,
        },
        &mut [],
        &mut [],
        &mut [],
        &mut terms,
        None,
    );
    assert!(r.is_err());
}

#[test]
fn scene_model_with_a_scratch_too_small_or_too_many_points_is_an_error() {
    use qqslam_core::render::LossNormalizers;
    use qqslam_core::scene::{ChunkScratch, Ray};
    let (small, model_cfg) = (scene(2), scene(8));
    let plan = SceneModel::plan(&model_cfg)
        .unwrap()
        .then(ChunkScratch::plan(&small).unwrap())
        .then(ChunkScratch::plan(&model_cfg).unwrap());
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let model = SceneModel::new(model_cfg, &mut arena).unwrap();
    let mut wrong = ChunkScratch::new(&small, &mut arena).unwrap();
    let mut right = ChunkScratch::new(&model_cfg, &mut arena).unwrap();
    // More points than a chunk holds.
    let n = model_cfg.chunk_points() + 1;
    let (pts, mut sdf) = (vec![0.0f32; 3 * n], vec![0.0f32; n]);
    let r = model.query(&pts, n, &mut right, &mut sdf, None);
    assert!(matches!(r, Err(SceneError::Shape(_))), "{r:?}");
    // A full chunk of the model through the smaller configuration's scratch.
    let rays = vec![Ray::default(); model_cfg.chunk_rays];
    let z = vec![1.0f32; model_cfg.chunk_points()];
    let norm = LossNormalizers::default();
    let r = model.chunk_loss(&rays, &z, &norm, z.len(), &mut wrong, None, false);
    assert!(matches!(r, Err(SceneError::Shape(_))), "{r:?}");
    assert!(model
        .chunk_loss(&rays, &z, &norm, z.len(), &mut right, None, false)
        .is_ok());
}
