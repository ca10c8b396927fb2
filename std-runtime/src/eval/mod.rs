//! Evaluation: trajectory error, mesh accuracy / completion, depth L1.

pub mod ate;
