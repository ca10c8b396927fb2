//! The quantized query (issue 3): everything that turns a world point into the
//! network input `q~ = [p~, h(p~), e(p~), t(p~)]` of METHOD.md, with backward
//! passes, allocation-free.
//!
//! - [`coord`]: coordinate quantization in the scene bound (straight-through);
//!   [`SceneBound`] itself lives in [`crate::geometry`].
//! - [`oneblob`]: one-blob encoding with tiny-cuda-nn's quartic kernel.
//! - [`hashgrid`]: multiresolution hash grid (tiny-cuda-nn semantics) and the
//!   unit-length feature normalisation.
//! - [`codebook`]: vector quantization, straight-through, `L_g` and `L_e`.
//! - [`query`]: the whole query with every ablation switch ([`QueryConfig`]).
//!
//! **Layout (everywhere):** batches are feature-major (SoA): `dim` features of
//! `n` points are `dim * n` floats, feature `f` of point `i` at `[f * n + i]`.
//! Points and coordinates are `3 * n` (x row, y row, z row). Backward passes
//! *accumulate* (`+=`) into input and parameter gradients.

use core::fmt;

use crate::error::{sub_slice, sub_slice_mut, ArenaError, ShapeError};

pub mod codebook;
pub mod coord;
pub mod hashgrid;
pub mod oneblob;
pub mod query;

pub use codebook::{CodeInit, Codebook, CodebookConfig};
pub use coord::{CoordQuantizer, SceneBound};
pub use hashgrid::{HashGrid, HashGridConfig, Level};
pub use oneblob::OneBlob;
pub use query::{QueryConfig, QueryEncoder, QueryGrads, QueryScratch, TsdfMode, INPUT_DIM};

/// Why an encoding call or configuration was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum EncodingError {
    /// A buffer has the wrong length.
    Shape(ShapeError),
    /// The arena cannot hold the component.
    Arena(ArenaError),
    /// The scene bound is empty or not finite.
    BadBound,
    /// A resolution or bin count is out of range.
    BadResolution,
    /// Hash grid parameters are out of range.
    BadGrid,
    /// Codebook parameters are out of range (or do not match the feature width).
    BadCodebook,
    /// A code id is not below the code count.
    BadCodeId,
    /// The batch exceeds the scratch capacity.
    BatchTooLarge {
        /// Points requested.
        got: usize,
        /// Capacity of the scratch.
        max: usize,
    },
    /// A backward pass was called without a matching forward pass.
    NoForward,
    /// The TSDF volume's bound differs from the query's (or no volume was given).
    TsdfMismatch,
    /// The TSDF volume configuration is out of range.
    BadTsdf,
}

impl fmt::Display for EncodingError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Shape(e) => write!(f, "encoding buffer: {e}"),
            Self::Arena(e) => write!(f, "encoding memory: {e}"),
            Self::BadBound => f.write_str("scene bound must be finite and non-empty"),
            Self::BadResolution => f.write_str("resolution or bin count out of range"),
            Self::BadGrid => f.write_str("hash grid parameters out of range"),
            Self::BadCodebook => f.write_str("codebook parameters out of range"),
            Self::BadCodeId => f.write_str("code id out of range"),
            Self::BatchTooLarge { got, max } => {
                write!(
                    f,
                    "batch of {got} points exceeds the scratch capacity {max}"
                )
            }
            Self::NoForward => f.write_str("backward called without a matching forward"),
            Self::TsdfMismatch => {
                f.write_str("TSDF volume missing or its bound differs from the query bound")
            }
            Self::BadTsdf => f.write_str("TSDF volume configuration out of range"),
        }
    }
}

impl core::error::Error for EncodingError {}

/// `rows * n`, the floats of an `n`-point batch of `rows` values per point, or
/// an error where the product overflows: a wrapped length could equal a short
/// buffer's and let the kernels' loops over `n` run past its end.
#[inline]
pub(crate) fn batch_len(rows: usize, n: usize) -> Result<usize, EncodingError> {
    rows.checked_mul(n)
        .ok_or(EncodingError::Shape(ShapeError::TooLarge {
            got: n,
            max: usize::MAX / rows.max(1),
        }))
}

/// The error of [`part`] and friends: out of line, as a panic would be, so
/// that the kernels' loops keep the code of a plain bounds check.
#[cold]
#[inline(never)]
fn past_end(end: usize, got: usize) -> EncodingError {
    EncodingError::Shape(ShapeError::Length { expected: end, got })
}

/// `s[at..at + len]`, or a shape error past the end. For kernels whose buffer
/// lengths were checked at entry, so that the error is never returned: a
/// bounds check like the slice's own, without a panic path.
#[inline(always)]
pub(crate) fn part<T>(s: &[T], at: usize, len: usize) -> Result<&[T], EncodingError> {
    Ok(sub_slice(s, at..at.saturating_add(len))?)
}

/// [`part`], mutable.
#[inline(always)]
pub(crate) fn part_mut<T>(s: &mut [T], at: usize, len: usize) -> Result<&mut [T], EncodingError> {
    Ok(sub_slice_mut(s, at..at.saturating_add(len))?)
}

/// `s[i]`, or a shape error past the end (see [`part`]).
#[inline(always)]
pub(crate) fn at<T: Copy>(s: &[T], i: usize) -> Result<T, EncodingError> {
    let got = s.len();
    s.get(i)
        .copied()
        .ok_or_else(|| past_end(i.saturating_add(1), got))
}

/// `&mut s[i]`, or a shape error past the end (see [`part`]).
#[inline(always)]
pub(crate) fn at_mut<T>(s: &mut [T], i: usize) -> Result<&mut T, EncodingError> {
    let got = s.len();
    s.get_mut(i)
        .ok_or_else(|| past_end(i.saturating_add(1), got))
}

impl From<ShapeError> for EncodingError {
    fn from(e: ShapeError) -> Self {
        Self::Shape(e)
    }
}

impl From<ArenaError> for EncodingError {
    fn from(e: ArenaError) -> Self {
        Self::Arena(e)
    }
}
