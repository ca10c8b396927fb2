//! Dense layers for tiny MLPs (widths 3..128) over batches of thousands of points.
//!
//! # Layout: feature-major
//! A batch of `n` points with `d` features is one slice of `d * n` floats where
//! feature `f` of point `i` sits at `[f * n + i]` (structure of arrays). The
//! reasons:
//! - SIMD runs across *points*, 8 per `f32x8` lane group, so every width works at
//!   full vector efficiency (the widths here, 81, 63, 15, 3 and 1, are mostly not
//!   multiples of 8; a batch-major layout would waste lanes or need masked tails on
//!   every row).
//! - A layer's forward is then `out_row[o] += w[o][k] * in_row[k]`: a broadcast
//!   weight times a contiguous vector, with a register tile of outputs × points
//!   ([`kernels`]); the backward to the inputs is the same kernel with the weight
//!   transposed, and the weight gradient is a dot product of two contiguous rows.
//! - Encoders write their rows of the input block directly (the codebook feature
//!   into rows 0..32, the one-blob into 32..80, ...), so concatenation is free.
//!
//! Weights are row-major `[out][in]`, followed by the bias when a layer has one;
//! an MLP's parameters are the concatenation of its layers' (see [`MlpSpec`]).
//! Callers process large batches in chunks of a few hundred points so that a
//! chunk's activations stay in cache (see `benches/mlp.rs`).

mod activation;
pub mod fixed;
pub mod kernels;
mod mlp;

pub use activation::Activation;
pub use kernels::Backend;
pub use mlp::{LayerSpec, MlpScratch, MlpSpec, MAX_LAYERS, MAX_WIDTH};
