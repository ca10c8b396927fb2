//! The scene model and its chunked forward + backward through the renderer.

use crate::arena::{Arena, ArenaPlan};
use crate::encoding::{EncodingError, QueryConfig, QueryEncoder, QueryGrads, QueryScratch};
use crate::error::{check_len, copy_exact, ArenaError, ShapeError};
use crate::nn::kernels::sparse::{CodeRows, SparseRows};
use crate::nn::{Activation, Backend, MlpScratch, MlpSpec};
use crate::render::composite::cut_index;
use crate::render::{
    render_loss_chunk, LossNormalizers, LossTerms, LossWeights, RayTargets, SamplingConfig,
    SamplingError,
};
use crate::rng::SplitMix64;
use crate::tsdf::{TsdfError, TsdfVolume};
use core::fmt;

use super::grads::ModelGrads;

/// Why a scene-model operation failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SceneError {
    /// Buffer sizes do not fit together.
    Shape(ShapeError),
    /// Not enough arena memory.
    Arena(ArenaError),
    /// The query encoder refused.
    Encoding(EncodingError),
    /// The TSDF volume refused.
    Tsdf(TsdfError),
    /// The sampling configuration is invalid.
    Sampling(SamplingError),
    /// A network, chunk or truncation setting is out of range.
    BadConfig,
}

impl fmt::Display for SceneError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape(e) => write!(f, "scene model: {e}"),
            Self::Arena(e) => write!(f, "scene model memory: {e}"),
            Self::Encoding(e) => write!(f, "scene model query: {e}"),
            Self::Tsdf(e) => write!(f, "scene model TSDF: {e}"),
            Self::Sampling(e) => write!(f, "scene model sampling: {e}"),
            Self::BadConfig => {
                f.write_str("scene model: network, chunk or truncation setting out of range")
            }
        }
    }
}

impl core::error::Error for SceneError {}

macro_rules! from_error {
    ($($t:ty => $v:ident),*) => {$(
        impl From<$t> for SceneError {
            fn from(e: $t) -> Self {
                Self::$v(e)
            }
        }
    )*};
}
from_error!(ShapeError => Shape, ArenaError => Arena, EncodingError => Encoding, TsdfError => Tsdf, SamplingError => Sampling);

/// Everything that shapes the scene model.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SceneConfig {
    /// The quantized query (bound, hash grid, codebook, ablation switches).
    pub query: QueryConfig,
    /// Samples along each ray.
    pub sampling: SamplingConfig,
    /// Rendering truncation `t` in metres (0.1); the SDF is in units of it.
    pub truncation: f32,
    /// Loss weights.
    pub loss: LossWeights,
    /// Hidden width of `f_s` (32).
    pub sdf_hidden: usize,
    /// Geometry feature passed from `f_s` to `f_c` (15).
    pub geo_features: usize,
    /// Hidden width of both hidden layers of `f_c` (32).
    pub rgb_hidden: usize,
    /// Rays per chunk (a chunk's activations should stay in cache: 12 x 43 points).
    pub chunk_rays: usize,
    /// Kernel implementation.
    pub backend: Backend,
    /// Seed of the network initialisation.
    pub seed: u64,
}

impl Default for SceneConfig {
    fn default() -> Self {
        Self {
            query: QueryConfig::default(),
            sampling: SamplingConfig::default(),
            truncation: 0.1,
            loss: LossWeights::default(),
            sdf_hidden: 32,
            geo_features: 15,
            rgb_hidden: 32,
            chunk_rays: 12,
            backend: Backend::Simd,
            seed: 0x51A4_0001,
        }
    }
}

impl SceneConfig {
    /// Checks every part.
    pub fn validate(&self) -> Result<(), SceneError> {
        self.query.validate()?;
        self.sampling.validate()?;
        if !(self.truncation.is_finite() && self.truncation > 0.0) {
            return Err(SceneError::BadConfig);
        }
        if self.chunk_rays == 0 || self.chunk_rays > 4096 {
            return Err(SceneError::BadConfig);
        }
        self.network_specs()?;
        Ok(())
    }

    /// `f_s` and `f_c`.
    pub fn network_specs(&self) -> Result<(MlpSpec, MlpSpec), SceneError> {
        let input = self.query.input_dim();
        let oneblob = self.query.oneblob_rows().len();
        let sdf = MlpSpec::new(
            &[input, self.sdf_hidden, 1 + self.geo_features],
            Activation::Relu,
            Activation::Identity,
            false,
        )
        .map_err(|_| SceneError::BadConfig)?;
        let rgb = MlpSpec::new(
            &[
                self.geo_features + oneblob,
                self.rgb_hidden,
                self.rgb_hidden,
                3,
            ],
            Activation::Relu,
            Activation::Sigmoid,
            false,
        )
        .map_err(|_| SceneError::BadConfig)?;
        Ok((sdf, rgb))
    }

    /// Points in one chunk.
    #[must_use]
    pub fn chunk_points(&self) -> usize {
        self.chunk_rays.saturating_mul(self.sampling.per_ray())
    }
}

/// One ray with its observation: world origin, direction (camera-frame z = 1, so a
/// sample at parameter `z` lies at depth `z`), observed colour in [0, 1] and depth
/// in metres (`<= 0`: none).
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[repr(C)]
pub struct Ray {
    /// World-frame origin.
    pub origin: [f32; 3],
    /// World-frame direction.
    pub dir: [f32; 3],
    /// Observed colour.
    pub rgb: [f32; 3],
    /// Observed depth.
    pub depth: f32,
}

/// The stages of [`SceneModel::chunk_loss_staged`], in order.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Stage {
    /// Sample depths along every ray of a batch and count the loss normalisers.
    Sample,
    /// Sample points and the quantized query (quantizer, hash grid, codebook, one-blob, TSDF).
    Encode,
    /// Forward of `f_s` and `f_c`.
    Networks,
    /// Volume rendering, losses and their backward to samples.
    Render,
    /// Backward of both networks.
    NetworksBackward,
    /// Codebook commitment and the query's backward (table scatter, point gradients).
    EncodeBackward,
    /// Codebook diversity term and the optimiser step.
    Optimizer,
    /// A tracking or bundle-adjustment chunk's pose gradients from its point
    /// gradients ([`crate::slam::evaluate_chunks_staged`]).
    PoseGradient,
}

impl Stage {
    /// Every stage, in the order one iteration runs them.
    pub const ALL: [Stage; 8] = [
        Stage::Sample,
        Stage::Encode,
        Stage::Networks,
        Stage::Render,
        Stage::NetworksBackward,
        Stage::EncodeBackward,
        Stage::PoseGradient,
        Stage::Optimizer,
    ];
}

/// Per-chunk working memory (one per thread).
#[derive(Debug)]
pub struct ChunkScratch<'a> {
    query: QueryScratch<'a>,
    sdf_mlp: MlpScratch<'a>,
    rgb_mlp: MlpScratch<'a>,
    points: &'a mut [f32],
    input: &'a mut [f32],
    rgb_in: &'a mut [f32],
    d_sdf_out: &'a mut [f32],
    d_rgb_out: &'a mut [f32],
    d_rgb_in: &'a mut [f32],
    d_input: &'a mut [f32],
    weights: &'a mut [f32],
    /// dL/d(world point) of the last chunk (SoA `3 x P`), when requested.
    d_points: &'a mut [f32],
    rendered: &'a mut [f32],
    /// Per-ray observations staged SoA: colour rows (`3 x R`) then depth (`R`).
    targets: &'a mut [f32],
    /// Samples before each ray's first-surface cut (the only ones the colour
    /// network has to see), and the colour rows scattered back to all samples.
    kept: &'a mut [u32],
    rgb_full: &'a mut [f32],
    d_rgb_kept: &'a mut [f32],
    /// One-blob window starts (`3 x P`) of all samples and of the kept ones,
    /// and the sparse first-layer kernels' scratch.
    ob_starts: &'a mut [u8],
    ob_starts_kept: &'a mut [u8],
    sparse_buf: &'a mut [f32],
    last_points: usize,
    last_rays: usize,
    /// What the buffers were sized for: points, rays, and the widths
    /// `[sdf in, sdf out, rgb in]` of the networks.
    max_points: usize,
    max_rays: usize,
    widths: [usize; 3],
}

impl<'a> ChunkScratch<'a> {
    /// Arena memory of one chunk scratch.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, SceneError> {
        // Bounds the sizes below (samples per ray, rays per chunk).
        config.validate()?;
        let (sdf, rgb) = config.network_specs()?;
        let p = config.chunk_points();
        let r = config.chunk_rays;
        Ok(QueryScratch::plan(&config.query, p)
            .then(sdf.scratch_plan(p))
            .then(rgb.scratch_plan(p))
            .with::<f32>(3 * p)
            .with::<f32>(sdf.in_dim() * p)
            .with::<f32>(rgb.in_dim() * p)
            .with::<f32>(sdf.out_dim() * p)
            .with::<f32>(3 * p)
            .with::<f32>(rgb.in_dim() * p)
            .with::<f32>(sdf.in_dim() * p)
            .with::<f32>(p)
            .with::<f32>(3 * p)
            .with::<f32>(4 * r)
            .with::<f32>(4 * r)
            .with::<u32>(p)
            .with::<f32>(3 * p)
            .with::<f32>(3 * p)
            .with::<u8>(3 * p)
            .with::<u8>(3 * p)
            .with::<f32>(sparse_scratch_len(config, &sdf, &rgb)))
    }

    /// Scratch carved from `arena` in the order of [`Self::plan`].
    pub fn new(config: &SceneConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        config.validate()?;
        let (sdf, rgb) = config.network_specs()?;
        let p = config.chunk_points();
        let r = config.chunk_rays;
        Ok(Self {
            query: QueryScratch::new(&config.query, p, arena)?,
            sdf_mlp: MlpScratch::new(&sdf, p, arena)?,
            rgb_mlp: MlpScratch::new(&rgb, p, arena)?,
            points: arena.alloc(3 * p)?,
            input: arena.alloc(sdf.in_dim() * p)?,
            rgb_in: arena.alloc(rgb.in_dim() * p)?,
            d_sdf_out: arena.alloc(sdf.out_dim() * p)?,
            d_rgb_out: arena.alloc(3 * p)?,
            d_rgb_in: arena.alloc(rgb.in_dim() * p)?,
            d_input: arena.alloc(sdf.in_dim() * p)?,
            weights: arena.alloc(p)?,
            d_points: arena.alloc(3 * p)?,
            rendered: arena.alloc(4 * r)?,
            targets: arena.alloc(4 * r)?,
            kept: arena.alloc(p)?,
            rgb_full: arena.alloc(3 * p)?,
            d_rgb_kept: arena.alloc(3 * p)?,
            ob_starts: arena.alloc(3 * p)?,
            ob_starts_kept: arena.alloc(3 * p)?,
            sparse_buf: arena.alloc(sparse_scratch_len(config, &sdf, &rgb))?,
            last_points: 0,
            last_rays: 0,
            max_points: p,
            max_rays: r,
            widths: [sdf.in_dim(), sdf.out_dim(), rgb.in_dim()],
        })
    }

    /// Whether `rays` rays of `points` samples of a model with networks
    /// `sdf` and `rgb` fit these buffers (a scratch made from another
    /// configuration may be smaller).
    fn check_fits(
        &self,
        sdf: &MlpSpec,
        rgb: &MlpSpec,
        rays: usize,
        points: usize,
    ) -> Result<(), SceneError> {
        if [sdf.in_dim(), sdf.out_dim(), rgb.in_dim()] != self.widths {
            return Err(SceneError::BadConfig);
        }
        for (got, max) in [(points, self.max_points), (rays, self.max_rays)] {
            if got > max {
                return Err(SceneError::Shape(ShapeError::TooLarge { got, max }));
            }
        }
        Ok(())
    }

    /// World sample points of the last chunk (SoA `3 x P`).
    #[must_use]
    pub fn points(&self) -> &[f32] {
        // `last_*` never exceed the chunk size the buffers were allocated for.
        self.points.get(..3 * self.last_points).unwrap_or(&[])
    }

    /// dL/d(world point) of the last chunk (SoA `3 x P`; zero unless requested).
    #[must_use]
    pub fn point_grads(&self) -> &[f32] {
        // `last_*` never exceed the chunk size the buffers were allocated for.
        self.d_points.get(..3 * self.last_points).unwrap_or(&[])
    }

    /// Rendered colour rows and depth of the last chunk (`4 x R`: r, g, b, depth rows).
    #[must_use]
    pub fn rendered(&self) -> &[f32] {
        // `last_*` never exceed the chunk size the buffers were allocated for.
        self.rendered.get(..4 * self.last_rays).unwrap_or(&[])
    }

    /// Code id chosen for each sample of the last chunk.
    #[must_use]
    pub fn code_ids(&self) -> &[u32] {
        self.query.code_ids()
    }
}

/// Floats of the sparse first-layer scratch: the one-blob block of the wider
/// of the two first layers.
fn sparse_scratch_len(config: &SceneConfig, sdf: &MlpSpec, rgb: &MlpSpec) -> usize {
    let bins = config.query.oneblob_bins as usize;
    let cb = &config.query.codebook;
    let (count, dim) = (cb.codes as usize, cb.dim as usize);
    let width = |m: &MlpSpec| m.layers().first().map_or(0, |l| l.out_dim);
    let s = SparseRows::scratch_len_with_codes(bins, width(sdf), count, dim);
    s.max(SparseRows::scratch_len(bins, width(rgb)))
}

/// Quantized query + networks + TSDF prior, all in arena memory.
#[derive(Debug)]
pub struct SceneModel<'a> {
    config: SceneConfig,
    encoder: QueryEncoder<'a>,
    tsdf: TsdfVolume<'a>,
    sdf_spec: MlpSpec,
    rgb_spec: MlpSpec,
    sdf_params: &'a mut [f32],
    rgb_params: &'a mut [f32],
}

impl<'a> SceneModel<'a> {
    /// Arena memory of the model's parameters and TSDF volume.
    pub fn plan(config: &SceneConfig) -> Result<ArenaPlan, SceneError> {
        let (sdf, rgb) = config.network_specs()?;
        Ok(QueryEncoder::plan(&config.query)
            .then(TsdfVolume::plan(&config.query.tsdf_volume))
            .with::<f32>(sdf.param_count())
            .with::<f32>(rgb.param_count()))
    }

    /// A freshly initialised model (seeded from the configuration).
    pub fn new(config: SceneConfig, arena: &mut Arena<'a>) -> Result<Self, SceneError> {
        config.validate()?;
        let (sdf_spec, rgb_spec) = config.network_specs()?;
        let encoder = QueryEncoder::new(config.query, arena)?;
        let tsdf = TsdfVolume::new(config.query.tsdf_volume, config.query.bound, arena)?;
        let sdf_params = arena.alloc::<f32>(sdf_spec.param_count())?;
        let rgb_params = arena.alloc::<f32>(rgb_spec.param_count())?;
        let mut rng = SplitMix64::new(config.seed);
        sdf_spec.init_params(sdf_params, || rng.next_f32())?;
        rgb_spec.init_params(rgb_params, || rng.next_f32())?;
        Ok(Self {
            config,
            encoder,
            tsdf,
            sdf_spec,
            rgb_spec,
            sdf_params,
            rgb_params,
        })
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &SceneConfig {
        &self.config
    }

    /// The query encoder (hash grid, codebook).
    #[inline]
    #[must_use]
    pub fn encoder(&self) -> &QueryEncoder<'a> {
        &self.encoder
    }

    /// The query encoder, mutable.
    #[inline]
    pub fn encoder_mut(&mut self) -> &mut QueryEncoder<'a> {
        &mut self.encoder
    }

    /// The TSDF prior.
    #[inline]
    #[must_use]
    pub fn tsdf(&self) -> &TsdfVolume<'a> {
        &self.tsdf
    }

    /// The TSDF prior, mutable (fusion).
    #[inline]
    pub fn tsdf_mut(&mut self) -> &mut TsdfVolume<'a> {
        &mut self.tsdf
    }

    /// `f_s` parameters.
    #[inline]
    #[must_use]
    pub fn sdf_params(&self) -> &[f32] {
        self.sdf_params
    }

    /// `f_c` parameters.
    #[inline]
    #[must_use]
    pub fn rgb_params(&self) -> &[f32] {
        self.rgb_params
    }

    /// `f_s` parameters, mutable.
    #[inline]
    pub fn sdf_params_mut(&mut self) -> &mut [f32] {
        self.sdf_params
    }

    /// `f_c` parameters, mutable.
    #[inline]
    pub fn rgb_params_mut(&mut self) -> &mut [f32] {
        self.rgb_params
    }

    /// Overwrites every parameter, the codebook and the TSDF prior with
    /// `other`'s (same configuration), without allocating: a snapshot that a
    /// tracking thread can read while the mapper keeps optimising the original.
    pub fn copy_from(&mut self, other: &SceneModel<'_>) -> Result<(), SceneError> {
        if self.config != other.config {
            return Err(SceneError::BadConfig);
        }
        self.encoder.copy_from(&other.encoder)?;
        self.tsdf.copy_from(&other.tsdf)?;
        copy_exact(self.sdf_params, other.sdf_params)?;
        copy_exact(self.rgb_params, other.rgb_params)?;
        Ok(())
    }

    /// Adds the code choices of the last chunk to the codebook's usage counts.
    pub fn record_code_usage(&mut self, scratch: &ChunkScratch<'_>) {
        self.encoder.record_usage(&scratch.query);
    }

    /// SDF (truncation units) and, if `rgb` is given, colour (`3 x n` rows) at world
    /// `points` (SoA `3 x n`, `n <= chunk_points`).
    pub fn query(
        &self,
        points: &[f32],
        n: usize,
        scratch: &mut ChunkScratch<'_>,
        sdf: &mut [f32],
        rgb: Option<&mut [f32]>,
    ) -> Result<(), SceneError> {
        check_len(sdf, n)?;
        scratch.check_fits(&self.sdf_spec, &self.rgb_spec, 0, n)?;
        let b = self.config.backend;
        let input = &mut scratch.input[..self.sdf_spec.in_dim() * n];
        self.encoder
            .forward(points, n, Some(&self.tsdf), &mut scratch.query, input)?;
        let out = self
            .sdf_spec
            .forward(b, self.sdf_params, input, n, &mut scratch.sdf_mlp)?;
        sdf.copy_from_slice(&out[..n]);
        if let Some(rgb) = rgb {
            check_len(rgb, 3 * n)?;
            let geo = self.config.geo_features;
            let ob = self.config.query.oneblob_rows();
            let rgb_in = &mut scratch.rgb_in[..self.rgb_spec.in_dim() * n];
            rgb_in[..geo * n].copy_from_slice(&out[n..(1 + geo) * n]);
            rgb_in[geo * n..].copy_from_slice(&input[ob.start * n..ob.end * n]);
            let c = self
                .rgb_spec
                .forward(b, self.rgb_params, rgb_in, n, &mut scratch.rgb_mlp)?;
            rgb.copy_from_slice(c);
        }
        Ok(())
    }

    /// Renders one chunk, adds its loss terms (batch-normalised by `norm`;
    /// `batch_points` is the batch's sample count, for the per-point codebook
    /// term) and, with `grads`, accumulates dL/d(parameters); with `point_grads`,
    /// leaves dL/d(world point) in the scratch ([`ChunkScratch::point_grads`]).
    pub fn chunk_loss(
        &self,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        batch_points: usize,
        scratch: &mut ChunkScratch<'_>,
        grads: Option<&mut ModelGrads<'_>>,
        point_grads: bool,
    ) -> Result<LossTerms, SceneError> {
        self.chunk_loss_staged(
            rays,
            z,
            norm,
            batch_points,
            scratch,
            grads,
            point_grads,
            &mut |_| {},
        )
    }

    /// Samples per ray of a batch of `rays` rays with `samples` sample depths:
    /// the same count on every ray, from 1 up to the scene's
    /// `sampling.per_ray()` (the size the chunk buffers are planned for), so
    /// tracking may sample fewer than mapping.
    pub fn samples_per_ray(&self, rays: usize, samples: usize) -> Result<usize, SceneError> {
        let most = self.config.sampling.per_ray();
        let wrong = SceneError::Shape(ShapeError::Length {
            expected: rays.saturating_mul(most),
            got: samples,
        });
        if rays == 0 {
            return if samples == 0 { Ok(most) } else { Err(wrong) };
        }
        let per_ray = samples / rays;
        if !samples.is_multiple_of(rays) || !(1..=most).contains(&per_ray) {
            return Err(wrong);
        }
        Ok(per_ray)
    }

    /// [`Self::chunk_loss`], calling `on_stage(stage)` when each [`Stage`] *ends*
    /// (a runtime passes a clock here to profile; the core has none).
    pub fn chunk_loss_staged(
        &self,
        rays: &[Ray],
        z: &[f32],
        norm: &LossNormalizers,
        batch_points: usize,
        scratch: &mut ChunkScratch<'_>,
        grads: Option<&mut ModelGrads<'_>>,
        point_grads: bool,
        on_stage: &mut dyn FnMut(Stage),
    ) -> Result<LossTerms, SceneError> {
        let r = rays.len();
        if r == 0 {
            return Ok(LossTerms::default());
        }
        let per_ray = self.samples_per_ray(r, z.len())?;
        let n = r * per_ray;
        if r > self.config.chunk_rays {
            return Err(SceneError::Shape(ShapeError::TooLarge {
                got: r,
                max: self.config.chunk_rays,
            }));
        }
        scratch.check_fits(&self.sdf_spec, &self.rgb_spec, r, n)?;
        let b = self.config.backend;
        let geo = self.config.geo_features;
        let ob = self.config.query.oneblob_rows();
        let (sdf_in, rgb_in_dim) = (self.sdf_spec.in_dim(), self.rgb_spec.in_dim());
        scratch.last_points = n;
        scratch.last_rays = r;

        // Sample points p = o + z d.
        let pts = &mut scratch.points[..3 * n];
        let targets = &mut scratch.targets[..4 * r];
        for (ray_index, ray) in rays.iter().enumerate() {
            for d in 0..3 {
                let (o, dir) = (ray.origin[d], ray.dir[d]);
                for k in 0..per_ray {
                    let i = ray_index * per_ray + k;
                    pts[d * n + i] = o + dir * z[i];
                }
                targets[d * r + ray_index] = ray.rgb[d];
            }
            targets[3 * r + ray_index] = ray.depth;
        }

        // Forward: query -> f_s -> [geo, h] -> f_c.
        let input = &mut scratch.input[..sdf_in * n];
        self.encoder.forward_for(
            pts,
            n,
            Some(&self.tsdf),
            &mut scratch.query,
            input,
            point_grads,
        )?;
        let oneblob = self.encoder.oneblob();
        let (bins, window) = (oneblob.bins() as usize, oneblob.window());
        let starts = &mut scratch.ob_starts[..3 * n];
        oneblob.windows(scratch.query.quantized_coords(), n, starts)?;
        let starts: &[u8] = starts;
        on_stage(Stage::Encode);
        // With the codebook on, the feature rows are codes: f_s's product with
        // them is a lookup in a per-chunk table of W_e code_b.
        let codes = self.config.query.use_codebook.then(|| CodeRows {
            dim: self.config.query.feature_dim(),
            codes: self.encoder.codebook().codes(),
            ids: scratch.query.code_ids(),
        });
        let sdf_blk = SparseRows {
            start: ob.start,
            bins,
            window,
            starts,
            codes,
        };
        let sdf_out = self.sdf_spec.forward_sparse(
            b,
            self.sdf_params,
            input,
            n,
            &mut scratch.sdf_mlp,
            Some((sdf_blk, &mut *scratch.sparse_buf)),
        )?;
        // The colour network only sees the samples in front of each ray's
        // first-surface cut: the rest get zero render weight, so their colour and
        // its gradient are exactly zero (this skips about half of f_c's work).
        let kept = &mut scratch.kept[..n];
        let mut m = 0;
        for ray in 0..r {
            let span = ray * per_ray..(ray + 1) * per_ray;
            let cut = cut_index(
                &sdf_out[span.clone()],
                &z[span.clone()],
                self.config.truncation,
            );
            for k in 0..cut {
                kept[m] = (span.start + k) as u32;
                m += 1;
            }
        }
        let kept = &kept[..m];
        let rgb_in = &mut scratch.rgb_in[..rgb_in_dim * m];
        for f in 0..geo {
            let src = &sdf_out[(1 + f) * n..(2 + f) * n];
            for (dst, &i) in rgb_in[f * m..(f + 1) * m].iter_mut().zip(kept) {
                *dst = src[i as usize];
            }
        }
        for f in 0..ob.len() {
            let src = &input[(ob.start + f) * n..(ob.start + f + 1) * n];
            for (dst, &i) in rgb_in[(geo + f) * m..(geo + f + 1) * m]
                .iter_mut()
                .zip(kept)
            {
                *dst = src[i as usize];
            }
        }
        let starts_kept = &mut scratch.ob_starts_kept[..3 * m];
        for d in 0..3 {
            for (dst, &i) in starts_kept[d * m..(d + 1) * m].iter_mut().zip(kept) {
                *dst = starts[d * n + i as usize];
            }
        }
        let starts_kept: &[u8] = starts_kept;
        let rgb_blk = SparseRows {
            start: geo,
            bins,
            window,
            starts: starts_kept,
            codes: None,
        };
        let rgb_full = &mut scratch.rgb_full[..3 * n];
        rgb_full.fill(0.0);
        if m > 0 {
            let rgb_kept = self.rgb_spec.forward_sparse(
                b,
                self.rgb_params,
                rgb_in,
                m,
                &mut scratch.rgb_mlp,
                Some((rgb_blk, &mut *scratch.sparse_buf)),
            )?;
            for c in 0..3 {
                for (j, &i) in kept.iter().enumerate() {
                    rgb_full[c * n + i as usize] = rgb_kept[c * m + j];
                }
            }
        }
        let rgb_out: &[f32] = rgb_full;
        on_stage(Stage::Networks);

        // Render + loss -> dL/ds, dL/dc.
        let mut terms = LossTerms::default();
        let d_sdf_out = &mut scratch.d_sdf_out[..self.sdf_spec.out_dim() * n];
        let d_rgb_out = &mut scratch.d_rgb_out[..3 * n];
        let (d_s, d_geo) = d_sdf_out.split_at_mut(n);
        let (target_rgb, target_depth) = scratch.targets[..4 * r].split_at(3 * r);
        let targets = RayTargets {
            rgb: target_rgb,
            depth: target_depth,
        };
        render_loss_chunk(
            self.config.truncation,
            per_ray,
            &self.config.loss,
            norm,
            &sdf_out[..n],
            rgb_out,
            z,
            targets,
            &mut scratch.weights[..n],
            d_s,
            d_rgb_out,
            &mut terms,
            Some(&mut scratch.rendered[..4 * r]),
        )?;

        on_stage(Stage::Render);

        let share = n as f32 / batch_points.max(n) as f32;
        let w_g = self.config.loss.commitment * share;
        if grads.is_none() && !point_grads {
            // Rendering only (evaluation, previews): no gradient is asked for,
            // so the backward passes are skipped; the commitment term is a
            // forward quantity and stays in the terms.
            let l_g = self
                .encoder
                .commitment_loss(&mut scratch.query, w_g, None)?;
            terms.commitment += f64::from(l_g * share);
            return Ok(terms);
        }

        // Backward: f_c -> (geo, h); f_s -> query input; query -> table / points.
        let mut grads = grads;
        let d_rgb_in = &mut scratch.d_rgb_in[..rgb_in_dim * m];
        d_geo.fill(0.0);
        if m > 0 {
            let d_rgb_kept = &mut scratch.d_rgb_kept[..3 * m];
            for c in 0..3 {
                for (j, &i) in kept.iter().enumerate() {
                    d_rgb_kept[c * m + j] = d_rgb_out[c * n + i as usize];
                }
            }
            // The one-blob rows' gradient only matters for point (pose) gradients.
            let rows = if point_grads { rgb_in_dim } else { geo };
            self.rgb_spec.backward_rows_sparse(
                b,
                self.rgb_params,
                rgb_in,
                m,
                &mut scratch.rgb_mlp,
                d_rgb_kept,
                grads.as_deref_mut().map(|g| &mut *g.rgb),
                Some(d_rgb_in),
                rows,
                Some((rgb_blk, &mut *scratch.sparse_buf)),
            )?;
            for f in 0..geo {
                let dst = &mut d_geo[f * n..(f + 1) * n];
                for (&g, &i) in d_rgb_in[f * m..(f + 1) * m].iter().zip(kept) {
                    dst[i as usize] = g;
                }
            }
        }
        let d_input = &mut scratch.d_input[..sdf_in * n];
        // Without point gradients only the feature rows feed anything (the table);
        // the one-blob and TSDF rows depend on the points alone.
        let rows = if point_grads {
            sdf_in
        } else {
            self.config.query.feature_rows().end
        };
        self.sdf_spec.backward_rows_sparse(
            b,
            self.sdf_params,
            input,
            n,
            &mut scratch.sdf_mlp,
            d_sdf_out,
            grads.as_deref_mut().map(|g| &mut *g.sdf),
            Some(d_input),
            rows,
            Some((sdf_blk, &mut *scratch.sparse_buf)),
        )?;
        if !point_grads {
            d_input[rows * n..].fill(0.0);
        }
        if point_grads {
            // f_c's one-blob rows add in through the windows only: both networks
            // see the same windows, and outside them both gradients are 0.
            for (j, &i) in kept.iter().enumerate() {
                rgb_blk.rows(j, m, |r| {
                    d_input[(ob.start + r) * n + i as usize] += d_rgb_in[(geo + r) * m + j];
                });
            }
        }
        on_stage(Stage::NetworksBackward);
        let l_g = self.encoder.commitment_loss(
            &mut scratch.query,
            w_g,
            grads.as_deref_mut().map(|g| &mut *g.codes),
        )?;
        terms.commitment += f64::from(l_g * share);
        let d_points = &mut scratch.d_points[..3 * n];
        d_points.fill(0.0);
        let qg = QueryGrads {
            table: grads.map(|g| &mut *g.table),
            points: if point_grads { Some(d_points) } else { None },
        };
        self.encoder.backward(d_input, &mut scratch.query, qg)?;
        on_stage(Stage::EncodeBackward);
        Ok(terms)
    }
}
