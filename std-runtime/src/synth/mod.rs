//! The synthetic scene generator: the analytic room of [`scene`] ray-cast into
//! RGB-D frames along a smooth trajectory, written in the TUM, Replica
//! (NICE-SLAM), ScanNet or 7-Scenes layout with ground-truth poses, a
//! ground-truth mesh (`gt_mesh.ply`) and exact surface samples (`gt_samples.ply`).
//!
//! Every layout also gets `gt_trajectory.txt` (TUM format, timestamps `i / fps`,
//! the timestamps the loaders assign) and `scene.json` (generator settings).

pub mod render;
pub mod scene;
pub mod write;

use glam::Vec3;
use qqslam_core::camera::{Intrinsics, Pose};
use serde::Serialize;

pub use write::{generate, Layout};

/// Settings of one generated sequence.
#[derive(Clone, Debug, Serialize)]
pub struct SynthParams {
    /// Number of frames.
    pub frames: usize,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Frame rate, Hz (timestamps are `i / fps`).
    pub fps: f64,
    /// Motion speed factor (1 = about 0.5 rad/s orbit, 0.15 m/s).
    pub speed: f32,
    /// Kinect-like axial depth noise.
    pub noise: bool,
    /// Fraction of depth pixels dropped at random (and grazing-angle holes) if > 0.
    pub holes: f32,
    /// Seed of every random choice.
    pub seed: u64,
    /// Voxel size of the ground-truth mesh, metres.
    pub gt_voxel: f32,
    /// Number of exact ground-truth surface samples.
    pub gt_samples: usize,
    /// Write `gt_mesh.ply` and `gt_samples.ply`.
    pub write_gt: bool,
}

impl Default for SynthParams {
    fn default() -> Self {
        Self {
            frames: 100,
            width: 320,
            height: 240,
            fps: 30.0,
            speed: 1.0,
            noise: false,
            holes: 0.0,
            seed: 0,
            gt_voxel: 0.02,
            gt_samples: 200_000,
            write_gt: true,
        }
    }
}

impl SynthParams {
    /// Checks every setting against its allowed range; the error names the
    /// command-line flag, the value and the range. Out-of-range values would
    /// otherwise hang the renderer (a zero or NaN frame rate makes every pose
    /// NaN), write files named `NaN.png`, or run out of memory.
    pub fn validate(&self) -> crate::Result<()> {
        fn bad(flag: &str, value: impl std::fmt::Display, allowed: &str) -> crate::Result<()> {
            Err(crate::Error::Invalid(format!(
                "{flag} {value}: out of range (allowed: {allowed})"
            )))
        }
        if !(1..=MAX_FRAMES).contains(&self.frames) {
            return bad("--frames", self.frames, &format!("1..={MAX_FRAMES}"));
        }
        for (flag, v) in [("--width", self.width), ("--height", self.height)] {
            if !(MIN_SIZE..=MAX_SIZE).contains(&v) {
                return bad(flag, v, &format!("{MIN_SIZE}..={MAX_SIZE} pixels"));
            }
        }
        // TUM depth stamps lie TUM_DEPTH_OFFSET after colour: frames must be
        // further apart than twice that for the nearest-stamp association to
        // pair each colour image with its own depth.
        if !(self.fps > 0.0 && self.fps <= MAX_FPS) {
            return bad("--fps", self.fps, &format!("0 < fps <= {MAX_FPS} Hz"));
        }
        if !(self.speed.is_finite() && self.speed.abs() <= MAX_SPEED) {
            return bad(
                "--speed",
                self.speed,
                &format!("-{MAX_SPEED} <= speed <= {MAX_SPEED}"),
            );
        }
        if !(0.0..1.0).contains(&self.holes) {
            return bad(
                "--holes",
                self.holes,
                "0 <= holes < 1, a fraction of pixels",
            );
        }
        if !(MIN_GT_VOXEL..=MAX_GT_VOXEL).contains(&self.gt_voxel) {
            return bad(
                "--gt-voxel",
                self.gt_voxel,
                &format!("{MIN_GT_VOXEL} <= voxel <= {MAX_GT_VOXEL} m"),
            );
        }
        if !(1..=MAX_GT_SAMPLES).contains(&self.gt_samples) {
            return bad(
                "--gt-samples",
                self.gt_samples,
                &format!("1..={MAX_GT_SAMPLES}"),
            );
        }
        Ok(())
    }
}

/// Most frames of one sequence (7-Scenes and Replica names hold six digits).
pub const MAX_FRAMES: usize = 1_000_000;
/// Smallest image side, pixels.
pub const MIN_SIZE: u32 = 8;
/// Largest image side, pixels (a frame's buffers stay below 1 GiB).
pub const MAX_SIZE: u32 = 8192;
/// Highest frame rate, Hz (see [`SynthParams::validate`]).
pub const MAX_FPS: f64 = 200.0;
/// Largest speed factor (at 1 the camera turns about 0.5 rad/s).
pub const MAX_SPEED: f32 = 100.0;
/// Finest ground-truth mesh voxel, metres (marching cubes over the room stays
/// below a billion cells).
pub const MIN_GT_VOXEL: f32 = 0.005;
/// Coarsest ground-truth mesh voxel, metres (the table still has a surface).
pub const MAX_GT_VOXEL: f32 = 0.5;
/// Most ground-truth surface samples.
pub const MAX_GT_SAMPLES: usize = 10_000_000;

/// Pinhole intrinsics of the generator (horizontal field of view about 64 degrees,
/// principal point at the image centre).
#[must_use]
pub fn intrinsics(width: u32, height: u32) -> Intrinsics {
    let f = 0.8 * width as f32;
    Intrinsics::new(
        f,
        f,
        (width as f32 - 1.0) * 0.5,
        (height as f32 - 1.0) * 0.5,
        width,
        height,
    )
    .expect("valid synthetic intrinsics")
}

/// Camera-to-world pose (OpenCV axes) at `eye` looking at `target`, world z up.
#[must_use]
pub fn look_at(eye: Vec3, target: Vec3) -> Pose {
    let z = (target - eye).normalize();
    let x = z.cross(Vec3::Z).normalize();
    let y = z.cross(x);
    Pose {
        rotation: glam::Mat3::from_cols(x, y, z),
        translation: eye,
    }
}

/// The smooth ground-truth trajectory: an orbit of radius 0.9 m around the
/// room centre at 1.2-1.4 m height, looking at a slowly moving point near the
/// table, at angle `0.5 * speed * t` rad.
#[must_use]
pub fn trajectory(p: &SynthParams) -> Vec<Pose> {
    (0..p.frames)
        .map(|i| {
            let t = i as f32 / p.fps as f32;
            let a = 0.5 * p.speed * t - 0.6;
            let eye = Vec3::new(0.9 * a.cos(), 0.9 * a.sin(), 1.3 + 0.1 * (3.0 * a).sin());
            let target = Vec3::new(
                0.2 - 0.7 * (a + 0.4).cos(),
                0.1 - 0.7 * (a + 0.4).sin(),
                0.55 + 0.1 * (2.0 * a).cos(),
            );
            look_at(eye, target)
        })
        .collect()
}
