//! Every run-time kernel form against the build's own: the same bits.
//! On a processor without AVX-512 there is only one form, and this says so.

use qqslam_core::encoding::{CodeInit, Codebook, CodebookConfig};
use qqslam_core::isa::{self, Isa};
use qqslam_core::rng::SplitMix64;
use qqslam_core::Arena;

/// `forward` under `form`: ids and quantized features.
fn search(cb: &Codebook<'_>, g: &[f32], n: usize, form: Isa) -> (Vec<u32>, Vec<f32>) {
    isa::limit(form);
    let mut e = vec![0.0; g.len()];
    let mut ids = vec![0; n];
    cb.forward(g, n, &mut e, &mut ids).unwrap();
    isa::limit(Isa::Avx512);
    (ids, e)
}

#[test]
fn the_wide_codebook_search_picks_the_codes_of_the_build_form() {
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
