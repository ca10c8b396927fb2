//! The backward passes: to the table (scatter-add) and to the input, the
//! latter also from a Jacobian recorded by the forward pass.

use super::forward::weights;
use super::hash::{block_corners, CornerPair};
use super::HashGrid;
use crate::encoding::{batch_len, part, part_mut, EncodingError};
use crate::error::check_len;
use crate::simd::{gather_pairs, load, store};
use wide::f32x8;

/// `lg[idx[j]] += pairs[j]` for every `j` in order, an entry's two features
/// in one two-float add (the same sums as two scalar adds). Indices past `lg`
/// are skipped (the corners keep every index in the level).
#[inline(always)]
pub(super) fn scatter_add_pairs(lg: &mut [[f32; 2]], idx: &[u32], pairs: &[[f32; 2]]) {
    for (&i, &p) in idx.iter().zip(pairs) {
        if let Some(e) = lg.get_mut(i as usize) {
            *e = [e[0] + p[0], e[1] + p[1]];
        }
    }
}

impl HashGrid<'_> {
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
            #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
            if crate::isa::active() == crate::isa::Isa::Avx512
                && super::avx512::backward_level(
                    level,
                    lt,
                    u,
                    n,
                    d0,
                    d1,
                    lg.as_deref_mut(),
                    d_u.as_deref_mut(),
                )
            {
                continue;
            }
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
                        let mut pairs = [[0.0f32; 2]; 8];
                        for j in 0..8 {
                            pairs[j] = [a0[j], a1[j]];
                        }
                        scatter_add_pairs(lg, &row[..lanes], &pairs[..lanes]);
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
