//! Replica in the NICE-SLAM layout: `results/frameNNNNNN.jpg` (or `.png`),
//! `results/depthNNNNNN.png` (u16 / 6553.5), `traj.txt` (optional: one row-major
//! 4x4 camera-to-world matrix per line, OpenCV axes as NICE-SLAM stores them).
//! Intrinsics and depth scale from `cam_params.json` (`{"camera": {w, h, fx,
//! fy, cx, cy, scale}}`, in the folder or its parent) if present, else the
//! standard 1200x680, fx = fy = 600, cx 599.5, cy 339.5, scale 6553.5.
//! Timestamps: frame `i` at `i / 30` s.

use super::{
    make_intrinsics, numbered_files, Format, FrameSource, LoadOptions, Sequence, NOMINAL_FPS,
};
use crate::dataset::trajectory::Trajectory;
use crate::error::{Error, Result};
use std::path::Path;

/// `(w, h, fx, fy, cx, cy, scale)` of the text of the `cam_params.json` at
/// `path`; errors name it and the missing key.
pub fn parse_cam_params(text: &str, path: &Path) -> Result<(u32, u32, f64, f64, f64, f64, f64)> {
    let j: serde_json::Value = serde_json::from_str(text).map_err(|e| Error::Parse {
        path: path.to_path_buf(),
        line: e.line(),
        msg: e.to_string(),
    })?;
    let c = &j["camera"];
    let num = |k: &str| {
        c[k].as_f64()
            .ok_or_else(|| Error::dataset(path, format!("missing number camera.{k}")))
    };
    Ok((
        num("w")? as u32,
        num("h")? as u32,
        num("fx")?,
        num("fy")?,
        num("cx")?,
        num("cy")?,
        num("scale")?,
    ))
}

/// Opens a NICE-SLAM Replica sequence.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let results = root.join("results");
    let mut colors = numbered_files(&results, "frame", ".jpg")?;
    if colors.is_empty() {
        colors = numbered_files(&results, "frame", ".png")?;
    }
    let traj_path = root.join("traj.txt");
    let traj = if traj_path.exists() {
        let traj = Trajectory::read_replica(&traj_path, NOMINAL_FPS)?;
        if traj.len() < colors.len() {
            return Err(Error::parse(
                &traj_path,
                traj.len(),
                format!(
                    "truncated: {} poses for {} frames in results/",
                    traj.len(),
                    colors.len()
                ),
            ));
        }
        Some(traj)
    } else {
        None
    };
    let sources = colors
        .iter()
        .enumerate()
        .map(|(i, (n, rgb))| FrameSource {
            rgb: rgb.clone(),
            depth: results.join(format!("depth{n:06}.png")),
            timestamp: i as f64 / NOMINAL_FPS,
            gt_pose: traj.as_ref().map(|t| t.poses[i].to_pose()),
        })
        .collect::<Vec<_>>();
    let mut params = (1200u32, 680u32, 600.0, 600.0, 599.5, 339.5, 6553.5f64);
    let mut kpath = root.to_path_buf();
    for dir in [root.to_path_buf(), root.join("..")] {
        let f = dir.join("cam_params.json");
        if f.exists() {
            params = parse_cam_params(&crate::io::read_text(&f)?, &f)?;
            kpath = f;
            break;
        }
    }
    let (w, h, fx, fy, cx, cy, scale) = params;
    let k = make_intrinsics(&kpath, fx, fy, cx, cy, w, h)?;
    Sequence::new(
        Format::Replica,
        root,
        k,
        sources,
        scale as f32,
        vec![],
        false,
        o,
    )
}
