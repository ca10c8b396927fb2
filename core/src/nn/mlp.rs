//! A multi-layer perceptron as a list of [`LayerSpec`]s over one flat
//! parameter slice, with its activations kept in an arena-backed [`MlpScratch`].

use super::kernels::sparse::{self, SparseRows, MAX_SPARSE_OUT};
use super::kernels::{self, Backend};
use super::Activation;
use crate::arena::{Arena, ArenaPlan};
use crate::error::{check_len, sub_slice, sub_slice_mut, ArenaError, ShapeError};

/// Most layers an [`MlpSpec`] can hold (fixed at compile time).
pub const MAX_LAYERS: usize = 8;
/// Widest layer input or output an [`MlpSpec`] accepts.
pub const MAX_WIDTH: usize = 4096;

/// One dense layer: `out = act(W in (+ b))`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LayerSpec {
    /// Input width.
    pub in_dim: usize,
    /// Output width.
    pub out_dim: usize,
    /// Activation applied to the output.
    pub activation: Activation,
    /// Whether the layer has a bias vector (the QQ-SLAM networks do not).
    pub bias: bool,
}

impl LayerSpec {
    /// Parameters of this layer: weights then (optionally) bias.
    #[inline]
    #[must_use]
    pub const fn param_count(&self) -> usize {
        self.in_dim * self.out_dim + if self.bias { self.out_dim } else { 0 }
    }
}

/// The shape of an MLP: consecutive layers whose widths chain.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct MlpSpec {
    layers: [LayerSpec; MAX_LAYERS],
    len: usize,
}

impl MlpSpec {
    /// An MLP `widths[0] -> widths[1] -> ... -> widths[last]`, `hidden` activation on
    /// every layer but the last, `output` on the last.
    pub fn new(
        widths: &[usize],
        hidden: Activation,
        output: Activation,
        bias: bool,
    ) -> Result<Self, ShapeError> {
        if widths.len() < 2 {
            return Err(ShapeError::Zero);
        }
        let n = widths.len() - 1;
        if n > MAX_LAYERS {
            return Err(ShapeError::TooLarge {
                got: n,
                max: MAX_LAYERS,
            });
        }
        if widths.contains(&0) {
            return Err(ShapeError::Zero);
        }
        if let Some(&w) = widths.iter().find(|&&w| w > MAX_WIDTH) {
            return Err(ShapeError::TooLarge {
                got: w,
                max: MAX_WIDTH,
            });
        }
        let blank = LayerSpec {
            in_dim: 1,
            out_dim: 1,
            activation: Activation::Identity,
            bias: false,
        };
        let mut layers = [blank; MAX_LAYERS];
        for (l, layer) in layers.iter_mut().enumerate().take(n) {
            *layer = LayerSpec {
                in_dim: widths[l],
                out_dim: widths[l + 1],
                activation: if l + 1 == n { output } else { hidden },
                bias,
            };
        }
        Ok(Self { layers, len: n })
    }

    /// The layers, first to last.
    #[inline]
    #[must_use]
    pub fn layers(&self) -> &[LayerSpec] {
        // `len` is in `1..=MAX_LAYERS` by construction (`new`); the fallback
        // only keeps the bound check from being a panic.
        self.layers.get(..self.len).unwrap_or(&self.layers[..1])
    }

    /// Input width.
    #[inline]
    #[must_use]
    pub fn in_dim(&self) -> usize {
        self.layers[0].in_dim
    }

    /// Output width.
    #[inline]
    #[must_use]
    pub fn out_dim(&self) -> usize {
        self.layers().last().unwrap_or(&self.layers[0]).out_dim
    }

    /// Total parameter count (the length of the parameter and gradient slices).
    #[must_use]
    pub fn param_count(&self) -> usize {
        self.layers().iter().map(LayerSpec::param_count).sum()
    }

    /// Multiply-adds per point of one forward pass.
    #[must_use]
    pub fn macs_per_point(&self) -> usize {
        self.layers().iter().map(|l| l.in_dim * l.out_dim).sum()
    }

    fn widest(&self) -> usize {
        self.layers()
            .iter()
            .map(|l| l.in_dim.max(l.out_dim))
            .max()
            .unwrap_or(1)
    }

    fn activation_floats(&self) -> usize {
        self.layers().iter().map(|l| l.out_dim).sum()
    }

    /// Arena memory for an [`MlpScratch`] of up to `max_points` points.
    #[must_use]
    pub fn scratch_plan(&self, max_points: usize) -> ArenaPlan {
        ArenaPlan::new()
            .with::<f32>(self.activation_floats().saturating_mul(max_points))
            .with::<f32>(self.widest().saturating_mul(max_points))
            .with::<f32>(self.widest().saturating_mul(max_points))
    }

    /// Initialises parameters like PyTorch's `nn.Linear` default (uniform in
    /// `+-1/sqrt(in_dim)` for weights and bias), from `uniform01` samples in `[0, 1)`.
    pub fn init_params(
        &self,
        params: &mut [f32],
        mut uniform01: impl FnMut() -> f32,
    ) -> Result<(), ShapeError> {
        check_len(params, self.param_count())?;
        let mut off = 0;
        for l in self.layers() {
            let bound = 1.0 / crate::math::sqrt(l.in_dim as f32);
            for p in sub_slice_mut(params, off..off + l.param_count())? {
                *p = (2.0 * uniform01() - 1.0) * bound;
            }
            off += l.param_count();
        }
        Ok(())
    }

    /// Forward pass over `n` points: `input` is `in_dim x n` feature-major. Keeps every
    /// layer's output in `scratch` and returns the last one (`out_dim x n`).
    pub fn forward<'s>(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &'s mut MlpScratch<'_>,
    ) -> Result<&'s [f32], ShapeError> {
        self.forward_sparse(backend, params, input, n, scratch, None)
    }

    /// [`Self::forward`] whose first layer skips the zero entries of a sparse
    /// input block (`sparse`: the block and the kernels' scratch, at least
    /// [`SparseRows::scratch_len`] floats). Same outputs up to summation order.
    /// The sparse kernels need the SIMD backend, a bias-free first layer and at
    /// most [`MAX_SPARSE_OUT`] outputs; otherwise the dense path runs.
    pub fn forward_sparse<'s>(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &'s mut MlpScratch<'_>,
        sparse: Option<(SparseRows<'_>, &mut [f32])>,
    ) -> Result<&'s [f32], ShapeError> {
        let mut sparse = sparse.filter(|_| self.sparse_ok(backend));
        check_len(params, self.param_count())?;
        check_len(input, self.in_dim() * n)?;
        scratch.check_fits(self, n)?;
        scratch.points = n;
        let mut p_off = 0;
        let mut a_off = 0;
        for (l, layer) in self.layers().iter().enumerate() {
            let (w, b) = split_layer(params, p_off, layer)?;
            let out_len = layer.out_dim * n;
            let have = scratch.activations.len();
            let (before, rest) =
                scratch
                    .activations
                    .split_at_mut_checked(a_off)
                    .ok_or(ShapeError::Length {
                        expected: a_off,
                        got: have,
                    })?;
            // The previous layer's output: the last `in_dim * n` floats before.
            let x: &[f32] = if l == 0 {
                input
            } else {
                &before[before.len().saturating_sub(layer.in_dim * n)..]
            };
            let y = sub_slice_mut(rest, 0..out_len)?;
            match sparse.as_mut() {
                Some((blk, buf)) if l == 0 => {
                    sparse::forward(w, layer.out_dim, layer.in_dim, x, y, n, blk, buf)?;
                    kernels::activate(backend, layer.activation, y);
                }
                _ => kernels::forward(
                    backend,
                    w,
                    b,
                    layer.out_dim,
                    layer.in_dim,
                    layer.activation,
                    x,
                    y,
                    n,
                )?,
            }
            p_off += layer.param_count();
            a_off += out_len;
        }
        sub_slice(
            scratch.activations,
            a_off.saturating_sub(self.out_dim() * n)..a_off,
        )
    }

    /// Backward pass after [`forward`](Self::forward) on the same `input` and `n`:
    /// given dL/d(output) (`out_dim x n`), accumulates dL/d(params) into `grads` and,
    /// when `d_input` is given, writes dL/d(input) (`in_dim x n`) into it.
    #[allow(clippy::too_many_arguments)]
    pub fn backward(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &mut MlpScratch<'_>,
        d_output: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
    ) -> Result<(), ShapeError> {
        let rows = self.in_dim();
        self.backward_rows(
            backend, params, input, n, scratch, d_output, grads, d_input, rows,
        )
    }

    fn sparse_ok(&self, backend: Backend) -> bool {
        let l = self.layers[0];
        backend == Backend::Simd && !l.bias && l.out_dim <= MAX_SPARSE_OUT
    }

    /// [`Self::backward_rows`] after [`Self::forward_sparse`]: the first layer's
    /// weight gradient skips the block's zero entries, and when `input_rows`
    /// covers the block its dL/d(input) rows hold `W^T dz` inside each point's
    /// windows and 0 outside (where, by [`SparseRows`]' contract, the block's
    /// derivative is 0, so nothing downstream changes).
    #[allow(clippy::too_many_arguments)]
    pub fn backward_rows_sparse(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &mut MlpScratch<'_>,
        d_output: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
        input_rows: usize,
        sparse: Option<(SparseRows<'_>, &mut [f32])>,
    ) -> Result<(), ShapeError> {
        let sparse = sparse.filter(|_| self.sparse_ok(backend));
        self.backward_impl(
            backend, params, input, n, scratch, d_output, grads, d_input, input_rows, sparse,
        )
    }

    /// [`backward`](Self::backward) writing only the first `input_rows` rows of
    /// dL/d(input) (the rest of `d_input` is left untouched), which saves the
    /// first layer's work on inputs whose gradient nobody needs.
    #[allow(clippy::too_many_arguments)]
    pub fn backward_rows(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &mut MlpScratch<'_>,
        d_output: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
        input_rows: usize,
    ) -> Result<(), ShapeError> {
        self.backward_impl(
            backend, params, input, n, scratch, d_output, grads, d_input, input_rows, None,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn backward_impl(
        &self,
        backend: Backend,
        params: &[f32],
        input: &[f32],
        n: usize,
        scratch: &mut MlpScratch<'_>,
        d_output: &[f32],
        grads: Option<&mut [f32]>,
        d_input: Option<&mut [f32]>,
        input_rows: usize,
        mut sparse: Option<(SparseRows<'_>, &mut [f32])>,
    ) -> Result<(), ShapeError> {
        check_len(params, self.param_count())?;
        check_len(input, self.in_dim() * n)?;
        check_len(d_output, self.out_dim() * n)?;
        if scratch.points != n {
            return Err(ShapeError::Length {
                expected: scratch.points,
                got: n,
            });
        }
        scratch.check_fits(self, n)?;
        let mut grads = grads;
        if let Some(g) = grads.as_deref() {
            check_len(g, self.param_count())?;
        }
        let mut d_input = d_input;
        if let Some(d) = d_input.as_deref() {
            check_len(d, self.in_dim() * n)?;
        }
        let MlpScratch {
            activations,
            grad_a,
            grad_b,
            ..
        } = scratch;
        // grad_a holds dL/d(current layer output); grad_b receives dL/d(its input).
        sub_slice_mut(grad_a, 0..d_output.len())?.copy_from_slice(d_output);
        let mut p_end = self.param_count();
        let mut a_end = self.activation_floats() * n;
        for (l, layer) in self.layers().iter().enumerate().rev() {
            let p_off = p_end - layer.param_count();
            let out_len = layer.out_dim * n;
            let a_off = a_end - out_len;
            let y = sub_slice(activations, a_off..a_end)?;
            let x: &[f32] = if l == 0 {
                input
            } else {
                sub_slice(activations, a_off.saturating_sub(layer.in_dim * n)..a_off)?
            };
            let dz = sub_slice_mut(grad_a, 0..out_len)?;
            kernels::activation_backward(backend, layer.activation, y, dz)?;
            let (w, _) = split_layer(params, p_off, layer)?;
            if let Some(g) = grads.as_deref_mut() {
                let nw = layer.in_dim * layer.out_dim;
                let (gw, gb) = sub_slice_mut(g, p_off..p_off + layer.param_count())?
                    .split_at_mut_checked(nw)
                    .ok_or(ShapeError::Length {
                        expected: nw,
                        got: layer.param_count(),
                    })?;
                let gb = if layer.bias { Some(gb) } else { None };
                match sparse.as_mut() {
                    Some((blk, buf)) if l == 0 => {
                        sparse::weight_grad(dz, x, layer.out_dim, layer.in_dim, n, gw, blk, buf)?;
                    }
                    _ => kernels::weight_grad(
                        backend,
                        dz,
                        x,
                        layer.out_dim,
                        layer.in_dim,
                        n,
                        gw,
                        gb,
                    )?,
                }
            }
            let in_len = layer.in_dim * n;
            if l > 0 {
                kernels::backward_input(
                    backend,
                    w,
                    layer.out_dim,
                    layer.in_dim,
                    dz,
                    sub_slice_mut(grad_b, 0..in_len)?,
                    n,
                    false,
                )?;
                core::mem::swap(grad_a, grad_b);
            } else if let Some(d) = d_input.as_deref_mut() {
                let rows = input_rows.min(layer.in_dim);
                if let Some((blk, buf)) = sparse.as_mut().filter(|(b, _)| rows >= b.end()) {
                    sparse::backward_input(
                        w,
                        layer.out_dim,
                        layer.in_dim,
                        rows,
                        dz,
                        d,
                        n,
                        blk,
                        buf,
                    )?;
                    p_end = p_off;
                    a_end = a_off;
                    continue;
                }
                kernels::backward_input_rows(
                    backend,
                    w,
                    layer.out_dim,
                    layer.in_dim,
                    rows,
                    dz,
                    d,
                    n,
                    false,
                )?;
            }
            p_end = p_off;
            a_end = a_off;
        }
        Ok(())
    }
}

fn split_layer<'p>(
    params: &'p [f32],
    off: usize,
    layer: &LayerSpec,
) -> Result<(&'p [f32], Option<&'p [f32]>), ShapeError> {
    let nw = layer.in_dim * layer.out_dim;
    let w = sub_slice(params, off..off + nw)?;
    let b = if layer.bias {
        Some(sub_slice(params, off + nw..off + nw + layer.out_dim)?)
    } else {
        None
    };
    Ok((w, b))
}

/// Per-batch memory of an MLP: every layer's output (kept for backward) and two
/// ping-pong gradient buffers.
#[derive(Debug)]
pub struct MlpScratch<'a> {
    activations: &'a mut [f32],
    grad_a: &'a mut [f32],
    grad_b: &'a mut [f32],
    capacity: usize,
    points: usize,
}

impl<'a> MlpScratch<'a> {
    /// Carves scratch for up to `max_points` points from `arena`, in the order of
    /// [`MlpSpec::scratch_plan`].
    pub fn new(
        spec: &MlpSpec,
        max_points: usize,
        arena: &mut Arena<'a>,
    ) -> Result<Self, ArenaError> {
        let activations =
            arena.alloc::<f32>(spec.activation_floats().saturating_mul(max_points))?;
        let grad_a = arena.alloc::<f32>(spec.widest().saturating_mul(max_points))?;
        let grad_b = arena.alloc::<f32>(spec.widest().saturating_mul(max_points))?;
        Ok(Self {
            activations,
            grad_a,
            grad_b,
            capacity: max_points,
            points: 0,
        })
    }

    /// Most points one call can process.
    #[inline]
    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Checks that `n` points of `spec` fit: `n` within the capacity, and the
    /// buffers large enough for `spec`, which need not be the spec this scratch
    /// was made for (a narrower one's buffers would be too short).
    fn check_fits(&self, spec: &MlpSpec, n: usize) -> Result<(), ShapeError> {
        if n == 0 {
            return Err(ShapeError::Zero);
        }
        if n > self.capacity {
            return Err(ShapeError::TooLarge {
                got: n,
                max: self.capacity,
            });
        }
        let fits = |buf: &[f32], per_point: usize| {
            let expected = per_point.saturating_mul(n);
            if buf.len() < expected {
                return Err(ShapeError::Length {
                    expected,
                    got: buf.len(),
                });
            }
            Ok(())
        };
        fits(self.activations, spec.activation_floats())?;
        fits(self.grad_a, spec.widest())?;
        fits(self.grad_b, spec.widest())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scratch_of_a_narrower_spec_is_an_error_not_a_panic() {
        let small = MlpSpec::new(&[2, 1], Activation::Relu, Activation::Identity, false).unwrap();
        let big =
            MlpSpec::new(&[4, 8, 8, 1], Activation::Relu, Activation::Identity, true).unwrap();
        let n = 4;
        let mut buf = [0u8; 1024];
        let mut arena = Arena::new(&mut buf);
        let mut scratch = MlpScratch::new(&small, n, &mut arena).unwrap();
        let params = [0.1f32; 128];
        let params = &params[..big.param_count()];
        let input = [0.5f32; 16];
        for backend in [Backend::Scalar, Backend::Simd] {
            assert!(matches!(
                big.forward(backend, params, &input, n, &mut scratch),
                Err(ShapeError::Length { .. })
            ));
        }
        // A forward of the small spec sets the point count; a backward of the
        // big one must still refuse the scratch.
        small
            .forward(Backend::Simd, &[0.3; 2], &input[..2 * n], n, &mut scratch)
            .unwrap();
        let d_out = [1.0f32; 4];
        let mut grads = [0.0f32; 128];
        let r = big.backward(
            Backend::Simd,
            params,
            &input,
            n,
            &mut scratch,
            &d_out,
            Some(&mut grads[..big.param_count()]),
            None,
        );
        assert!(matches!(r, Err(ShapeError::Length { .. })));
    }
}
