//! Pinhole intrinsics, camera-to-world poses and borrowed RGB-D image views.
//!
//! **Convention (one, everywhere in qqslam):** OpenCV camera axes — x right,
//! y down, z forward (the camera looks along +z); pixel `(u, v)` has its centre at
//! integer coordinates, `u` the column and `v` the row; poses are
//! *camera-to-world* rigid transforms, `p_world = R p_cam + t`. Dataset loaders
//! convert into this convention; nothing else does.

use crate::error::ShapeError;
use crate::math;
use core::fmt;
use glam::{Mat3, Mat4, Quat, Vec3};

/// Why intrinsics or images were rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CameraError {
    /// A focal length is zero, negative or not finite, or a principal point is not finite.
    BadIntrinsics,
    /// Width or height is zero.
    EmptyImage,
    /// A pixel buffer does not match the stated size.
    Shape(ShapeError),
    /// A pose matrix is not finite or not a rotation after orthonormalisation.
    BadPose,
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::BadIntrinsics => {
                f.write_str("intrinsics must be finite with positive focal lengths")
            }
            Self::EmptyImage => f.write_str("image has zero width or height"),
            Self::Shape(e) => write!(f, "image buffer: {e}"),
            Self::BadPose => f.write_str("pose is not a finite rigid transform"),
        }
    }
}

impl core::error::Error for CameraError {}

/// Pinhole intrinsics of an image of `width` x `height` pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Intrinsics {
    /// Focal length along x, in pixels.
    pub fx: f32,
    /// Focal length along y, in pixels.
    pub fy: f32,
    /// Principal point x, in pixels.
    pub cx: f32,
    /// Principal point y, in pixels.
    pub cy: f32,
    /// Image width in pixels.
    pub width: u32,
    /// Image height in pixels.
    pub height: u32,
}

impl Intrinsics {
    /// Validated intrinsics.
    pub fn new(
        fx: f32,
        fy: f32,
        cx: f32,
        cy: f32,
        width: u32,
        height: u32,
    ) -> Result<Self, CameraError> {
        if !(fx.is_finite()
            && fy.is_finite()
            && fx > 0.0
            && fy > 0.0
            && cx.is_finite()
            && cy.is_finite())
        {
            return Err(CameraError::BadIntrinsics);
        }
        if width == 0 || height == 0 {
            return Err(CameraError::EmptyImage);
        }
        Ok(Self {
            fx,
            fy,
            cx,
            cy,
            width,
            height,
        })
    }

    /// Number of pixels.
    #[inline]
    #[must_use]
    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// Camera-frame direction through pixel `(u, v)` with z = 1 (not normalised).
    #[inline]
    #[must_use]
    pub fn ray_direction(&self, u: f32, v: f32) -> Vec3 {
        Vec3::new((u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0)
    }

    /// Camera-frame point seen at pixel `(u, v)` with depth `z` (along the optical axis).
    #[inline]
    #[must_use]
    pub fn unproject(&self, u: f32, v: f32, z: f32) -> Vec3 {
        self.ray_direction(u, v) * z
    }

    /// Pixel coordinates of a camera-frame point, or `None` if it is behind the camera.
    #[inline]
    #[must_use]
    pub fn project(&self, p: Vec3) -> Option<(f32, f32)> {
        if p.z <= 0.0 {
            return None;
        }
        Some((self.fx * p.x / p.z + self.cx, self.fy * p.y / p.z + self.cy))
    }

    /// Intrinsics of the same camera after downscaling the image by an integer `factor`
    /// (pixel centres stay consistent with the integer-centre convention).
    #[must_use]
    pub fn downscaled(&self, factor: u32) -> Self {
        let f = factor.max(1) as f32;
        Self {
            fx: self.fx / f,
            fy: self.fy / f,
            cx: (self.cx + 0.5) / f - 0.5,
            cy: (self.cy + 0.5) / f - 0.5,
            width: (self.width / factor.max(1)).max(1),
            height: (self.height / factor.max(1)).max(1),
        }
    }

    /// Intrinsics after cropping `border` pixels from every side.
    #[must_use]
    pub fn cropped(&self, border: u32) -> Self {
        let b = border as f32;
        Self {
            cx: self.cx - b,
            cy: self.cy - b,
            width: self.width.saturating_sub(2 * border).max(1),
            height: self.height.saturating_sub(2 * border).max(1),
            ..*self
        }
    }
}

/// A rigid camera-to-world transform `p_world = rotation * p_cam + translation`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Rotation part (orthonormal, det +1).
    pub rotation: Mat3,
    /// Translation part (camera centre in world coordinates), metres.
    pub translation: Vec3,
}

impl Default for Pose {
    fn default() -> Self {
        Self::IDENTITY
    }
}

impl Pose {
    /// The identity transform.
    pub const IDENTITY: Self = Self {
        rotation: Mat3::IDENTITY,
        translation: Vec3::ZERO,
    };

    /// A pose from a unit quaternion and a translation.
    #[inline]
    #[must_use]
    pub fn from_quat_translation(q: Quat, t: Vec3) -> Self {
        Self {
            rotation: Mat3::from_quat(q.normalize()),
            translation: t,
        }
    }

    /// A pose from a 4x4 homogeneous matrix, re-orthonormalising its rotation
    /// (real trajectories such as 7-Scenes' are slightly non-orthonormal).
    pub fn from_mat4(m: Mat4) -> Result<Self, CameraError> {
        if !m.is_finite() {
            return Err(CameraError::BadPose);
        }
        let r = Mat3::from_mat4(m);
        let rotation = orthonormalize(r).ok_or(CameraError::BadPose)?;
        Ok(Self {
            rotation,
            translation: m.w_axis.truncate(),
        })
    }

    /// The 4x4 homogeneous matrix.
    #[inline]
    #[must_use]
    pub fn to_mat4(&self) -> Mat4 {
        Mat4::from_cols(
            self.rotation.x_axis.extend(0.0),
            self.rotation.y_axis.extend(0.0),
            self.rotation.z_axis.extend(0.0),
            self.translation.extend(1.0),
        )
    }

    /// The rotation as a unit quaternion.
    #[inline]
    #[must_use]
    pub fn quat(&self) -> Quat {
        Quat::from_mat3(&self.rotation).normalize()
    }

    /// `self * other` (apply `other` first).
    #[inline]
    #[must_use]
    pub fn compose(&self, other: &Self) -> Self {
        Self {
            rotation: self.rotation * other.rotation,
            translation: self.rotation * other.translation + self.translation,
        }
    }

    /// The inverse transform.
    #[inline]
    #[must_use]
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        Self {
            rotation: rt,
            translation: -(rt * self.translation),
        }
    }

    /// Transforms a point.
    #[inline]
    #[must_use]
    pub fn transform_point(&self, p: Vec3) -> Vec3 {
        self.rotation * p + self.translation
    }

    /// Transforms a direction (rotation only).
    #[inline]
    #[must_use]
    pub fn transform_vector(&self, v: Vec3) -> Vec3 {
        self.rotation * v
    }

    /// True when every entry is finite.
    #[inline]
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.rotation.is_finite() && self.translation.is_finite()
    }

    /// The SE(3) exponential of a tangent vector `[rho (3), omega (3)]`
    /// (translation part first), exact and NaN-free at zero.
    #[must_use]
    pub fn exp(xi: [f32; 6]) -> Self {
        let rho = Vec3::new(xi[0], xi[1], xi[2]);
        let w = Vec3::new(xi[3], xi[4], xi[5]);
        let theta2 = w.length_squared();
        let theta = math::sqrt(theta2);
        // Taylor expansions below a small angle keep the map smooth at identity.
        let (a, b, c) = if theta < 1e-4 {
            (
                1.0 - theta2 / 6.0,
                0.5 - theta2 / 24.0,
                1.0 / 6.0 - theta2 / 120.0,
            )
        } else {
            let s = math::sin(theta);
            let co = math::cos(theta);
            (
                s / theta,
                (1.0 - co) / theta2,
                (theta - s) / (theta2 * theta),
            )
        };
        let k = skew(w);
        let k2 = k * k;
        let rotation = Mat3::IDENTITY + k * a + k2 * b;
        let v = Mat3::IDENTITY + k * b + k2 * c;
        Self {
            rotation,
            translation: v * rho,
        }
    }

    /// Rotation angle (radians) of `self^-1 * other`: atan2 of the
    /// skew-symmetric part's norm (2 sin) and the trace minus one (2 cos),
    /// which keeps small angles precise (acos of the trace loses them in f32,
    /// resolving nothing below ~0.02 degrees).
    #[must_use]
    pub fn rotation_angle_to(&self, other: &Self) -> f32 {
        let r = self.rotation.transpose() * other.rotation;
        let skew = Vec3::new(
            r.y_axis.z - r.z_axis.y,
            r.z_axis.x - r.x_axis.z,
            r.x_axis.y - r.y_axis.x,
        );
        let cos2 = r.x_axis.x + r.y_axis.y + r.z_axis.z - 1.0;
        libm::atan2f(skew.length(), cos2)
    }
}

/// The skew-symmetric cross-product matrix `[w]x`.
#[inline]
#[must_use]
pub fn skew(w: Vec3) -> Mat3 {
    Mat3::from_cols(
        Vec3::new(0.0, w.z, -w.y),
        Vec3::new(-w.z, 0.0, w.x),
        Vec3::new(w.y, -w.x, 0.0),
    )
}

/// Nearest rotation to `r` by Gram-Schmidt on its columns, or `None` if degenerate
/// or a reflection.
fn orthonormalize(r: Mat3) -> Option<Mat3> {
    let x = r.x_axis.try_normalize()?;
    let y = (r.y_axis - x * x.dot(r.y_axis)).try_normalize()?;
    let z = x.cross(y);
    if z.dot(r.z_axis) <= 0.0 {
        return None;
    }
    Some(Mat3::from_cols(x, y, z))
}

/// A borrowed depth image: metres along the optical axis, row-major; `0` marks
/// an invalid pixel.
#[derive(Clone, Copy, Debug)]
pub struct DepthView<'a> {
    width: u32,
    height: u32,
    data: &'a [f32],
}

impl<'a> DepthView<'a> {
    /// Wraps `data` of exactly `width * height` depths.
    pub fn new(width: u32, height: u32, data: &'a [f32]) -> Result<Self, CameraError> {
        if width == 0 || height == 0 {
            return Err(CameraError::EmptyImage);
        }
        crate::error::check_len(data, width as usize * height as usize)
            .map_err(CameraError::Shape)?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    #[inline]
    #[must_use]
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    #[inline]
    #[must_use]
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The depths, row-major.
    #[inline]
    #[must_use]
    pub fn data(&self) -> &'a [f32] {
        self.data
    }

    /// Depth at column `u`, row `v`; `None` outside the image, for zero, negative or non-finite depth.
    #[inline]
    #[must_use]
    pub fn valid_at(&self, u: u32, v: u32) -> Option<f32> {
        if u >= self.width || v >= self.height {
            return None;
        }
        // In bounds (`new` checked the length), but `get` keeps it panic-free.
        let d = *self
            .data
            .get(v as usize * self.width as usize + u as usize)?;
        (d.is_finite() && d > 0.0).then_some(d)
    }
}

/// A borrowed colour image: RGB8 interleaved, row-major.
#[derive(Clone, Copy, Debug)]
pub struct RgbView<'a> {
    width: u32,
    height: u32,
    data: &'a [u8],
}

impl<'a> RgbView<'a> {
    /// Wraps `data` of exactly `3 * width * height` bytes.
    pub fn new(width: u32, height: u32, data: &'a [u8]) -> Result<Self, CameraError> {
        if width == 0 || height == 0 {
            return Err(CameraError::EmptyImage);
        }
        crate::error::check_len(data, 3 * width as usize * height as usize)
            .map_err(CameraError::Shape)?;
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Width in pixels.
    #[inline]
    #[must_use]
    pub fn width(&self) -> u32 {
        self.width
    }

    /// Height in pixels.
    #[inline]
    #[must_use]
    pub fn height(&self) -> u32 {
        self.height
    }

    /// The bytes, RGB interleaved, row-major.
    #[inline]
    #[must_use]
    pub fn data(&self) -> &'a [u8] {
        self.data
    }

    /// Colour at column `u`, row `v` as floats in [0, 1]; `None` outside the image.
    #[inline]
    #[must_use]
    pub fn at(&self, u: u32, v: u32) -> Option<[f32; 3]> {
        let s = 1.0 / 255.0;
        self.pixel(u, v)
            .map(|[r, g, b]| [r as f32 * s, g as f32 * s, b as f32 * s])
    }

    /// Colour bytes at column `u`, row `v`; `None` outside the image.
    #[inline]
    #[must_use]
    pub fn pixel(&self, u: u32, v: u32) -> Option<[u8; 3]> {
        if u >= self.width || v >= self.height {
            return None;
        }
        let i = 3 * (v as usize * self.width as usize + u as usize);
        // In bounds (`new` checked the length), but `get` keeps it panic-free.
        match self.data.get(i..i + 3) {
            Some(&[r, g, b]) => Some([r, g, b]),
            _ => None,
        }
    }
}

/// One RGB-D frame: colour and depth of the same size, registered.
#[derive(Clone, Copy, Debug)]
pub struct FrameView<'a> {
    /// Colour image.
    pub rgb: RgbView<'a>,
    /// Depth image, same size as `rgb`.
    pub depth: DepthView<'a>,
}

impl<'a> FrameView<'a> {
    /// Pairs colour and depth, checking that their sizes match.
    pub fn new(rgb: RgbView<'a>, depth: DepthView<'a>) -> Result<Self, CameraError> {
        if rgb.width() != depth.width() || rgb.height() != depth.height() {
            return Err(CameraError::Shape(ShapeError::Length {
                expected: rgb.width() as usize * rgb.height() as usize,
                got: depth.width() as usize * depth.height() as usize,
            }));
        }
        Ok(Self { rgb, depth })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotation_angle_is_precise_from_tiny_to_half_turn() {
        for angle in [1e-5f32, 1e-4, 1e-3, 0.5, 2.0, 3.1] {
            let r = Pose::exp([0.0, 0.0, 0.0, angle * 0.6, -angle * 0.8, 0.0]);
            let got = Pose::IDENTITY.rotation_angle_to(&r);
            assert!((got - angle).abs() <= 0.01 * angle, "{angle}: {got}");
        }
        assert_eq!(Pose::IDENTITY.rotation_angle_to(&Pose::IDENTITY), 0.0);
    }

    #[test]
    fn exp_is_finite_at_identity_and_inverse_roundtrips() {
        let p = Pose::exp([0.0; 6]);
        assert_eq!(p.rotation, Mat3::IDENTITY);
        let q = Pose::exp([0.1, -0.2, 0.3, 0.2, 0.1, -0.4]);
        let id = q.compose(&q.inverse());
        assert!((id.rotation - Mat3::IDENTITY).abs_diff_eq(Mat3::ZERO, 1e-5));
        assert!(id.translation.length() < 1e-5);
        assert!((q.rotation.determinant() - 1.0).abs() < 1e-5);
    }

    #[test]
    fn exp_matches_small_angle_branch_continuously() {
        let a = Pose::exp([0.1, 0.2, 0.3, 0.0, 0.0, 0.99999e-2]);
        let b = Pose::exp([0.1, 0.2, 0.3, 0.0, 0.0, 1.00001e-2]);
        assert!((a.translation - b.translation).length() < 1e-6);
    }

    #[test]
    fn project_unproject_roundtrip() {
        let k = Intrinsics::new(585.0, 585.0, 320.0, 240.0, 640, 480).unwrap();
        let p = k.unproject(100.0, 50.0, 2.0);
        let (u, v) = k.project(p).unwrap();
        assert!((u - 100.0).abs() < 1e-4 && (v - 50.0).abs() < 1e-4);
        assert!(Intrinsics::new(0.0, 1.0, 0.0, 0.0, 1, 1).is_err());
    }

    #[test]
    fn image_views_check_sizes() {
        let d = [1.0f32; 6];
        assert!(DepthView::new(3, 2, &d).is_ok());
        assert!(DepthView::new(3, 3, &d).is_err());
        let c = [0u8; 18];
        let rgb = RgbView::new(3, 2, &c).unwrap();
        let depth = DepthView::new(3, 2, &d).unwrap();
        assert!(FrameView::new(rgb, depth).is_ok());
        let depth2 = DepthView::new(2, 3, &d).unwrap();
        assert!(FrameView::new(rgb, depth2).is_err());
    }
}
