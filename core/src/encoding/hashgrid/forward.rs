//! The forward pass (interpolated features, optionally with their Jacobian
//! in the input).

use super::hash::{block_corners, CornerPair};
use super::HashGrid;
use crate::encoding::{batch_len, part, part_mut, EncodingError};
use crate::error::check_len;
use crate::simd::{gather_pairs, store};
use wide::f32x8;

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
pub(super) fn weights(frac: &[f32x8; 3]) -> [f32x8; 8] {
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

impl HashGrid<'_> {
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
            #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
            if crate::isa::active() == crate::isa::Isa::Avx512 {
                let jl: &mut [f32] = if JAC {
                    part_mut(jac, 6 * l * n, 6 * n)?
                } else {
                    &mut []
                };
                if super::avx512::forward_level::<JAC>(level, lt, u, n, o0, o1, jl) {
                    continue;
                }
            }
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
}
