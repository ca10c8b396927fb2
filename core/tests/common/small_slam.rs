//! A SLAM configuration small enough for tests on 32x24 frames of the room:
//! a 2^12 hash table, a 32^3 TSDF, 3 iterations, a keyframe every 2 frames.
#![allow(dead_code)]

use qqslam_core::encoding::{QueryConfig, SceneBound};
use qqslam_core::slam::{BundleConfig, KeyframeStoreConfig, SlamConfig, TrackingConfig};
use qqslam_core::tsdf::TsdfConfig;

pub fn config() -> SlamConfig {
    let bound = SceneBound::new([-2.2, -1.7, -2.2], [2.2, 1.7, 2.7]);
    let mut query = QueryConfig::for_bound(bound, 0.1);
    query.grid.log2_table_size = 12;
    query.tsdf_volume = TsdfConfig {
        resolution: 32,
        ..TsdfConfig::default()
    };
    let mut c = SlamConfig::default();
    c.scene.query = query;
    c.tracking = TrackingConfig {
        iterations: 3,
        rays: 64,
        border: 2,
        ..TrackingConfig::default()
    };
    c.bundle = BundleConfig {
        iterations: 3,
        rays: 96,
        border: 2,
        ..BundleConfig::default()
    };
    c.keyframes = KeyframeStoreConfig {
        max_rays: 4096,
        max_keyframes: 8,
        pixel_fraction: 0.1,
    };
    c.init_iterations = 3;
    c.keyframe_every = 2;
    c
}
