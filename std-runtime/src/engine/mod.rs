//! Running SLAM and reconstruction over a dataset: run setup and the serial
//! loop ([`pipeline`]), the concurrent tracking/mapping loop ([`concurrent`]),
//! the threaded ray evaluator ([`parallel`]) and the arena memory behind them
//! ([`memory`]); what a run makes of the model afterwards: meshes
//! ([`extract`]), held-out depth and previews ([`depth_eval`]), the map file
//! ([`map_file`]); and its output folder ([`outputs`]); keyframes re-fused
//! into the TSDF prior when later adjustments move them ([`refusion`]); the clocks
//! behind the run's profile ([`profile`]).

pub mod concurrent;
pub mod depth_eval;
pub mod extract;
pub mod map_file;
pub mod memory;
pub mod outputs;
pub mod parallel;
pub mod pipeline;
pub mod profile;
pub mod refusion;
