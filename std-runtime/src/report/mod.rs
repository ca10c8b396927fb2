//! What a run shows its user: per-frame records and the summary
//! ([`summary`]), where its time went ([`profile`]), progress bars ([`progress`]), the plot canvas ([`plot`]) and
//! the plots a run writes ([`run_plots`]).

pub mod plot;
pub mod profile;
pub mod progress;
pub mod run_plots;
pub mod summary;
