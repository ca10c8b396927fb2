//! A small model (and its fixed-point map) to restore into, shared by the targets.
#![allow(dead_code)]

use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound};
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::glam::Vec3;
use qqslam_core::persist;
use qqslam_core::scene::{SceneConfig, SceneModel};
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage};
use qqslam_core::Arena;

pub fn config(storage: TsdfStorage) -> SceneConfig {
    let mut q = QueryConfig::for_bound(SceneBound::new([-1.0; 3], [1.0; 3]), 0.25);
    q.grid = HashGridConfig::with_finest(4, 8, 4, 8.0);
    q.codebook.dim = 8;
    q.codebook.codes = 16;
    q.tsdf_volume = TsdfConfig {
        resolution: 8,
        storage,
        ..TsdfConfig::default()
    };
    SceneConfig {
        query: q,
        sdf_hidden: 8,
        rgb_hidden: 8,
        ..SceneConfig::default()
    }
}

/// Fuses two views of a slanted wall, so that the TSDF has observed and
/// unobserved vertices.
pub fn fuse(model: &mut SceneModel<'_>) {
    let (w, h) = (16u32, 12u32);
    let k = Intrinsics::new(10.0, 10.0, 7.5, 5.5, w, h).unwrap();
    let depth: Vec<f32> = (0..w * h)
        .map(|i| 0.6 + 0.6 * (i % w) as f32 / w as f32)
        .collect();
    let view = DepthView::new(w, h, &depth).unwrap();
    for f in 0..2 {
        let pose = Pose {
            translation: Vec3::new(0.05 * f as f32, 0.0, -0.8),
            ..Pose::IDENTITY
        };
        model.tsdf_mut().fuse(&view, &k, &pose).unwrap();
    }
}

/// Runs `f` with a fresh model and fixed map of [`config`] (the model fused
/// when `fused`).
pub fn with_targets(
    storage: TsdfStorage,
    fused: bool,
    f: impl FnOnce(&mut SceneModel<'_>, &mut FixedSceneMap<'_>),
) {
    let cfg = config(storage);
    let mut mb = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut fb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut model = SceneModel::new(cfg, &mut Arena::new(&mut mb)).unwrap();
    if fused {
        fuse(&mut model);
    }
    let mut fixed = FixedSceneMap::new(cfg, &mut Arena::new(&mut fb)).unwrap();
    fixed.export(&model).unwrap();
    f(&mut model, &mut fixed);
}

/// Every byte of a model's state (its serialisation).
pub fn model_state(model: &SceneModel<'_>) -> Vec<u8> {
    let mut v = vec![0u8; persist::serialized_len(model, None)];
    persist::serialize(model, None, &mut v).unwrap();
    v
}

/// Every tensor and parameter of a fixed map.
pub fn fixed_state(f: &FixedSceneMap<'_>) -> Vec<u8> {
    let mut v = format!("{:?}", f.params()).into_bytes();
    for a in [f.table(), f.codes(), f.tsdf(), f.weights()] {
        v.extend(a.iter().flat_map(|x| x.to_le_bytes()));
    }
    v
}

/// The format's CRC-32 (zlib's), to re-sign edited buffers.
pub fn crc32(data: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c ^= u32::from(b);
        for _ in 0..8 {
            c = if c & 1 != 0 {
                0xEDB8_8320 ^ (c >> 1)
            } else {
                c >> 1
            };
        }
    }
    c ^ 0xFFFF_FFFF
}
