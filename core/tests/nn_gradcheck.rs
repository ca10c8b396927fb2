//! Finite-difference checks of every layer, activation and MLP backward pass.
//!
//! The numerical gradient comes from an independent f64 restatement of the
//! network (plain per-point loops), differentiated by central differences with
//! h = 1e-6; the analytic one from the crate's f32 backward. Loss: L = sum r * y
//! with fixed random weights r.

mod common;

use common::{buffer, max_rel_err, TestRng};
use qqslam_core::nn::{Activation, Backend, LayerSpec, MlpScratch, MlpSpec};
use qqslam_core::Arena;

fn act64(a: Activation, x: f64) -> f64 {
    match a {
        Activation::Identity => x,
        Activation::Relu => x.max(0.0),
        Activation::Sigmoid => 1.0 / (1.0 + (-x).exp()),
    }
}

/// f64 reference forward of the whole MLP for point-major inputs; returns L and
/// the smallest |pre-activation| of a ReLU (to keep away from kinks).
fn loss64(layers: &[LayerSpec], params: &[f64], input: &[f64], n: usize, r: &[f64]) -> (f64, f64) {
    let mut loss = 0.0;
    let mut min_kink = f64::INFINITY;
    for i in 0..n {
        let mut h: Vec<f64> = (0..layers[0].in_dim).map(|k| input[k * n + i]).collect();
        let mut off = 0;
        for l in layers {
            let mut out = vec![0.0; l.out_dim];
            for (o, v) in out.iter_mut().enumerate() {
                let mut z: f64 = (0..l.in_dim)
                    .map(|k| params[off + o * l.in_dim + k] * h[k])
                    .sum();
                if l.bias {
                    z += params[off + l.in_dim * l.out_dim + o];
                }
                if l.activation == Activation::Relu {
                    min_kink = min_kink.min(z.abs());
                }
                *v = act64(l.activation, z);
            }
            off += l.param_count();
            h = out;
        }
        for (o, v) in h.iter().enumerate() {
            loss += r[o * n + i] * v;
        }
    }
    (loss, min_kink)
}

struct Check {
    param_err: f64,
    input_err: f64,
}

fn gradcheck(spec: &MlpSpec, backend: Backend, n: usize, seed: u64) -> Check {
    let mut rng = TestRng::new(seed);
    let mut params = vec![0.0f32; spec.param_count()];
    spec.init_params(&mut params, || rng.uniform()).unwrap();
    // Larger weights than the default init so sigmoid/relu curvature matters.
    params.iter_mut().for_each(|p| *p *= 2.0);
    let input = rng.vec(spec.in_dim() * n, -1.0, 1.0);
    let r = rng.vec(spec.out_dim() * n, -1.0, 1.0);

    let mut buf = buffer(spec.scratch_plan(n).bytes());
    let mut arena = Arena::new(&mut buf);
    let mut scratch = MlpScratch::new(spec, n, &mut arena).unwrap();
    spec.forward(backend, &params, &input, n, &mut scratch)
        .unwrap();
    let mut grads = vec![0.0f32; spec.param_count()];
    let mut d_input = vec![0.0f32; spec.in_dim() * n];
    spec.backward(
        backend,
        &params,
        &input,
        n,
        &mut scratch,
        &r,
        Some(&mut grads),
        Some(&mut d_input),
    )
    .unwrap();

    let p64: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    let x64: Vec<f64> = input.iter().map(|&v| v as f64).collect();
    let r64: Vec<f64> = r.iter().map(|&v| v as f64).collect();
    let (_, kink) = loss64(spec.layers(), &p64, &x64, n, &r64);
    assert!(
        kink > 1e-5,
        "test point too close to a ReLU kink ({kink}); change the seed"
    );
    let h = 1e-6;
    let fd = |p: &[f64], x: &[f64]| loss64(spec.layers(), p, x, n, &r64).0;

    let mut num_p = Vec::new();
    let mut ana_p = Vec::new();
    for j in (0..p64.len()).step_by((p64.len() / 60).max(1)) {
        let mut a = p64.clone();
        let mut b = p64.clone();
        a[j] += h;
        b[j] -= h;
        num_p.push((fd(&a, &x64) - fd(&b, &x64)) / (2.0 * h));
        ana_p.push(grads[j] as f64);
    }
    let mut num_x = Vec::new();
    let mut ana_x = Vec::new();
    for j in (0..x64.len()).step_by((x64.len() / 60).max(1)) {
        let mut a = x64.clone();
        let mut b = x64.clone();
        a[j] += h;
        b[j] -= h;
        num_x.push((fd(&p64, &a) - fd(&p64, &b)) / (2.0 * h));
        ana_x.push(d_input[j] as f64);
    }
    let scale = |v: &[f64]| v.iter().fold(0.0f64, |m, x| m.max(x.abs())) * 1e-2;
    Check {
        param_err: max_rel_err(&num_p, &ana_p, scale(&num_p).max(1e-6)),
        input_err: max_rel_err(&num_x, &ana_x, scale(&num_x).max(1e-6)),
    }
}

#[test]
fn single_layers_every_activation_with_and_without_bias() {
    let mut seed = 1;
    for backend in [Backend::Scalar, Backend::Simd] {
        for act in [Activation::Identity, Activation::Relu, Activation::Sigmoid] {
            for bias in [false, true] {
                for &(i, o, n) in &[(3, 5, 13), (81, 32, 37), (7, 1, 24)] {
                    let spec = MlpSpec::new(&[i, o], act, act, bias).unwrap();
                    let c = gradcheck(&spec, backend, n, seed);
                    seed += 1;
                    assert!(
                        c.param_err < 1e-3 && c.input_err < 1e-3,
                        "{backend:?} {act:?} bias={bias} {i}->{o} n={n}: param {:.2e} input {:.2e}",
                        c.param_err,
                        c.input_err
                    );
                }
            }
        }
    }
}

#[test]
fn qqslam_networks() {
    let sdf = MlpSpec::new(&[81, 32, 16], Activation::Relu, Activation::Identity, false).unwrap();
    let rgb = MlpSpec::new(
        &[63, 32, 32, 3],
        Activation::Relu,
        Activation::Sigmoid,
        false,
    )
    .unwrap();
    for backend in [Backend::Scalar, Backend::Simd] {
        for (spec, seed) in [(&sdf, 100), (&rgb, 200)] {
            let c = gradcheck(spec, backend, 29, seed);
            assert!(
                c.param_err < 1e-3 && c.input_err < 1e-3,
                "{backend:?}: {:.2e} {:.2e}",
                c.param_err,
                c.input_err
            );
        }
    }
}

#[test]
fn gradcheck_detects_a_wrong_gradient() {
    // The checker must be able to fail: corrupt the analytic gradient of one layer
    // by using the wrong loss weights and expect a large error.
    let spec = MlpSpec::new(&[4, 3], Activation::Sigmoid, Activation::Sigmoid, true).unwrap();
    let n = 8;
    let mut rng = TestRng::new(7);
    let mut params = vec![0.0f32; spec.param_count()];
    spec.init_params(&mut params, || rng.uniform()).unwrap();
    let input = rng.vec(4 * n, -1.0, 1.0);
    let r = rng.vec(3 * n, -1.0, 1.0);
    let mut buf = buffer(spec.scratch_plan(n).bytes());
    let mut arena = Arena::new(&mut buf);
    let mut scratch = MlpScratch::new(&spec, n, &mut arena).unwrap();
    spec.forward(Backend::Simd, &params, &input, n, &mut scratch)
        .unwrap();
    let wrong_r: Vec<f32> = r.iter().map(|v| v * 1.01).collect();
    let mut grads = vec![0.0f32; spec.param_count()];
    spec.backward(
        Backend::Simd,
        &params,
        &input,
        n,
        &mut scratch,
        &wrong_r,
        Some(&mut grads),
        None,
    )
    .unwrap();
    let p64: Vec<f64> = params.iter().map(|&v| v as f64).collect();
    let x64: Vec<f64> = input.iter().map(|&v| v as f64).collect();
    let r64: Vec<f64> = r.iter().map(|&v| v as f64).collect();
    let h = 1e-6;
    let mut a = p64.clone();
    let mut b = p64.clone();
    a[0] += h;
    b[0] -= h;
    let num = (loss64(spec.layers(), &a, &x64, n, &r64).0
        - loss64(spec.layers(), &b, &x64, n, &r64).0)
        / (2.0 * h);
    assert!(max_rel_err(&[num], &[grads[0] as f64], 1e-6) > 5e-3);
}
