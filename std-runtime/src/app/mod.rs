//! The `qqslam` command line: clap definitions ([`cli`]) and one module per
//! subcommand. The top layer: nothing else in the crate imports it.

pub mod ablate;
pub mod bench;
pub mod cli;
pub mod commands;
pub mod convergence;
pub mod fixed_eval;
pub mod localize;
pub mod track_check;
