//! Caller-provided memory, carved into typed slices (RustFFT's
//! `process_with_scratch` pattern, generalised to whole models).
//!
//! A component states what it needs as an [`ArenaPlan`] (a `const fn` sum of typed
//! allocations), the caller allocates [`ArenaPlan::bytes`] bytes however it likes
//! (a static array on a microcontroller, a `Vec<u8>` on a desktop) and hands them to
//! an [`Arena`], from which the component takes its slices in the same order.
//! Every allocation is aligned to [`ARENA_ALIGN`] bytes (a cache line, and enough for
//! any SIMD load), and its size is rounded up to a multiple of it, so the plan is
//! exact: an arena of exactly `plan.bytes()` bytes always suffices, whatever the
//! alignment of the buffer's start.

use crate::error::ArenaError;
use bytemuck::Pod;

/// Alignment (and size granularity) of every arena allocation, in bytes.
pub const ARENA_ALIGN: usize = 64;

/// Rounds `bytes` up to a multiple of [`ARENA_ALIGN`], or `None` on overflow.
#[inline]
const fn round_up(bytes: usize) -> Option<usize> {
    match bytes.checked_add(ARENA_ALIGN - 1) {
        Some(b) => Some(b / ARENA_ALIGN * ARENA_ALIGN),
        None => None,
    }
}

/// The exact memory a sequence of arena allocations needs.
///
/// Build it with [`ArenaPlan::with`] in the same order the allocations will be
/// taken; it saturates instead of overflowing, so an absurd configuration yields
/// a plan no buffer can satisfy rather than a panic.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ArenaPlan {
    body: usize,
}

impl ArenaPlan {
    /// An empty plan.
    pub const EMPTY: Self = Self { body: 0 };

    /// An empty plan.
    #[inline]
    #[must_use]
    pub const fn new() -> Self {
        Self::EMPTY
    }

    /// Adds an allocation of `count` elements of `T`.
    #[inline]
    #[must_use]
    pub const fn with<T>(self, count: usize) -> Self {
        let bytes = match count.checked_mul(core::mem::size_of::<T>()) {
            Some(b) => b,
            None => usize::MAX,
        };
        self.with_bytes(bytes)
    }

    /// Adds an allocation of `bytes` raw bytes.
    #[inline]
    #[must_use]
    pub const fn with_bytes(self, bytes: usize) -> Self {
        let rounded = match round_up(bytes) {
            Some(r) => r,
            None => usize::MAX,
        };
        Self {
            body: self.body.saturating_add(rounded),
        }
    }

    /// Adds every allocation of another plan (taken after this one's).
    #[inline]
    #[must_use]
    pub const fn then(self, other: Self) -> Self {
        Self {
            body: self.body.saturating_add(other.body),
        }
    }

    /// Bytes a buffer must have for these allocations, including the worst-case
    /// padding needed to align the buffer's start.
    #[inline]
    #[must_use]
    pub const fn bytes(&self) -> usize {
        if self.body == 0 {
            0
        } else {
            self.body.saturating_add(ARENA_ALIGN - 1)
        }
    }

    /// Bytes of the allocations themselves, without start padding.
    #[inline]
    #[must_use]
    pub const fn body_bytes(&self) -> usize {
        self.body
    }
}

/// A bump allocator over a caller-provided byte buffer.
///
/// Slices handed out live as long as the buffer (`'a`), so a model can keep them
/// in its own struct. Allocations are zero-filled. There is no free: drop the
/// arena and reuse the buffer.
#[derive(Debug)]
pub struct Arena<'a> {
    rest: &'a mut [u8],
    used: usize,
}

impl<'a> Arena<'a> {
    /// Wraps a buffer; nothing is touched until the first allocation.
    #[inline]
    #[must_use]
    pub fn new(buffer: &'a mut [u8]) -> Self {
        Self {
            rest: buffer,
            used: 0,
        }
    }

    /// Bytes not yet handed out (some may be lost to alignment).
    #[inline]
    #[must_use]
    pub fn remaining(&self) -> usize {
        self.rest.len()
    }

    /// Bytes consumed so far, padding included.
    #[inline]
    #[must_use]
    pub fn used(&self) -> usize {
        self.used
    }

    /// Takes `count` zeroed elements of `T`, aligned to [`ARENA_ALIGN`].
    pub fn alloc<T: Pod>(&mut self, count: usize) -> Result<&'a mut [T], ArenaError> {
        let bytes = count
            .checked_mul(core::mem::size_of::<T>())
            .ok_or(ArenaError::Overflow)?;
        if bytes == 0 {
            return Ok(&mut []);
        }
        let rounded = round_up(bytes).ok_or(ArenaError::Overflow)?;
        let addr = self.rest.as_ptr() as usize;
        let pad = (ARENA_ALIGN - addr % ARENA_ALIGN) % ARENA_ALIGN;
        let needed = pad.checked_add(rounded).ok_or(ArenaError::Overflow)?;
        let available = self.rest.len();
        let too_small = ArenaError::TooSmall { needed, available };
        if needed > available {
            return Err(too_small);
        }
        // Checked splits (`pad + bytes <= needed <= available`): the sizes are
        // exact, but a miscount must be an error, never a panic.
        let rest = core::mem::take(&mut self.rest);
        let (head, tail) = rest.split_at_mut_checked(needed).ok_or(too_small)?;
        self.rest = tail;
        self.used += needed;
        let block = head.get_mut(pad..pad + bytes).ok_or(too_small)?;
        block.fill(0);
        // Alignment and size are exact by construction, so the cast cannot fail;
        // map the impossible case to an error rather than a panic all the same.
        bytemuck::try_cast_slice_mut(block).map_err(|_| ArenaError::Overflow)
    }

    /// Takes `count` elements of `T` and fills them with `value`.
    pub fn alloc_filled<T: Pod>(
        &mut self,
        count: usize,
        value: T,
    ) -> Result<&'a mut [T], ArenaError> {
        let s = self.alloc::<T>(count)?;
        s.fill(value);
        Ok(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_is_exact_for_any_start_alignment() {
        let plan = ArenaPlan::new()
            .with::<f32>(3)
            .with::<u16>(100)
            .with::<u8>(1);
        let mut storage = [0u8; 1024];
        for offset in 0..ARENA_ALIGN {
            let buf = &mut storage[offset..offset + plan.bytes()];
            let mut arena = Arena::new(buf);
            let a = arena.alloc::<f32>(3).unwrap();
            let b = arena.alloc::<u16>(100).unwrap();
            let c = arena.alloc::<u8>(1).unwrap();
            assert_eq!((a.len(), b.len(), c.len()), (3, 100, 1));
            assert_eq!(a.as_ptr() as usize % ARENA_ALIGN, 0);
            assert_eq!(b.as_ptr() as usize % ARENA_ALIGN, 0);
        }
    }

    #[test]
    fn too_small_is_an_error_not_a_panic() {
        // 256 bytes: room for one 64-byte block whatever the start alignment.
        let mut storage = [0u8; 256];
        let mut arena = Arena::new(&mut storage);
        let err = arena.alloc::<f32>(1000).unwrap_err();
        assert!(matches!(err, ArenaError::TooSmall { available: 256, .. }));
        assert_eq!(
            arena.alloc::<f32>(usize::MAX).unwrap_err(),
            ArenaError::Overflow
        );
        // A failed allocation leaves the arena usable.
        assert!(arena.alloc::<u8>(4).is_ok());
    }

    #[test]
    fn allocations_are_zeroed_and_disjoint() {
        let mut storage = [0xAAu8; 512];
        let mut arena = Arena::new(&mut storage);
        let a = arena.alloc::<u32>(8).unwrap();
        let b = arena.alloc::<u32>(8).unwrap();
        assert!(a.iter().chain(b.iter()).all(|&x| x == 0));
        a.fill(1);
        assert!(b.iter().all(|&x| x == 0));
    }

    #[test]
    fn saturating_plan_never_fits() {
        let plan = ArenaPlan::new().with::<f64>(usize::MAX);
        assert_eq!(plan.bytes(), usize::MAX);
    }
}
