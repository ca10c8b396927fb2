//! A small model (and its fixed-point map) to restore into, shared by the targets.

use qqslam_core::encoding::{HashGridConfig, QueryConfig, SceneBound};
use qqslam_core::fixed_map::FixedSceneMap;
use qqslam_core::scene::{SceneConfig, SceneModel};
use qqslam_core::tsdf::TsdfConfig;
use qqslam_core::Arena;

pub fn config() -> SceneConfig {
    let mut q = QueryConfig::for_bound(SceneBound::new([-1.0; 3], [1.0; 3]), 0.25);
    q.grid = HashGridConfig::with_finest(4, 8, 4, 8.0);
    q.codebook.dim = 8;
    q.codebook.codes = 16;
    q.tsdf_volume = TsdfConfig {
        resolution: 8,
        ..TsdfConfig::default()
    };
    SceneConfig {
        query: q,
        sdf_hidden: 8,
        rgb_hidden: 8,
        ..SceneConfig::default()
    }
}

/// Runs `f` with a fresh model and fixed map of [`config`].
pub fn with_targets(f: impl FnOnce(&mut SceneModel<'_>, &mut FixedSceneMap<'_>)) {
    let cfg = config();
    let mut mb = vec![0u8; SceneModel::plan(&cfg).unwrap().bytes()];
    let mut fb = vec![0u8; FixedSceneMap::plan(&cfg).unwrap().bytes()];
    let mut model = SceneModel::new(cfg, &mut Arena::new(&mut mb)).unwrap();
    let mut fixed = FixedSceneMap::new(cfg, &mut Arena::new(&mut fb)).unwrap();
    fixed.export(&model).unwrap();
    f(&mut model, &mut fixed);
}
