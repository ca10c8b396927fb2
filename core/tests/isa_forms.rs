//! Every run-time kernel form against the build's own: the same bits.
//! On a processor without AVX-512 there is only one form, and this says so.
//! A mutant check: the wide gemm's fused multiply-add split into a product and
//! a sum, or its weight-gradient halves swapped, fails these.

mod common;

use common::{OneBlobInput, ONEBLOB_BINS};
use qqslam_core::encoding::hashgrid::{HashGrid, HashGridConfig};
use qqslam_core::encoding::{CodeInit, Codebook, CodebookConfig};
use qqslam_core::isa::{self, Isa};
use qqslam_core::nn::kernels::sparse::{self, SparseRows};
use qqslam_core::nn::kernels::{backward_input, backward_input_rows, forward, weight_grad};
use qqslam_core::nn::{Activation, Backend};
use qqslam_core::rng::SplitMix64;
use qqslam_core::Arena;
use std::sync::Mutex;

/// `isa::limit` is one setting for the whole process: the tests take turns.
static FORM: Mutex<()> = Mutex::new(());

/// `f` with the kernels capped at `form`.
fn under<T>(form: Isa, f: impl FnOnce() -> T) -> T {
    isa::limit(form);
    let out = f();
    isa::limit(Isa::Avx512);
    out
}

/// Whether this processor and build have a wide form to compare (and why not).
fn wide_form_exists() -> bool {
    if isa::detected() != Isa::Avx512 {
        eprintln!("no AVX-512 here: only the build form exists, nothing to compare");
        return false;
    }
    if !cfg!(all(target_arch = "x86_64", target_feature = "fma")) {
        eprintln!("a build without FMA has no wide form (it would round differently)");
        return false;
    }
    true
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

/// `forward` under `form`: ids and quantized features.
fn search(cb: &Codebook<'_>, g: &[f32], n: usize, form: Isa) -> (Vec<u32>, Vec<f32>) {
    under(form, || {
        let mut e = vec![0.0; g.len()];
        let mut ids = vec![0; n];
        cb.forward(g, n, &mut e, &mut ids).unwrap();
        (ids, e)
    })
}

/// Uniform floats in `[lo, hi)`, with a few exact zeros of both signs and
/// huge values, which the forms must carry alike.
fn values(rng: &mut SplitMix64, len: usize, lo: f32, hi: f32) -> Vec<f32> {
    let mut v: Vec<f32> = (0..len).map(|_| lo + (hi - lo) * rng.next_f32()).collect();
    for (j, special) in [0.0, -0.0, 1e30, -1e-30].into_iter().enumerate() {
        if let Some(x) = v.get_mut(7 * j + 3) {
            *x = special;
        }
    }
    v
}

#[test]
fn the_wide_dense_layer_kernels_give_the_build_forms_bits() {
    let _turn = FORM.lock().unwrap_or_else(|e| e.into_inner());
    if !wide_form_exists() {
        return;
    }
    let mut rng = SplitMix64::new(5);
    // (in, out): the scene model's layers, every 4-row remainder, a reduction
    // of exactly the wide gemm's panel (128) and one past it (its fallback).
    let shapes = [
        (1, 1),
        (3, 5),
        (33, 32),
        (32, 16),
        (63, 32),
        (32, 3),
        (7, 130),
        (128, 4),
        (129, 6),
    ];
    let batches = [1usize, 7, 8, 15, 16, 17, 63, 64, 65, 100, 516];
    for &(in_dim, out_dim) in &shapes {
        for &n in &batches {
            let what = format!("{in_dim} -> {out_dim}, {n} points");
            let w = values(&mut rng, out_dim * in_dim, -1.0, 1.0);
            let b = values(&mut rng, out_dim, -1.0, 1.0);
            let x = values(&mut rng, in_dim * n, -2.0, 2.0);
            let dz = values(&mut rng, out_dim * n, -1.0, 1.0);
            let dx0 = values(&mut rng, in_dim * n, -1.0, 1.0);
            let dw0 = values(&mut rng, out_dim * in_dim, -1.0, 1.0);
            let run = |form: Isa| {
                under(form, || {
                    let mut y = vec![0.0; out_dim * n];
                    let bias = (n % 2 == 0).then_some(&b[..]);
                    let act = Activation::Relu;
                    forward(Backend::Simd, &w, bias, out_dim, in_dim, act, &x, &mut y, n).unwrap();
                    let mut dx = dx0.clone();
                    backward_input(Backend::Simd, &w, out_dim, in_dim, &dz, &mut dx, n, true)
                        .unwrap();
                    let mut dx_rows = dx0.clone();
                    let rows = in_dim.div_ceil(2);
                    backward_input_rows(
                        Backend::Simd,
                        &w,
                        out_dim,
                        in_dim,
                        rows,
                        &dz,
                        &mut dx_rows,
                        n,
                        false,
                    )
                    .unwrap();
                    let mut dw = dw0.clone();
                    let mut db = vec![0.5; out_dim];
                    weight_grad(
                        Backend::Simd,
                        &dz,
                        &x,
                        out_dim,
                        in_dim,
                        n,
                        &mut dw,
                        Some(&mut db),
                    )
                    .unwrap();
                    [y, dx, dx_rows, dw, db].map(|v| bits(&v))
                })
            };
            let (build, wide) = (run(Isa::Build), run(Isa::Avx512));
            for (name, (b, w)) in [
                "forward",
                "input grad",
                "input grad rows",
                "weight grad",
                "bias grad",
            ]
            .iter()
            .zip(build.iter().zip(&wide))
            {
                assert!(b == w, "{name}, {what}: the forms differ");
            }
        }
    }
}

#[test]
fn the_wide_kernels_under_the_sparse_first_layer_give_the_build_forms_bits() {
    let _turn = FORM.lock().unwrap_or_else(|e| e.into_inner());
    if !wide_form_exists() {
        return;
    }
    let mut rng = SplitMix64::new(8);
    // (out, rows before the block, rows after, points, code rows): the dense
    // column ranges either side of the block are the wide kernels' strided
    // and offset cases.
    for (out_dim, before, after, n, code_dim) in [
        (32, 33, 1, 516, 0),
        (32, 32, 3, 37, 32),
        (13, 15, 0, 16, 10),
        (32, 0, 3, 65, 0),
        // Odd numbers of 8-output vectors, and the widest sparse layer.
        (20, 12, 2, 23, 12),
        (5, 4, 0, 9, 4),
        (64, 0, 0, 40, 0),
    ] {
        let bins = ONEBLOB_BINS;
        let in_dim = before + 3 * bins + after;
        let u: Vec<f32> = (0..3 * n).map(|_| rng.next_f32()).collect();
        let input = OneBlobInput::new(
            &u,
            n,
            values(&mut rng, in_dim * n, -1.0, 1.0),
            before,
            values(&mut rng, 128 * code_dim, -1.0, 1.0),
            code_dim,
        );
        let (x, blk) = (&input.x, input.rows());
        let w = values(&mut rng, out_dim * in_dim, -0.5, 0.5);
        let dz = values(&mut rng, out_dim * n, -1.0, 1.0);
        let dw0 = values(&mut rng, out_dim * in_dim, -1.0, 1.0);
        let run = |form: Isa| {
            under(form, || {
                let mut buf =
                    vec![0f32; SparseRows::scratch_len_with_codes(bins, out_dim, 128, code_dim)];
                let mut y = vec![0.0; out_dim * n];
                sparse::forward(&w, out_dim, in_dim, x, &mut y, n, &blk, &mut buf).unwrap();
                let mut dw = dw0.clone();
                sparse::weight_grad(&dz, x, out_dim, in_dim, n, &mut dw, &blk, &mut buf).unwrap();
                let mut dx = vec![0.25; in_dim * n];
                sparse::backward_input(
                    &w, out_dim, in_dim, in_dim, &dz, &mut dx, n, &blk, &mut buf,
                )
                .unwrap();
                [y, dw, dx].map(|v| bits(&v))
            })
        };
        let (build, wide) = (run(Isa::Build), run(Isa::Avx512));
        for (name, (b, w)) in ["forward", "weight grad", "input grad"]
            .iter()
            .zip(build.iter().zip(&wide))
        {
            assert!(
                b == w,
                "sparse {name}, out {out_dim}, {before}+48+{after} rows, {n} points"
            );
        }
    }
}

#[test]
fn the_wide_codebook_search_picks_the_codes_of_the_build_form() {
    let _turn = FORM.lock().unwrap_or_else(|e| e.into_inner());
    if isa::detected() != Isa::Avx512 {
        eprintln!("no AVX-512 here: only the build form exists, nothing to compare");
        return;
    }
    if !cfg!(all(target_arch = "x86_64", target_feature = "fma")) {
        eprintln!("a build without FMA has no wide codebook form (it would round differently)");
        return;
    }
    for (codes, dim) in [(128u32, 32u32), (64, 32), (256, 32), (7, 5), (1, 64)] {
        let cfg = CodebookConfig {
            codes,
            dim,
            init: CodeInit::Bernoulli,
            lambda: 0.1,
        };
        let mut buf = vec![0u8; Codebook::plan(&cfg).bytes()];
        let mut arena = Arena::new(&mut buf);
        let mut cb = Codebook::new(cfg, &mut arena, 3).unwrap();
        let d = dim as usize;
        // Two equal codes: a tie the lower id must win in every form.
        if codes > 2 {
            let first: Vec<f32> = cb.codes()[..d].to_vec();
            cb.codes_mut()[2 * d..3 * d].copy_from_slice(&first);
        }
        let mut rng = SplitMix64::new(11);
        // Whole 32-point blocks, a 16-point block and an 8-lane tail.
        let n = 32 * 5 + 16 + 5;
        let mut g: Vec<f32> = (0..d * n).map(|_| rng.next_f32() * 2.0 - 1.0).collect();
        // Some points sit exactly on code 0 (and its copy, code 2).
        for i in (0..n).step_by(9) {
            for f in 0..d {
                g[f * n + i] = cb.codes()[f];
            }
        }
        // Non-finite and huge features: NaN scores never win, in either form.
        for (i, v) in [
            (4, f32::NAN),
            (40, f32::INFINITY),
            (77, -f32::INFINITY),
            (100, f32::MAX),
        ] {
            g[i] = v;
        }
        let (ids_build, e_build) = search(&cb, &g, n, Isa::Build);
        let (ids_wide, e_wide) = search(&cb, &g, n, Isa::Avx512);
        assert_eq!(ids_build, ids_wide, "{codes} codes of width {dim}");
        assert_eq!(e_build, e_wide);
        if codes > 2 {
            assert!(
                ids_wide.iter().step_by(9).all(|&id| id == 0),
                "the tie goes to id 0"
            );
        }
    }
}

#[test]
fn the_wide_hash_grid_gives_the_build_forms_features_jacobian_and_gradients() {
    let _turn = FORM.lock().unwrap_or_else(|e| e.into_inner());
    if !wide_form_exists() {
        return;
    }
    // (levels, log2 T, base, finest): the 7scenes preset's grid (dense levels of
    // sizes that are no power of two, then hashed ones), a small table every
    // level of which is hashed, and a grid whose levels are all dense.
    for (levels, log2_t, base, finest) in [(16, 16, 16, 400.0), (4, 8, 16, 64.0), (3, 19, 4, 12.0)]
    {
        let cfg = HashGridConfig {
            init_range: 0.5,
            ..HashGridConfig::with_finest(levels, log2_t, base, finest)
        };
        let mut buf = vec![0u8; HashGrid::plan(&cfg).bytes()];
        let mut arena = Arena::new(&mut buf);
        let grid = HashGrid::new(cfg, &mut arena, 9).unwrap();
        let mut rng = SplitMix64::new(21);
        // Whole 16-point vectors, 8-lane remainders and 1-point batches.
        for n in [1, 7, 8, 15, 16, 17, 40, 516] {
            // Inside the unit cube, on its faces, a little outside it, and
            // non-finite: the forms must index and wrap alike.
            let mut u: Vec<f32> = (0..3 * n).map(|_| rng.uniform(-0.05, 1.05)).collect();
            for (j, special) in [0.0, 1.0, -0.0, f32::NAN, 1e30, -1e30, 0.999_999_9]
                .into_iter()
                .enumerate()
            {
                if let Some(x) = u.get_mut(5 * j + 2) {
                    *x = special;
                }
            }
            let d_out = values(&mut rng, grid.dim() * n, -1.0, 1.0);
            let run = |form: Isa| {
                under(form, || {
                    let mut out = vec![0.5; grid.dim() * n];
                    grid.forward(&u, n, &mut out).unwrap();
                    let mut out_j = vec![0.5; grid.dim() * n];
                    let mut jac = vec![0.5; grid.jacobian_len(n)];
                    grid.forward_with_jacobian(&u, n, &mut out_j, &mut jac)
                        .unwrap();
                    // Backward: to the table alone (mapping), to the points
                    // alone, and to both (bundle adjustment's pose steps).
                    let table0 = values(&mut rng.clone(), grid.table().len(), -1.0, 1.0);
                    let mut tg = table0.clone();
                    grid.backward(&u, n, &d_out, Some(&mut tg), None).unwrap();
                    let mut du = vec![0.25; 3 * n];
                    grid.backward(&u, n, &d_out, None, Some(&mut du)).unwrap();
                    let mut tg_both = table0;
                    let mut du_both = vec![-0.5; 3 * n];
                    grid.backward(&u, n, &d_out, Some(&mut tg_both), Some(&mut du_both))
                        .unwrap();
                    [out, out_j, jac, tg, du, tg_both, du_both].map(|v| bits(&v))
                })
            };
            let (build, wide) = (run(Isa::Build), run(Isa::Avx512));
            for (name, (b, w)) in [
                "features",
                "features beside the Jacobian",
                "Jacobian",
                "table gradient",
                "input gradient",
                "table gradient beside the input's",
                "input gradient beside the table's",
            ]
            .iter()
            .zip(build.iter().zip(&wide))
            {
                assert!(b == w, "{name}, {levels} levels of 2^{log2_t}, {n} points");
            }
        }
    }
}
