//! MLP kernel benchmark: forward and forward+backward throughput of the two
//! QQ-SLAM networks at the tracking batch (1024 rays x 43 samples = 44 032
//! points), scalar vs SIMD, as a fraction of this machine's FMA peak measured in
//! the same run with a register-resident loop.
//!
//! Run: `cargo bench -p qqslam-core --bench mlp` (single thread; numbers are
//! medians of repeated runs).

use qqslam_core::nn::{Activation, Backend, MlpScratch, MlpSpec};
use qqslam_core::Arena;
use std::hint::black_box;
use std::time::Instant;
use wide::f32x8;

const POINTS: usize = 1024 * 43;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Seconds per call of `f`, median over `reps` after one warm-up.
fn time(reps: usize, mut f: impl FnMut()) -> f64 {
    f();
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

/// Single-thread FMA peak in GFLOP/s: 12 independent accumulator chains (enough to
/// cover FMA latency x throughput), all in registers.
fn fma_peak() -> f64 {
    let iters = 20_000_000u64;
    let run = || {
        let mut acc = [f32x8::splat(0.0); 12];
        let a = black_box(f32x8::splat(0.999_999));
        let b = black_box(f32x8::splat(1e-7));
        for _ in 0..iters {
            for x in acc.iter_mut() {
                *x = x.mul_add(a, b);
            }
        }
        black_box(acc);
    };
    let secs = time(5, run);
    (iters * 12 * 8 * 2) as f64 / secs / 1e9
}

struct Row {
    name: &'static str,
    backend: Backend,
    chunk: usize,
    fwd: f64,
    fwd_bwd: f64,
}

fn bench_mlp(name: &'static str, spec: &MlpSpec, backend: Backend, chunk: usize) -> Row {
    let chunks = POINTS.div_ceil(chunk);
    let mut state = 0x1234_5678u32;
    let mut rnd = move || {
        state ^= state << 13;
        state ^= state >> 17;
        state ^= state << 5;
        (state >> 8) as f32 / (1u32 << 24) as f32
    };
    let mut params = vec![0.0f32; spec.param_count()];
    spec.init_params(&mut params, &mut rnd).unwrap();
    let input: Vec<f32> = (0..spec.in_dim() * chunk * chunks)
        .map(|_| rnd() * 2.0 - 1.0)
        .collect();
    let d_out: Vec<f32> = (0..spec.out_dim() * chunk).map(|_| rnd() - 0.5).collect();
    let mut grads = vec![0.0f32; spec.param_count()];
    let mut d_in = vec![0.0f32; spec.in_dim() * chunk];
    let mut buf = vec![0u8; spec.scratch_plan(chunk).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut scratch = MlpScratch::new(spec, chunk, &mut arena).unwrap();
    let block = spec.in_dim() * chunk;
    let reps = if backend == Backend::Scalar { 3 } else { 7 };
    let fwd = time(reps, || {
        for c in 0..chunks {
            let x = &input[c * block..(c + 1) * block];
            black_box(
                spec.forward(backend, &params, x, chunk, &mut scratch)
                    .unwrap(),
            );
        }
    });
    let fwd_bwd = time(reps, || {
        for c in 0..chunks {
            let x = &input[c * block..(c + 1) * block];
            spec.forward(backend, &params, x, chunk, &mut scratch)
                .unwrap();
            spec.backward(
                backend,
                &params,
                x,
                chunk,
                &mut scratch,
                &d_out,
                Some(&mut grads),
                Some(&mut d_in),
            )
            .unwrap();
        }
    });
    black_box(&grads);
    let pts = (chunks * chunk) as f64;
    Row {
        name,
        backend,
        chunk,
        fwd: pts / fwd,
        fwd_bwd: pts / fwd_bwd,
    }
}

fn main() {
    let peak = fma_peak();
    println!("qqslam MLP benchmark, 1 thread, batch {POINTS} points (1024 rays x 43 samples)");
    println!("measured FMA peak (register-resident f32x8 mul_add loop): {peak:.1} GFLOP/s");
    let sdf = MlpSpec::new(&[81, 32, 16], Activation::Relu, Activation::Identity, false).unwrap();
    let rgb = MlpSpec::new(
        &[63, 32, 32, 3],
        Activation::Relu,
        Activation::Sigmoid,
        false,
    )
    .unwrap();
    println!(
        "{:<12} {:>7} {:>6} {:>12} {:>9} {:>7} {:>12} {:>9} {:>7}",
        "network",
        "backend",
        "chunk",
        "fwd Mpts/s",
        "GFLOP/s",
        "%peak",
        "f+b Mpts/s",
        "GFLOP/s",
        "%peak"
    );
    let mut results = Vec::new();
    for (name, spec) in [("81-32-16", &sdf), ("63-32-32-3", &rgb)] {
        for &chunk in &[POINTS, 43 * 12] {
            for backend in [Backend::Scalar, Backend::Simd] {
                let r = bench_mlp(name, spec, backend, chunk);
                let macs = spec.macs_per_point() as f64;
                let gf = r.fwd * 2.0 * macs / 1e9;
                let gfb = r.fwd_bwd * 6.0 * macs / 1e9;
                println!(
                    "{:<12} {:>7} {:>6} {:>12.2} {:>9.1} {:>6.1}% {:>12.2} {:>9.1} {:>6.1}%",
                    r.name,
                    format!("{:?}", r.backend),
                    r.chunk,
                    r.fwd / 1e6,
                    gf,
                    100.0 * gf / peak,
                    r.fwd_bwd / 1e6,
                    gfb,
                    100.0 * gfb / peak
                );
                results.push(r);
            }
        }
    }
    println!("\nSIMD / scalar speed-up (same network and chunk):");
    for pair in results.chunks(2) {
        println!(
            "  {:<12} chunk {:>6}: forward {:.2}x, forward+backward {:.2}x",
            pair[0].name,
            pair[0].chunk,
            pair[1].fwd / pair[0].fwd,
            pair[1].fwd_bwd / pair[0].fwd_bwd
        );
    }
    println!(
        "(FLOPs: forward 2*MACs per point, forward+backward 6*MACs: input and weight gradients.)"
    );
}
