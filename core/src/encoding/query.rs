//! The full quantized query.
