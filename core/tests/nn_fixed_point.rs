//! Fixed-point dense forward (i8 / i16 weights, i16 activations, i32 accumulate)
//! against the f32 kernel, within the bound stated in `nn::fixed`.

mod common;

use common::TestRng;
use qqslam_core::nn::fixed::{quantize, quantize_with_scale, scale_for, FixedDense, FixedElem};
use qqslam_core::nn::kernels::forward;
use qqslam_core::nn::{Activation, Backend};

fn check<W: FixedElem>(in_dim: usize, out_dim: usize, n: usize, act_bits: u32, seed: u64) -> f32 {
    let mut rng = TestRng::new(seed);
    let w = rng.vec(out_dim * in_dim, -0.5, 0.5);
    let x = rng.vec(in_dim * n, -1.0, 1.0);
    let mut wq = vec![W::default(); w.len()];
    let w_scale = quantize(&w, &mut wq).unwrap();
    let x_max = (1i32 << act_bits) - 1;
    let x_scale = scale_for(&x, x_max).unwrap();
    let mut xq = vec![0i16; x.len()];
    quantize_with_scale(&x, x_scale, x_max, &mut xq).unwrap();

    let layer = FixedDense::new(&wq, w_scale, out_dim, in_dim, x_max).unwrap();
    let mut acc = vec![0i32; out_dim * n];
    layer.forward_i32(&xq, n, &mut acc).unwrap();
    let mut y = vec![0.0f32; out_dim * n];
    forward(
        Backend::Scalar,
        &w,
        None,
        out_dim,
        in_dim,
        Activation::Identity,
        &x,
        &mut y,
        n,
    )
    .unwrap();

    let mut worst_ratio = 0.0f32;
    for o in 0..out_dim {
        for i in 0..n {
            let fixed = acc[o * n + i] as f32 * w_scale * x_scale;
            let xp: Vec<f32> = (0..in_dim).map(|k| x[k * n + i]).collect();
            let bound = FixedDense::<W>::error_bound(
                &w[o * in_dim..(o + 1) * in_dim],
                &xp,
                w_scale,
                x_scale,
            );
            // 1e-5 relative slack for the f32 reference's own rounding.
            let err = (fixed - y[o * n + i]).abs();
            assert!(
                err <= bound * 1.0001 + 1e-5,
                "{out_dim}x{in_dim} o={o} i={i}: err {err} > bound {bound}"
            );
            worst_ratio = worst_ratio.max(err / bound);
        }
    }
    worst_ratio
}

#[test]
fn i8_weights_within_bound() {
    let r = check::<i8>(81, 32, 50, 15, 1);
    assert!(r > 0.0);
}

#[test]
fn i16_weights_within_bound() {
    // i16 x i16 products need fewer activation bits to keep the i32 accumulator safe.
    check::<i16>(63, 32, 50, 10, 2);
    check::<i16>(32, 3, 17, 11, 3);
}

#[test]
fn i16_error_is_much_smaller_than_i8() {
    let mut rng = TestRng::new(9);
    let w = rng.vec(32 * 16, -0.5, 0.5);
    let mut q8 = vec![0i8; w.len()];
    let mut q16 = vec![0i16; w.len()];
    let s8 = quantize(&w, &mut q8).unwrap();
    let s16 = quantize(&w, &mut q16).unwrap();
    let err = |q: &dyn Fn(usize) -> f32| {
        (0..w.len())
            .map(|j| (q(j) - w[j]).abs())
            .fold(0.0f32, f32::max)
    };
    let e8 = err(&|j| q8[j] as f32 * s8);
    let e16 = err(&|j| q16[j] as f32 * s16);
    assert!(e8 <= s8 * 0.5 + 1e-7 && e16 <= s16 * 0.5 + 1e-7);
    assert!(e16 * 100.0 < e8);
}
