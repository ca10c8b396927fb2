//! ScanNet (exported with the ScanNet SensReader): `color/N.jpg`, `depth/N.png`
//! (u16 / 1000), `pose/N.txt` (4x4 camera-to-world, OpenCV axes; `-inf` marks
//! frames without a pose), `intrinsic/intrinsic_depth.txt` (4x4, fx = m00,
//! fy = m11, cx = m02, cy = m12). Colour is resized to the depth size (ScanNet
//! colour is 1296x968, depth 640x480). Timestamps: frame `N` at `N / 30` s.

use super::{
    make_intrinsics, numbered_files, read_matrix, read_pose_file, Format, FrameSource, LoadOptions,
    Sequence, NOMINAL_FPS,
};
use crate::error::Result;
use std::path::Path;

/// Opens a ScanNet scene.
pub fn open(root: &Path, o: LoadOptions) -> Result<Sequence> {
    let colors = numbered_files(&root.join("color"), "", ".jpg")?;
    let mut sources = Vec::with_capacity(colors.len());
    for (n, rgb) in colors {
        sources.push(FrameSource {
            rgb,
            depth: root.join(format!("depth/{n}.png")),
            timestamp: n as f64 / NOMINAL_FPS,
            gt_pose: read_pose_file(&root.join(format!("pose/{n}.txt")))?,
        });
    }
    let kf = root.join("intrinsic/intrinsic_depth.txt");
    let m = read_matrix(&kf, 4, 4)?;
    let (w, h) = match sources.first() {
        Some(s) => super::image_size(&s.depth)?,
        None => (640, 480),
    };
    let k = make_intrinsics(&kf, m[0], m[5], m[2], m[6], w, h)?;
    Sequence::new(Format::Scannet, root, k, sources, 1000.0, vec![], true, o)
}
