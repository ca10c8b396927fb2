//! Optimisers over flat parameter slices.
