//! Microsoft 7-Scenes: `frame-NNNNNN.color.(jpg|png)`, `frame-NNNNNN.depth.png`
//! (u16 millimetres; 0 and 65535 invalid), `frame-NNNNNN.pose.txt` (4x4
//! camera-to-world, slightly non-orthonormal: re-orthonormalised by SVD; optional,
//! but then for every frame or for none).
//! Intrinsics from `camera-intrinsics.txt` (3x3) if present, else fx = fy = 585,
//! cx 320, cy 240 for 640x480 images (other sizes need the file).
//!
//! Colour is not registered to depth in the real data: the Kinect's colour
//! camera sees a wider field (fx about 525) than its depth camera (585), so
//! colour pixel `(u, v)` is not depth pixel `(u, v)` (36 px apart at the image
//! edges). A folder with the published depth camera (640x480, fx = fy = 585, cx 320,
//! cy 240) has its colour resampled into the depth camera's pixels with
//! [`KINECT_COLOR`] (the colour intrinsics DSAC++ and others use for 7-Scenes;
//! the two sensors' 2.5 cm offset is not known, so it is left out);
//! `dataset.color_intrinsics` names another colour camera and
//! `dataset.register_color = false` keeps the stored pixels.
//! Timestamps: frame `N` at `N / 30` s.

use super::{
    make_intrinsics, read_matrix, read_pose_files, Format, FrameSource, LoadOptions, Sequence,
    NOMINAL_FPS,
};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

/// The image size of the published default intrinsics.
const DEFAULT_SIZE: (u32, u32) = (640, 480);

/// The published depth camera `[fx, fy, cx, cy]` at [`DEFAULT_SIZE`].
const KINECT_DEPTH: [f32; 4] = [585.0, 585.0, 320.0, 240.0];

/// The Kinect colour camera `[fx, fy, cx, cy]` assumed for folders with the
/// published depth camera.
pub const KINECT_COLOR: [f32; 4] = [525.0, 525.0, 320.0, 240.0];

/// Up to twelve entry names of `dir` (sorted), for an error message.
fn found_entries(dir: &Path) -> Result<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    if names.is_empty() {
        return Ok("an empty folder".into());
    }
    names.sort();
    let more = names.len().saturating_sub(12);
    names.truncate(12);
    let mut s = names.join(", ");
    if more > 0 {
        s.push_str(&format!(" and {more} more"));
    }
    Ok(s)
}

/// Opens a 7-Scenes sequence folder.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let mut frames: Vec<(u64, PathBuf)> = Vec::new();
    for e in std::fs::read_dir(root).map_err(|e| Error::io(root, e))? {
        let e = e.map_err(|e| Error::io(root, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let num = name
            .strip_prefix("frame-")
            .and_then(|r| {
                r.strip_suffix(".color.jpg")
                    .or_else(|| r.strip_suffix(".color.png"))
            })
            .and_then(|n| n.parse::<u64>().ok());
        if let Some(n) = num {
            frames.push((n, e.path()));
        }
    }
    frames.sort();
    if frames.is_empty() {
        let hint = match super::Format::detect(root) {
            Ok(f) if f != Format::SevenScenes => {
                format!(" (this looks like a {f} folder: leave out --format, or give its layout)")
            }
            _ => String::new(),
        };
        return Err(Error::dataset(
            root,
            format!(
                "not a 7-Scenes sequence: expected frame-NNNNNN.color.png (or .jpg) files with \
                 frame-NNNNNN.depth.png, found {}{hint}",
                found_entries(root)?
            ),
        ));
    }
    let pose_paths: Vec<PathBuf> = frames
        .iter()
        .map(|(n, _)| root.join(format!("frame-{n:06}.pose.txt")))
        .collect();
    let poses = read_pose_files(&pose_paths, false)?;
    let sources: Vec<FrameSource> = frames
        .into_iter()
        .zip(poses)
        .map(|((n, rgb), gt_pose)| FrameSource {
            rgb,
            depth: root.join(format!("frame-{n:06}.depth.png")),
            timestamp: n as f64 / NOMINAL_FPS,
            gt_pose,
        })
        .collect();
    let kf = root.join("camera-intrinsics.txt");
    let (w, h) = super::image_size(&sources[0].depth)?;
    let k = if kf.exists() {
        let m = read_matrix(&kf, 3, 3)?;
        make_intrinsics(&kf, m[0], m[4], m[2], m[5], w, h)?
    } else if (w, h) == DEFAULT_SIZE {
        let [fx, fy, cx, cy] = KINECT_DEPTH;
        make_intrinsics(
            root,
            f64::from(fx),
            f64::from(fy),
            f64::from(cx),
            f64::from(cy),
            w,
            h,
        )?
    } else {
        // The published defaults are the Kinect's at 640x480; at another size
        // they would silently put the principal point off centre.
        return Err(Error::dataset(
            &kf,
            format!(
                "missing, and the images are {w}x{h}: the default intrinsics (fx = fy = 585, \
                 cx 320, cy 240) hold for 640x480 only; write `fx 0 cx / 0 fy cy / 0 0 1` into \
                 this file"
            ),
        ));
    };
    let kinect = (k.width, k.height) == DEFAULT_SIZE && [k.fx, k.fy, k.cx, k.cy] == KINECT_DEPTH;
    let o = LoadOptions {
        color_intrinsics: o.color_intrinsics.or(kinect.then_some(KINECT_COLOR)),
        ..o
    };
    Sequence::new(
        Format::SevenScenes,
        root,
        k,
        sources,
        1000.0,
        vec![65535],
        false,
        o,
    )
}
