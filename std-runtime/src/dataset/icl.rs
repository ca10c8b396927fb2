//! ICL-NUIM in the slambook2 layout: `color/N.png`, `depth/N.png` (u16 / 5000),
//! `pose.txt` (optional; `tx ty tz qx qy qz qw` per line, camera-to-world), frames
//! numbered from 1. Intrinsics fx 481.2, fy -480.0, cx 319.5, cy 239.5.
//!
//! **Conversion.** ICL-NUIM's negative `fy` means its camera y axis points up
//! (image rows grow downwards while y grows upwards). With its rotations
//! proper, camera and world frames are both mirrored relative to ours, so we
//! flip both (flipping only the camera would leave an improper rotation):
//! `F = diag(1, -1, 1)`, `p_cv = F p_icl` for the camera and `G = F` for the
//! world, so the delivered pose is `R = G R_icl F`, `t = G t_icl` (a proper
//! rotation again) with `fy = +480`. Depth is along the optical axis and is
//! unchanged. Timestamps: frame `N` at `N / 30` s.

use super::{
    make_intrinsics, numbered_files, Format, FrameSource, LoadOptions, Sequence, NOMINAL_FPS,
};
use crate::dataset::trajectory::content_lines;
use crate::error::{Error, Result};
use glam::{Mat3, Quat, Vec3};
use qqslam_core::camera::Pose;
use std::path::Path;

/// ICL-NUIM intrinsics `(fx, fy, cx, cy)` as published (negative fy).
pub const ICL_INTRINSICS: (f64, f64, f64, f64) = (481.2, -480.0, 319.5, 239.5);

/// Converts an ICL-NUIM pose (negative-fy camera) into the OpenCV convention.
#[must_use]
pub fn icl_to_opencv(r: Mat3, t: Vec3) -> Pose {
    let f = Mat3::from_diagonal(Vec3::new(1.0, -1.0, 1.0));
    Pose {
        rotation: f * r * f,
        translation: f * t,
    }
}

/// The poses of `pose.txt`, converted; errors name the file and line.
fn read_poses(pose_path: &Path) -> Result<Vec<Pose>> {
    parse_poses(&crate::io::read_text(pose_path)?, pose_path)
}

/// The poses of the text of the `pose.txt` at `pose_path`, converted; errors
/// name that file and the line.
pub fn parse_poses(text: &str, pose_path: &Path) -> Result<Vec<Pose>> {
    let mut poses = Vec::new();
    for (line_no, line) in content_lines(text) {
        let v: Vec<f32> = line
            .split_whitespace()
            .map(|s| {
                s.parse()
                    .map_err(|_| Error::parse(pose_path, line_no, format!("`{s}` is not a number")))
            })
            .collect::<Result<_>>()?;
        if v.len() != 7 {
            return Err(Error::parse(
                pose_path,
                line_no,
                format!("expected `tx ty tz qx qy qz qw`, found {} numbers", v.len()),
            ));
        }
        if v.iter().any(|x| !x.is_finite()) {
            return Err(Error::parse(pose_path, line_no, "non-finite value"));
        }
        let q = Quat::from_xyzw(v[3], v[4], v[5], v[6]);
        if q.length() < 1e-6 {
            return Err(Error::parse(pose_path, line_no, "zero quaternion"));
        }
        // Divided by the largest component first: beyond about 1e19 the
        // squares overflow and `normalize` would give a zero quaternion.
        let largest = glam::Vec4::from(q).abs().max_element();
        poses.push(icl_to_opencv(
            Mat3::from_quat((q / largest).normalize()),
            Vec3::new(v[0], v[1], v[2]),
        ));
    }
    Ok(poses)
}

/// Opens an ICL-NUIM sequence in the slambook2 layout.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let colors = numbered_files(&root.join("color"), "", ".png")?;
    let pose_path = root.join("pose.txt");
    let poses = if pose_path.exists() {
        let poses = read_poses(&pose_path)?;
        if poses.len() < colors.len() {
            return Err(Error::parse(
                &pose_path,
                poses.len().max(1),
                format!(
                    "truncated: {} poses for {} frames",
                    poses.len(),
                    colors.len()
                ),
            ));
        }
        Some(poses)
    } else {
        None
    };
    let sources = colors
        .iter()
        .enumerate()
        .map(|(i, (n, rgb))| FrameSource {
            rgb: rgb.clone(),
            depth: root.join(format!("depth/{n}.png")),
            timestamp: *n as f64 / NOMINAL_FPS,
            gt_pose: poses.as_ref().map(|p| p[i]),
        })
        .collect::<Vec<_>>();
    let (w, h) = match sources.first() {
        Some(s) => super::image_size(&s.depth)?,
        None => (640, 480),
    };
    let (fx, fy, cx, cy) = ICL_INTRINSICS;
    let k = make_intrinsics(root, fx, -fy, cx, cy, w, h)?;
    Sequence::new(Format::Icl, root, k, sources, 5000.0, vec![], false, o)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by the `dataset_text` fuzz target: a component too large to
    /// square (in f32) made the rotation all zeros.
    #[test]
    fn huge_quaternion_components_normalise() {
        let poses = parse_poses("0 0 0 0 0 3e30 3e30\n", Path::new("pose.txt")).unwrap();
        let r = poses[0].rotation;
        assert!((r.determinant() - 1.0).abs() < 1e-5, "{r:?}");
    }
}
