//! Evaluation: trajectory error ([`ate`]), mesh accuracy / completion
//! ([`mesh_metrics`]) after culling to the observed region ([`cull`]), and
//! depth L1 ([`depth`]).

pub mod ate;
pub mod cull;
pub mod depth;
pub mod mesh_metrics;
