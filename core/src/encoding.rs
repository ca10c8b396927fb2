//! The quantized query: coordinate grid, one-blob, hash grid and codebook (issue 3).
