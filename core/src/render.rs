//! Volume rendering of SDF samples along camera rays (NeuralRGBD / Co-SLAM
//! style), its backward pass, and the rendering and SDF losses of QQ-SLAM.
//!
//! Within a chunk of `R` rays with `N` samples each, sample `n` of ray `r` is
//! point `r * N + n` of the feature-major network batch: the SDF row and the three
//! colour rows are read with that indexing, and gradients are written back with it.
//!
//! - [`rays`]: camera rays from intrinsics and a pose, and the pose gradient.
//! - [`sampling`]: stratified + near-surface depths per ray, sorted.
//! - [`composite`]: SDF -> bell weights -> colour and depth, and the backward.
//! - [`loss`]: weights of the loss terms, normalisers, and the chunk loss that
//!   turns rendered rays into dL/d(sdf) and dL/d(colour) per sample.

pub mod composite;
pub mod loss;
pub mod rays;
pub mod sampling;

pub use composite::{composite_ray, composite_ray_backward, RayRender};
pub use loss::{
    classify, render_loss_chunk, LossNormalizers, LossTerms, LossWeights, RayTargets, SampleZone,
};
pub use rays::{camera_ray, pose_gradient_about, pose_gradient_left};
pub use sampling::{sample_ray, SamplingConfig, SamplingError, MAX_SAMPLES};
