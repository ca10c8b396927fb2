//! The scene model of QQ-SLAM: the quantized query (quantizer, one-blob, hash
//! grid, codebook, TSDF prior) feeding the SDF network `f_s` (81 -> 32 -> 16) and
//! the colour network `f_c` (63 -> 32 -> 32 -> 3, sigmoid), rendered along rays.
//!
//! The unit of work is a *chunk* of rays ([`SceneModel::chunk_loss`]): the model
//! is read-only there and every gradient goes into a caller-owned
//! [`ModelGrads`], so a runtime can run chunks on several threads with one
//! [`ChunkScratch`] + [`ModelGrads`] each and sum the gradients. A whole
//! iteration on one thread is [`map_iteration`].

mod grads;
mod model;
mod optimizer;
mod synthetic;

pub use grads::ModelGrads;
pub use model::{ChunkScratch, Ray, SceneConfig, SceneError, SceneModel, Stage};
pub use optimizer::{
    map_iteration, map_iteration_staged, sample_batch, sample_batch_with, MapLearningRates,
    MapOptimizer, MapScratch, TableStep,
};
pub use synthetic::synthetic_rays;
