//! The SIMD kernels agree with the scalar reference within 1e-5 (relative to
//! the magnitude of the terms summed), over widths 1..130 and batches with every
//! tail length.

mod common;

use common::TestRng;
use qqslam_core::nn::kernels::{
    activate, activation_backward, backward_input, forward, weight_grad,
};
use qqslam_core::nn::{Activation, Backend};

fn assert_close(a: &[f32], b: &[f32], scale: &[f32], what: &str) {
    for (i, ((x, y), s)) in a.iter().zip(b).zip(scale).enumerate() {
        let tol = 1e-5 * s.max(1.0);
        assert!(
            (x - y).abs() <= tol,
            "{what}[{i}]: simd {x} vs scalar {y} (tol {tol})"
        );
    }
}

/// |W| |x| per output, the natural scale of the rounding error of a dot product.
fn abs_product(w: &[f32], x: &[f32], m: usize, k: usize, n: usize, transposed: bool) -> Vec<f32> {
    let mut out = vec![0.0f32; m * n];
    for r in 0..m {
        for c in 0..k {
            let wv = if transposed {
                w[c * m + r]
            } else {
                w[r * k + c]
            }
            .abs();
            for i in 0..n {
                out[r * n + i] += wv * x[c * n + i].abs();
            }
        }
    }
    out
}

#[test]
fn all_kernels_match_scalar() {
    let mut rng = TestRng::new(42);
    let shapes = [
        (1, 1),
        (3, 5),
        (81, 32),
        (32, 16),
        (63, 32),
        (32, 3),
        (130, 7),
        (16, 1),
        (4, 128),
    ];
    for &(in_dim, out_dim) in &shapes {
        for n in [1usize, 7, 8, 9, 23, 24, 25, 47, 100] {
            let w = rng.vec(out_dim * in_dim, -1.0, 1.0);
            let b = rng.vec(out_dim, -1.0, 1.0);
            let x = rng.vec(in_dim * n, -2.0, 2.0);
            for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
                let mut ys = vec![0.0; out_dim * n];
                let mut yv = vec![0.0; out_dim * n];
                forward(
                    Backend::Scalar,
                    &w,
                    Some(&b),
                    out_dim,
                    in_dim,
                    act,
                    &x,
                    &mut ys,
                    n,
                )
                .unwrap();
                forward(
                    Backend::Simd,
                    &w,
                    Some(&b),
                    out_dim,
                    in_dim,
                    act,
                    &x,
                    &mut yv,
                    n,
                )
                .unwrap();
                let scale = abs_product(&w, &x, out_dim, in_dim, n, false);
                assert_close(
                    &yv,
                    &ys,
                    &scale,
                    &format!("forward {in_dim}->{out_dim} n={n} {act:?}"),
                );
            }
            let dz = rng.vec(out_dim * n, -1.0, 1.0);
            let mut dxs = rng.vec(in_dim * n, -1.0, 1.0);
            let mut dxv = dxs.clone();
            backward_input(Backend::Scalar, &w, out_dim, in_dim, &dz, &mut dxs, n, true).unwrap();
            backward_input(Backend::Simd, &w, out_dim, in_dim, &dz, &mut dxv, n, true).unwrap();
            let scale = abs_product(&w, &dz, in_dim, out_dim, n, true);
            assert_close(
                &dxv,
                &dxs,
                &scale,
                &format!("backward_input {in_dim}->{out_dim} n={n}"),
            );

            let mut dws = vec![0.5; out_dim * in_dim];
            let mut dwv = dws.clone();
            let mut dbs = vec![0.0; out_dim];
            let mut dbv = dbs.clone();
            weight_grad(
                Backend::Scalar,
                &dz,
                &x,
                out_dim,
                in_dim,
                n,
                &mut dws,
                Some(&mut dbs),
            )
            .unwrap();
            weight_grad(
                Backend::Simd,
                &dz,
                &x,
                out_dim,
                in_dim,
                n,
                &mut dwv,
                Some(&mut dbv),
            )
            .unwrap();
            let scale: Vec<f32> = (0..out_dim * in_dim)
                .map(|j| {
                    (0..n)
                        .map(|i| (dz[(j / in_dim) * n + i] * x[(j % in_dim) * n + i]).abs())
                        .sum()
                })
                .collect();
            assert_close(
                &dwv,
                &dws,
                &scale,
                &format!("weight_grad {in_dim}->{out_dim} n={n}"),
            );
            assert_close(&dbv, &dbs, &[n as f32; 256][..out_dim], "bias grad");
        }
    }
}

#[test]
fn activation_kernels_match_scalar() {
    let mut rng = TestRng::new(3);
    for len in [1usize, 8, 13, 64, 99] {
        let x = rng.vec(len, -30.0, 30.0);
        for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
            let mut a = x.clone();
            let mut b = x.clone();
            activate(Backend::Scalar, act, &mut a);
            activate(Backend::Simd, act, &mut b);
            assert_close(&b, &a, &vec![1.0; len], &format!("{act:?}"));
            let mut da = rng.vec(len, -1.0, 1.0);
            let mut db = da.clone();
            activation_backward(Backend::Scalar, act, &a, &mut da).unwrap();
            activation_backward(Backend::Simd, act, &a, &mut db).unwrap();
            assert_close(&db, &da, &vec![1.0; len], &format!("{act:?} backward"));
        }
    }
}

#[test]
fn bad_shapes_are_errors_not_panics() {
    let w = [0.0f32; 6];
    let x = [0.0f32; 9];
    let mut y = [0.0f32; 6];
    let mut fwd = |out_dim, in_dim, n| {
        forward(
            Backend::Simd,
            &w,
            None,
            out_dim,
            in_dim,
            Activation::Relu,
            &x,
            &mut y,
            n,
        )
    };
    assert!(fwd(2, 3, 3).is_ok());
    assert!(fwd(3, 3, 3).is_err());
    assert!(fwd(2, 3, 4).is_err());
    assert!(fwd(2, 3, 0).is_err());
    let mut dw = [0.0f32; 5];
    assert!(weight_grad(Backend::Simd, &y, &x, 2, 3, 3, &mut dw, None).is_err());
}

#[test]
fn partial_input_gradient_equals_the_first_rows_of_the_full_one() {
    use qqslam_core::nn::kernels::backward_input_rows;
    let mut rng = TestRng::new(8);
    let (out_dim, in_dim, n) = (16, 81, 37);
    let w = rng.vec(out_dim * in_dim, -1.0, 1.0);
    let dz = rng.vec(out_dim * n, -1.0, 1.0);
    for backend in [Backend::Scalar, Backend::Simd] {
        let mut full = vec![0.0; in_dim * n];
        backward_input(backend, &w, out_dim, in_dim, &dz, &mut full, n, false).unwrap();
        let mut part = vec![7.0; in_dim * n];
        backward_input_rows(backend, &w, out_dim, in_dim, 32, &dz, &mut part, n, false).unwrap();
        assert_eq!(&part[..32 * n], &full[..32 * n]);
        assert!(
            part[32 * n..].iter().all(|&v| v == 7.0),
            "rows past the limit must be untouched"
        );
        assert!(
            backward_input_rows(backend, &w, out_dim, in_dim, 82, &dz, &mut part, n, false)
                .is_err()
        );
    }
}
