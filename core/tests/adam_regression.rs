//! Adam trains a small MLP on a regression problem to a small loss.

mod common;

use common::{buffer, TestRng};
use qqslam_core::nn::{Activation, Backend, MlpScratch, MlpSpec};
use qqslam_core::optim::{Adam, AdamConfig};
use qqslam_core::{Arena, ArenaPlan};

#[test]
fn adam_fits_a_smooth_function() {
    let spec = MlpSpec::new(
        &[2, 32, 32, 1],
        Activation::Relu,
        Activation::Identity,
        true,
    )
    .unwrap();
    let n = 256;
    let mut rng = TestRng::new(11);
    let input = rng.vec(2 * n, -1.0, 1.0);
    let target: Vec<f32> = (0..n)
        .map(|i| (2.0 * input[i]).sin() * input[n + i] + 0.3)
        .collect();
    let plan = spec.scratch_plan(n).then(Adam::plan(spec.param_count()));
    let mut buf = buffer(plan.bytes());
    let mut arena = Arena::new(&mut buf);
    let mut scratch = MlpScratch::new(&spec, n, &mut arena).unwrap();
    let mut adam = Adam::new(spec.param_count(), &mut arena).unwrap();
    let mut params = vec![0.0f32; spec.param_count()];
    spec.init_params(&mut params, || rng.uniform()).unwrap();
    let cfg = AdamConfig {
        lr: 1e-2,
        beta1: 0.9,
        beta2: 0.99,
        ..AdamConfig::default()
    };
    let mut grads = vec![0.0f32; spec.param_count()];
    let mut d_out = vec![0.0f32; n];
    let mut losses = Vec::new();
    for _ in 0..600 {
        let y = spec
            .forward(Backend::Simd, &params, &input, n, &mut scratch)
            .unwrap();
        let mut loss = 0.0;
        for i in 0..n {
            let e = y[i] - target[i];
            loss += e * e / n as f32;
            d_out[i] = 2.0 * e / n as f32;
        }
        losses.push(loss);
        grads.fill(0.0);
        spec.backward(
            Backend::Simd,
            &params,
            &input,
            n,
            &mut scratch,
            &d_out,
            Some(&mut grads),
            None,
        )
        .unwrap();
        adam.step(&cfg, &mut params, &grads).unwrap();
    }
    let first = losses[0];
    let last = *losses.last().unwrap();
    assert!(last < 2e-3 && last < first / 50.0, "loss {first} -> {last}");
    let _ = ArenaPlan::new();
}
