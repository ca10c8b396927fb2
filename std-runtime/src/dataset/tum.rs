//! TUM RGB-D: `rgb.txt` and `depth.txt` (`timestamp filename`), optional
//! `groundtruth.txt` (`t tx ty tz qx qy qz qw`, camera-to-world of the optical
//! frame, already OpenCV axes); depth PNG u16 / 5000.
//!
//! Association: every colour frame takes the nearest depth frame, which must be
//! within `max_dt` (else an error naming `rgb.txt` and the line, or the frame
//! is dropped with `LoadOptions::skip_unassociated`); the
//! ground-truth pose is the nearest one within `max_dt`, or none.
//! Intrinsics: `intrinsics.txt` (`fx fy cx cy [width height]`, written by
//! `qqslam synth`) if present, else the published fr1 / fr2 / fr3 values picked
//! from the folder name (`freiburg1`, `fr1`, ...), for 640x480 images only.
//! With the published freiburg 1 and 2 intrinsics comes their published lens
//! distortion: colour and depth are undistorted on load ([`super::undistort`];
//! `dataset.undistort = false` keeps the stored images). freiburg 3's images are
//! stored undistorted; an `intrinsics.txt` camera has no distortion.

use super::undistort::Distortion;
use super::{make_intrinsics, Format, FrameSource, LoadOptions, Sequence};
use crate::dataset::trajectory::{content_lines, Trajectory};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// Published TUM intrinsics `(fx, fy, cx, cy)` of freiburg 1, 2 and 3.
pub const FREIBURG: [(f64, f64, f64, f64); 3] = [
    (517.3, 516.5, 318.6, 255.3),
    (520.9, 521.0, 325.1, 249.7),
    (535.4, 539.2, 320.1, 247.6),
];

/// Published lens distortion of freiburg 1 and 2 (`k1 k2 p1 p2 k3`, the RGB
/// camera, to which TUM registers depth); freiburg 3 is stored undistorted.
pub const FREIBURG_DISTORTION: [Option<Distortion>; 3] = [
    Some(Distortion {
        k1: 0.2624,
        k2: -0.9531,
        p1: -0.0054,
        p2: 0.0026,
        k3: 1.1633,
    }),
    Some(Distortion {
        k1: 0.2312,
        k2: -0.7849,
        p1: -0.0033,
        p2: -0.0001,
        k3: 0.9172,
    }),
    None,
];

/// `(line, timestamp, file)` entries of a TUM list file.
fn read_list(path: &Path) -> Result<Vec<(usize, f64, PathBuf)>> {
    parse_list(&crate::io::read_text(path)?, path)
}

/// `(line, timestamp, file)` entries of the text of the TUM list file `path`
/// (`rgb.txt`, `depth.txt`); files are relative to its folder, errors name it.
pub fn parse_list(text: &str, path: &Path) -> Result<Vec<(usize, f64, PathBuf)>> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let mut out = Vec::new();
    for (line_no, line) in content_lines(text) {
        let mut it = line.split_whitespace();
        let (Some(t), Some(f), None) = (it.next(), it.next(), it.next()) else {
            return Err(Error::parse(path, line_no, "expected `timestamp filename`"));
        };
        let t: f64 = t
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite())
            .ok_or_else(|| Error::parse(path, line_no, format!("`{t}` is not a timestamp")))?;
        // Association picks the nearest stamp: a repeated or earlier one would
        // pair frames with the wrong images without a word.
        if let Some(&(prev_line, prev, _)) = out.last() {
            if t <= prev {
                return Err(Error::parse(
                    path,
                    line_no,
                    format!(
                        "timestamp {t:.6} is not after {prev:.6} on line {prev_line}: \
                         timestamps must increase strictly"
                    ),
                ));
            }
        }
        out.push((line_no, t, dir.join(f)));
    }
    if out.is_empty() {
        return Err(Error::parse(path, 1, "no entries"));
    }
    Ok(out)
}

fn nearest(stamps: &[f64], t: f64) -> Option<(usize, f64)> {
    stamps
        .iter()
        .enumerate()
        .map(|(i, &s)| (i, (s - t).abs()))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// Intrinsics from the text of `intrinsics.txt` at `path` (`fx fy cx cy
/// [width height]`; without a size, the images' `w` x `h`); errors name `path`.
pub fn parse_intrinsics(
    text: &str,
    path: &Path,
    w: u32,
    h: u32,
) -> Result<qqslam_core::camera::Intrinsics> {
    let f = path;
    let (line_no, line) = content_lines(text)
        .next()
        .ok_or_else(|| Error::parse(f, 1, "empty intrinsics file"))?;
    let v: Vec<f64> = line
        .split_whitespace()
        .map(|s| {
            s.parse()
                .map_err(|_| Error::parse(f, line_no, format!("`{s}` is not a number")))
        })
        .collect::<Result<_>>()?;
    if v.len() != 4 && v.len() != 6 {
        return Err(Error::parse(
            f,
            line_no,
            "expected `fx fy cx cy [width height]`",
        ));
    }
    let (w, h) = if v.len() == 6 {
        (v[4] as u32, v[5] as u32)
    } else {
        (w, h)
    };
    make_intrinsics(f, v[0], v[1], v[2], v[3], w, h)
}

/// The camera of the stored images, and its lens distortion if known.
fn intrinsics(
    root: &Path,
    w: u32,
    h: u32,
) -> Result<(qqslam_core::camera::Intrinsics, Option<Distortion>)> {
    let f = root.join("intrinsics.txt");
    if f.exists() {
        return Ok((
            parse_intrinsics(&crate::io::read_text(&f)?, &f, w, h)?,
            None,
        ));
    }
    let name = root
        .canonicalize()
        .unwrap_or_else(|_| root.to_path_buf())
        .to_string_lossy()
        .to_lowercase();
    for (i, k) in FREIBURG.iter().enumerate() {
        let n = i + 1;
        if name.contains(&format!("freiburg{n}")) || name.contains(&format!("fr{n}")) {
            // Published for the sensor's 640x480: at another size (a resized
            // copy) they would put the principal point in the wrong place.
            if (w, h) != (640, 480) {
                return Err(Error::dataset(
                    &f,
                    format!(
                        "missing, and the images are {w}x{h}: the published freiburg{n} \
                         intrinsics hold for 640x480 only; write `fx fy cx cy width height` \
                         into this file"
                    ),
                ));
            }
            let k = make_intrinsics(root, k.0, k.1, k.2, k.3, w, h)?;
            return Ok((k, FREIBURG_DISTORTION[i]));
        }
    }
    Err(Error::dataset(
        root,
        "no intrinsics.txt and the folder name does not say freiburg1/2/3",
    ))
}

/// Opens a TUM RGB-D sequence.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let rgb_txt = root.join("rgb.txt");
    let depth_txt = root.join("depth.txt");
    let rgb = read_list(&rgb_txt)?;
    let depth = read_list(&depth_txt)?;
    let gt_path = root.join("groundtruth.txt");
    let gt = if gt_path.exists() {
        Some(Trajectory::read_tum(&gt_path)?)
    } else {
        None
    };
    let gt_stamps: Vec<f64> = gt
        .as_ref()
        .map(|g| g.poses.iter().map(|p| p.timestamp).collect())
        .unwrap_or_default();
    let depth_stamps: Vec<f64> = depth.iter().map(|d| d.1).collect();
    let mut sources = Vec::with_capacity(rgb.len());
    for (line, t, file) in rgb {
        let (j, dt) = nearest(&depth_stamps, t).expect("non-empty depth list");
        if dt > o.max_dt && o.skip_unassociated {
            continue;
        }
        if dt > o.max_dt {
            return Err(Error::Association {
                path: rgb_txt.clone(),
                line,
                timestamp: t,
                other: depth_txt.clone(),
                max_dt: o.max_dt,
            });
        }
        let gt_pose = nearest(&gt_stamps, t)
            .filter(|&(_, d)| d <= o.max_dt)
            .map(|(k, _)| gt.as_ref().unwrap().poses[k].to_pose());
        sources.push(FrameSource {
            rgb: file,
            depth: depth[j].2.clone(),
            timestamp: t,
            gt_pose,
        });
    }
    let (w, h) = super::image_size(&sources[0].depth)?;
    let (k, distortion) = intrinsics(root, w, h)?;
    let sequence = Sequence::new(Format::Tum, root, k, sources, 5000.0, vec![], false, o)?;
    Ok(match distortion {
        Some(d) => sequence.with_distortion(&d),
        None => sequence,
    })
}
