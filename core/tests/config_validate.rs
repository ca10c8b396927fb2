//! `SlamConfig::validate` against the constructors, over configurations with
//! edge and absurd values: every configuration it accepts builds a system,
//! every other one is refused (by a `Result`, never a panic or an overflow).

use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::render::MAX_SAMPLES;
use qqslam_core::rng::SplitMix64;
use qqslam_core::slam::{
    ConfigError, ConfigField, SerialEvaluator, SlamConfig, SlamSystem, MAX_TRACKING_ITERATIONS,
};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

fn small() -> SlamConfig {
    let bound = SceneBound::new([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]);
    let mut c = SlamConfig::default();
    c.scene.query = QueryConfig::for_bound(bound, 0.1);
    c.scene.query.grid.log2_table_size = 8;
    c.scene.query.tsdf_volume = TsdfConfig {
        resolution: 8,
        ..TsdfConfig::default()
    };
    c.keyframes.max_rays = 512;
    c.keyframes.max_keyframes = 4;
    c.tracking.rays = 16;
    c.bundle.rays = 32;
    c
}

/// Whether the system and its evaluator can be built (memory is not the
/// question); `None` when the memory they need is too large to try here.
fn builds(c: &SlamConfig) -> Option<bool> {
    let Ok(plan) = SlamSystem::plan(c) else {
        return Some(false);
    };
    let Ok(eval) = SerialEvaluator::plan(&c.scene) else {
        return Some(false);
    };
    let bytes = plan.then(eval).bytes();
    if bytes > 64 << 20 {
        return None;
    }
    let mut buf = vec![0u8; bytes];
    let mut arena = Arena::new(&mut buf);
    Some(
        SlamSystem::new(*c, &mut arena).is_ok()
            && SerialEvaluator::new(&c.scene, &mut arena).is_ok(),
    )
}

/// One field of `c` set to an edge or absurd value, chosen by `pick`.
fn mutate(c: &mut SlamConfig, pick: u64, r: &mut SplitMix64) {
    let f =
        [0.0, -1.0, f32::NAN, f32::INFINITY, 1e-9, 0.5, 1.0, 2.0, 1e9][(r.next_u64() % 9) as usize];
    let n = [
        0usize,
        1,
        2,
        3,
        15,
        16,
        63,
        64,
        65,
        128,
        129,
        4096,
        4097,
        65534,
        65535,
        usize::MAX,
    ][(r.next_u64() % 16) as usize];
    let u = n.min(u32::MAX as usize) as u32;
    let s = &mut c.scene;
    match pick % 40 {
        0 => s.query.bound.min[n % 3] = f,
        1 => s.query.coord_resolution = u,
        2 => s.query.oneblob_bins = u,
        3 => s.query.grid.levels = u,
        4 => s.query.grid.log2_table_size = u,
        5 => s.query.grid.base_resolution = u,
        6 => s.query.grid.per_level_scale = f,
        7 => s.query.grid.init_range = f,
        8 => s.query.codebook.codes = u,
        9 => s.query.codebook.dim = u,
        10 => s.query.codebook.lambda = f,
        11 => s.query.tsdf_volume.resolution = u.min(64),
        12 => s.query.tsdf_volume.truncation_voxels = f,
        13 => s.query.tsdf_volume.empty_value = f,
        14 => s.sampling.stratified = n,
        15 => s.sampling.surface = n,
        16 => s.sampling.near = f,
        17 => s.sampling.far = f,
        18 => s.sampling.surface_range = f,
        19 => s.sampling.depth_margin = f,
        20 => s.truncation = f,
        21 => s.loss.sdf = f,
        22 => s.sdf_hidden = n,
        23 => s.geo_features = n,
        24 => s.rgb_hidden = n,
        25 => s.chunk_rays = n,
        26 => c.tracking.iterations = n,
        27 => c.tracking.warmup_iterations = n,
        28 => c.tracking.rays = n.min(4096),
        29 => c.tracking.adam.lr_rotation = f,
        30 => c.tracking.adam.beta2 = f,
        31 => c.tracking.min_valid_depth = f,
        32 => c.tracking.lr_final_ratio = f,
        33 => c.bundle.rays = n.min(4096),
        34 => c.bundle.pose_adam.lr_translation = f,
        35 => c.keyframes.max_rays = n.min(1 << 16),
        36 => c.keyframes.max_keyframes = n,
        37 => c.keyframes.pixel_fraction = f,
        38 => c.rates.grid.lr = f,
        _ => {
            c.keyframe_every = u;
            c.divergence_ratio = f;
        }
    }
}

#[test]
fn validate_agrees_with_the_constructors() {
    assert!(small().validate().is_ok());
    assert_eq!(builds(&small()), Some(true));
    let mut r = SplitMix64::new(9);
    let (mut accepted, mut refused) = (0, 0);
    for i in 0..600u64 {
        let mut c = small();
        mutate(&mut c, i, &mut r);
        if i % 3 == 0 {
            mutate(&mut c, r.next_u64(), &mut r);
        }
        let valid = c.validate();
        let Some(built) = builds(&c) else {
            continue;
        };
        match valid {
            Ok(()) => accepted += 1,
            Err(_) => refused += 1,
        }
        assert_eq!(valid.is_ok(), built, "validate says {valid:?}: {c:?}");
    }
    assert!(accepted > 50 && refused > 50, "{accepted} / {refused}");
}

#[test]
fn rule_texts_state_the_limits_the_core_has() {
    let mut c = small();
    c.scene.sampling.surface = MAX_SAMPLES;
    let e = c.validate().unwrap_err();
    assert_eq!(e.field(), Some(ConfigField::SurfaceSamples));
    assert!(e.to_string().contains(&MAX_SAMPLES.to_string()), "{e}");
    let mut c = small();
    c.tracking.warmup_iterations = MAX_TRACKING_ITERATIONS + 1;
    let e = c.validate().unwrap_err();
    assert_eq!(e.field(), Some(ConfigField::TrackingWarmupIterations));
    assert!(
        e.to_string().contains(&MAX_TRACKING_ITERATIONS.to_string()),
        "{e}"
    );
    let mut c = small();
    c.tracking.iterations = 0;
    assert_eq!(
        c.validate().unwrap_err().to_string(),
        format!("`tracking.iterations` must be in 1..={MAX_TRACKING_ITERATIONS}")
    );
    assert!(matches!(c.validate(), Err(ConfigError::OutOfRange { .. })));
}
