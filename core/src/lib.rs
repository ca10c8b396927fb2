//! `qqslam-core`: the allocation-free heart of qqslam, a CPU implementation of
//! *Query Quantized Neural SLAM* (QQ-SLAM).
//!
//! The crate is `#![no_std]` and never allocates: every buffer comes from a
//! caller-provided [`arena::Arena`] whose exact size the caller can compute up
//! front from a configuration ([`arena::ArenaPlan`]).
//!
//! Layout of the crate:
//! - [`arena`]: carving typed slices out of one caller-provided byte buffer.
//! - [`budget`]: the arena bytes each part of a SLAM system needs.
//! - [`camera`]: intrinsics, camera-to-world poses and borrowed RGB-D image views.
//! - [`error`]: small `Copy` error enums, one per kind of operation.
//! - [`geometry`]: the scene bound, shared by the encodings and the TSDF volume.
//! - [`isa`]: vector extensions found at run time (CPUID), for kernels with a wider form.
//! - [`nn`]: dense layers for tiny MLPs (scalar reference + SIMD), backward passes,
//!   fixed-point storage.
//! - [`optim`]: Adam over flat parameter slices.
//! - [`encoding`]: the quantized query (coordinate grid, one-blob, hash grid, codebook).
//! - [`tsdf`]: the TSDF prior volume.
//! - [`scene`]: the scene model (query + networks + TSDF) and map optimisation.
//! - [`slam`]: tracking, keyframe ray store, bundle adjustment.
//! - [`render`]: ray sampling, volume rendering and the losses, with backward.
//! - [`persist`]: map serialisation into caller buffers (checksummed, versioned).
//! - [`fixed_map`]: the map in fixed point, queried and rendered without an FPU.
//! - `simd` (crate-private): the shared 8-lane loads, stores, gathers and
//!   prefetch, each instruction-set specific form beside its portable one.
#![no_std]
#![deny(missing_docs)]
#![deny(unsafe_code)]

pub mod arena;
pub mod budget;
pub mod camera;
pub mod encoding;
pub mod error;
pub mod fixed_map;
pub mod geometry;
pub mod isa;
pub(crate) mod math;
pub mod nn;
pub mod optim;
pub mod persist;
pub mod render;
pub mod rng;
pub mod scene;
pub(crate) mod simd;
pub mod slam;
pub mod tsdf;

pub use arena::{Arena, ArenaPlan};
pub use budget::Budget;
pub use error::{ArenaError, ShapeError};
pub use glam;
