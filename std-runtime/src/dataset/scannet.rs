//! ScanNet (exported with the ScanNet SensReader): `color/N.jpg`, `depth/N.png`
//! (u16 / 1000), `pose/N.txt` (4x4 camera-to-world, OpenCV axes; `-inf` marks
//! frames without a pose; optional, but then for every frame or for none),
//! `intrinsic/intrinsic_depth.txt` (4x4, fx = m00, fy = m11, cx = m02,
//! cy = m12). Colour is resized to the depth size (ScanNet colour is 1296x968,
//! depth 640x480). Timestamps: frame `N` at `N / 30` s.

use super::{
    make_intrinsics, numbered_files, read_matrix, read_pose_files, Format, FrameSource,
    LoadOptions, Sequence, NOMINAL_FPS,
};
use crate::error::Result;
use std::path::{Path, PathBuf};

/// Opens a ScanNet scene.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let colors = numbered_files(&root.join("color"), "", ".jpg")?;
    let pose_paths: Vec<PathBuf> = colors
        .iter()
        .map(|(n, _)| root.join(format!("pose/{n}.txt")))
        .collect();
    let poses = read_pose_files(&pose_paths, true)?;
    let sources: Vec<FrameSource> = colors
        .into_iter()
        .zip(poses)
        .map(|((n, rgb), gt_pose)| FrameSource {
            rgb,
            depth: root.join(format!("depth/{n}.png")),
            timestamp: n as f64 / NOMINAL_FPS,
            gt_pose,
        })
        .collect();
    let kf = root.join("intrinsic/intrinsic_depth.txt");
    let m = read_matrix(&kf, 4, 4)?;
    let (w, h) = match sources.first() {
        Some(s) => super::image_size(&s.depth)?,
        None => (640, 480),
    };
    let k = make_intrinsics(&kf, m[0], m[5], m[2], m[6], w, h)?;
    Sequence::new(Format::Scannet, root, k, sources, 1000.0, vec![], true, o)
}
