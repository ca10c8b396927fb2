//! Microsoft 7-Scenes: `frame-NNNNNN.color.(jpg|png)`, `frame-NNNNNN.depth.png`
//! (u16 millimetres; 0 and 65535 invalid), `frame-NNNNNN.pose.txt` (4x4
//! camera-to-world, slightly non-orthonormal: re-orthonormalised by SVD; optional,
//! but then for every frame or for none).
//! Intrinsics from `camera-intrinsics.txt` (3x3) if present, else fx = fy = 585,
//! cx 320, cy 240. Colour is not exactly registered to depth in the real data.
//! Timestamps: frame `N` at `N / 30` s.

use super::{
    make_intrinsics, read_matrix, read_pose_files, Format, FrameSource, LoadOptions, Sequence,
    NOMINAL_FPS,
};
use crate::error::{Error, Result};
use std::path::{Path, PathBuf};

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
    let (w, h) = match sources.first() {
        Some(s) => super::image_size(&s.depth)?,
        None => (640, 480),
    };
    let k = if kf.exists() {
        let m = read_matrix(&kf, 3, 3)?;
        make_intrinsics(&kf, m[0], m[4], m[2], m[5], w, h)?
    } else {
        make_intrinsics(root, 585.0, 585.0, 320.0, 240.0, w, h)?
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
