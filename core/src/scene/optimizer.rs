//! Adam over every map parameter group, and one whole mapping iteration on a
//! single thread.

use super::grads::ModelGrads;
use super::model::{ChunkScratch, Ray, SceneConfig, SceneError, SceneModel, Stage};
use crate::arena::{Arena, ArenaPlan};
use crate::error::ShapeError;
use crate::optim::{Adam, AdamConfig, AdamStep};
use crate::render::{classify, sample_ray, LossNormalizers, LossTerms, SampleZone, SamplingConfig};
use crate::rng::SplitMix64;

/// Adam settings per parameter group.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct MapLearningRates {
    /// Hash table (lr 1e-2, betas (0.9, 0.99), eps 1e-15 as tiny-cuda-nn).
    pub grid: AdamConfig,
    /// Both networks (lr 1e-2, betas (0.9, 0.99)).
    pub networks: AdamConfig,
    /// Codebook (lr 1e-3).
    pub codes: AdamConfig,
}

impl Default for MapLearningRates {
    fn default() -> Self {
        let base = AdamConfig {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-15,
            weight_decay: 0.0,
        };
        Self {
            grid: base,
            networks: base,
            codes: AdamConfig {
                lr: 1e-3,
                eps: 1e-8,
                ..base
            },
        }
    }
}

/// The hash table's Adam update handed out by [`MapOptimizer::step_with`]:
/// `(step, params, grads, m, v)`.
pub type TableStep<'f> =
    dyn FnMut(&AdamStep, &mut [f32], &[f32], &mut [f32], &mut [f32]) -> Result<(), ShapeError> + 'f;

/// Adam state of the hash table, codebook and both networks.
#[derive(Debug)]
pub struct MapOptimizer<'a> {
    /// Learning rates and Adam settings.
    pub rates: MapLearningRates,
    table: Adam<'a>,
    codes: Adam<'a>,
    sdf: Adam<'a>,
    rgb: Adam<'a>,
}

fn group_sizes(config: &SceneConfig) -> Result<[usize; 4], SceneError> {
    let (sdf, rgb) = config.network_specs()?;
    Ok([
        config.query.grid.param_count(),
        config.query.codebook.codes as usize * config.query.codebook.dim as usize,
        sdf.param_count(),
        rgb.param_count(),
    ])
}

impl<'a> MapOptimizer<'a> {
    /// Arena memory of the optimiser state.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, SceneError> {
        let [t, c, s, r] = group_sizes(config)?;
        Ok(Adam::plan(t)
            .then(Adam::plan(c))
            .then(Adam::plan(s))
            .then(Adam::plan(r)))
    }

    /// Fresh optimiser state.
    pub fn new(
        config: &SceneConfig,
        rates: MapLearningRates,
        arena: &mut Arena<'a>,
    ) -> Result<Self, SceneError> {
        for r in [rates.grid, rates.networks, rates.codes] {
            r.validate().map_err(|_| SceneError::BadConfig)?;
        }
        let [t, c, s, r] = group_sizes(config)?;
        Ok(Self {
            rates,
            table: Adam::new(t, arena)?,
            codes: Adam::new(c, arena)?,
            sdf: Adam::new(s, arena)?,
            rgb: Adam::new(r, arena)?,
        })
    }

    /// One Adam step on every group, then the codebook's renormalisation.
    pub fn step(
        &mut self,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
    ) -> Result<(), SceneError> {
        self.step_with(model, grads, &mut |step, p, g, m, v| step.apply(p, g, m, v))
    }

    /// [`Self::step`] handing the hash table's update (nearly all the work) to
    /// `table_step(step, params, grads, m, v)`, which must apply `step` to every
    /// element (a runtime splits it across threads; the result is the same).
    pub fn step_with(
        &mut self,
        model: &mut SceneModel<'_>,
        grads: &ModelGrads<'_>,
        table_step: &mut TableStep<'_>,
    ) -> Result<(), SceneError> {
        let params = model.encoder_mut().grid_mut().table_mut();
        crate::error::check_len(params, self.table.len())?;
        crate::error::check_len(grads.table, self.table.len())?;
        let (step, m, v) = self.table.begin_step(&self.rates.grid);
        table_step(&step, params, grads.table, m, v)?;
        if model.config().query.use_codebook {
            self.codes.step(
                &self.rates.codes,
                model.encoder_mut().codebook_mut().codes_mut(),
                grads.codes,
            )?;
            model.encoder_mut().codebook_mut().renormalize();
        }
        self.sdf
            .step(&self.rates.networks, model.sdf_params_mut(), grads.sdf)?;
        self.rgb
            .step(&self.rates.networks, model.rgb_params_mut(), grads.rgb)?;
        Ok(())
    }
}

/// Memory of a single-threaded mapping iteration over up to `max_rays` rays.
#[derive(Debug)]
pub struct MapScratch<'a> {
    /// Sample depths of the batch (`max_rays x per_ray`).
    pub z: &'a mut [f32],
    /// Chunk working memory.
    pub chunk: ChunkScratch<'a>,
    /// Gradients.
    pub grads: ModelGrads<'a>,
}

impl<'a> MapScratch<'a> {
    /// Arena memory for batches of up to `max_rays` rays.
    pub fn plan(config: &SceneConfig, max_rays: usize) -> Result<ArenaPlan, SceneError> {
        Ok(ArenaPlan::new()
            .with::<f32>(max_rays.saturating_mul(config.sampling.per_ray()))
            .then(ChunkScratch::plan(config)?)
            .then(ModelGrads::plan(config)?))
    }

    /// Scratch carved from `arena`.
    pub fn new(
        config: &SceneConfig,
        max_rays: usize,
        arena: &mut Arena<'a>,
    ) -> Result<Self, SceneError> {
        Ok(Self {
            z: arena.alloc(max_rays.saturating_mul(config.sampling.per_ray()))?,
            chunk: ChunkScratch::new(config, arena)?,
            grads: ModelGrads::new(config, arena)?,
        })
    }
}

/// Samples depths for every ray of a batch into `z` and counts the loss normalisers.
pub fn sample_batch(
    config: &SceneConfig,
    rays: &[Ray],
    z: &mut [f32],
    rng: &mut SplitMix64,
) -> Result<LossNormalizers, SceneError> {
    sample_batch_with(&config.sampling, config.truncation, rays, z, rng)
}

/// [`sample_batch`] with another `sampling` than the scene's (tracking's, see
/// `TrackingConfig::sampling`): `z` holds `rays.len() * sampling.per_ray()`
/// depths, which the scene's chunk evaluation takes as long as that count is
/// at most the scene's own.
pub fn sample_batch_with(
    sampling: &SamplingConfig,
    truncation: f32,
    rays: &[Ray],
    z: &mut [f32],
    rng: &mut SplitMix64,
) -> Result<LossNormalizers, SceneError> {
    let per_ray = sampling.per_ray();
    crate::error::check_len(z, rays.len() * per_ray)?;
    let mut norm = LossNormalizers::default();
    // `validate` keeps `per_ray >= 1`; max(1) drops the zero-chunk-size panic path.
    for (ray, zr) in rays.iter().zip(z.chunks_exact_mut(per_ray.max(1))) {
        sample_ray(sampling, ray.depth, &mut || rng.next_f32(), zr);
        norm.rays += 1;
        let d = ray.depth;
        if d.is_finite() && d > 0.0 {
            norm.depth_rays += 1;
            for &zk in zr.iter() {
                match classify(zk, d, truncation) {
                    SampleZone::Free => norm.free_samples += 1,
                    SampleZone::Band => norm.band_samples += 1,
                    SampleZone::Behind => {}
                }
            }
        }
    }
    Ok(norm)
}

/// One mapping iteration on one thread: sample, render every chunk, add the
/// codebook diversity term, take an Adam step. Returns the loss terms.
pub fn map_iteration(
    model: &mut SceneModel<'_>,
    optimizer: &mut MapOptimizer<'_>,
    rays: &[Ray],
    scratch: &mut MapScratch<'_>,
    rng: &mut SplitMix64,
) -> Result<LossTerms, SceneError> {
    map_iteration_staged(model, optimizer, rays, scratch, rng, &mut |_| {})
}

/// [`map_iteration`], reporting the end of each [`Stage`] to `on_stage`.
pub fn map_iteration_staged(
    model: &mut SceneModel<'_>,
    optimizer: &mut MapOptimizer<'_>,
    rays: &[Ray],
    scratch: &mut MapScratch<'_>,
    rng: &mut SplitMix64,
    on_stage: &mut dyn FnMut(Stage),
) -> Result<LossTerms, SceneError> {
    let per_ray = model.config().sampling.per_ray();
    let total = rays.len() * per_ray;
    if scratch.z.len() < total {
        return Err(SceneError::Shape(crate::error::ShapeError::TooLarge {
            got: rays.len(),
            max: scratch.z.len() / per_ray,
        }));
    }
    let z = &mut scratch.z[..total];
    let norm = sample_batch(model.config(), rays, z, rng)?;
    scratch.grads.zero();
    on_stage(Stage::Sample);
    let mut terms = LossTerms::default();
    let chunk_rays = model.config().chunk_rays;
    for (chunk, zc) in rays.chunks(chunk_rays).zip(z.chunks(chunk_rays * per_ray)) {
        let t = model.chunk_loss_staged(
            chunk,
            zc,
            &norm,
            total,
            &mut scratch.chunk,
            Some(&mut scratch.grads),
            false,
            on_stage,
        )?;
        terms.add(&t);
        model.record_code_usage(&scratch.chunk);
    }
    if model.config().query.use_codebook {
        let gamma = model.config().loss.diversity;
        terms.diversity = f64::from(
            model
                .encoder()
                .diversity_loss(-gamma, Some(scratch.grads.codes))?,
        );
    }
    optimizer.step(model, &scratch.grads)?;
    on_stage(Stage::Optimizer);
    Ok(terms)
}
