//! TSDF fusion of synthetic plane and sphere depth maps against the analytic
//! signed distance, and exactness of re-fusion with a corrected pose.
#![allow(clippy::needless_range_loop)]

use glam::{Mat3, Vec3};
use qqslam_core::camera::{DepthView, Intrinsics, Pose};
use qqslam_core::encoding::SceneBound;
use qqslam_core::tsdf::{TsdfConfig, TsdfStorage, TsdfVolume};
use qqslam_core::Arena;

const RES: u32 = 64;
const W: u32 = 128;

fn intrinsics() -> Intrinsics {
    Intrinsics::new(110.0, 110.0, 63.5, 63.5, W, W).unwrap()
}

fn bound() -> SceneBound {
    SceneBound::new([0.0; 3], [2.0; 3])
}

fn volume(buf: &mut Vec<u8>, storage: TsdfStorage) -> TsdfVolume<'_> {
    let cfg = TsdfConfig {
        resolution: RES,
        truncation_voxels: 5.0,
        storage,
        empty_value: 1.0,
    };
    *buf = vec![0u8; TsdfVolume::plan(&cfg).bytes()];
    let mut arena = Arena::new(buf);
    TsdfVolume::new(cfg, bound(), &mut arena).unwrap()
}

/// A camera at `eye` looking at `target` (OpenCV axes: z forward, y down).
fn look_at(eye: Vec3, target: Vec3) -> Pose {
    let z = (target - eye).normalize();
    let up = if z.y.abs() > 0.9 {
        Vec3::X
    } else {
        Vec3::NEG_Y
    };
    let x = up.cross(z).normalize();
    let x = -x; // keep a right-handed frame with y pointing down
    let y = z.cross(x);
    assert!((Mat3::from_cols(x, y, z).determinant() - 1.0).abs() < 1e-4);
    Pose {
        rotation: Mat3::from_cols(x, y, z),
        translation: eye,
    }
}

/// Depth (along the optical axis) of the first hit of each pixel's ray with `sdf`
/// by sphere tracing; 0 where the ray misses.
fn render(pose: &Pose, k: &Intrinsics, sdf: &dyn Fn(Vec3) -> f32) -> Vec<f32> {
    let mut depth = vec![0f32; (k.width * k.height) as usize];
    for v in 0..k.height {
        for u in 0..k.width {
            let dir_c = k.ray_direction(u as f32, v as f32);
            let dir = pose.transform_vector(dir_c).normalize();
            let mut t = 0.0f32;
            for _ in 0..200 {
                let d = sdf(pose.translation + dir * t);
                if d.abs() < 1e-6 {
                    let p_c = pose.inverse().transform_point(pose.translation + dir * t);
                    depth[(v * k.width + u) as usize] = p_c.z;
                    break;
                }
                t += d;
                if t > 6.0 {
                    break;
                }
            }
        }
    }
    depth
}

fn sphere(p: Vec3) -> f32 {
    (p - Vec3::new(1.0, 1.0, 1.1)).length() - 0.45
}

fn plane(p: Vec3) -> f32 {
    // Slanted plane through (1, 1, 1.2) with normal towards the camera side.
    let n = Vec3::new(0.2, -0.1, -1.0).normalize();
    (p - Vec3::new(1.0, 1.0, 1.2)).dot(n)
}

/// Checks fused values against `sdf` at vertices seen from `pose` near the
/// surface whose surface normal faces the camera (projective and Euclidean
/// distances agree there up to a cosine). Returns the vertices checked.
fn check_against_analytic(vol: &TsdfVolume, pose: &Pose, sdf: &dyn Fn(Vec3) -> f32) -> usize {
    let k = intrinsics();
    let voxel = vol.voxel_size()[0];
    let trunc = vol.truncation();
    let inv = pose.inverse();
    let mut checked = 0;
    for kz in 0..RES {
        for jy in 0..RES {
            for ix in 0..RES {
                let p = vol.vertex_position(ix, jy, kz);
                let sd = sdf(p);
                if sd.abs() > 1.5 * voxel {
                    continue;
                }
                let Some((u, v)) = k.project(inv.transform_point(p)) else {
                    continue;
                };
                if !(2.0..W as f32 - 3.0).contains(&u) || !(2.0..W as f32 - 3.0).contains(&v) {
                    continue;
                }
                // Normal by central differences; require it to face the camera.
                let e = 1e-3;
                let n = Vec3::new(
                    sdf(p + Vec3::X * e) - sdf(p - Vec3::X * e),
                    sdf(p + Vec3::Y * e) - sdf(p - Vec3::Y * e),
                    sdf(p + Vec3::Z * e) - sdf(p - Vec3::Z * e),
                )
                .normalize();
                let view = (pose.translation - p).normalize();
                if n.dot(view) < 0.8 {
                    continue;
                }
                let (t, count) = vol.vertex(ix, jy, kz).unwrap();
                assert!(
                    count > 0,
                    "vertex ({ix},{jy},{kz}) near the surface was not fused"
                );
                let err = (t * trunc - sd).abs();
                assert!(
                    err <= voxel,
                    "vertex ({ix},{jy},{kz}): tsdf {} m vs sdf {sd} m",
                    t * trunc
                );
                checked += 1;
            }
        }
    }
    checked
}

#[test]
fn fused_plane_and_sphere_match_analytic_sdf_within_a_voxel() {
    let k = intrinsics();
    for (name, sdf) in [
        ("plane", &plane as &dyn Fn(Vec3) -> f32),
        ("sphere", &sphere),
    ] {
        for storage in [TsdfStorage::Fixed, TsdfStorage::F32] {
            let mut buf = Vec::new();
            let mut vol = volume(&mut buf, storage);
            let pose = look_at(Vec3::new(1.1, 0.9, -0.4), Vec3::new(1.0, 1.0, 1.1));
            let depth = render(&pose, &k, sdf);
            assert!(
                depth.iter().filter(|&&d| d > 0.0).count() > 1000,
                "{name} is visible"
            );
            let dv = DepthView::new(W, W, &depth).unwrap();
            let stats = vol.fuse(&dv, &k, &pose).unwrap();
            assert!(stats.updated > 1000);
            let checked = check_against_analytic(&vol, &pose, sdf);
            assert!(checked > 100, "{name}: only {checked} vertices checked");
            // Free space in front of the surface is +1, far behind stays unobserved.
            let (t_free, c_free) = vol.vertex(RES / 2, RES / 2, 2).unwrap();
            assert_eq!(c_free, 1);
            assert!((t_free - 1.0).abs() < 1e-6, "{name}: free space {t_free}");
        }
    }
}

fn volumes_equal_exactly(a: &TsdfVolume, b: &TsdfVolume) -> bool {
    for kz in 0..RES {
        for jy in 0..RES {
            for ix in 0..RES {
                let (va, ca) = a.vertex(ix, jy, kz).unwrap();
                let (vb, cb) = b.vertex(ix, jy, kz).unwrap();
                if va.to_bits() != vb.to_bits() || ca != cb {
                    return false;
                }
            }
        }
    }
    true
}

fn max_difference(a: &TsdfVolume, b: &TsdfVolume) -> (f32, bool) {
    let mut m = 0f32;
    let mut counts_equal = true;
    for kz in 0..RES {
        for jy in 0..RES {
            for ix in 0..RES {
                let (va, ca) = a.vertex(ix, jy, kz).unwrap();
                let (vb, cb) = b.vertex(ix, jy, kz).unwrap();
                m = m.max((va - vb).abs());
                counts_equal &= ca == cb;
            }
        }
    }
    (m, counts_equal)
}

#[test]
fn refusion_with_corrected_pose_equals_fusion_from_scratch() {
    let k = intrinsics();
    let true_a = look_at(Vec3::new(1.1, 0.9, -0.4), Vec3::new(1.0, 1.0, 1.1));
    let true_b = look_at(Vec3::new(-0.2, 1.2, 0.5), Vec3::new(1.0, 1.0, 1.1));
    let depth_a = render(&true_a, &k, &sphere);
    let depth_b = render(&true_b, &k, &sphere);
    let da = DepthView::new(W, W, &depth_a).unwrap();
    let db = DepthView::new(W, W, &depth_b).unwrap();
    // The coarse pose of frame A is off by 4 cm and 2 degrees.
    let coarse_a = true_a.compose(&Pose::exp([0.03, -0.02, 0.0173, 0.02, -0.025, 0.01]));
    for storage in [TsdfStorage::Fixed, TsdfStorage::F32] {
        let (mut b1, mut b2, mut b3) = (Vec::new(), Vec::new(), Vec::new());
        let mut refused = volume(&mut b1, storage);
        refused.fuse(&da, &k, &coarse_a).unwrap();
        refused.fuse(&db, &k, &true_b).unwrap();
        let mut scratch = volume(&mut b2, storage);
        scratch.fuse(&da, &k, &true_a).unwrap();
        scratch.fuse(&db, &k, &true_b).unwrap();
        let mut wrong = volume(&mut b3, storage);
        wrong.fuse(&da, &k, &coarse_a).unwrap();
        wrong.fuse(&db, &k, &true_b).unwrap();
        assert!(
            !volumes_equal_exactly(&wrong, &scratch),
            "the coarse pose makes a difference"
        );
        let stats = refused.refuse(&da, &k, &coarse_a, &true_a).unwrap();
        assert_eq!(stats.saturated, 0);
        match storage {
            TsdfStorage::Fixed => assert!(
                volumes_equal_exactly(&refused, &scratch),
                "fixed-point re-fusion is bit-exact"
            ),
            TsdfStorage::F32 => {
                let (m, counts) = max_difference(&refused, &scratch);
                assert!(counts, "counts are exact");
                assert!(m < 1e-5, "f32 re-fusion differs by {m}");
            }
        }
        // Unfusing everything returns to the empty volume.
        refused.unfuse(&da, &k, &true_a).unwrap();
        refused.unfuse(&db, &k, &true_b).unwrap();
        let mut b4 = Vec::new();
        let empty = volume(&mut b4, storage);
        if storage == TsdfStorage::Fixed {
            assert!(volumes_equal_exactly(&refused, &empty));
        } else {
            assert!(max_difference(&refused, &empty).1);
        }
    }
}

/// Garbage in (NaN/inf depths, degenerate intrinsics built without `new`,
/// far-away poses, bad lookups) gives errors or no-ops, never a panic.
#[test]
fn pathological_inputs_do_not_panic() {
    let mut buf = Vec::new();
    let mut vol = volume(&mut buf, TsdfStorage::Fixed);
    let k = intrinsics();
    let mut depth = vec![1.0f32; (W * W) as usize];
    for (i, d) in depth.iter_mut().enumerate() {
        *d = match i % 5 {
            0 => f32::NAN,
            1 => f32::INFINITY,
            2 => -1.0,
            3 => 1e30,
            _ => 0.7,
        };
    }
    let dv = DepthView::new(W, W, &depth).unwrap();
    let pose = look_at(Vec3::new(1.0, 1.0, -0.5), Vec3::new(1.0, 1.0, 1.0));
    vol.fuse(&dv, &k, &pose).unwrap();
    for bad_k in [
        Intrinsics { fx: f32::NAN, ..k },
        Intrinsics {
            fx: 0.0,
            fy: 0.0,
            ..k
        },
        Intrinsics { cx: 1e30, ..k },
    ] {
        vol.fuse(&dv, &bad_k, &pose).unwrap();
    }
    let far = Pose {
        translation: Vec3::splat(1e30),
        ..pose
    };
    vol.fuse(&dv, &k, &far).unwrap();
    let nan_pose = Pose {
        translation: Vec3::NAN,
        ..pose
    };
    assert!(vol.fuse(&dv, &k, &nan_pose).is_err());
    let small = Intrinsics {
        width: 4,
        height: 4,
        ..k
    };
    assert!(vol.fuse(&dv, &small, &pose).is_err());
    // Unfusing a frame that was never fused is counted, not applied.
    let mut buf2 = Vec::new();
    let mut empty = volume(&mut buf2, TsdfStorage::Fixed);
    let stats = empty.unfuse(&dv, &k, &pose).unwrap();
    assert!(stats.saturated > 0 && stats.updated == 0);
    let u = [f32::NAN, f32::INFINITY, -1e30, 0.5, 2.0, 0.5];
    let mut t = [0f32; 2];
    let mut g = [0f32; 6];
    vol.lookup(&u, 2, true, &mut t, Some(&mut g)).unwrap();
    assert!(t.iter().all(|x| x.is_finite()));
}

#[test]
fn observed_marks_what_the_camera_saw_and_nothing_behind_it() {
    let mut buf = Vec::new();
    let mut vol = volume(&mut buf, TsdfStorage::Fixed);
    let k = intrinsics();
    let pose = look_at(Vec3::new(1.0, 1.0, -0.2), Vec3::new(1.0, 1.0, 1.1));
    let centre = Vec3::new(1.0, 1.0, 1.1);
    let front = centre - Vec3::Z * 0.45;
    let back = centre + Vec3::Z * 0.45;
    assert!(!vol.observed(front), "nothing is observed before fusion");
    let depth = render(&pose, &k, &sphere);
    let dv = DepthView::new(W, W, &depth).unwrap();
    vol.fuse(&dv, &k, &pose).unwrap();
    // The visible cap and the free space in front of it were seen.
    assert!(vol.observed(front));
    assert!(vol.observed(front - Vec3::Z * 0.3));
    // Occluded: the far side of the sphere, more than a truncation behind the cap.
    assert!(!vol.observed(back));
    // Outside the frustum (behind the camera) and outside the bound.
    assert!(!vol.observed(Vec3::new(1.0, 1.0, -0.25)));
    assert!(!vol.observed(Vec3::new(1.0, 1.0, 2.5)));
    assert!(!vol.observed(Vec3::splat(f32::NAN)));
    // The f32 storage agrees.
    let mut buf32 = Vec::new();
    let mut vol32 = volume(&mut buf32, TsdfStorage::F32);
    vol32.fuse(&dv, &k, &pose).unwrap();
    assert!(vol32.observed(front) && !vol32.observed(back));
}

/// A fusion pass split into slabs ([`TsdfVolume::integrate_in_parts`]) gives
/// the volume and statistics of the whole pass, bit for bit, whatever the
/// number of parts, the order they run in, threads running them at once, or a
/// runner that leaves some unrun; re-fusion in parts too.
#[test]
fn fusion_in_parts_equals_one_pass() {
    use qqslam_core::tsdf::{run_in_turn, FusePart, MAX_FUSE_PARTS};
    let k = intrinsics();
    let pose_a = look_at(Vec3::new(1.1, 0.9, -0.4), Vec3::new(1.0, 1.0, 1.1));
    let pose_b = look_at(Vec3::new(-0.2, 1.2, 0.5), Vec3::new(1.0, 1.0, 1.1));
    let depth_a = render(&pose_a, &k, &sphere);
    let depth_b = render(&pose_b, &k, &plane);
    let da = DepthView::new(W, W, &depth_a).unwrap();
    let db = DepthView::new(W, W, &depth_b).unwrap();
    let moved = pose_a.compose(&Pose::exp([0.03, -0.02, 0.0173, 0.02, -0.025, 0.01]));
    let backwards = |parts: &mut [FusePart<'_>]| {
        for p in parts.iter_mut().rev() {
            p.run();
        }
    };
    let threaded = |parts: &mut [FusePart<'_>]| {
        std::thread::scope(|s| {
            for p in parts.iter_mut() {
                s.spawn(move || p.run());
            }
        });
    };
    let every_other = |parts: &mut [FusePart<'_>]| {
        for p in parts.iter_mut().step_by(2) {
            p.run();
        }
    };
    type Runner<'r> = &'r dyn Fn(&mut [FusePart<'_>]);
    let runners: [(&str, Runner<'_>); 4] = [
        ("in turn", &run_in_turn),
        ("backwards", &backwards),
        ("threads", &threaded),
        ("every other", &every_other),
    ];
    for storage in [TsdfStorage::Fixed, TsdfStorage::F32] {
        let mut b0 = Vec::new();
        let mut whole = volume(&mut b0, storage);
        let s_a = whole.fuse(&da, &k, &moved).unwrap();
        let s_b = whole.fuse(&db, &k, &pose_b).unwrap();
        let s_r = whole.refuse(&da, &k, &moved, &pose_a).unwrap();
        assert!(s_a.updated > 0 && s_b.updated > 0 && s_r.updated > 0);
        for parts in [1, 2, 3, 7, MAX_FUSE_PARTS, 1000] {
            for (name, runner) in runners {
                let mut b1 = Vec::new();
                let mut split = volume(&mut b1, storage);
                let mut run = |p: &mut [FusePart<'_>]| runner(p);
                let a = split
                    .integrate_in_parts(&da, &k, &moved, false, parts, &mut run)
                    .unwrap();
                let b = split
                    .integrate_in_parts(&db, &k, &pose_b, false, parts, &mut run)
                    .unwrap();
                let r = split
                    .refuse_in_parts(&da, &k, &moved, &pose_a, parts, &mut run)
                    .unwrap();
                assert_eq!(
                    (a, b, r),
                    (s_a, s_b, s_r),
                    "{storage:?}, {parts} parts, {name}"
                );
                assert!(
                    volumes_equal_exactly(&split, &whole),
                    "{storage:?}, {parts} parts, {name}"
                );
            }
        }
        // The runner sees at most MAX_FUSE_PARTS parts, and more than one when asked.
        let mut b2 = Vec::new();
        let mut v = volume(&mut b2, storage);
        let mut seen = 0;
        v.integrate_in_parts(&da, &k, &pose_a, false, 4, &mut |p| seen = p.len())
            .unwrap();
        assert_eq!(seen, 4);
    }
}

/// The batch lookup (8 points at a time) against the one-point `sample`, bit
/// for bit, on a fused sphere: values, tanh and gradients, at random points,
/// at the bound's faces and vertices, outside it and at non-finite input, for
/// batch lengths that leave a ragged last block.
#[test]
fn batch_lookup_equals_single_samples_bit_for_bit() {
    for storage in [TsdfStorage::Fixed, TsdfStorage::F32] {
        let mut buf = Vec::new();
        let mut vol = volume(&mut buf, storage);
        let k = intrinsics();
        let pose = look_at(Vec3::new(1.0, 1.0, -0.2), Vec3::new(1.0, 1.0, 1.1));
        let depth = render(&pose, &k, &sphere);
        vol.fuse(&DepthView::new(W, W, &depth).unwrap(), &k, &pose)
            .unwrap();
        let mut pts: Vec<[f32; 3]> = Vec::new();
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..301 {
            let mut p = [0f32; 3];
            for x in &mut p {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                *x = (state >> 40) as f32 / (1u64 << 24) as f32 * 1.2 - 0.1;
            }
            pts.push(p);
        }
        let edge = [
            0.0,
            -0.0,
            1.0,
            1.0 - f32::EPSILON,
            0.5,
            f32::NAN,
            f32::INFINITY,
            -1e30,
        ];
        for &a in &edge {
            for &b in &[0.0, 1.0, 0.25, f32::NAN] {
                pts.push([a, b, 1.0 - b]);
                pts.push([b, a, 0.5]);
                pts.push([0.5, b, a]);
            }
        }
        // A vertex of the grid exactly, on every axis.
        let v = 17.0 / (RES - 1) as f32;
        pts.push([v, v, v]);
        for n in [pts.len(), 1, 7, 9, 16] {
            let mut u = vec![0f32; 3 * n];
            for (i, p) in pts.iter().take(n).enumerate() {
                for d in 0..3 {
                    u[d * n + i] = p[d];
                }
            }
            for tanh in [false, true] {
                let mut out = vec![0f32; n];
                let mut grad = vec![0f32; 3 * n];
                vol.lookup(&u, n, tanh, &mut out, Some(&mut grad)).unwrap();
                for (i, p) in pts.iter().take(n).enumerate() {
                    let (t, g) = vol.sample(*p);
                    let (t, g) = if tanh {
                        let th = wide::f32x8::splat(t).tanh().to_array()[0];
                        let s = 1.0 - th * th;
                        (th, g.map(|x| x * s))
                    } else {
                        (t, g)
                    };
                    let got = [out[i], grad[i], grad[n + i], grad[2 * n + i]];
                    let want = [t, g[0], g[1], g[2]];
                    assert_eq!(
                        got.map(f32::to_bits),
                        want.map(f32::to_bits),
                        "{storage:?} point {p:?} (tanh {tanh}, n {n}): {got:?} against {want:?}"
                    );
                }
            }
        }
    }
}
