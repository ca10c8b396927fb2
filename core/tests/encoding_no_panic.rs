//! The encodings' entry points on inputs that once reached a panic or sit at
//! the edge of an invariant the panic-freedom argument relies on (see
//! `capi/check_no_panic.sh`): batch lengths whose product overflows, and
//! coordinates far outside the unit cube, infinite or NaN.

use qqslam_core::encoding::hashgrid::normalize_features;
use qqslam_core::encoding::{
    CodeInit, Codebook, CodebookConfig, CoordQuantizer, EncodingError, HashGrid, HashGridConfig,
    OneBlob, SceneBound,
};
use qqslam_core::rng::SplitMix64;
use qqslam_core::Arena;

/// `3 * HUGE` wraps to 2 and `6 * HUGE` to 4: a wrapped length check would
/// accept two-float buffers for a batch of `HUGE` points.
const HUGE: usize = usize::MAX / 3 + 1;

fn is_shape_error<T: core::fmt::Debug>(r: Result<T, EncodingError>) -> bool {
    matches!(r, Err(EncodingError::Shape(_)))
}

#[test]
fn overflowing_batch_lengths_are_errors() {
    assert_eq!((HUGE.wrapping_mul(3), HUGE.wrapping_mul(6)), (2, 4));
    let (mut a2, mut b2, mut c4) = ([0f32; 2], [0f32; 2], [0f32; 4]);
    let q = CoordQuantizer::new(SceneBound::default(), 100, true).unwrap();
    assert!(is_shape_error(q.forward(&[0.0; 2], HUGE, &mut a2, &mut b2)));
    assert!(is_shape_error(q.backward(&[0.0; 2], HUGE, &mut a2)));

    // Two bins: 6 rows.
    let ob = OneBlob::new(2).unwrap();
    assert!(is_shape_error(ob.forward(&[0.0; 2], HUGE, &mut c4)));
    assert!(is_shape_error(
        ob.backward(&[0.0; 2], HUGE, &[0.0; 4], &mut a2)
    ));
    assert!(is_shape_error(ob.windows(&[0.0; 2], HUGE, &mut [0u8; 2])));

    // Three levels: 6 output rows, 18 Jacobian rows (`18 * HUGE` wraps to 12).
    let cfg = HashGridConfig::with_finest(3, 10, 4, 16.0);
    let mut buf = vec![0u8; HashGrid::plan(&cfg).bytes()];
    let grid = HashGrid::new(cfg, &mut Arena::new(&mut buf), 1).unwrap();
    let mut jac = [0f32; 12];
    assert!(is_shape_error(grid.forward(&[0.0; 2], HUGE, &mut c4)));
    assert!(is_shape_error(
        grid.forward_with_jacobian(&[0.0; 2], HUGE, &mut c4, &mut jac)
    ));
    assert!(is_shape_error(
        grid.input_grad_from_jacobian(&jac, HUGE, &[0.0; 4], &mut a2)
    ));
    assert!(is_shape_error(grid.backward(
        &[0.0; 2],
        HUGE,
        &[0.0; 4],
        None,
        Some(&mut a2)
    )));
}

#[test]
fn extreme_coordinates_stay_inside_every_level() {
    // Level 0 is dense with 6^3 = 216 entries (not a power of two: indices wrap
    // by `%`), the finest levels hash into 2^10 entries (masked).
    let cfg = HashGridConfig::with_finest(4, 10, 6, 300.0);
    assert!(cfg.level(0).dense && cfg.level(0).size == 216 && !cfg.level(3).dense);
    let mut buf = vec![0u8; HashGrid::plan(&cfg).bytes()];
    let mut grid = HashGrid::new(cfg, &mut Arena::new(&mut buf), 3).unwrap();
    let mut rng = SplitMix64::new(9);
    for v in grid.table_mut() {
        *v = rng.uniform(-1.0, 1.0);
    }
    // Finite positions (`u * scale` stays finite below 1e30 * 2^24) ...
    let finite = [
        -1e30,
        1e30,
        -3.0,
        2.0,
        1.0,
        0.0,
        -0.0,
        1.0 + f32::EPSILON,
        -f32::MIN_POSITIVE,
    ];
    // ... and coordinates whose position is infinite or NaN.
    let bad = [
        f32::NAN,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::MAX,
        f32::MIN,
    ];
    // Every finite value on every axis, then the non-finite ones.
    let mut pts: Vec<[f32; 3]> = Vec::new();
    for (k, &x) in finite.iter().enumerate() {
        pts.push([
            x,
            finite[(k + 3) % finite.len()],
            finite[(k + 7) % finite.len()],
        ]);
    }
    let n_finite = pts.len();
    for &x in &bad {
        pts.push([x, 0.5, 0.5]);
        pts.push([0.5, 0.5, x]);
    }
    let n = pts.len();
    let mut u = vec![0f32; 3 * n];
    for (i, p) in pts.iter().enumerate() {
        for d in 0..3 {
            u[d * n + i] = p[d];
        }
    }
    let dim = grid.dim();
    let mut out = vec![0f32; dim * n];
    let mut jac = vec![0f32; grid.jacobian_len(n)];
    grid.forward(&u, n, &mut out).unwrap();
    let plain = out.clone();
    grid.forward_with_jacobian(&u, n, &mut out, &mut jac)
        .unwrap();
    // Features of finite points are finite (the weights of a far point are 0 or 1).
    for r in 0..dim {
        for i in 0..n_finite {
            assert!(out[r * n + i].is_finite(), "row {r} point {i}");
            assert_eq!(out[r * n + i].to_bits(), plain[r * n + i].to_bits());
        }
    }
    let d_out = vec![1f32; dim * n];
    let mut tg = vec![0f32; grid.table().len()];
    let mut du = vec![0f32; 3 * n];
    grid.backward(&u, n, &d_out, Some(&mut tg), Some(&mut du))
        .unwrap();
    grid.input_grad_from_jacobian(&jac, n, &d_out, &mut du)
        .unwrap();
    let mut norms = vec![0f32; n];
    normalize_features(&mut out, dim, n, &mut norms).unwrap();
}

#[test]
fn codebook_picks_a_valid_code_for_non_finite_features() {
    let cfg = CodebookConfig {
        codes: 5,
        dim: 4,
        init: CodeInit::Uniform,
        lambda: 0.1,
    };
    let mut buf = vec![0u8; Codebook::plan(&cfg).bytes()];
    let cb = Codebook::new(cfg, &mut Arena::new(&mut buf), 2).unwrap();
    let n = 19;
    for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, f32::MAX] {
        let g = vec![v; 4 * n];
        let (mut e, mut ids) = (vec![0f32; 4 * n], vec![u32::MAX; n]);
        cb.forward(&g, n, &mut e, &mut ids).unwrap();
        assert!(ids.iter().all(|&id| id < 5), "{v}: {ids:?}");
        let mut d_g = vec![0f32; 4 * n];
        let mut d_codes = vec![0f32; cb.codes().len()];
        cb.commitment_loss(&g, &ids, n, 1.0, Some(&mut d_g), Some(&mut d_codes))
            .unwrap();
    }
    // An id past the code count is an error, not an out-of-range gather.
    let ids = vec![5u32; n];
    assert_eq!(
        cb.commitment_loss(&vec![0.0; 4 * n], &ids, n, 1.0, None, None),
        Err(EncodingError::BadCodeId)
    );
}
