//! Culling a reconstruction to the region the cameras observed.
//!
//! A point is *observed* when, for at least one camera, it lies in front of
//! the camera between `near` and `far`, projects inside the image and, when
//! that frame's depth map is given, is not behind the observed surface by more
//! than `tolerance` (`z <= depth + tolerance`; pixels without depth do not
//! count as observing). A face is kept when its three vertices are observed.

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

/// Culling settings.
#[derive(Clone, Copy, Debug)]
pub struct CullParams {
    /// Intrinsics shared by all views.
    pub intrinsics: Intrinsics,
    /// Nearest observed distance along the optical axis, metres.
    pub near: f32,
    /// Farthest observed distance, metres.
    pub far: f32,
    /// Allowed distance behind the observed depth, metres.
    pub tolerance: f32,
}

/// Whether `p` is observed by any of `views`.
#[must_use]
pub fn observed(p: Vec3, views: &[View<'_>], c: &CullParams) -> bool {
    let k = &c.intrinsics;
    views.iter().any(|v| {
        let q = v.pose.inverse().transform_point(p);
        if q.z < c.near || q.z > c.far {
            return false;
        }
        let Some((u, w)) = k.project(q) else {
            return false;
        };
        let (ui, vi) = (u.round(), w.round());
        if ui < 0.0 || vi < 0.0 || ui >= k.width as f32 || vi >= k.height as f32 {
            return false;
        }
        match v.depth {
            None => true,
            Some(d) => {
                let z = d[vi as usize * k.width as usize + ui as usize];
                z > 0.0 && q.z <= z + c.tolerance
            }
        }
    })
}

/// The faces of `mesh` whose three vertices are observed.
#[must_use]
pub fn cull_mesh(mesh: &Mesh, views: &[View<'_>], c: &CullParams) -> Mesh {
    let seen: Vec<bool> = mesh
        .vertices
        .iter()
        .map(|&p| observed(p, views, c))
        .collect();
    mesh.filter_faces(|f| f.iter().all(|&i| seen[i as usize]))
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

    #[test]
    fn frustum_range_and_depth_decide_visibility() {
        let k = Intrinsics::new(50.0, 50.0, 31.5, 23.5, 64, 48).unwrap();
        let depth = vec![2.0f32; 64 * 48];
        let c = CullParams {
            intrinsics: k,
            near: 0.1,
            far: 5.0,
            tolerance: 0.05,
        };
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
}
