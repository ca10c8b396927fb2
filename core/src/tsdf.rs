//! The TSDF prior volume (issue 3).
