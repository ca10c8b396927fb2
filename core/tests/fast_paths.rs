//! The speed-only paths against the straightforward ones they replace: the
//! hash grid's Jacobian-cached input gradient against its recomputing backward,
//! and the query encoder's `forward_for(point_grads)` against `forward`.
#![allow(clippy::needless_range_loop)]

mod common;

use common::TestRng;
use qqslam_core::encoding::{
    HashGrid, HashGridConfig, QueryConfig, QueryEncoder, QueryGrads, QueryScratch, SceneBound,
    TsdfMode,
};
use qqslam_core::Arena;

fn close(a: &[f32], b: &[f32], rel: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = a.iter().fold(0.0f32, |m, x| m.max(x.abs())).max(1e-30);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= rel * scale,
            "{what}[{i}]: {x} vs {y} (scale {scale})"
        );
    }
}

/// Dense and hashed levels, a batch that is not a multiple of 8, points on the
/// faces of the unit cube: the cached Jacobian gives the backward's `dL/du`.
#[test]
fn hashgrid_jacobian_input_gradient_matches_backward() {
    let cfg = HashGridConfig::with_finest(16, 12, 4, 200.0);
    let mut buf = vec![0u8; HashGrid::plan(&cfg).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut grid = HashGrid::new(cfg, &mut arena, 7).unwrap();
    let mut rng = TestRng::new(11);
    for v in grid.table_mut() {
        *v = rng.range(-1.0, 1.0);
    }
    assert!(grid.levels().iter().any(|l| l.dense) && grid.levels().iter().any(|l| !l.dense));
    for n in [1usize, 8, 37] {
        let mut u = rng.vec(3 * n, 0.0, 1.0);
        u[0] = 0.0;
        u[3 * n - 1] = 1.0;
        let dim = grid.dim();
        let mut out_a = vec![0f32; dim * n];
        let mut out_b = vec![0f32; dim * n];
        let mut jac = vec![0f32; grid.jacobian_len(n)];
        grid.forward(&u, n, &mut out_a).unwrap();
        grid.forward_with_jacobian(&u, n, &mut out_b, &mut jac)
            .unwrap();
        assert_eq!(out_a, out_b, "features must not change (n = {n})");
        let d_out = rng.vec(dim * n, -1.0, 1.0);
        let mut du_ref = rng.vec(3 * n, -1.0, 1.0);
        let mut du_fast = du_ref.clone();
        grid.backward(&u, n, &d_out, None, Some(&mut du_ref))
            .unwrap();
        grid.input_grad_from_jacobian(&jac, n, &d_out, &mut du_fast)
            .unwrap();
        close(&du_fast, &du_ref, 1e-5, "d_u");
    }
    // Wrong lengths are errors.
    let mut jac = vec![0f32; 3];
    let mut out = vec![0f32; grid.dim()];
    assert!(grid
        .forward_with_jacobian(&[0.5; 3], 1, &mut out, &mut jac)
        .is_err());
}

fn query_grads(
    enc: &QueryEncoder<'_>,
    points: &[f32],
    n: usize,
    fast: bool,
    d_in: &[f32],
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let cfg = enc.config();
    let mut sbuf = vec![0u8; QueryScratch::plan(cfg, n).bytes()];
    let mut sarena = Arena::new(&mut sbuf);
    let mut scratch = QueryScratch::new(cfg, n, &mut sarena).unwrap();
    let mut out = vec![0f32; cfg.input_dim() * n];
    enc.forward_for(points, n, None, &mut scratch, &mut out, fast)
        .unwrap();
    enc.commitment_loss(&mut scratch, 0.3, None).unwrap();
    let mut table = vec![0f32; enc.grid().table().len()];
    let mut dp = vec![0f32; 3 * n];
    enc.backward(
        d_in,
        &mut scratch,
        QueryGrads {
            table: Some(&mut table),
            points: Some(&mut dp),
        },
    )
    .unwrap();
    (out, table, dp)
}

/// The whole query (snapping, normalisation, codebook, one-blob): the point
/// gradient through the cached Jacobian equals the recomputed one, and the
/// encoding and the table gradient are bit-identical.
#[test]
fn query_forward_for_point_grads_matches_forward() {
    let bound = SceneBound::new([-2.0; 3], [2.0; 3]);
    let mut cfg = QueryConfig::for_bound(bound, 0.05);
    cfg.tsdf = TsdfMode::Off;
    cfg.grid = HashGridConfig::with_finest(16, 12, 8, 80.0);
    let mut buf = vec![0u8; QueryEncoder::plan(&cfg).bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut enc = QueryEncoder::new(cfg, &mut arena).unwrap();
    let mut rng = TestRng::new(5);
    for v in enc.grid_mut().table_mut() {
        *v = rng.range(-0.5, 0.5);
    }
    let n = 45;
    let points = rng.vec(3 * n, -2.2, 2.2);
    let d_in = rng.vec(cfg.input_dim() * n, -1.0, 1.0);
    let (out_a, table_a, dp_a) = query_grads(&enc, &points, n, false, &d_in);
    let (out_b, table_b, dp_b) = query_grads(&enc, &points, n, true, &d_in);
    assert_eq!(out_a, out_b);
    assert_eq!(table_a, table_b);
    assert!(dp_a.iter().any(|&x| x != 0.0));
    close(&dp_b, &dp_a, 1e-5, "dL/dp");
}
