//! Evaluation: trajectory error ([`ate`]), mesh accuracy / completion /
//! precision ([`mesh_metrics`]) after culling to the observed region
//! ([`crate::mesh::cull`]), and depth L1 ([`depth`]).

pub mod ate;
pub mod depth;
pub mod mesh_metrics;
