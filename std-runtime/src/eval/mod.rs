//! Evaluation: trajectory error ([`ate`]), mesh accuracy / completion /
//! precision ([`mesh_metrics`]) after culling to the observed region
//! ([`crate::mesh::cull`]). Held-out depth errors are computed by the run
//! itself ([`crate::engine::pipeline`]).

pub mod ate;
pub mod mesh_metrics;
