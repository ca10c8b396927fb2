//! Camera rays and the gradient of a loss with respect to the camera pose.

use crate::camera::{Intrinsics, Pose};
use glam::Vec3;

/// World-frame origin and direction of the ray through pixel `(u, v)`.
///
/// The direction is *not* normalised: its camera-frame z component is 1, so a
/// sample at parameter `z` along it lies at depth `z`, directly comparable with a
/// depth image.
#[inline]
#[must_use]
pub fn camera_ray(k: &Intrinsics, pose: &Pose, u: f32, v: f32) -> (Vec3, Vec3) {
    (
        pose.translation,
        pose.transform_vector(k.ray_direction(u, v)),
    )
}

/// dL/d(xi) for a left perturbation `T <- exp(xi) T` at `xi = 0`, given world points
/// `p_i` (SoA, `3 x n`) and dL/dp_i (same layout): `[sum g_i, sum p_i x g_i]`
/// (translation part first, matching [`Pose::exp`]).
#[must_use]
pub fn pose_gradient_left(points: &[f32], grads: &[f32], n: usize) -> [f32; 6] {
    pose_gradient_about(points, grads, n, Vec3::ZERO)
}

/// dL/d(delta_t, omega) for the camera-centred update
/// `R <- exp(omega) R, t <- t + delta_t` (rotation about the camera centre `centre`,
/// which decouples rotation from translation): `[sum g_i, sum (p_i - centre) x g_i]`.
#[must_use]
pub fn pose_gradient_about(points: &[f32], grads: &[f32], n: usize, centre: Vec3) -> [f32; 6] {
    let mut out = [0.0f64; 6];
    let (Some(p), Some(g)) = (soa_rows(points, n), soa_rows(grads, n)) else {
        return [0.0; 6];
    };
    for t in pose_terms(p, g, centre) {
        // f64 accumulation: tens of thousands of small terms.
        for (o, t) in out.iter_mut().zip(t) {
            *o += t as f64;
        }
    }
    out.map(|v| v as f32)
}

/// The term of each sample in a pose gradient about `centre`,
/// `[g_i, (p_i - centre) x g_i]`, from the rows of SoA points and their
/// gradients (the one place it is computed; callers sum the terms).
#[inline]
pub(crate) fn pose_terms<'s>(
    points: [&'s [f32]; 3],
    grads: [&'s [f32]; 3],
    centre: Vec3,
) -> impl Iterator<Item = [f32; 6]> + 's {
    let ([px, py, pz], [gx, gy, gz]) = (points, grads);
    let rows = px.iter().zip(py).zip(pz).zip(gx.iter().zip(gy).zip(gz));
    rows.map(move |(((&x, &y), &z), ((&a, &b), &c))| {
        let p = Vec3::new(x, y, z) - centre;
        let g = Vec3::new(a, b, c);
        let c = p.cross(g);
        [g.x, g.y, g.z, c.x, c.y, c.z]
    })
}

/// The three rows `[0, n)`, `[n, 2n)`, `[2n, 3n)` of an SoA `3 x n` buffer;
/// `None` when it is shorter.
#[inline]
pub(crate) fn soa_rows(s: &[f32], n: usize) -> Option<[&[f32]; 3]> {
    let (a, rest) = s.split_at_checked(n)?;
    let (b, rest) = rest.split_at_checked(n)?;
    Some([a, b, rest.get(..n)?])
}

/// [`soa_rows`], mutable.
#[inline]
pub(crate) fn soa_rows_mut(s: &mut [f32], n: usize) -> Option<[&mut [f32]; 3]> {
    let (a, rest) = s.split_at_mut_checked(n)?;
    let (b, rest) = rest.split_at_mut_checked(n)?;
    Some([a, b, rest.get_mut(..n)?])
}
