//! `qqslam`: the desktop runtime around `qqslam-core`.

pub mod parallel;
