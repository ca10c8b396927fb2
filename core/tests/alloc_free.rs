//! A forward + backward + Adam step over preallocated arena memory performs zero
//! heap allocations (counted by a global allocator on this thread only).

mod common;

use common::TestRng;
use qqslam_core::nn::{Activation, Backend, MlpScratch, MlpSpec};
use qqslam_core::optim::{Adam, AdamConfig};
use qqslam_core::Arena;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

struct Counting;

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
    static COUNT: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNTING.with(Cell::get) {
            COUNT.with(|c| c.set(c.get() + 1));
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn count_allocations(f: impl FnOnce()) -> usize {
    COUNT.with(|c| c.set(0));
    COUNTING.with(|c| c.set(true));
    f();
    COUNTING.with(|c| c.set(false));
    COUNT.with(Cell::get)
}

#[test]
fn counter_sees_allocations() {
    let n = count_allocations(|| {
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
    let allocations = count_allocations(|| {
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
