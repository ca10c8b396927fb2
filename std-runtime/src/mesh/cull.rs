//! Culling a mesh (or points) to what the cameras observed.
//!
//! A camera *observes* a point when the point lies in front of it between
//! `near` and `far`, projects inside the image (nearest pixel) and, when the
//! camera's depth map is given, that pixel has a valid depth `D` (> 0) which
//! the point's camera depth `z` satisfies under the [`DepthRule`]:
//!
//! - [`DepthRule::NotOccluded`]: `z <= D + tolerance`, the point is not
//!   hidden behind the observed surface; free space in front of it counts as
//!   observed (the culling of `qqslam eval --cull --cull-depth`, as in
//!   Co-SLAM's evaluation).
//! - [`DepthRule::NearSurface`]: `|z - D| <= band`, the camera measured a
//!   surface at the point; free space does not count. This is what the mesh
//!   `qqslam run` / `reconstruct` deliver keeps: the network also puts
//!   surfaces where no ray ever went (behind walls, outside every frustum) and
//!   in free space it was never told about; only surfaces some camera
//!   measured are kept.
//!
//! A face is kept when its three vertices are observed by some camera (not
//! necessarily the same one).

use crate::mesh::Mesh;
use glam::Vec3;
use qqslam_core::camera::{Intrinsics, Pose};

/// One camera used for culling.
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    /// Camera-to-world pose.
    pub pose: Pose,
    /// Optional depth map (metres, 0 invalid) of the camera's image.
    pub depth: Option<&'a [f32]>,
}

/// How a view's depth map decides whether it observes a point.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DepthRule {
    /// Not behind the measured depth by more than `tolerance` metres.
    NotOccluded {
        /// Allowed distance behind the measured depth, metres.
        tolerance: f32,
    },
    /// Within `band` metres of the measured depth, on either side.
    NearSurface {
        /// Allowed distance from the measured depth, metres.
        band: f32,
    },
}

/// Culling settings.
#[derive(Clone, Copy, Debug)]
pub struct CullParams {
    /// Intrinsics shared by all views.
    pub intrinsics: Intrinsics,
    /// Nearest observed distance along the optical axis, metres.
    pub near: f32,
    /// Farthest observed distance, metres.
    pub far: f32,
    /// What a view's depth map requires (views without depth use the frustum only).
    pub rule: DepthRule,
}

/// Whether the camera with world-to-camera transform `inv` (and `depth`) observes `p`.
#[inline]
fn sees(inv: &Pose, depth: Option<&[f32]>, p: Vec3, c: &CullParams) -> bool {
    let k = &c.intrinsics;
    let q = inv.transform_point(p);
    // Also false for NaN.
    if !(q.z >= c.near && q.z <= c.far) {
        return false;
    }
    let Some((u, w)) = k.project(q) else {
        return false;
    };
    let (ui, vi) = (u.round(), w.round());
    if !(ui >= 0.0 && vi >= 0.0 && ui < k.width as f32 && vi < k.height as f32) {
        return false;
    }
    let Some(d) = depth else {
        return true;
    };
    let z = d
        .get(vi as usize * k.width as usize + ui as usize)
        .copied()
        .unwrap_or(0.0);
    if !(z > 0.0 && z.is_finite()) {
        return false;
    }
    match c.rule {
        DepthRule::NotOccluded { tolerance } => q.z <= z + tolerance,
        DepthRule::NearSurface { band } => (q.z - z).abs() <= band,
    }
}

/// Whether `p` is observed by any of `views`.
#[must_use]
pub fn observed(p: Vec3, views: &[View<'_>], c: &CullParams) -> bool {
    views.iter().any(|v| sees(&v.pose.inverse(), v.depth, p, c))
}

/// Sets `seen[i]` for every point `points[i]` that `view` observes.
pub fn mark_observed(points: &[Vec3], view: &View<'_>, c: &CullParams, seen: &mut [bool]) {
    let inv = view.pose.inverse();
    for (s, &p) in seen.iter_mut().zip(points) {
        if !*s && sees(&inv, view.depth, p, c) {
            *s = true;
        }
    }
}

/// Which of `points` any of `count` views observes, where `view(j)` produces
/// view `j`'s pose and depth map (e.g. read from disk): views are spread over
/// `threads` threads, each holding one depth map at a time. Stops at the first
/// error (the one of the lowest-numbered thread if several fail).
pub fn observed_streaming<E: Send>(
    points: &[Vec3],
    count: usize,
    view: impl Fn(usize) -> Result<(Pose, Option<Vec<f32>>), E> + Sync,
    c: &CullParams,
    threads: usize,
) -> Result<Vec<bool>, E> {
    let threads = threads.clamp(1, count.max(1));
    let parts: Vec<Result<Vec<bool>, E>> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let view = &view;
                s.spawn(move || -> Result<Vec<bool>, E> {
                    let mut seen = vec![false; points.len()];
                    for j in (t..count).step_by(threads) {
                        let (pose, depth) = view(j)?;
                        let v = View {
                            pose,
                            depth: depth.as_deref(),
                        };
                        mark_observed(points, &v, c, &mut seen);
                    }
                    Ok(seen)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().expect("culling threads do not panic"))
            .collect()
    });
    let mut out = vec![false; points.len()];
    for part in parts {
        for (o, s) in out.iter_mut().zip(part?) {
            *o |= s;
        }
    }
    Ok(out)
}

/// The faces of `mesh` whose three vertices are marked in `keep` (one flag per vertex).
#[must_use]
pub fn keep_faces(mesh: &Mesh, keep: &[bool]) -> Mesh {
    mesh.filter_faces(|f| f.iter().all(|&i| keep.get(i as usize) == Some(&true)))
}

/// The faces of `mesh` whose three vertices are observed.
#[must_use]
pub fn cull_mesh(mesh: &Mesh, views: &[View<'_>], c: &CullParams) -> Mesh {
    let mut seen = vec![false; mesh.vertices.len()];
    for v in views {
        mark_observed(&mesh.vertices, v, c, &mut seen);
    }
    keep_faces(mesh, &seen)
}

/// The points of `points` that are observed.
#[must_use]
pub fn cull_points(points: &[Vec3], views: &[View<'_>], c: &CullParams) -> Vec<Vec3> {
    points
        .iter()
        .copied()
        .filter(|&p| observed(p, views, c))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(rule: DepthRule) -> CullParams {
        CullParams {
            intrinsics: Intrinsics::new(50.0, 50.0, 31.5, 23.5, 64, 48).unwrap(),
            near: 0.1,
            far: 5.0,
            rule,
        }
    }

    #[test]
    fn frustum_range_and_depth_decide_visibility() {
        let depth = vec![2.0f32; 64 * 48];
        let c = params(DepthRule::NotOccluded { tolerance: 0.05 });
        let plain = [View {
            pose: Pose::IDENTITY,
            depth: None,
        }];
        let with_depth = [View {
            pose: Pose::IDENTITY,
            depth: Some(&depth),
        }];
        assert!(observed(Vec3::new(0.0, 0.0, 1.0), &plain, &c));
        assert!(!observed(Vec3::new(0.0, 0.0, -1.0), &plain, &c), "behind");
        assert!(
            !observed(Vec3::new(3.0, 0.0, 1.0), &plain, &c),
            "outside the image"
        );
        assert!(
            !observed(Vec3::new(0.0, 0.0, 6.0), &plain, &c),
            "beyond far"
        );
        assert!(observed(Vec3::new(0.0, 0.0, 2.04), &with_depth, &c));
        assert!(
            !observed(Vec3::new(0.0, 0.0, 3.0), &with_depth, &c),
            "occluded"
        );
        let moved = [View {
            pose: Pose {
                rotation: glam::Mat3::IDENTITY,
                translation: Vec3::new(0.0, 0.0, 2.0),
            },
            depth: None,
        }];
        assert!(
            !observed(Vec3::new(0.0, 0.0, 1.0), &moved, &c),
            "behind the moved camera"
        );
    }

    #[test]
    fn near_surface_rule_drops_free_space_and_holes() {
        let mut depth = vec![2.0f32; 64 * 48];
        // The optical axis meets the image at (31.5, 23.5), rounded to pixel
        // (32, 24): that pixel has no depth.
        depth[24 * 64 + 32] = 0.0;
        let view = [View {
            pose: Pose::IDENTITY,
            depth: Some(&depth),
        }];
        let c = params(DepthRule::NearSurface { band: 0.05 });
        let free = params(DepthRule::NotOccluded { tolerance: 0.05 });
        let p = |z: f32| Vec3::new(0.4, 0.0, z);
        assert!(observed(p(2.04), &view, &c) && observed(p(1.96), &view, &c));
        assert!(!observed(p(2.1), &view, &c), "behind the surface");
        assert!(!observed(p(1.0), &view, &c), "free space");
        assert!(observed(p(1.0), &view, &free), "free space, other rule");
        let hole = Vec3::new(0.0, 0.0, 2.0);
        assert!(!observed(hole, &view, &c) && !observed(hole, &view, &free));
        assert!(!observed(Vec3::new(0.4, 0.0, f32::NAN), &view, &c));
    }

    #[test]
    fn streaming_equals_the_views_at_once_and_faces_need_three_vertices() {
        let depth = vec![2.0f32; 64 * 48];
        let c = params(DepthRule::NearSurface { band: 0.05 });
        // Views side by side along x: each sees a different part of the wall z = 2.
        let poses: Vec<Pose> = (0..5)
            .map(|i| Pose {
                rotation: glam::Mat3::IDENTITY,
                translation: Vec3::new(i as f32 * 1.5, 0.0, 0.0),
            })
            .collect();
        let points: Vec<Vec3> = (0..200)
            .map(|i| Vec3::new(i as f32 * 0.05 - 2.0, 0.0, 2.0 + (i % 3) as f32 * 0.04))
            .collect();
        let views: Vec<View<'_>> = poses
            .iter()
            .map(|&pose| View {
                pose,
                depth: Some(&depth),
            })
            .collect();
        let at_once: Vec<bool> = points.iter().map(|&p| observed(p, &views, &c)).collect();
        for threads in [1, 2, 3, 8] {
            let streamed = observed_streaming(
                &points,
                poses.len(),
                |j| Ok::<_, ()>((poses[j], Some(depth.clone()))),
                &c,
                threads,
            )
            .unwrap();
            assert_eq!(streamed, at_once, "{threads} threads");
        }
        assert!(at_once.iter().any(|&s| s) && at_once.iter().any(|&s| !s));
        let failed = observed_streaming(
            &points,
            poses.len(),
            |j| if j == 3 { Err(j) } else { Ok((poses[j], None)) },
            &c,
            2,
        );
        assert_eq!(failed, Err(3));

        let mesh = Mesh {
            vertices: vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z],
            faces: vec![[0, 1, 2], [1, 2, 3]],
            colors: Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9], [10, 11, 12]]),
        };
        let kept = keep_faces(&mesh, &[false, true, true, true]);
        assert_eq!(kept.faces, vec![[0, 1, 2]]);
        assert_eq!(kept.vertices, vec![Vec3::X, Vec3::Y, Vec3::Z]);
        // Vertex colours (network or code ids) follow their vertices.
        assert_eq!(kept.colors, Some(vec![[4, 5, 6], [7, 8, 9], [10, 11, 12]]));
        assert!(keep_faces(&mesh, &[true; 2]).faces.is_empty(), "short mask");
    }
}
