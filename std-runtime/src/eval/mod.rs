//! Evaluation: trajectory error ([`ate`]), mesh accuracy / completion /
//! precision ([`mesh_metrics`]) after culling to the observed region
//! ([`crate::mesh::cull`]), and `qqslam eval`'s comparisons of files
//! ([`compare`]), tracking convergence across runs ([`convergence`]). Held-out depth errors need the model, so the run computes
//! them (`engine::depth_eval`).

pub mod ate;
pub mod compare;
pub mod convergence;
pub mod mesh_metrics;
