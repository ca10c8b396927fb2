//! `qqslam`: the desktop runtime around `qqslam-core`.
