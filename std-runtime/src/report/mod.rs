//! What a run shows its user: progress bars ([`progress`]) and plots ([`plot`]).

pub mod plot;
pub mod progress;
pub mod run_plots;
pub mod summary;
