//! RGB-D dataset readers behind one trait, [`Dataset`].
//!
//! Supported layouts (auto-detected by [`open`], see [`Format::detect`]):
//! TUM RGB-D ([`tum`]), Replica in the NICE-SLAM layout ([`replica`]), ScanNet
//! ([`scannet`]), 7-Scenes ([`sevenscenes`]) and the slambook2 ICL-NUIM layout
//! ([`icl`]).
//!
//! **Convention.** Every frame is delivered in the core's convention: OpenCV
//! camera axes (x right, y down, z forward), pixel centres at integer
//! coordinates, ground-truth poses camera-to-world, depth in metres along the
//! optical axis with 0 for invalid pixels, colour RGB8. TUM, Replica
//! (NICE-SLAM `traj.txt`), ScanNet and 7-Scenes poses are already OpenCV-style
//! camera-to-world and pass through unchanged (rotations re-orthonormalised);
//! ICL-NUIM's negative `fy` is converted explicitly in [`icl`].
//!
//! **Ground truth is optional** in every layout (`groundtruth.txt`, `traj.txt`,
//! `pose/`, `frame-*.pose.txt`, `pose.txt`): without it every frame's
//! `gt_pose` is `None`. A ground-truth file that exists but cannot be parsed
//! (or holds too few poses) is an error naming the file and line; with one
//! pose file per frame (ScanNet, 7-Scenes), either every frame has its file or
//! none does (see `read_pose_files`).
//!
//! Optional preprocessing ([`LoadOptions`]): integer downscale (colour: box
//! average; depth: mean of the valid depths of the block when they agree within
//! 10 %, otherwise the nearest one, so that no depth is invented across an
//! edge), then a border crop; intrinsics follow
//! (`Intrinsics::downscaled`, then `Intrinsics::cropped`).

pub mod icl;
pub mod replica;
pub mod scannet;
pub mod sevenscenes;
pub mod trajectory;
pub mod tum;
pub mod undistort;

use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::error::{Error, Result};
use crate::io::image::{depth_to_metres, read_depth_u16, read_rgb};
use qqslam_core::camera::{CameraError, DepthView, FrameView, Intrinsics, Pose, RgbView};
use std::path::{Path, PathBuf};

/// Nominal frame rate used for timestamps of layouts that have none
/// (Replica, ScanNet, 7-Scenes, ICL-NUIM): frame number `n` gets `n / 30` s.
pub const NOMINAL_FPS: f64 = 30.0;

/// A dataset layout.
#[derive(
    Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// TUM RGB-D.
    Tum,
    /// Replica, NICE-SLAM preprocessing.
    Replica,
    /// ScanNet (exported `color/ depth/ pose/ intrinsic/`).
    Scannet,
    /// Microsoft 7-Scenes.
    #[serde(rename = "7scenes")]
    #[value(name = "7scenes")]
    SevenScenes,
    /// ICL-NUIM in the slambook2 layout (`color/ depth/ pose.txt`).
    Icl,
}

impl Format {
    /// Guesses the layout of `root` from the files it contains:
    /// `rgb.txt` + `depth.txt` → TUM; `results/` with `frame*` images (or
    /// `traj.txt` + `results/`) → Replica; `color/` + `depth/` with `pose/` or
    /// `intrinsic/` → ScanNet; `color/` + `depth/` otherwise (with or without
    /// `pose.txt`) → ICL-NUIM; `frame-*.color.*` → 7-Scenes. Ground-truth files
    /// are never required: a recording without them is recognised too.
    pub fn detect(root: &Path) -> Result<Self> {
        let has = |p: &str| root.join(p).exists();
        let is_dir = |p: &str| root.join(p).is_dir();
        if !root.exists() {
            return Err(Error::dataset(root, "does not exist"));
        }
        if !root.is_dir() {
            return Err(Error::dataset(root, "not a folder"));
        }
        if has("rgb.txt") && has("depth.txt") {
            return Ok(Self::Tum);
        }
        if is_dir("results")
            && (has("traj.txt") || any_entry(&root.join("results"), |n| n.starts_with("frame"))?)
        {
            return Ok(Self::Replica);
        }
        if is_dir("color") && is_dir("depth") {
            return Ok(if has("pose") || has("intrinsic") {
                Self::Scannet
            } else {
                Self::Icl
            });
        }
        if any_entry(root, |n| n.starts_with("frame-") && n.contains(".color."))? {
            return Ok(Self::SevenScenes);
        }
        Err(Error::dataset(
            root,
            "unrecognised dataset layout (expected TUM rgb.txt + depth.txt, Replica results/frame*, \
             ScanNet color/ depth/ intrinsic/, ICL color/ depth/, or 7-Scenes frame-*.color.*)",
        ))
    }
}

impl std::fmt::Display for Format {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Tum => "TUM RGB-D",
            Self::Replica => "Replica",
            Self::Scannet => "ScanNet",
            Self::SevenScenes => "7-Scenes",
            Self::Icl => "ICL-NUIM",
        })
    }
}

/// Whether some entry of `dir` has a name satisfying `pred`.
fn any_entry(dir: &Path, pred: impl Fn(&str) -> bool) -> Result<bool> {
    Ok(std::fs::read_dir(dir)
        .map_err(|e| Error::io(dir, e))?
        .filter_map(|e| e.ok())
        .any(|e| pred(&e.file_name().to_string_lossy())))
}

/// Preprocessing and association options of the loaders.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoadOptions {
    /// Force a layout instead of auto-detection.
    pub format: Option<Format>,
    /// Integer downscale factor (1 = full resolution).
    pub downscale: u32,
    /// Pixels cropped from every border after downscaling.
    pub crop: u32,
    /// Maximum timestamp difference when associating TUM colour, depth and poses, seconds.
    pub max_dt: f64,
    /// Override of the layout's depth scale (raw units per metre).
    pub depth_scale: Option<f32>,
    /// Drop TUM colour frames without a depth frame within `max_dt` instead of
    /// failing (real sequences have a few; the default is to fail and name the line).
    pub skip_unassociated: bool,
    /// Undistort the images of layouts whose lens distortion is known (TUM
    /// freiburg 1 and 2, see [`tum`]).
    pub undistort: bool,
    /// Intrinsics `[fx, fy, cx, cy]` of the colour camera, in the stored colour
    /// image's pixels, when colour is not registered to depth: every colour
    /// image is resampled into the depth camera's pixel grid (same centre and
    /// orientation assumed). `None`: the layout's own (7-Scenes' Kinect colour
    /// camera, see [`sevenscenes`]), else colour pixel `(u, v)` is depth pixel
    /// `(u, v)`.
    pub color_intrinsics: Option<[f32; 4]>,
    /// Resample colour into the depth camera at all (`color_intrinsics` or the
    /// layout's colour camera); off keeps the stored colour pixels.
    pub register_color: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            format: None,
            downscale: 1,
            crop: 0,
            max_dt: 0.02,
            depth_scale: None,
            skip_unassociated: false,
            undistort: true,
            color_intrinsics: None,
            register_color: true,
        }
    }
}

/// One RGB-D frame, owned, in the core's convention.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Position in the sequence (0-based).
    pub index: usize,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Image width after preprocessing.
    pub width: u32,
    /// Image height after preprocessing.
    pub height: u32,
    /// RGB8, row-major.
    pub rgb: Vec<u8>,
    /// Depth in metres along the optical axis, 0 = invalid, row-major.
    pub depth: Vec<f32>,
    /// Ground-truth camera-to-world pose, if the dataset has one for this frame.
    pub gt_pose: Option<Pose>,
}

impl Frame {
    /// Whether some pixel has a valid (finite, positive) depth.
    #[must_use]
    pub fn has_valid_depth(&self) -> bool {
        self.depth.iter().any(|&z| z.is_finite() && z > 0.0)
    }

    /// A borrowed view for the core.
    pub fn view(&self) -> Result<FrameView<'_>, CameraError> {
        FrameView::new(
            RgbView::new(self.width, self.height, &self.rgb)?,
            DepthView::new(self.width, self.height, &self.depth)?,
        )
    }
}

/// A readable RGB-D sequence.
pub trait Dataset: Send + Sync {
    /// The layout.
    fn format(&self) -> Format;
    /// The dataset folder.
    fn root(&self) -> &Path;
    /// Intrinsics of the delivered (preprocessed) frames.
    fn intrinsics(&self) -> Intrinsics;
    /// Number of frames.
    fn len(&self) -> usize;
    /// True when there are no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Loads frame `i` (`0 <= i < len()`).
    fn frame(&self, i: usize) -> Result<Frame>;
    /// Timestamp of frame `i` without loading images.
    fn timestamp(&self, i: usize) -> f64;
    /// Ground-truth pose of frame `i` without loading images.
    fn gt_pose(&self, i: usize) -> Option<Pose>;
    /// Iterates over all frames in order.
    fn frames(&self) -> Box<dyn Iterator<Item = Result<Frame>> + '_> {
        Box::new((0..self.len()).map(move |i| self.frame(i)))
    }
    /// The ground-truth trajectory (frames without a pose are skipped).
    fn gt_trajectory(&self) -> Trajectory {
        Trajectory {
            poses: (0..self.len())
                .filter_map(|i| {
                    self.gt_pose(i)
                        .map(|p| StampedPose::from_pose(self.timestamp(i), &p))
                })
                .collect(),
        }
    }
}

/// Where one frame's files are, as listed by a loader.
#[derive(Clone, Debug)]
pub struct FrameSource {
    /// Colour image.
    pub rgb: PathBuf,
    /// Depth image.
    pub depth: PathBuf,
    /// Timestamp, seconds.
    pub timestamp: f64,
    /// Ground-truth camera-to-world pose, already in the OpenCV convention.
    pub gt_pose: Option<Pose>,
}

/// The common loader: a list of frame files plus the layout's camera and depth encoding.
#[derive(Clone, Debug)]
pub struct Sequence {
    format: Format,
    root: PathBuf,
    /// Intrinsics of the stored images (before preprocessing).
    raw_intrinsics: Intrinsics,
    sources: Vec<FrameSource>,
    depth_scale: f32,
    invalid_depth: Vec<u16>,
    /// Resize colour to the depth size (ScanNet stores larger colour images).
    resize_color: bool,
    /// The lens's undistortion map, when the layout knows the lens.
    undistorter: Option<undistort::Undistorter>,
    /// The colour-to-depth resampling map ([`LoadOptions::color_intrinsics`]).
    color_registration: Option<undistort::Undistorter>,
    options: LoadOptions,
}

impl Sequence {
    /// Assembles a sequence (used by the format modules).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        format: Format,
        root: &Path,
        raw_intrinsics: Intrinsics,
        sources: Vec<FrameSource>,
        depth_scale: f32,
        invalid_depth: Vec<u16>,
        resize_color: bool,
        options: LoadOptions,
    ) -> Result<Self> {
        if sources.is_empty() {
            return Err(Error::dataset(root, "no frames found"));
        }
        if options.downscale == 0 {
            return Err(Error::Invalid("downscale must be at least 1".into()));
        }
        let k = raw_intrinsics.downscaled(options.downscale);
        if k.width <= 2 * options.crop || k.height <= 2 * options.crop {
            return Err(Error::Invalid(format!(
                "crop {} leaves no pixels of a {}x{} image",
                options.crop, k.width, k.height
            )));
        }
        let color_registration = match options.color_intrinsics.filter(|_| options.register_color) {
            Some([fx, fy, cx, cy]) => {
                let color = Intrinsics::new(fx, fy, cx, cy, raw_intrinsics.width, raw_intrinsics.height)
                    .map_err(|_| {
                        Error::Invalid(format!(
                            "dataset.color_intrinsics = [{fx}, {fy}, {cx}, {cy}]: the focal lengths must be finite and positive and the principal point finite"
                        ))
                    })?;
                Some(undistort::Undistorter::reprojection(
                    &raw_intrinsics,
                    &color,
                ))
            }
            None => None,
        };
        Ok(Self {
            format,
            root: root.to_path_buf(),
            raw_intrinsics,
            sources,
            depth_scale: options.depth_scale.unwrap_or(depth_scale),
            invalid_depth,
            resize_color,
            undistorter: None,
            color_registration,
            options,
        })
    }

    /// Undistorts every frame for a lens with distortion `d` (the stored
    /// images' camera), unless [`LoadOptions::undistort`] is off.
    #[must_use]
    pub fn with_distortion(mut self, d: &undistort::Distortion) -> Self {
        if self.options.undistort {
            self.undistorter = Some(undistort::Undistorter::new(&self.raw_intrinsics, d));
        }
        self
    }

    /// The frame files.
    #[must_use]
    pub fn sources(&self) -> &[FrameSource] {
        &self.sources
    }
}

impl Dataset for Sequence {
    fn format(&self) -> Format {
        self.format
    }
    fn root(&self) -> &Path {
        &self.root
    }
    fn intrinsics(&self) -> Intrinsics {
        self.raw_intrinsics
            .downscaled(self.options.downscale)
            .cropped(self.options.crop)
    }
    fn len(&self) -> usize {
        self.sources.len()
    }
    fn timestamp(&self, i: usize) -> f64 {
        self.sources[i].timestamp
    }
    fn gt_pose(&self, i: usize) -> Option<Pose> {
        self.sources[i].gt_pose
    }
    fn frame(&self, i: usize) -> Result<Frame> {
        let s = &self.sources[i];
        let (dw, dh, raw) = read_depth_u16(&s.depth)?;
        let (mut cw, mut ch, mut rgb) = read_rgb(&s.rgb)?;
        if self.resize_color && (cw, ch) != (dw, dh) {
            let img = image::RgbImage::from_raw(cw, ch, rgb).expect("decoded size");
            let r = image::imageops::resize(&img, dw, dh, image::imageops::FilterType::Triangle);
            (cw, ch, rgb) = (dw, dh, r.into_raw());
        }
        if (cw, ch) != (dw, dh) {
            return Err(Error::SizeMismatch {
                rgb: s.rgb.clone(),
                rgb_size: (cw, ch),
                depth: s.depth.clone(),
                depth_size: (dw, dh),
            });
        }
        let k = self.raw_intrinsics;
        if (dw, dh) != (k.width, k.height) {
            return Err(Error::image(
                &s.depth,
                format!(
                    "image is {dw}x{dh} but the intrinsics are for {}x{}",
                    k.width, k.height
                ),
            ));
        }
        let mut depth = depth_to_metres(&raw, self.depth_scale, &self.invalid_depth);
        if let Some(r) = &self.color_registration {
            rgb = r.rgb(&rgb);
        }
        if let Some(u) = &self.undistorter {
            (rgb, depth) = (u.rgb(&rgb), u.depth(&depth));
        }
        let (w, h, rgb, depth) = preprocess(dw, dh, rgb, depth, &self.options);
        Ok(Frame {
            index: i,
            timestamp: s.timestamp,
            width: w,
            height: h,
            rgb,
            depth,
            gt_pose: s.gt_pose,
        })
    }
}

/// Downscale then crop, as documented at the top of this module.
fn preprocess(
    w: u32,
    h: u32,
    rgb: Vec<u8>,
    depth: Vec<f32>,
    o: &LoadOptions,
) -> (u32, u32, Vec<u8>, Vec<f32>) {
    let (mut w, mut h, mut rgb, mut depth) = (w, h, rgb, depth);
    let f = o.downscale.max(1);
    if f > 1 {
        let (nw, nh) = ((w / f).max(1), (h / f).max(1));
        let mut r2 = vec![0u8; 3 * (nw * nh) as usize];
        let mut d2 = vec![0f32; (nw * nh) as usize];
        let mut vals = Vec::with_capacity((f * f) as usize);
        for y in 0..nh {
            for x in 0..nw {
                let mut acc = [0u32; 3];
                vals.clear();
                for dy in 0..f {
                    for dx in 0..f {
                        let i = ((y * f + dy) * w + x * f + dx) as usize;
                        for c in 0..3 {
                            acc[c] += rgb[3 * i + c] as u32;
                        }
                        if depth[i] > 0.0 {
                            vals.push(depth[i]);
                        }
                    }
                }
                let o = (y * nw + x) as usize;
                for c in 0..3 {
                    r2[3 * o + c] = ((acc[c] + f * f / 2) / (f * f)) as u8;
                }
                if !vals.is_empty() {
                    let lo = vals.iter().copied().fold(f32::INFINITY, f32::min);
                    let hi = vals.iter().copied().fold(0.0, f32::max);
                    d2[o] = if hi - lo <= 0.1 * lo {
                        vals.iter().sum::<f32>() / vals.len() as f32
                    } else {
                        lo
                    };
                }
            }
        }
        (w, h, rgb, depth) = (nw, nh, r2, d2);
    }
    let b = o.crop;
    if b > 0 {
        let (nw, nh) = (w - 2 * b, h - 2 * b);
        let mut r2 = Vec::with_capacity(3 * (nw * nh) as usize);
        let mut d2 = Vec::with_capacity((nw * nh) as usize);
        for y in b..h - b {
            let row = (y * w) as usize;
            r2.extend_from_slice(&rgb[3 * (row + b as usize)..3 * (row + (w - b) as usize)]);
            d2.extend_from_slice(&depth[row + b as usize..row + (w - b) as usize]);
        }
        (w, h, rgb, depth) = (nw, nh, r2, d2);
    }
    (w, h, rgb, depth)
}

/// Opens the dataset at `root`, detecting its layout unless `options.format` is set.
pub fn open(root: &Path, options: LoadOptions) -> Result<Box<dyn Dataset>> {
    let format = match options.format {
        Some(f) => f,
        None => Format::detect(root)?,
    };
    let seq = match format {
        Format::Tum => tum::open(root, options)?,
        Format::Replica => replica::open(root, options)?,
        Format::Scannet => scannet::open(root, options)?,
        Format::SevenScenes => sevenscenes::open(root, options)?,
        Format::Icl => icl::open(root, options)?,
    };
    Ok(Box::new(seq))
}

/// Parses a whitespace-separated matrix of `rows x cols` numbers from a text
/// file (blank lines and `#` comments ignored); errors name the file and line.
pub(crate) fn read_matrix(path: &Path, rows: usize, cols: usize) -> Result<Vec<f64>> {
    parse_matrix(&crate::io::read_text(path)?, path, rows, cols)
}

/// A whitespace-separated `rows x cols` matrix from the text of the file
/// `path` (7-Scenes `camera-intrinsics.txt`, ScanNet `intrinsic_depth.txt`),
/// row-major; errors name `path` and the line.
pub fn parse_matrix(text: &str, path: &Path, rows: usize, cols: usize) -> Result<Vec<f64>> {
    Ok(parse_matrix_lines(text, path, rows, cols)?
        .into_iter()
        .map(|(_, v)| v)
        .collect())
}

/// [`parse_matrix`], every number with its 1-based line.
fn parse_matrix_lines(
    text: &str,
    path: &Path,
    rows: usize,
    cols: usize,
) -> Result<Vec<(usize, f64)>> {
    let mut vals = Vec::with_capacity(rows * cols);
    let mut last_line = 1;
    for (line_no, line) in crate::dataset::trajectory::content_lines(text) {
        last_line = line_no;
        for tok in line.split_whitespace() {
            let v: f64 = tok
                .parse()
                .map_err(|_| Error::parse(path, line_no, format!("`{tok}` is not a number")))?;
            vals.push((line_no, v));
        }
    }
    if vals.len() != rows * cols {
        return Err(Error::parse(
            path,
            last_line,
            format!(
                "expected a {rows}x{cols} matrix ({} numbers), found {}",
                rows * cols,
                vals.len()
            ),
        ));
    }
    Ok(vals)
}

/// A camera-to-world pose from a 4x4 row-major matrix file. With
/// `infinite_marks_lost` (ScanNet, which writes `-inf` for frames it lost), a
/// matrix with infinite entries is `Ok(None)`; any other non-finite value
/// (NaN, or infinity elsewhere) is an error naming its line.
pub(crate) fn read_pose_file(path: &Path, infinite_marks_lost: bool) -> Result<Option<Pose>> {
    parse_pose_file(&crate::io::read_text(path)?, path, infinite_marks_lost)
}

/// [`read_pose_file`] of the text of the pose file `path` (7-Scenes
/// `frame-*.pose.txt`, ScanNet `pose/N.txt`).
pub fn parse_pose_file(text: &str, path: &Path, infinite_marks_lost: bool) -> Result<Option<Pose>> {
    let v = parse_matrix_lines(text, path, 4, 4)?;
    let nan = v.iter().find(|(_, x)| x.is_nan());
    let inf = v.iter().find(|(_, x)| x.is_infinite());
    match (nan, inf) {
        (None, Some(_)) if infinite_marks_lost => return Ok(None),
        (Some(&(line, x)), _) | (None, Some(&(line, x))) => {
            return Err(Error::parse(path, line, format!("non-finite value `{x}`")));
        }
        (None, None) => {}
    }
    for &(line, x) in [3, 7, 11].map(|i| &v[i]) {
        crate::dataset::trajectory::check_f32_translation(path, line, &[x])?;
    }
    let flat: Vec<f64> = v.iter().map(|&(_, x)| x).collect();
    let m = nalgebra::Matrix4::from_row_slice(&flat);
    let p = crate::dataset::trajectory::pose_from_matrix(&m)
        .ok_or_else(|| Error::parse(path, 1, "not a rigid transform"))?;
    Ok(Some(p.to_pose()))
}

/// Ground-truth poses of a layout with one pose file per frame (7-Scenes,
/// ScanNet), in the order of `paths`. When no frame has its file the dataset has
/// no ground truth (a user's own recording) and every pose is `None`. Otherwise
/// every frame must have one: a partial set is almost always an incomplete copy,
/// and ATE over the frames that happen to have poses (or a start at a pose file
/// that happens to exist) would be silently wrong, so the first missing file is
/// an error. `infinite_marks_lost` as in [`read_pose_file`].
pub(crate) fn read_pose_files(
    paths: &[PathBuf],
    infinite_marks_lost: bool,
) -> Result<Vec<Option<Pose>>> {
    let present = paths.iter().filter(|p| p.exists()).count();
    if present == 0 {
        return Ok(vec![None; paths.len()]);
    }
    paths
        .iter()
        .map(|p| {
            if p.exists() {
                read_pose_file(p, infinite_marks_lost)
            } else {
                Err(Error::dataset(
                    p,
                    format!(
                        "missing, but {present} of the {} frames have a pose file: ground truth \
                         must be given for every frame or for none (remove the pose files to run \
                         without ground truth)",
                        paths.len()
                    ),
                ))
            }
        })
        .collect()
}

/// Intrinsics from numbers, naming `path` on failure.
pub fn make_intrinsics(
    path: &Path,
    fx: f64,
    fy: f64,
    cx: f64,
    cy: f64,
    w: u32,
    h: u32,
) -> Result<Intrinsics> {
    // A principal point off the image is a wrong file (or the intrinsics of
    // another resolution), never a camera: every ray would be skewed.
    for (name, c, size) in [("cx", cx, w), ("cy", cy, h)] {
        if !(0.0..=f64::from(size)).contains(&c) {
            return Err(Error::dataset(
                path,
                format!(
                    "bad intrinsics: {name} = {c} lies outside the {w}x{h} image (allowed: 0 <= {name} <= {size})"
                ),
            ));
        }
    }
    Intrinsics::new(fx as f32, fy as f32, cx as f32, cy as f32, w, h)
        .map_err(|e| Error::dataset(path, format!("bad intrinsics: {e}")))
}

/// Size of an image file without decoding the pixels.
pub(crate) fn image_size(path: &Path) -> Result<(u32, u32)> {
    image::image_dimensions(path).map_err(|e| Error::image(path, e.to_string()))
}

/// Sorted `(number, path)` of the files in `dir` named `{prefix}{number}{suffix}`.
pub(crate) fn numbered_files(
    dir: &Path,
    prefix: &str,
    suffix: &str,
) -> Result<Vec<(u64, PathBuf)>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let e = e.map_err(|e| Error::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if let Some(num) = name
            .strip_prefix(prefix)
            .and_then(|r| r.strip_suffix(suffix))
            .and_then(|n| n.parse::<u64>().ok())
        {
            out.push((num, e.path()));
        }
    }
    out.sort();
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Found by the `dataset_text` fuzz target: a translation finite in f64
    /// became infinite in the delivered f32 pose.
    #[test]
    fn pose_file_translation_beyond_f32_is_an_error_naming_line_and_value() {
        let text = "1 0 0 0\n0 1 0 4.8e302\n0 0 1 0\n0 0 0 1\n";
        let e = parse_pose_file(text, Path::new("pose/0.txt"), true).unwrap_err();
        let msg = e.to_string();
        assert!(msg.contains("pose/0.txt") && msg.contains('2'), "{msg}");
        assert!(
            msg.contains("4.8e302") && msg.contains("32-bit float"),
            "{msg}"
        );
        let ok = parse_pose_file(&text.replace("4.8e302", "3e38"), Path::new("p"), true);
        assert!(ok.unwrap().unwrap().translation.is_finite());
    }

    #[test]
    fn downscale_does_not_invent_depth_across_edges_and_crop_cuts_borders() {
        // 4x2 image: left block depths 1.0 and 1.05 (agree), right block 1.0 and 3.0 (edge).
        let depth = vec![1.0, 1.05, 1.0, 3.0, 1.0, 1.05, 0.0, 3.0];
        let rgb: Vec<u8> = (0..24).map(|i| (i * 10) as u8).collect();
        let o = LoadOptions {
            downscale: 2,
            ..LoadOptions::default()
        };
        let (w, h, c, d) = preprocess(4, 2, rgb.clone(), depth.clone(), &o);
        assert_eq!((w, h), (2, 1));
        assert!((d[0] - 1.025).abs() < 1e-6, "mean of agreeing depths");
        assert_eq!(d[1], 1.0, "nearest depth at an edge, never 2.0");
        // red of the first block: pixels 0, 1, 4, 5 -> (0 + 30 + 120 + 150) / 4 = 75
        assert_eq!(c[0], 75);
        let o = LoadOptions {
            crop: 1,
            ..LoadOptions::default()
        };
        let big: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let (w, h, _, d) = preprocess(4, 4, vec![0; 48], big, &o);
        assert_eq!((w, h), (2, 2));
        assert_eq!(d, vec![5.0, 6.0, 9.0, 10.0]);
    }
}
