//! Timestamped camera-to-world trajectories in f64, read from and written to the
//! TUM format (`t tx ty tz qx qy qz qw`) and the NICE-SLAM Replica `traj.txt`
//! format (16 row-major floats of the 4x4 camera-to-world matrix per line).

use crate::error::{Error, Result};
use crate::io::{write_atomic, Overwrite};
use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};
use qqslam_core::camera::Pose;

use std::path::Path;

/// One timestamped camera-to-world pose (f64).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StampedPose {
    /// Time, seconds.
    pub timestamp: f64,
    /// Camera centre in world coordinates, metres.
    pub translation: Vector3<f64>,
    /// Camera-to-world rotation.
    pub rotation: UnitQuaternion<f64>,
}

impl StampedPose {
    /// Converts to the core's f32 [`Pose`].
    #[must_use]
    pub fn to_pose(&self) -> Pose {
        let q = self.rotation;
        Pose::from_quat_translation(
            glam::Quat::from_xyzw(q.i as f32, q.j as f32, q.k as f32, q.w as f32),
            glam::Vec3::new(
                self.translation.x as f32,
                self.translation.y as f32,
                self.translation.z as f32,
            ),
        )
    }

    /// From the core's f32 [`Pose`] at `timestamp`.
    #[must_use]
    pub fn from_pose(timestamp: f64, pose: &Pose) -> Self {
        let r = pose.rotation;
        let m = Matrix3::new(
            r.x_axis.x as f64,
            r.y_axis.x as f64,
            r.z_axis.x as f64,
            r.x_axis.y as f64,
            r.y_axis.y as f64,
            r.z_axis.y as f64,
            r.x_axis.z as f64,
            r.y_axis.z as f64,
            r.z_axis.z as f64,
        );
        let t = pose.translation;
        // `Rotation3::from_matrix` iterates until it converges, which it never
        // does on a NaN (a diverged pose): such a rotation stays NaN, so that
        // it is refused downstream instead of becoming the identity, and the
        // iterations are bounded (a rotation converges in a few).
        let rotation = if m.iter().all(|x| x.is_finite()) {
            UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_eps(
                &m,
                f64::EPSILON,
                100,
                Rotation3::identity(),
            ))
        } else {
            UnitQuaternion::new_unchecked(nalgebra::Quaternion::new(
                f64::NAN,
                f64::NAN,
                f64::NAN,
                f64::NAN,
            ))
        };
        Self {
            timestamp,
            translation: Vector3::new(t.x as f64, t.y as f64, t.z as f64),
            rotation,
        }
    }

    /// The 4x4 homogeneous camera-to-world matrix.
    #[must_use]
    pub fn to_matrix(&self) -> Matrix4<f64> {
        let mut m = self.rotation.to_homogeneous();
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&self.translation);
        m
    }
}

/// A sequence of timestamped poses, in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Trajectory {
    /// The poses.
    pub poses: Vec<StampedPose>,
}

fn parse_floats(path: &Path, line_no: usize, line: &str, n: usize) -> Result<Vec<f64>> {
    let vals: Vec<&str> = line
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .collect();
    if vals.len() != n {
        return Err(Error::parse(
            path,
            line_no,
            format!(
                "expected {n} numbers, found {} (truncated or malformed line)",
                vals.len()
            ),
        ));
    }
    vals.iter()
        .map(|s| {
            s.parse::<f64>()
                .map_err(|_| Error::parse(path, line_no, format!("`{s}` is not a number")))
        })
        .collect()
}

/// Poses reach the core in f32, where a larger translation would be infinite.
pub(crate) fn check_f32_translation(path: &Path, line_no: usize, t: &[f64]) -> Result<()> {
    match t.iter().find(|x| x.abs() > f64::from(f32::MAX)) {
        Some(x) => Err(Error::parse(
            path,
            line_no,
            format!("translation `{x:e}` is beyond the range of a 32-bit float"),
        )),
        None => Ok(()),
    }
}

/// Lines of a text file without comments (`#`) and blank lines, with 1-based numbers.
pub(crate) fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    // Windows editors start UTF-8 files with a byte-order mark, which is not
    // whitespace to `trim`.
    text.strip_prefix('\u{feff}')
        .unwrap_or(text)
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

impl Trajectory {
    /// Number of poses.
    #[must_use]
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Parses TUM text (`timestamp tx ty tz qx qy qz qw`, `#` comments); `path` names errors.
    pub fn parse_tum(text: &str, path: &Path) -> Result<Self> {
        let mut poses = Vec::new();
        for (line_no, line) in content_lines(text) {
            let v = parse_floats(path, line_no, line, 8)?;
            if v.iter().any(|x| !x.is_finite()) {
                return Err(Error::parse(path, line_no, "non-finite value"));
            }
            check_f32_translation(path, line_no, &[v[1], v[2], v[3]])?;
            let q = nalgebra::Quaternion::new(v[7], v[4], v[5], v[6]);
            let rotation =
                unit_quaternion(q).ok_or_else(|| Error::parse(path, line_no, "zero quaternion"))?;
            poses.push(StampedPose {
                timestamp: v[0],
                translation: Vector3::new(v[1], v[2], v[3]),
                rotation,
            });
        }
        if poses.is_empty() {
            return Err(Error::parse(path, 1, "no poses in file"));
        }
        Ok(Self { poses })
    }

    /// Reads a TUM trajectory file.
    pub fn read_tum(path: &Path) -> Result<Self> {
        Self::parse_tum(&crate::io::read_text(path)?, path)
    }

    /// Reads a NICE-SLAM Replica `traj.txt` (16 floats per line, row-major c2w);
    /// pose `i` gets timestamp `i / fps`.
    pub fn read_replica(path: &Path, fps: f64) -> Result<Self> {
        Self::parse_replica(&crate::io::read_text(path)?, path, fps)
    }

    /// Parses Replica `traj.txt` text (as [`Self::read_replica`]); `path` names errors.
    pub fn parse_replica(text: &str, path: &Path, fps: f64) -> Result<Self> {
        let mut poses = Vec::new();
        for (line_no, line) in content_lines(text) {
            let v = parse_floats(path, line_no, line, 16)?;
            check_f32_translation(path, line_no, &[v[3], v[7], v[11]])?;
            let m = Matrix4::from_row_slice(&v);
            let p = pose_from_matrix(&m)
                .ok_or_else(|| Error::parse(path, line_no, "not a rigid transform"))?;
            poses.push(StampedPose {
                timestamp: poses.len() as f64 / fps,
                ..p
            });
        }
        if poses.is_empty() {
            return Err(Error::parse(path, 1, "no poses in file"));
        }
        Ok(Self { poses })
    }

    /// Reads a trajectory, guessing the format from the first data line
    /// (8 numbers: TUM; 16 numbers: Replica `traj.txt` at `fps`).
    pub fn read_any(path: &Path, fps: f64) -> Result<Self> {
        Self::parse_any(&crate::io::read_text(path)?, path, fps)
    }

    /// Parses trajectory text in either format (as [`Self::read_any`]); `path` names errors.
    pub fn parse_any(text: &str, path: &Path, fps: f64) -> Result<Self> {
        let n = content_lines(text)
            .next()
            .map(|(_, l)| l.split_whitespace().count())
            .unwrap_or(0);
        if n == 16 {
            Self::parse_replica(text, path, fps)
        } else {
            Self::parse_tum(text, path)
        }
    }

    /// TUM text of the trajectory.
    #[must_use]
    pub fn to_tum_string(&self) -> String {
        let mut s = String::from("# timestamp tx ty tz qx qy qz qw\n");
        for p in &self.poses {
            let q = p.rotation;
            s.push_str(&format!(
                "{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n",
                p.timestamp, p.translation.x, p.translation.y, p.translation.z, q.i, q.j, q.k, q.w
            ));
        }
        s
    }

    /// Replica `traj.txt` text (16 row-major floats per line).
    #[must_use]
    pub fn to_replica_string(&self) -> String {
        let mut s = String::new();
        for p in &self.poses {
            let m = p.to_matrix();
            let row: Vec<String> = (0..4)
                .flat_map(|r| (0..4).map(move |c| (r, c)))
                .map(|(r, c)| format!("{:.9e}", m[(r, c)]))
                .collect();
            s.push_str(&row.join(" "));
            s.push('\n');
        }
        s
    }

    /// Writes the TUM format atomically.
    pub fn write_tum(&self, path: &Path, overwrite: Overwrite) -> Result<()> {
        let s = self.to_tum_string();
        write_atomic(path, overwrite, |w| w.write_all(s.as_bytes()))
    }

    /// Writes the Replica `traj.txt` format atomically.
    pub fn write_replica(&self, path: &Path, overwrite: Overwrite) -> Result<()> {
        let s = self.to_replica_string();
        write_atomic(path, overwrite, |w| w.write_all(s.as_bytes()))
    }
}

/// A pose from `tx ty tz qx qy qz qw` (TUM order, camera-to-world; an eighth,
/// leading timestamp is ignored), the quaternion normalised; the error says
/// what is wrong.
fn pose_from_values(v: &[f64]) -> std::result::Result<StampedPose, String> {
    let v = match v.len() {
        7 => v,
        8 => &v[1..],
        n => {
            return Err(format!(
            "expected 7 numbers `tx ty tz qx qy qz qw` (or 8 with a leading timestamp), found {n}"
        ))
        }
    };
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(format!("non-finite value `{x}`"));
    }
    let q = nalgebra::Quaternion::new(v[6], v[3], v[4], v[5]);
    let rotation = unit_quaternion(q)
        .ok_or("the quaternion `qx qy qz qw` is zero and cannot be normalised")?;
    Ok(StampedPose {
        timestamp: 0.0,
        translation: Vector3::new(v[0], v[1], v[2]),
        rotation,
    })
}

/// `q` (finite) normalised, or `None` when it is (nearly) zero. Divided by its
/// largest component first: the norm of components beyond about 1e154
/// overflows to infinity, and dividing by that gives a zero "unit" quaternion.
fn unit_quaternion(q: nalgebra::Quaternion<f64>) -> Option<UnitQuaternion<f64>> {
    if q.norm() < 1e-9 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(q / q.coords.amax()))
}

/// Parses a camera-to-world pose given as text (`qqslam run --first-pose`):
/// either the numbers `tx ty tz qx qy qz qw` themselves (spaces or commas
/// between them), or the path of a file whose first line (after `#` comments)
/// holds them, such as a TUM trajectory, whose leading timestamp is ignored.
/// Values must be finite and the quaternion non-zero (it is normalised).
/// Errors name the text, or the file and line.
pub fn parse_pose_arg(arg: &str) -> Result<StampedPose> {
    let tokens: Vec<&str> = arg
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .collect();
    let looks_numeric = tokens.len() > 1 || tokens.iter().all(|t| t.parse::<f64>().is_ok());
    if looks_numeric {
        let v = tokens
            .iter()
            .map(|t| {
                t.parse::<f64>()
                    .map_err(|_| Error::Invalid(format!("`{arg}`: `{t}` is not a number")))
            })
            .collect::<Result<Vec<f64>>>()?;
        return pose_from_values(&v).map_err(|m| Error::Invalid(format!("`{arg}`: {m}")));
    }
    let path = Path::new(arg);
    if !path.is_file() {
        return Err(Error::Invalid(format!(
            "`{arg}` is neither `tx ty tz qx qy qz qw` nor an existing file"
        )));
    }
    let text = crate::io::read_text(path)?;
    let (line_no, line) = content_lines(&text)
        .next()
        .ok_or_else(|| Error::parse(path, 1, "no pose in file"))?;
    let v = line
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|t| {
            t.parse::<f64>()
                .map_err(|_| Error::parse(path, line_no, format!("`{t}` is not a number")))
        })
        .collect::<Result<Vec<f64>>>()?;
    pose_from_values(&v).map_err(|m| Error::parse(path, line_no, m))
}

/// A rigid pose from a 4x4 matrix (rotation re-orthonormalised by SVD), or `None`
/// if not finite, degenerate or a reflection.
#[must_use]
pub fn pose_from_matrix(m: &Matrix4<f64>) -> Option<StampedPose> {
    if m.iter().any(|x| !x.is_finite()) {
        return None;
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let svd = r.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let rot = u * vt;
    // Written so that NaN fails: the SVD of entries near f64::MAX gives NaNs.
    if !(rot.determinant() > 0.5 && svd.singular_values.min() >= 1e-6) {
        return None;
    }
    Some(StampedPose {
        timestamp: 0.0,
        translation: m.fixed_view::<3, 1>(0, 3).into_owned(),
        rotation: UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rot)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_rotation_converts_in_bounded_time() {
        // A NaN rotation (a diverged pose, or synth at --fps 0) must not hang
        // the conversion, nor turn into a valid rotation.
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let mut pose = Pose::IDENTITY;
            pose.rotation.x_axis.x = f32::NAN;
            let _ = tx.send(StampedPose::from_pose(0.0, &pose));
        });
        let p = rx
            .recv_timeout(std::time::Duration::from_secs(10))
            .expect("from_pose does not return for a NaN rotation");
        assert!(!p.rotation.coords.iter().all(|c| c.is_finite()));
        // A proper rotation converts exactly as before.
        let q = glam::Quat::from_axis_angle(glam::Vec3::new(0.3, -0.8, 0.5).normalize(), 3.0);
        let pose = Pose {
            rotation: glam::Mat3::from_quat(q),
            translation: glam::Vec3::ZERO,
        };
        let p = StampedPose::from_pose(0.0, &pose);
        let back = p.rotation.quaternion();
        let dot =
            (back.w * q.w as f64 + back.i * q.x as f64 + back.j * q.y as f64 + back.k * q.z as f64)
                .abs();
        assert!((dot - 1.0).abs() < 1e-6, "{dot}");
    }

    #[test]
    fn tum_and_replica_roundtrip() {
        let p = Path::new("x.txt");
        let t = Trajectory::parse_tum("# c\n1.0 1 2 3 0 0 0 1\n2.0 0.5 0 0 0.2 0.1 0 0.97\n", p)
            .unwrap();
        let back = Trajectory::parse_tum(&t.to_tum_string(), p).unwrap();
        assert_eq!(back.len(), 2);
        assert!((back.poses[1].translation - t.poses[1].translation).norm() < 1e-9);
        let dir = std::env::temp_dir().join(format!("qqslam-traj-{}", std::process::id()));
        let f = dir.join("traj.txt");
        t.write_replica(&f, Overwrite(true)).unwrap();
        let r = Trajectory::read_replica(&f, 1.0).unwrap();
        assert!(r.poses[1].rotation.angle_to(&t.poses[1].rotation) < 1e-7);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Found by the `dataset_text` fuzz target: a component too large to
    /// square made the stored rotation a zero quaternion.
    #[test]
    fn huge_quaternion_components_normalise() {
        let text = "1.0 0 0 0 0.6 0.6 -0.3 -3.9e299\n2.0 0 0 0 1e300 1e300 1e300 1e300\n";
        let t = Trajectory::parse_tum(text, Path::new("gt.txt")).unwrap();
        for (p, w) in t.poses.iter().zip([-1.0, 0.5]) {
            assert!((p.rotation.norm() - 1.0).abs() < 1e-12, "{p:?}");
            assert!((p.rotation.w - w).abs() < 1e-12, "{p:?}");
        }
        let p = parse_pose_arg("0 0 0 1e300 0 0 1e300").unwrap();
        assert!((p.rotation.i - 0.5f64.sqrt()).abs() < 1e-12, "{p:?}");
        let back = Trajectory::parse_tum(&t.to_tum_string(), Path::new("again.txt")).unwrap();
        assert_eq!(back.len(), 2);
    }

    /// Found by the `dataset_text` fuzz target: a matrix entry near f64::MAX
    /// gave a NaN rotation that the rigidity checks let through.
    #[test]
    fn matrix_with_an_entry_near_the_f64_limit_is_not_rigid() {
        let m = Matrix4::new(
            0.538,
            0.336,
            -0.785,
            0.024,
            0.853,
            -204668.0,
            4.77557e302,
            -4.0,
            -0.0,
            -0.919,
            -0.394,
            1.22,
            0.0,
            0.0,
            0.0,
            10000.0,
        );
        assert!(pose_from_matrix(&m).is_none());
    }

    #[test]
    fn truncated_line_names_file_and_line() {
        let e = Trajectory::parse_tum("1 0 0 0 0 0 0 1\n2 0 0 0 0\n", Path::new("gt.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("gt.txt:2:"), "{e}");
    }

    /// Poses go to the core in f32: a translation an f32 cannot hold is an
    /// error naming the file, the line and the value, in both formats.
    #[test]
    fn translation_beyond_f32_names_file_line_and_value() {
        let e = Trajectory::parse_tum("1 0 0 0 0 0 0 1\n2 0 4e38 0 0 0 0 1\n", Path::new("gt.txt"))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("gt.txt:2:") && e.contains("4e38"), "{e}");
        let row = "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1";
        let far = "1 0 0 0 0 1 0 0 0 0 1 -1e39 0 0 0 1";
        let e = Trajectory::parse_replica(
            &format!("{row}\n{row}\n{far}\n"),
            Path::new("traj.txt"),
            30.0,
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("traj.txt:3:") && e.contains("-1e39"), "{e}");
        // The largest f32 itself is accepted.
        let edge = format!("1 {:e} 0 0 0 0 0 1\n", f64::from(f32::MAX));
        let t = Trajectory::parse_tum(&edge, Path::new("gt.txt")).unwrap();
        assert!(t.poses[0].to_pose().translation.is_finite());
    }

    #[test]
    fn pose_args_parse_numbers_or_a_file_and_reject_bad_values() {
        let p = parse_pose_arg("1 2 3 0 0 0 1").unwrap();
        assert_eq!(p.translation, Vector3::new(1.0, 2.0, 3.0));
        assert!(p.rotation.angle() < 1e-12);
        // Commas work, and the quaternion is normalised (qw = 2 is the identity).
        let q = parse_pose_arg("0.5,0,0, 0,0,0,2").unwrap();
        assert!(q.rotation.angle() < 1e-12 && q.translation.x == 0.5);
        let r = parse_pose_arg("0 0 0 0 0 0.7071068 0.7071068").unwrap();
        assert!((r.rotation.angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-6);
        // A leading timestamp (a TUM line) is ignored.
        assert_eq!(
            parse_pose_arg("17.5 1 2 3 0 0 0 1").unwrap().translation,
            p.translation
        );
        for (bad, says) in [
            ("1 2 3 0 0 1", "found 6"),
            ("1 2 3 0 0 0 0", "zero"),
            ("1 2 nan 0 0 0 1", "non-finite"),
            ("1 2 3 0 0 0 inf", "non-finite"),
            ("1 2 3 0 0 x 1", "`x` is not a number"),
            ("5", "found 1"),
            ("/nonexistent/first-pose.txt", "neither"),
        ] {
            let e = parse_pose_arg(bad).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains(bad), "{bad}: {e}");
        }
        // A file: its first pose line, errors with file and line.
        let dir = std::env::temp_dir().join(format!("qqslam-pose-arg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("start.txt");
        std::fs::write(
            &f,
            "# timestamp tx ty tz qx qy qz qw\n3.0 1 2 3 0 0 0 1\n4.0 9 9 9 0 0 0 1\n",
        )
        .unwrap();
        let from_file = parse_pose_arg(f.to_str().unwrap()).unwrap();
        assert_eq!(from_file.translation, p.translation);
        std::fs::write(&f, "\n# c\n1 2 3 0 0 0 0\n").unwrap();
        let e = parse_pose_arg(f.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("start.txt:3:") && e.contains("zero"), "{e}");
        std::fs::write(&f, "# nothing\n").unwrap();
        let e = parse_pose_arg(f.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("start.txt:1:") && e.contains("no pose"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
