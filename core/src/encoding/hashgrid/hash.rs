//! Corner indexing: the table index and trilinear weight of each of a
//! point's 8 cell corners, for one point (the scalar reference) and for 8
//! points at a time, with the prefetch of the entries they will touch.

use super::Level;
use crate::simd::{fused_mul_add, load, prefetch_at};
use wide::{f32x8, i32x8, u32x8};

/// tiny-cuda-nn's coherent prime hash factors.
pub const PRIMES: [u32; 3] = [1, 2_654_435_761, 805_459_861];

impl Level {
    /// Table index (within the level) of integer grid vertex `(x, y, z)`.
    #[inline(always)]
    #[must_use]
    pub fn index(&self, x: u32, y: u32, z: u32) -> u32 {
        let i = if self.dense {
            x.wrapping_add(y.wrapping_mul(self.resolution))
                .wrapping_add(z.wrapping_mul(self.resolution.wrapping_mul(self.resolution)))
        } else {
            x.wrapping_mul(PRIMES[0]) ^ y.wrapping_mul(PRIMES[1]) ^ z.wrapping_mul(PRIMES[2])
        };
        if self.size.is_power_of_two() {
            i & (self.size - 1)
        } else {
            i % self.size.max(1)
        }
    }
}

impl Level {
    /// Scalar reference of the batch kernels: the 8 corner indices (within the
    /// level) and trilinear weights of normalised position `u`, corner `c` with
    /// bit 0 = x, bit 1 = y, bit 2 = z.
    #[must_use]
    pub fn corners(&self, u: [f32; 3]) -> ([u32; 8], [f32; 8]) {
        let mut g = [0u32; 3];
        let mut fr = [0.0f32; 3];
        for d in 0..3 {
            let p = crate::math::fma(u[d], self.scale, 0.5);
            let f = crate::math::floor(p);
            fr[d] = p - f;
            g[d] = f as i32 as u32;
        }
        let mut idx = [0u32; 8];
        let mut w = [0.0f32; 8];
        for c in 0..8 {
            let mut wc = 1.0;
            let mut v = g;
            for d in 0..3 {
                if (c >> d) & 1 == 1 {
                    wc *= fr[d];
                    v[d] = v[d].wrapping_add(1);
                } else {
                    wc *= 1.0 - fr[d];
                }
            }
            idx[c] = self.index(v[0], v[1], v[2]);
            w[c] = wc;
        }
        (idx, w)
    }
}

/// Corner indices and fractional positions of 8 points at one level.
pub(super) struct Corners {
    pub(super) idx: [[u32; 8]; 8],
    pub(super) frac: [f32x8; 3],
}

#[inline(always)]
fn corners(level: &Level, u: [f32x8; 3], out: &mut Corners) {
    let s = f32x8::splat(level.scale);
    let half = f32x8::splat(0.5);
    let mut frac = [f32x8::ZERO; 3];
    let mut base = [u32x8::ZERO; 3];
    for d in 0..3 {
        let p = fused_mul_add(u[d], s, half);
        let f = p.floor();
        frac[d] = p - f;
        // tiny-cuda-nn: (uint32_t)(int)floorf(pos).
        let gi: i32x8 = f.trunc_int();
        base[d] = bytemuck::cast(gi);
    }
    let one = u32x8::splat(1);
    let xs = [base[0], base[0] + one];
    let (ys, zs) = if level.dense {
        let r = u32x8::splat(level.resolution);
        let r2 = u32x8::splat(level.resolution.wrapping_mul(level.resolution));
        (
            [base[1] * r, (base[1] + one) * r],
            [base[2] * r2, (base[2] + one) * r2],
        )
    } else {
        let p1 = u32x8::splat(PRIMES[1]);
        let p2 = u32x8::splat(PRIMES[2]);
        (
            [base[1] * p1, (base[1] + one) * p1],
            [base[2] * p2, (base[2] + one) * p2],
        )
    };
    let size = level.size.max(1);
    let pow2 = size.is_power_of_two();
    let mask = u32x8::splat(size - 1);
    out.frac = frac;
    for (c, row) in out.idx.iter_mut().enumerate() {
        let (x, y, z) = (xs[c & 1], ys[(c >> 1) & 1], zs[(c >> 2) & 1]);
        let v = if level.dense { x + y + z } else { x ^ y ^ z };
        if pow2 {
            *row = (v & mask).to_array();
        } else {
            *row = v.to_array();
            // Dense levels of non-power-of-two size: only corners past the far
            // face (u = 1) exceed the level; wrap them as tiny-cuda-nn does.
            for i in row.iter_mut() {
                if *i >= size {
                    *i %= size;
                }
            }
        }
    }
}

/// The corners of the (up to) 8 points from `i` on of `u` (`3 * n`, axis-major)
/// into `out`, with the entries of `lt` they will touch requested from memory
/// now: the gathers of one block are cache misses at the fine levels, and
/// asking a block ahead overlaps them with the previous block's arithmetic.
/// Past the end: nothing (`out` is left as it was and not read).
#[inline(always)]
pub(super) fn block_corners(
    out: &mut Corners,
    level: &Level,
    u: &[f32],
    n: usize,
    i: usize,
    lt: &[[f32; 2]],
) {
    if i >= n {
        return;
    }
    let lanes = (n - i).min(8);
    let uu = [
        load(&u[i..i + lanes]),
        load(&u[n + i..n + i + lanes]),
        load(&u[2 * n + i..2 * n + i + lanes]),
    ];
    corners(level, uu, out);
    // Dense levels are coarse and index cells in raster order, so a block's
    // corners share cache lines with the previous block's; prefetching them
    // measurably costs more than it hides (7% of a mapping iteration).
    if !level.dense {
        for row in &out.idx {
            for &e in &row[..lanes] {
                prefetch_at(lt, e as usize);
            }
        }
    }
}

impl Corners {
    const EMPTY: Self = Self {
        idx: [[0; 8]; 8],
        frac: [f32x8::ZERO; 3],
    };
}

/// Two [`Corners`] buffers used in turn (the current block's and the next
/// one's), so that blocks are written in place instead of moved.
pub(super) struct CornerPair {
    bufs: [Corners; 2],
    current: usize,
}

impl CornerPair {
    #[inline(always)]
    pub(super) fn new() -> Self {
        Self {
            bufs: [Corners::EMPTY, Corners::EMPTY],
            current: 0,
        }
    }

    /// The next block's buffer (to fill).
    #[inline(always)]
    pub(super) fn next_mut(&mut self) -> &mut Corners {
        &mut self.bufs[self.current ^ 1]
    }

    /// The current block's corners and the next block's buffer.
    #[inline(always)]
    pub(super) fn split(&mut self) -> (&Corners, &mut Corners) {
        let [a, b] = &mut self.bufs;
        if self.current == 0 {
            (a, b)
        } else {
            (b, a)
        }
    }

    /// Makes the next block the current one.
    #[inline(always)]
    pub(super) fn advance(&mut self) {
        self.current ^= 1;
    }
}
