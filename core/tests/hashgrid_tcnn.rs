//! The hash grid against an independent restatement of tiny-cuda-nn's formulas
//! (grid.h: `grid_scale`, `grid_resolution`, `grid_index`, `coherent_prime_hash`,
//! `pos_fract`, the offset table), written here from the formulas with std
//! arithmetic rather than by calling the crate's level geometry.

use qqslam_core::encoding::{HashGrid, HashGridConfig};
use qqslam_core::rng::SplitMix64;
use qqslam_core::Arena;

struct RefLevel {
    scale: f32,
    res: u32,
    offset: u32,
    size: u32,
    hashed: bool,
}

/// tiny-cuda-nn's level table: `exp2f(l * log2f(b)) * base - 1` in f32.
fn ref_levels(levels: u32, log2_t: u32, base: u32, per_level_scale: f32) -> Vec<RefLevel> {
    let log2_b = per_level_scale.log2();
    let mut out = Vec::new();
    let mut offset = 0u32;
    for l in 0..levels {
        let scale = (l as f32 * log2_b).exp2() * base as f32 - 1.0;
        let res = scale.ceil() as u32 + 1;
        let max_params = 1u32 << log2_t;
        // params_in_level = min(next_multiple(res^3, 8), max_params), in u64 to avoid overflow.
        let cube = (res as u64).pow(3);
        let size = (cube.div_ceil(8) * 8).min(max_params as u64) as u32;
        // grid_index's stride loop: hashed iff hashmap_size < stride (= res^3).
        let mut stride = 1u64;
        for _ in 0..3 {
            if stride > size as u64 {
                break;
            }
            stride *= res as u64;
        }
        out.push(RefLevel {
            scale,
            res,
            offset,
            size,
            hashed: (size as u64) < stride,
        });
        offset += size;
    }
    out
}

fn ref_corners(lv: &RefLevel, x: [f32; 3]) -> ([u32; 8], [f32; 8]) {
    let mut grid = [0u32; 3];
    let mut frac = [0f32; 3];
    for d in 0..3 {
        let pos = x[d].mul_add(lv.scale, 0.5);
        let t = pos.floor();
        grid[d] = t as i32 as u32;
        frac[d] = pos - t;
    }
    let mut idx = [0u32; 8];
    let mut w = [0f32; 8];
    for c in 0..8 {
        let mut weight = 1.0f32;
        let mut local = [0u32; 3];
        for d in 0..3 {
            if c & (1 << d) == 0 {
                weight *= 1.0 - frac[d];
                local[d] = grid[d];
            } else {
                weight *= frac[d];
                local[d] = grid[d].wrapping_add(1);
            }
        }
        let index = if lv.hashed {
            let p = [1u32, 2_654_435_761, 805_459_861];
            (local[0].wrapping_mul(p[0]))
                ^ (local[1].wrapping_mul(p[1]))
                ^ (local[2].wrapping_mul(p[2]))
        } else {
            // uint32 arithmetic, wrapping like CUDA's.
            local[0]
                .wrapping_add(local[1].wrapping_mul(lv.res))
                .wrapping_add(local[2].wrapping_mul(lv.res * lv.res))
        };
        idx[c] = index % lv.size;
        w[c] = weight;
    }
    (idx, w)
}

fn check_config(cfg: HashGridConfig, expect_switch: bool) {
    let rl = ref_levels(
        cfg.levels,
        cfg.log2_table_size,
        cfg.base_resolution,
        cfg.per_level_scale,
    );
    let plan = HashGrid::plan(&cfg);
    let mut buf = vec![0u8; plan.bytes()];
    let mut arena = Arena::new(&mut buf);
    let mut grid = HashGrid::new(cfg, &mut arena, 1).unwrap();
    // A table with larger entries than the 1e-4 init so that errors show.
    let mut rng = SplitMix64::new(99);
    for v in grid.table_mut() {
        *v = rng.uniform(-1.0, 1.0);
    }
    let total: u32 = rl.iter().map(|l| l.size).sum();
    assert_eq!(grid.table().len(), 2 * total as usize);
    // Level geometry.
    let mut switched = false;
    for (l, (a, b)) in grid.levels().iter().zip(&rl).enumerate() {
        assert_eq!(a.scale.to_bits(), b.scale.to_bits(), "scale of level {l}");
        assert_eq!(
            (a.resolution, a.offset, a.size, a.dense),
            (b.res, b.offset, b.size, !b.hashed),
            "level {l}"
        );
        if l > 0 && !rl[l - 1].hashed && b.hashed {
            switched = true;
        }
    }
    assert_eq!(
        switched, expect_switch,
        "a level switching from dense to hashed"
    );
    // Chosen points: corners of the cube, the centre, near-boundary and random points.
    let mut pts: Vec<[f32; 3]> = vec![
        [0.0, 0.0, 0.0],
        [1.0, 1.0, 1.0],
        [0.5, 0.5, 0.5],
        [0.5, 0.25, 0.999],
        [0.123_456, 0.654_321, 0.999_9],
        [1e-7, 0.999_999, 0.333_333],
        // Outside the unit cube: negative cells wrap through (uint32_t)(int) as in tcnn.
        [-0.05, 1.1, 0.5],
        [-1.0, -0.3, 2.0],
    ];
    for _ in 0..61 {
        pts.push([rng.next_f32(), rng.next_f32(), rng.next_f32()]);
    }
    let n = pts.len();
    let mut u = vec![0f32; 3 * n];
    for (i, p) in pts.iter().enumerate() {
        for d in 0..3 {
            u[d * n + i] = p[d];
        }
    }
    let mut out = vec![0f32; grid.dim() * n];
    grid.forward(&u, n, &mut out).unwrap();
    for (l, lv) in rl.iter().enumerate() {
        let level = grid.levels()[l];
        for (i, p) in pts.iter().enumerate() {
            let (ri, rw) = ref_corners(lv, *p);
            let (ci, cw) = level.corners(*p);
            assert_eq!(ci, ri, "indices, level {l}, point {p:?}");
            for c in 0..8 {
                assert!(
                    (cw[c] - rw[c]).abs() <= 1e-6,
                    "weight {c}, level {l}, point {p:?}"
                );
            }
            for f in 0..2 {
                let want: f32 = (0..8)
                    .map(|c| rw[c] * grid.table()[2 * (lv.offset + ri[c]) as usize + f])
                    .sum();
                let got = out[(2 * l + f) * n + i];
                assert!(
                    (got - want).abs() <= 1e-5,
                    "feature {f} level {l} point {p:?}: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn default_grid_matches_tcnn_restatement() {
    // 16 levels, T = 2^16, base 16, finest 400 (the benchmark's grid): levels 0-4 dense.
    check_config(HashGridConfig::with_finest(16, 16, 16, 400.0), true);
}

#[test]
fn large_table_and_default_query_grid_match() {
    check_config(HashGridConfig::with_finest(16, 19, 16, 600.0), true);
    check_config(HashGridConfig::default(), true);
}

#[test]
fn all_dense_grid_matches() {
    check_config(HashGridConfig::with_finest(4, 16, 8, 24.0), false);
}
