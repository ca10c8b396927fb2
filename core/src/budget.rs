//! Memory budgets: the arena bytes each part of a [`SlamSystem`] and its
//! [`SerialEvaluator`] take, for sizing a device before anything is allocated.
//!
//! The parts are read off the same `plan` functions the components allocate
//! with, so [`Budget::total`] is exactly [`Budget::plan`]`.bytes()`: an arena of
//! that size always suffices and one [`ARENA_ALIGN`] block less never does.

use crate::arena::{ArenaPlan, ARENA_ALIGN};
use crate::encoding::{Codebook, HashGrid};
use crate::scene::{MapOptimizer, ModelGrads, SceneError};
use crate::slam::{
    BundleAdjuster, KeyframeStore, SerialEvaluator, SlamConfig, SlamSystem, Tracker,
};
use crate::tsdf::TsdfVolume;

/// Arena bytes per part of a SLAM system (each a multiple of [`ARENA_ALIGN`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Budget {
    /// Weights of `f_s` and `f_c`.
    pub networks: usize,
    /// Hash grid table.
    pub hash_table: usize,
    /// Codebook codes and their usage counts.
    pub codebook: usize,
    /// TSDF prior volume.
    pub tsdf: usize,
    /// Adam moments of table, codebook and networks.
    pub adam: usize,
    /// One set of parameter gradients (bundle adjustment).
    pub gradients: usize,
    /// Tracking rays and sample depths.
    pub tracking: usize,
    /// Bundle adjustment rays, sample depths and keyframe pose optimisers.
    pub bundle: usize,
    /// Keyframe ray store and keyframe poses.
    pub keyframes: usize,
    /// Per-chunk working memory of the evaluator (activations, query scratch).
    pub scratch: usize,
    /// Worst-case padding to align the buffer's start.
    pub padding: usize,
}

impl Budget {
    /// Rows of [`Self::parts`].
    pub const PARTS: usize = 11;

    /// The arena plan of a system and its serial evaluator, in allocation order
    /// ([`SlamSystem::new`] then [`SerialEvaluator::new`] from one arena).
    pub fn plan(config: &SlamConfig) -> Result<ArenaPlan, SceneError> {
        Ok(SlamSystem::plan(config)?.then(SerialEvaluator::plan(&config.scene)?))
    }

    /// The budget of `config`.
    pub fn for_config(config: &SlamConfig) -> Result<Self, SceneError> {
        let s = &config.scene;
        let q = &s.query;
        let (sdf, rgb) = s.network_specs()?;
        let body = |p: ArenaPlan| p.body_bytes();
        let gradients = body(ModelGrads::plan(s)?);
        let bundle = body(BundleAdjuster::plan(
            &config.bundle,
            s,
            config.keyframes.max_keyframes,
        )?);
        let mut b = Self {
            networks: body(
                ArenaPlan::new()
                    .with::<f32>(sdf.param_count())
                    .with::<f32>(rgb.param_count()),
            ),
            hash_table: body(HashGrid::plan(&q.grid)),
            codebook: body(Codebook::plan(&q.codebook)),
            tsdf: body(TsdfVolume::plan(&q.tsdf_volume)),
            adam: body(MapOptimizer::plan(s)?),
            gradients,
            tracking: body(Tracker::plan(&config.tracking, s)),
            // The adjuster's plan ends with its gradient set, listed on its own.
            bundle: bundle.saturating_sub(gradients),
            keyframes: body(KeyframeStore::plan(&config.keyframes)),
            scratch: body(SerialEvaluator::plan(s)?),
            padding: 0,
        };
        b.padding = if b.body() == 0 { 0 } else { ARENA_ALIGN - 1 };
        Ok(b)
    }

    /// Sum of the parts without the start padding (saturating).
    #[must_use]
    fn body(&self) -> usize {
        self.parts()
            .iter()
            .take(Self::PARTS - 1)
            .fold(0usize, |a, (_, b)| a.saturating_add(*b))
    }

    /// Bytes of the whole arena: what [`SlamSystem::new`] followed by
    /// [`SerialEvaluator::new`] need (saturating).
    #[must_use]
    pub fn total(&self) -> usize {
        self.body().saturating_add(self.padding)
    }

    /// Bytes that stay live between frames for an inference-only map (querying
    /// SDF and colour): the model (networks, table, codebook, TSDF) plus scratch.
    #[must_use]
    pub fn inference(&self) -> usize {
        [self.networks, self.hash_table, self.codebook, self.tsdf]
            .iter()
            .fold(self.scratch, |a, b| a.saturating_add(*b))
    }

    /// Bytes of a tracking-only system against a fixed map: the inference-only
    /// map plus the tracker's rays (tracking needs no parameter gradients).
    #[must_use]
    pub fn tracking_only(&self) -> usize {
        self.inference().saturating_add(self.tracking)
    }

    /// Every part with a short name, in allocation-independent display order
    /// (the padding last).
    #[must_use]
    pub fn parts(&self) -> [(&'static str, usize); Self::PARTS] {
        [
            ("networks", self.networks),
            ("hash table", self.hash_table),
            ("codebook", self.codebook),
            ("TSDF", self.tsdf),
            ("Adam state", self.adam),
            ("gradients", self.gradients),
            ("tracking", self.tracking),
            ("bundle adjustment", self.bundle),
            ("keyframe store", self.keyframes),
            ("evaluator scratch", self.scratch),
            ("alignment padding", self.padding),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::encoding::{QueryConfig, SceneBound};
    use crate::tsdf::TsdfConfig;

    fn small() -> SlamConfig {
        let bound = SceneBound::new([-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]);
        let mut c = SlamConfig::default();
        c.scene.query = QueryConfig::for_bound(bound, 0.1);
        c.scene.query.grid.log2_table_size = 10;
        c.scene.query.tsdf_volume = TsdfConfig {
            resolution: 16,
            ..TsdfConfig::default()
        };
        c.keyframes.max_rays = 1000;
        c.keyframes.max_keyframes = 4;
        c
    }

    #[test]
    fn total_equals_the_real_plan() {
        let mut configs = [SlamConfig::default(), small(), small()];
        configs[2].scene.chunk_rays = 3;
        configs[2].tracking.rays = 17;
        for c in configs {
            let b = Budget::for_config(&c).unwrap();
            assert_eq!(b.total(), Budget::plan(&c).unwrap().bytes());
            assert!(b
                .parts()
                .iter()
                .all(|(_, n)| n % ARENA_ALIGN == 0 || *n == 63));
            assert!(b.inference() < b.tracking_only() && b.tracking_only() < b.total());
        }
    }

    #[test]
    fn parts_track_their_settings() {
        let a = Budget::for_config(&small()).unwrap();
        let mut c = small();
        c.scene.query.grid.log2_table_size = 11;
        let b = Budget::for_config(&c).unwrap();
        assert!(b.hash_table > a.hash_table);
        // Adam keeps two moments per parameter, gradients one.
        assert_eq!(b.adam - a.adam, 2 * (b.hash_table - a.hash_table));
        assert_eq!(b.gradients - a.gradients, b.hash_table - a.hash_table);
        assert_eq!((b.tsdf, b.keyframes), (a.tsdf, a.keyframes));
    }

    #[test]
    fn bad_config_is_an_error() {
        let mut c = small();
        c.scene.sdf_hidden = 0;
        assert!(Budget::for_config(&c).is_err());
    }
}
