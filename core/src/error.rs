//! Small `Copy` error types, one per kind of operation (smoltcp style).

use core::fmt;

/// A caller-provided arena cannot hold the requested allocation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ArenaError {
    /// The arena has `available` bytes left but `needed` are required.
    TooSmall {
        /// Bytes this allocation needed (including alignment padding).
        needed: usize,
        /// Bytes that were left in the arena.
        available: usize,
    },
    /// The requested element count overflows `usize` when converted to bytes.
    Overflow,
}

impl fmt::Display for ArenaError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::TooSmall { needed, available } => write!(
                f,
                "arena too small: {needed} bytes needed, {available} available"
            ),
            Self::Overflow => f.write_str("arena allocation size overflows usize"),
        }
    }
}

impl core::error::Error for ArenaError {}

/// Slice lengths or dimensions handed to a kernel do not fit together.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ShapeError {
    /// A buffer has `got` elements where `expected` are required.
    Length {
        /// Elements required.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// A dimension that must be non-zero is zero.
    Zero,
    /// A dimension exceeds the compile-time capacity `max`.
    TooLarge {
        /// The value given.
        got: usize,
        /// The largest value supported.
        max: usize,
    },
}

impl fmt::Display for ShapeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Length { expected, got } => {
                write!(f, "buffer has {got} elements, {expected} expected")
            }
            Self::Zero => f.write_str("a dimension is zero"),
            Self::TooLarge { got, max } => write!(f, "dimension {got} exceeds the maximum {max}"),
        }
    }
}

impl core::error::Error for ShapeError {}

/// Copies `src` into `dst`, which must have the same length.
#[inline]
pub fn copy_exact<T: Copy>(dst: &mut [T], src: &[T]) -> Result<(), ShapeError> {
    check_len(dst, src.len())?;
    dst.copy_from_slice(src);
    Ok(())
}

/// `s[r]`, or the length error of a buffer too short for `r`: for slices of
/// buffers whose lengths were checked against the shapes, so that the error is
/// never returned; a miscount becomes an error instead of a panic.
#[inline(always)]
pub fn sub_slice<T>(s: &[T], r: core::ops::Range<usize>) -> Result<&[T], ShapeError> {
    let got = s.len();
    let expected = r.end;
    s.get(r).ok_or(ShapeError::Length { expected, got })
}

/// [`sub_slice`] of a mutable slice.
#[inline(always)]
pub fn sub_slice_mut<T>(s: &mut [T], r: core::ops::Range<usize>) -> Result<&mut [T], ShapeError> {
    let got = s.len();
    let expected = r.end;
    s.get_mut(r).ok_or(ShapeError::Length { expected, got })
}

/// Checks that `buf` has exactly `expected` elements.
#[inline]
pub fn check_len<T>(buf: &[T], expected: usize) -> Result<(), ShapeError> {
    if buf.len() == expected {
        Ok(())
    } else {
        Err(ShapeError::Length {
            expected,
            got: buf.len(),
        })
    }
}
