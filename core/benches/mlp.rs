//! MLP kernel benchmark: forward and forward+backward throughput of the two
//! QQ-SLAM networks at the tracking batch (1024 rays x 43 samples = 44 032
//! points), scalar vs SIMD (the build's 8-lane form and, on a processor with
//! AVX-512F, the 16-lane form chosen at run time), each as a fraction of this
//! machine's FMA peak for its vector width, measured in the same run with a
//! register-resident loop.
//!
//! Run: `cargo bench -p qqslam-core --bench mlp` (single thread; numbers are
//! medians of repeated runs).

use qqslam_core::isa::{self, Isa};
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

/// [`fma_peak`] for 16-lane AVX-512F vectors, `None` without them.
fn fma_peak_avx512() -> Option<f64> {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm512_fmadd_ps, _mm512_set1_ps};
        #[target_feature(enable = "avx512f")]
        fn chains(iters: u64) -> f32 {
            let mut acc = [_mm512_set1_ps(0.0); 12];
            let a = _mm512_set1_ps(black_box(0.999_999));
            let b = _mm512_set1_ps(black_box(1e-7));
            for _ in 0..iters {
                for x in acc.iter_mut() {
                    *x = _mm512_fmadd_ps(*x, a, b);
                }
            }
            black_box(acc);
            0.0
        }
        if isa::detected() != Isa::Avx512 {
            return None;
        }
        let iters = 20_000_000u64;
        // SAFETY: `detected` found AVX-512F enabled by the operating system.
        #[allow(unsafe_code)]
        let secs = time(5, || {
            black_box(unsafe { chains(iters) });
        });
        Some((iters * 12 * 16 * 2) as f64 / secs / 1e9)
    }
    #[cfg(not(target_arch = "x86_64"))]
    None
}

struct Row {
    name: &'static str,
    backend: &'static str,
    chunk: usize,
    fwd: f64,
    fwd_bwd: f64,
}

fn bench_mlp(
    name: &'static str,
    spec: &MlpSpec,
    (label, backend, form): (&'static str, Backend, Isa),
    chunk: usize,
) -> Row {
    isa::limit(form);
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
    isa::limit(Isa::Avx512);
    let pts = (chunks * chunk) as f64;
    Row {
        name,
        backend: label,
        chunk,
        fwd: pts / fwd,
        fwd_bwd: pts / fwd_bwd,
    }
}

fn main() {
    let peak = fma_peak();
    let peak16 = fma_peak_avx512();
    println!("qqslam MLP benchmark, 1 thread, batch {POINTS} points (1024 rays x 43 samples)");
    println!("measured FMA peak (register-resident f32x8 mul_add loop): {peak:.1} GFLOP/s");
    let mut forms = vec![
        ("Scalar", Backend::Scalar, Isa::Build, peak),
        ("Simd8", Backend::Simd, Isa::Build, peak),
    ];
    match peak16 {
        Some(p) => {
            println!("measured FMA peak (the same in 16-lane AVX-512F vectors): {p:.1} GFLOP/s");
            forms.push(("Simd16", Backend::Simd, Isa::Avx512, p));
        }
        None => println!("no AVX-512F here: the 8-lane form is the only SIMD form"),
    }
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
            for &(label, backend, form, peak) in &forms {
                let r = bench_mlp(name, spec, (label, backend, form), chunk);
                let macs = spec.macs_per_point() as f64;
                let gf = r.fwd * 2.0 * macs / 1e9;
                let gfb = r.fwd_bwd * 6.0 * macs / 1e9;
                println!(
                    "{:<12} {:>7} {:>6} {:>12.2} {:>9.1} {:>6.1}% {:>12.2} {:>9.1} {:>6.1}%",
                    r.name,
                    r.backend,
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
    println!("\nspeed-up over the scalar form (same network and chunk):");
    for group in results.chunks(forms.len()) {
        for r in &group[1..] {
            println!(
                "  {:<12} chunk {:>6} {:<7}: forward {:.2}x, forward+backward {:.2}x",
                r.name,
                r.chunk,
                r.backend,
                r.fwd / group[0].fwd,
                r.fwd_bwd / group[0].fwd_bwd
            );
        }
    }
    println!(
        "(FLOPs: forward 2*MACs per point, forward+backward 6*MACs: input and weight gradients.)"
    );
}
