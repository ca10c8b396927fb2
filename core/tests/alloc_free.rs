//! A forward + backward + Adam step over preallocated arena memory performs zero
//! heap allocations (counted by a global allocator on this thread only).

mod common;

use common::TestRng;
use qqslam_core::nn::{Activation, Backend, MlpScratch, MlpSpec};
use qqslam_core::optim::{Adam, AdamConfig};
use qqslam_core::Arena;
#[path = "common/counting_alloc.rs"]
mod counting_alloc;

use counting_alloc::counted;

#[test]
fn counter_sees_allocations() {
    let ((), n) = counted(|| {
        let v = vec![1u8; 100];
        std::hint::black_box(v);
    });
    assert_eq!(n, 1);
}

#[test]
fn mlp_step_allocates_nothing() {
    let sdf = MlpSpec::new(&[81, 32, 16], Activation::Relu, Activation::Identity, false).unwrap();
    let n = 43 * 16;
    let plan = sdf.scratch_plan(n).then(Adam::plan(sdf.param_count()));
    let mut buf = vec![0u8; plan.bytes()];
    let mut params = vec![0.0f32; sdf.param_count()];
    let mut grads = vec![0.0f32; sdf.param_count()];
    let mut rng = TestRng::new(5);
    sdf.init_params(&mut params, || rng.uniform()).unwrap();
    let input = rng.vec(81 * n, -1.0, 1.0);
    let d_out = rng.vec(16 * n, -1.0, 1.0);
    let mut d_in = vec![0.0f32; 81 * n];
    let cfg = AdamConfig::with_lr(1e-2);
    let ((), allocations) = counted(|| {
        let mut arena = Arena::new(&mut buf);
        let mut scratch = MlpScratch::new(&sdf, n, &mut arena).unwrap();
        let mut adam = Adam::new(sdf.param_count(), &mut arena).unwrap();
        for backend in [Backend::Scalar, Backend::Simd] {
            for _ in 0..3 {
                sdf.forward(backend, &params, &input, n, &mut scratch)
                    .unwrap();
                grads.fill(0.0);
                sdf.backward(
                    backend,
                    &params,
                    &input,
                    n,
                    &mut scratch,
                    &d_out,
                    Some(&mut grads),
                    Some(&mut d_in),
                )
                .unwrap();
                adam.step(&cfg, &mut params, &grads).unwrap();
            }
        }
    });
    assert_eq!(allocations, 0);
}
