//! `qqslam`: the desktop runtime around `qqslam-core` — dataset readers, the
//! synthetic scene generator, marching cubes and PLY, evaluation, configuration
//! and the `qqslam` command-line tool.
//!
//! **Camera convention** (the core's, see `qqslam_core::camera`): OpenCV axes
//! (x right, y down, z forward), pixel centres at integer coordinates, poses
//! camera-to-world. Every loader converts into it explicitly.
#![deny(missing_docs)]

// Layers, top to bottom; a module imports only from the layers below it
// (tests/layers.rs holds this): app; engine; report; eval; config, synth;
// dataset, mesh; io; error, rng.
pub mod app;
pub mod config;
pub mod dataset;
pub mod engine;
pub mod error;
pub mod eval;
pub mod io;
pub mod mesh;
pub mod report;
pub mod rng;
pub mod synth;

pub use error::{Error, Result};
