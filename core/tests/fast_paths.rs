//! The speed-only paths against the straightforward ones they replace: the
//! hash grid's Jacobian-cached input gradient against its recomputing backward,
//! and the query encoder's `forward_for(point_grads)` against `forward`.
#![allow(clippy::needless_range_loop)]

mod common;

use common::{OneBlobInput, TestRng};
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

/// A one-blob input block (rows `start..start + 48`) between dense rows, its
/// windows, and the sparse first-layer kernels against the dense ones: the
/// forward and the weight gradient agree, the dense rows of dL/dx agree, and the
/// one-blob backward of the sparse dL/dx block gives the dense block's dL/du;
/// with code rows, their table lookup and per-code weight gradient too.
#[test]
fn sparse_oneblob_layer_matches_dense() {
    use qqslam_core::encoding::OneBlob;
    use qqslam_core::nn::kernels::sparse::{self, SparseRows};
    use qqslam_core::nn::kernels::{backward_input, forward, weight_grad};
    use qqslam_core::nn::{Activation, Backend};
    let ob = OneBlob::new(16).unwrap();
    let mut rng = TestRng::new(21);
    let cases = [
        (32, 32, 1, 37, 0),
        (32, 32, 1, 37, 32),
        (13, 15, 0, 16, 0),
        (13, 15, 0, 16, 10),
        (32, 0, 3, 9, 0),
    ];
    for (out_dim, before, after, n, code_dim) in cases {
        let bins = 16;
        let in_dim = before + 3 * bins + after;
        let mut u = rng.vec(3 * n, -0.2, 1.2);
        // Faces, wrap-around and exact bin edges.
        for (j, v) in [0.0, 1.0, 0.5, 1.0 / 16.0, 15.0 / 16.0, 2.0 / 16.0]
            .iter()
            .enumerate()
        {
            u[j] = *v;
        }
        let input = OneBlobInput::new(
            &u,
            n,
            rng.vec(in_dim * n, -1.0, 1.0),
            before,
            rng.vec(128 * code_dim, -1.0, 1.0),
            code_dim,
        );
        let x = &input.x;
        let blk = input.rows();
        // The block really is sparse: most entries lie outside the windows.
        let nonzero = x[before * n..(before + 3 * bins) * n]
            .iter()
            .filter(|&&v| v != 0.0)
            .count();
        assert!(nonzero <= 15 * n, "{nonzero} non-zeros");
        let w = rng.vec(out_dim * in_dim, -0.5, 0.5);
        let mut buf = vec![0f32; SparseRows::scratch_len_with_codes(bins, out_dim, 128, code_dim)];
        let mut y_dense = vec![0f32; out_dim * n];
        let mut y_sparse = vec![0f32; out_dim * n];
        forward(
            Backend::Simd,
            &w,
            None,
            out_dim,
            in_dim,
            Activation::Identity,
            x,
            &mut y_dense,
            n,
        )
        .unwrap();
        sparse::forward(&w, out_dim, in_dim, x, &mut y_sparse, n, &blk, &mut buf).unwrap();
        close(&y_sparse, &y_dense, 1e-5, "forward");

        let dz = rng.vec(out_dim * n, -1.0, 1.0);
        let mut gw_dense = rng.vec(out_dim * in_dim, -1.0, 1.0);
        let mut gw_sparse = gw_dense.clone();
        weight_grad(
            Backend::Simd,
            &dz,
            x,
            out_dim,
            in_dim,
            n,
            &mut gw_dense,
            None,
        )
        .unwrap();
        sparse::weight_grad(&dz, x, out_dim, in_dim, n, &mut gw_sparse, &blk, &mut buf).unwrap();
        close(&gw_sparse, &gw_dense, 1e-5, "weight grad");

        let mut dx_dense = vec![0f32; in_dim * n];
        let mut dx_sparse = vec![7f32; in_dim * n];
        backward_input(
            Backend::Simd,
            &w,
            out_dim,
            in_dim,
            &dz,
            &mut dx_dense,
            n,
            false,
        )
        .unwrap();
        sparse::backward_input(
            &w,
            out_dim,
            in_dim,
            in_dim,
            &dz,
            &mut dx_sparse,
            n,
            &blk,
            &mut buf,
        )
        .unwrap();
        let (b0, b1) = (before * n, (before + 3 * bins) * n);
        close(&dx_sparse[..b0], &dx_dense[..b0], 1e-5, "dx before");
        close(&dx_sparse[b1..], &dx_dense[b1..], 1e-5, "dx after");
        let mut du_dense = vec![0f32; 3 * n];
        let mut du_sparse = vec![0f32; 3 * n];
        ob.backward(&u, n, &dx_dense[b0..b1], &mut du_dense)
            .unwrap();
        ob.backward(&u, n, &dx_sparse[b0..b1], &mut du_sparse)
            .unwrap();
        assert!(du_dense.iter().any(|&v| v != 0.0));
        close(&du_sparse, &du_dense, 1e-5, "one-blob dL/du");
    }
    // A window start past the bins is an error, not a wrong row.
    let starts = [16u8, 0, 0];
    let blk = SparseRows {
        start: 0,
        bins: 16,
        window: 5,
        starts: &starts,
        codes: None,
    };
    let mut buf = vec![0f32; SparseRows::scratch_len(16, 4)];
    let (w, x) = (vec![0f32; 4 * 48], vec![0f32; 48]);
    let mut y = vec![0f32; 4];
    assert!(sparse::forward(&w, 4, 48, &x, &mut y, 1, &blk, &mut buf).is_err());
}
