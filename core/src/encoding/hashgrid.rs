//! Multiresolution hash grid (Instant-NGP) with tiny-cuda-nn semantics
//! (METHOD.md step 3), forward and backward to the table and to the input.
//!
//! Per level `l`: `scale_l = exp2(l log2(b)) * base - 1` (in f32, as tiny-cuda-nn),
//! `res_l = ceil(scale_l) + 1`, `size_l = min(next_multiple_of_8(res_l^3), T)`,
//! `pos = fma(u, scale_l, 0.5)`, corner `c` (bit 0 = x, bit 1 = y, bit 2 = z) at
//! `floor(pos) + bits(c)` with weight `prod_d (bit ? frac_d : 1 - frac_d)`;
//! index `(x + y res + z res^2) mod size_l` while `res_l^3 <= size_l` (dense),
//! else `(x * 1 ^ y * 2654435761 ^ z * 805459861) mod size_l` (u32 wrapping).
//!
//! Memory layout: the table is level-major, 2 features per entry, f32:
//! `table[2 * (offset_l + index) + f]`; a gradient buffer has the same layout.
//! Output: `2 * levels` rows of `n` (row `2 l + f`, tiny-cuda-nn's order).
//!
//! Kernels process 8 points at a time, level by level (one level's table stays
//! hot in cache): positions, weights and their derivatives are `f32x8`, corner
//! indices are computed in integer lanes and the gathers/scatters are scalar.
//! Backward recomputes corner indices instead of caching them (8 x u32 per point
//! and level would be 22 MB for 44 032 points, more traffic than the hashing).
// Index loops over lanes/corners read better than zipped iterators in these kernels.
#![allow(clippy::needless_range_loop)]

use super::{batch_len, part, part_mut, EncodingError};
use crate::arena::{Arena, ArenaPlan};
use crate::error::{check_len, copy_exact};
use crate::rng::SplitMix64;
use crate::simd::{fused_mul_add, gather_pairs, load, prefetch_at, store};
use wide::{f32x8, i32x8, u32x8};

/// Most levels a grid may have.
pub const MAX_LEVELS: usize = 24;
/// Features per level (fixed, as in METHOD.md).
pub const FEATURES_PER_LEVEL: usize = 2;
/// tiny-cuda-nn's coherent prime hash factors.
pub const PRIMES: [u32; 3] = [1, 2_654_435_761, 805_459_861];

/// Hash grid hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct HashGridConfig {
    /// Number of levels (METHOD.md: 16).
    pub levels: u32,
    /// log2 of the per-level table size T (16; 19 for large scenes).
    pub log2_table_size: u32,
    /// Coarsest resolution (16).
    pub base_resolution: u32,
    /// Per-level scale factor `b` (`exp(ln(R_f / base) / (levels - 1))`).
    pub per_level_scale: f32,
    /// Half-width of the uniform initialisation (1e-4).
    pub init_range: f32,
}

impl Default for HashGridConfig {
    /// METHOD.md's grid for the default `[-6, 6]^3` bound and 2 cm voxels
    /// (finest resolution 600).
    fn default() -> Self {
        Self::with_finest(16, 16, 16, 600.0)
    }
}

impl HashGridConfig {
    /// A grid of `levels` levels whose finest level has resolution `finest`
    /// (`b = exp(ln(finest / base) / (levels - 1))`, computed in f64 like the
    /// Python configs that feed tiny-cuda-nn).
    #[must_use]
    pub fn with_finest(
        levels: u32,
        log2_table_size: u32,
        base_resolution: u32,
        finest: f32,
    ) -> Self {
        let per_level_scale = if levels > 1 && base_resolution > 0 {
            crate::math::exp_f64(
                crate::math::ln_f64(f64::from(finest) / f64::from(base_resolution))
                    / f64::from(levels - 1),
            ) as f32
        } else {
            1.0
        };
        Self {
            levels,
            log2_table_size,
            base_resolution,
            per_level_scale,
            init_range: 1e-4,
        }
    }

    /// Output width (`2 * levels`).
    #[inline]
    #[must_use]
    pub const fn dim(&self) -> usize {
        self.levels as usize * FEATURES_PER_LEVEL
    }

    /// Checks ranges.
    pub fn validate(&self) -> Result<(), EncodingError> {
        if self.levels == 0
            || self.levels as usize > MAX_LEVELS
            || !(1..=26).contains(&self.log2_table_size)
            || self.base_resolution == 0
            || !(self.per_level_scale.is_finite() && self.per_level_scale >= 1.0)
            || !(self.init_range.is_finite() && self.init_range >= 0.0)
        {
            return Err(EncodingError::BadGrid);
        }
        let top = self.level(self.levels - 1);
        if !(top.scale.is_finite() && top.scale < 16_777_216.0) {
            return Err(EncodingError::BadGrid);
        }
        Ok(())
    }

    /// Geometry of level `l` (offset included), computed as tiny-cuda-nn does.
    #[must_use]
    pub fn level(&self, l: u32) -> Level {
        let mut offset = 0u32;
        let mut out = Level::default();
        for k in 0..=l.min(MAX_LEVELS as u32) {
            out = self.level_no_offset(k, offset);
            offset = offset.saturating_add(out.size);
        }
        out
    }

    fn level_no_offset(&self, l: u32, offset: u32) -> Level {
        let log2_b = crate::math::log2(self.per_level_scale);
        let scale = crate::math::exp2(l as f32 * log2_b) * self.base_resolution as f32 - 1.0;
        // Saturating: absurd configurations must reach validate() without overflow.
        let res = (crate::math::ceil(scale) as u32).saturating_add(1);
        let cells = u64::from(res).saturating_pow(3);
        let t = 1u64 << self.log2_table_size.min(31);
        let size = cells.div_ceil(8).saturating_mul(8).min(t) as u32;
        Level {
            scale,
            resolution: res,
            offset,
            size,
            dense: cells <= u64::from(size),
        }
    }

    /// Entries of all levels together (`sum size_l`).
    #[must_use]
    pub fn total_entries(&self) -> usize {
        let l = self.level(self.levels.saturating_sub(1));
        l.offset as usize + l.size as usize
    }

    /// Floats in the table (and in its gradient buffer).
    #[must_use]
    pub fn param_count(&self) -> usize {
        self.total_entries() * FEATURES_PER_LEVEL
    }
}

/// Geometry of one level.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Level {
    /// `scale_l` (positions are `u * scale + 0.5`).
    pub scale: f32,
    /// Grid vertices per axis, `ceil(scale) + 1`.
    pub resolution: u32,
    /// First entry of the level in the table.
    pub offset: u32,
    /// Entries of the level (`params_in_level`).
    pub size: u32,
    /// Dense (`res^3 <= size`) or hashed indexing.
    pub dense: bool,
}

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

/// The hash grid: configuration, per-level geometry and the table (in arena memory).
#[derive(Debug)]
pub struct HashGrid<'a> {
    config: HashGridConfig,
    levels: [Level; MAX_LEVELS],
    table: &'a mut [f32],
}

/// Corner indices and fractional positions of 8 points at one level.
struct Corners {
    idx: [[u32; 8]; 8],
    frac: [f32x8; 3],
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
fn block_corners(out: &mut Corners, level: &Level, u: &[f32], n: usize, i: usize, lt: &[[f32; 2]]) {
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
struct CornerPair {
    bufs: [Corners; 2],
    current: usize,
}

impl CornerPair {
    #[inline(always)]
    fn new() -> Self {
        Self {
            bufs: [Corners::EMPTY, Corners::EMPTY],
            current: 0,
        }
    }

    /// The next block's buffer (to fill).
    #[inline(always)]
    fn next_mut(&mut self) -> &mut Corners {
        &mut self.bufs[self.current ^ 1]
    }

    /// The current block's corners and the next block's buffer.
    #[inline(always)]
    fn split(&mut self) -> (&Corners, &mut Corners) {
        let [a, b] = &mut self.bufs;
        if self.current == 0 {
            (a, b)
        } else {
            (b, a)
        }
    }

    /// Makes the next block the current one.
    #[inline(always)]
    fn advance(&mut self) {
        self.current ^= 1;
    }
}

/// `d/dfrac_d` of the trilinear interpolation of corner values `c` (corner
/// `k`: bit 0 = x, bit 1 = y, bit 2 = z), by nested differences and lerps.
#[inline(always)]
fn trilinear_jacobian(c: &[f32x8; 8], frac: &[f32x8; 3]) -> [f32x8; 3] {
    let [fx, fy, fz] = *frac;
    // Along x for each (y, z) = (0,0), (1,0), (0,1), (1,1).
    let dx: [f32x8; 4] = core::array::from_fn(|yz| c[2 * yz + 1] - c[2 * yz]);
    let ex: [f32x8; 4] = core::array::from_fn(|yz| fx.mul_add(dx[yz], c[2 * yz]));
    let lerp = |a: f32x8, b: f32x8, t: f32x8| t.mul_add(b - a, a);
    let jx = lerp(lerp(dx[0], dx[1], fy), lerp(dx[2], dx[3], fy), fz);
    let dy = [ex[1] - ex[0], ex[3] - ex[2]];
    let jy = lerp(dy[0], dy[1], fz);
    let g0 = fy.mul_add(dy[0], ex[0]);
    let g1 = fy.mul_add(dy[1], ex[2]);
    [jx, jy, g1 - g0]
}

/// Trilinear weights of the 8 corners.
#[inline(always)]
fn weights(frac: &[f32x8; 3]) -> [f32x8; 8] {
    let one = f32x8::ONE;
    let wx = [one - frac[0], frac[0]];
    let wy = [one - frac[1], frac[1]];
    let wz = [one - frac[2], frac[2]];
    let mut w = [f32x8::ZERO; 8];
    for (c, wc) in w.iter_mut().enumerate() {
        *wc = wx[c & 1] * wy[(c >> 1) & 1] * wz[(c >> 2) & 1];
    }
    w
}

impl<'a> HashGrid<'a> {
    /// Arena memory of the table of a grid with `config`.
    #[must_use]
    pub fn plan(config: &HashGridConfig) -> ArenaPlan {
        ArenaPlan::new().with::<f32>(config.param_count())
    }

    /// Arena memory of a gradient buffer for the table (same layout).
    #[must_use]
    pub fn grad_plan(config: &HashGridConfig) -> ArenaPlan {
        Self::plan(config)
    }

    /// A grid whose table is taken from `arena` and initialised uniform in
    /// `[-init_range, init_range)` from `seed`.
    pub fn new(
        config: HashGridConfig,
        arena: &mut Arena<'a>,
        seed: u64,
    ) -> Result<Self, EncodingError> {
        config.validate()?;
        let mut levels = [Level::default(); MAX_LEVELS];
        let mut offset = 0u32;
        for (l, lv) in levels.iter_mut().enumerate().take(config.levels as usize) {
            *lv = config.level_no_offset(l as u32, offset);
            offset = offset.checked_add(lv.size).ok_or(EncodingError::BadGrid)?;
        }
        let table = arena.alloc::<f32>(config.param_count())?;
        let mut grid = Self {
            config,
            levels,
            table,
        };
        grid.reinit(seed);
        Ok(grid)
    }

    /// Re-draws the table uniform in `[-init_range, init_range)`.
    pub fn reinit(&mut self, seed: u64) {
        let mut rng = SplitMix64::new(seed);
        let r = self.config.init_range;
        for v in self.table.iter_mut() {
            *v = rng.uniform(-r, r);
        }
    }

    /// The configuration.
    #[inline]
    #[must_use]
    pub fn config(&self) -> &HashGridConfig {
        &self.config
    }

    /// Geometry of the levels.
    #[inline]
    #[must_use]
    pub fn levels(&self) -> &[Level] {
        // `levels <= MAX_LEVELS` (validated in `new`); the min only drops the check.
        &self.levels[..(self.config.levels as usize).min(MAX_LEVELS)]
    }

    /// Output rows (`2 * levels`).
    #[inline]
    #[must_use]
    pub fn dim(&self) -> usize {
        self.config.dim()
    }

    /// The table, `table[2 * (offset_l + index) + f]` (the optimiser's parameters).
    #[inline]
    #[must_use]
    pub fn table(&self) -> &[f32] {
        self.table
    }

    /// The table, mutable.
    #[inline]
    pub fn table_mut(&mut self) -> &mut [f32] {
        self.table
    }

    /// Overwrites the table with `other`'s (same configuration).
    pub fn copy_from(&mut self, other: &HashGrid<'_>) -> Result<(), EncodingError> {
        if self.config != other.config {
            return Err(EncodingError::BadGrid);
        }
        Ok(copy_exact(self.table, other.table)?)
    }

    /// Interpolated features of `u` (SoA `3 * n`) into `out` (`2 L * n`, row `2 l + f`).
    pub fn forward(&self, u: &[f32], n: usize, out: &mut [f32]) -> Result<(), EncodingError> {
        check_len(u, batch_len(3, n)?)?;
        check_len(out, batch_len(self.dim(), n)?)?;
        self.forward_impl::<false>(u, n, out, &mut [])
    }

    /// Floats of the Jacobian [`Self::forward_with_jacobian`] writes for `n` points
    /// (`3 * dim * n`).
    #[inline]
    #[must_use]
    pub fn jacobian_len(&self, n: usize) -> usize {
        (3 * self.dim()).saturating_mul(n)
    }

    /// [`Self::forward`] that also writes `jac` (`3 * dim * n`, row `3 r + d`):
    /// `d out_r / d u_d` of each point, from the corner features the forward
    /// gathers anyway, so that [`Self::input_grad_from_jacobian`] gets `dL/du`
    /// without gathering the table again.
    pub fn forward_with_jacobian(
        &self,
        u: &[f32],
        n: usize,
        out: &mut [f32],
        jac: &mut [f32],
    ) -> Result<(), EncodingError> {
        check_len(u, batch_len(3, n)?)?;
        check_len(out, batch_len(self.dim(), n)?)?;
        check_len(jac, batch_len(3 * self.dim(), n)?)?;
        self.forward_impl::<true>(u, n, out, jac)
    }

    #[inline(always)]
    fn forward_impl<const JAC: bool>(
        &self,
        u: &[f32],
        n: usize,
        out: &mut [f32],
        jac: &mut [f32],
    ) -> Result<(), EncodingError> {
        for (l, level) in self.levels().iter().enumerate() {
            let lt = part(
                self.table,
                2 * level.offset as usize,
                2 * level.size as usize,
            )?;
            // An even length, so the cast cannot fail; no panic path for it.
            let lt: &[[f32; 2]] =
                bytemuck::try_cast_slice(lt).map_err(|_| EncodingError::BadGrid)?;
            // Rows 2l and 2l + 1 of `out` (`dim * n`, checked by the callers).
            let rows = part_mut(out, 2 * l * n, 2 * n)?;
            let (o0, o1) = rows.split_at_mut_checked(n).ok_or(EncodingError::BadGrid)?;
            let s = f32x8::splat(level.scale);
            let mut i = 0;
            let mut pair = CornerPair::new();
            block_corners(pair.next_mut(), level, u, n, 0, lt);
            pair.advance();
            while i < n {
                let lanes = (n - i).min(8);
                let (c, next) = pair.split();
                block_corners(next, level, u, n, i + lanes, lt);
                let w = weights(&c.frac);
                let (mut a0, mut a1) = (f32x8::ZERO, f32x8::ZERO);
                let mut feats = [[f32x8::ZERO; 8]; 2];
                for k in 0..8 {
                    let [f0, f1] = gather_pairs(lt, &c.idx[k]);
                    a0 = w[k].mul_add(f0, a0);
                    a1 = w[k].mul_add(f1, a1);
                    feats[0][k] = f0;
                    feats[1][k] = f1;
                }
                let j = if JAC {
                    [
                        trilinear_jacobian(&feats[0], &c.frac),
                        trilinear_jacobian(&feats[1], &c.frac),
                    ]
                } else {
                    [[f32x8::ZERO; 3]; 2]
                };
                store(&mut o0[i..i + lanes], a0);
                store(&mut o1[i..i + lanes], a1);
                if JAC {
                    for f in 0..2 {
                        for d in 0..3 {
                            let row = (3 * (2 * l + f) + d) * n + i;
                            store(&mut jac[row..row + lanes], j[f][d] * s);
                        }
                    }
                }
                pair.advance();
                i += lanes;
            }
        }
        Ok(())
    }

    /// `d_u += J^T d_out` with the Jacobian of [`Self::forward_with_jacobian`]
    /// (at the same points): the input part of [`Self::backward`] without
    /// touching the table.
    pub fn input_grad_from_jacobian(
        &self,
        jac: &[f32],
        n: usize,
        d_out: &[f32],
        d_u: &mut [f32],
    ) -> Result<(), EncodingError> {
        check_len(jac, batch_len(3 * self.dim(), n)?)?;
        check_len(d_out, batch_len(self.dim(), n)?)?;
        check_len(d_u, batch_len(3, n)?)?;
        let rows = self.dim();
        let mut i = 0;
        while i < n {
            let lanes = (n - i).min(8);
            let mut acc = [f32x8::ZERO; 3];
            for r in 0..rows {
                let g = load(part(d_out, r * n + i, lanes)?);
                for (d, a) in acc.iter_mut().enumerate() {
                    let row = (3 * r + d) * n + i;
                    *a = g.mul_add(load(part(jac, row, lanes)?), *a);
                }
            }
            for (d, a) in acc.iter().enumerate() {
                let dst = part_mut(d_u, d * n + i, lanes)?;
                let prev = load(dst);
                store(dst, prev + *a);
            }
            i += lanes;
        }
        Ok(())
    }

    /// Backward of [`Self::forward`] at the same `u`: accumulates
    /// `table_grad += dL/dtable` (scatter-add, table layout) and
    /// `d_u += dL/du` (SoA `3 * n`); either may be `None`.
    pub fn backward(
        &self,
        u: &[f32],
        n: usize,
        d_out: &[f32],
        mut table_grad: Option<&mut [f32]>,
        mut d_u: Option<&mut [f32]>,
    ) -> Result<(), EncodingError> {
        check_len(u, batch_len(3, n)?)?;
        check_len(d_out, batch_len(self.dim(), n)?)?;
        if let Some(g) = table_grad.as_deref() {
            check_len(g, self.table.len())?;
        }
        if let Some(g) = d_u.as_deref() {
            check_len(g, 3 * n)?;
        }
        for (l, level) in self.levels().iter().enumerate() {
            let range = 2 * level.offset as usize..2 * (level.offset + level.size) as usize;
            let lt: &[[f32; 2]] = bytemuck::try_cast_slice(&self.table[range.clone()])
                .map_err(|_| EncodingError::BadGrid)?;
            let mut lg = match table_grad.as_deref_mut() {
                Some(g) => Some(
                    bytemuck::try_cast_slice_mut::<f32, [f32; 2]>(&mut g[range.clone()])
                        .map_err(|_| EncodingError::BadGrid)?,
                ),
                None => None,
            };
            let d0 = &d_out[2 * l * n..(2 * l + 1) * n];
            let d1 = &d_out[(2 * l + 1) * n..(2 * l + 2) * n];
            let s = f32x8::splat(level.scale);
            let mut i = 0;
            // The scatter's entries when there is one, else the gather's.
            let mut pair = CornerPair::new();
            block_corners(pair.next_mut(), level, u, n, 0, lg.as_deref().unwrap_or(lt));
            pair.advance();
            while i < n {
                let lanes = (n - i).min(8);
                let (c, next) = pair.split();
                block_corners(next, level, u, n, i + lanes, lg.as_deref().unwrap_or(lt));
                let g0 = load(&d0[i..i + lanes]);
                let g1 = load(&d1[i..i + lanes]);
                // One pass over the corners: scatter-add into the gradient table and
                // gather features for dL/du, sharing the index computation.
                let want_du = d_u.is_some();
                let w = weights(&c.frac);
                let one = f32x8::ONE;
                let fr = &c.frac;
                let wx = [one - fr[0], fr[0]];
                let wy = [one - fr[1], fr[1]];
                let wz = [one - fr[2], fr[2]];
                let mut acc = [f32x8::ZERO; 3];
                for k in 0..8 {
                    let row = &c.idx[k];
                    if let Some(lg) = lg.as_deref_mut() {
                        let a0 = (w[k] * g0).to_array();
                        let a1 = (w[k] * g1).to_array();
                        for j in 0..lanes {
                            let e = &mut lg[row[j] as usize];
                            e[0] += a0[j];
                            e[1] += a1[j];
                        }
                    }
                    if want_du {
                        // dL/dfrac_d = sum_c (d w_c / d frac_d) (g . feat_c).
                        let [f0, f1] = gather_pairs(lt, row);
                        let dot = g0.mul_add(f0, g1 * f1);
                        let (bx, by, bz) = (k & 1, (k >> 1) & 1, (k >> 2) & 1);
                        let sx = if bx == 1 { dot } else { -dot };
                        let sy = if by == 1 { dot } else { -dot };
                        let sz = if bz == 1 { dot } else { -dot };
                        acc[0] = (wy[by] * wz[bz]).mul_add(sx, acc[0]);
                        acc[1] = (wx[bx] * wz[bz]).mul_add(sy, acc[1]);
                        acc[2] = (wx[bx] * wy[by]).mul_add(sz, acc[2]);
                    }
                }
                if let Some(du) = d_u.as_deref_mut() {
                    for (d, a) in acc.iter().enumerate() {
                        let dst = &mut du[d * n + i..d * n + i + lanes];
                        let prev = load(dst);
                        store(dst, a.mul_add(s, prev));
                    }
                }
                pair.advance();
                i += lanes;
            }
        }
        Ok(())
    }
}

/// Smallest norm the feature normalisation divides by.
pub const NORM_EPS: f32 = 1e-12;

/// Normalises each point's `dim`-vector (rows of `g`, `dim * n`) to unit length in
/// place and records the pre-normalisation norms in `norms` (`n`).
pub fn normalize_features(
    g: &mut [f32],
    dim: usize,
    n: usize,
    norms: &mut [f32],
) -> Result<(), EncodingError> {
    check_len(g, batch_len(dim, n)?)?;
    check_len(norms, n)?;
    let mut i = 0;
    while i < n {
        let lanes = (n - i).min(8);
        let mut ss = f32x8::ZERO;
        for f in 0..dim {
            let v = load(&g[f * n + i..f * n + i + lanes]);
            ss = v.mul_add(v, ss);
        }
        let norm = ss.sqrt();
        let inv = f32x8::ONE / norm.fast_max(f32x8::splat(NORM_EPS));
        store(&mut norms[i..i + lanes], norm);
        for f in 0..dim {
            let row = &mut g[f * n + i..f * n + i + lanes];
            let v = load(row);
            store(row, v * inv);
        }
        i += lanes;
    }
    Ok(())
}

/// Backward of [`normalize_features`]: turns `d` (`dL/d g_normalised`, `dim * n`)
/// into `dL/d g_raw` in place, given the normalised `g` and the recorded norms:
/// `d_raw = (d - g (g . d)) / norm`.
pub fn normalize_features_backward(
    g: &[f32],
    dim: usize,
    n: usize,
    norms: &[f32],
    d: &mut [f32],
) -> Result<(), EncodingError> {
    let len = batch_len(dim, n)?;
    check_len(g, len)?;
    check_len(d, len)?;
    check_len(norms, n)?;
    let eps = f32x8::splat(NORM_EPS);
    let mut i = 0;
    while i < n {
        let lanes = (n - i).min(8);
        let mut dot = f32x8::ZERO;
        for f in 0..dim {
            let a = load(part(g, f * n + i, lanes)?);
            let b = load(part(d, f * n + i, lanes)?);
            dot = a.mul_add(b, dot);
        }
        let norm = load(part(norms, i, lanes)?);
        // Below eps the forward divided by the constant eps: the Jacobian is 1/eps.
        let small = norm.simd_lt(eps);
        let dot = small.select(f32x8::ZERO, dot);
        let inv = f32x8::ONE / norm.fast_max(eps);
        for f in 0..dim {
            let a = load(part(g, f * n + i, lanes)?);
            let row = part_mut(d, f * n + i, lanes)?;
            let b = load(row);
            store(row, (b - a * dot) * inv);
        }
        i += lanes;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_levels_match_the_reference_table() {
        // Bench restatement (finest 400): levels 0-4 dense, 5-15 hashed.
        let c = HashGridConfig::with_finest(16, 16, 16, 400.0);
        let dense: usize = (0..16).filter(|&l| c.level(l).dense).count();
        assert_eq!(dense, 5);
        assert_eq!(c.level(0).resolution, 16);
        assert_eq!(c.level(0).size, 4096);
        assert_eq!(c.level(15).size, 65536);
        assert!(c.validate().is_ok());
    }

    #[test]
    fn absurd_configurations_are_errors_not_panics() {
        let mut c = HashGridConfig::with_finest(16, 16, 16, 1e30);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c.per_level_scale = f32::INFINITY;
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c = HashGridConfig::with_finest(0, 16, 16, 100.0);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        c = HashGridConfig::with_finest(24, 40, 16, 100.0);
        assert_eq!(c.validate(), Err(EncodingError::BadGrid));
        let _ = HashGridConfig::with_finest(30, 16, u32::MAX, f32::MAX).param_count();
    }
}
