//! Links `qqslam-core` without `std` or `alloc` (see Cargo.toml).
#![no_std]

use qqslam_core::nn::{Activation, Backend, MlpScratch, MlpSpec};
use qqslam_core::optim::{Adam, AdamConfig};
use qqslam_core::Arena;

#[panic_handler]
fn panic(_: &core::panic::PanicInfo<'_>) -> ! {
    loop {}
}

/// One forward + backward + Adam step of a tiny MLP on stack memory; returns 0 on success.
#[no_mangle]
pub extern "C" fn qqslam_nostd_check() -> i32 {
    let Ok(spec) = MlpSpec::new(&[3, 8, 1], Activation::Relu, Activation::Sigmoid, true) else {
        return 1;
    };
    let mut memory = [0u8; 8192];
    let mut arena = Arena::new(&mut memory);
    let Ok(mut scratch) = MlpScratch::new(&spec, 8, &mut arena) else {
        return 2;
    };
    let Ok(mut adam) = Adam::new(spec.param_count(), &mut arena) else {
        return 3;
    };
    let mut params = [0.1f32; 41];
    let mut grads = [0.0f32; 41];
    let input = [0.5f32; 24];
    let d_out = [1.0f32; 8];
    if spec.forward(Backend::Simd, &params, &input, 8, &mut scratch).is_err() {
        return 4;
    }
    if spec.backward(Backend::Simd, &params, &input, 8, &mut scratch, &d_out, Some(&mut grads), None).is_err() {
        return 5;
    }
    if adam.step(&AdamConfig::default(), &mut params, &grads).is_err() {
        return 6;
    }
    0
}
