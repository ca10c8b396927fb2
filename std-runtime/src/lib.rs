//! `qqslam`: the desktop runtime around `qqslam-core` — dataset readers, the
//! synthetic scene generator, marching cubes and PLY, evaluation, configuration
//! and the `qqslam` command-line tool.
//!
//! **Camera convention** (the core's, see `qqslam_core::camera`): OpenCV axes
//! (x right, y down, z forward), pixel centres at integer coordinates, poses
//! camera-to-world. Every loader converts into it explicitly.
#![deny(missing_docs)]

pub mod ablate;
pub mod bench;
pub mod cli;
pub mod commands;
pub mod concurrent;
pub mod config;
pub mod dataset;
pub mod error;
pub mod eval;
pub mod fixed_eval;
pub mod image_io;
pub mod interrupt;
pub mod io;
pub mod memory;
pub mod mesh;
pub mod parallel;
pub mod pipeline;
pub mod plot;
pub mod slam_config;
pub mod synth;
pub mod track_check;
pub mod trajectory;

pub use error::{Error, Result};
