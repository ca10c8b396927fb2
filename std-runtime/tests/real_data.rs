//! Accuracy on real Kinect frames cannot slip unseen: SLAM on the first 100
//! frames of 7-Scenes RedKitchen 600-799 with the `7scenes` preset and the
//! default seed, ATE and Sim(3) scale within bounds near the figures measured
//! when the bounds were set (docs/RESULTS.md).
//!
//! The frames live in `../shared/data` beside the repository, not in it; the
//! test says loudly that it skipped when they are absent (or set
//! `QQSLAM_SHARED_DATA` to the folder holding `7scenes-redkitchen-600-799`).

use qqslam::config::Config;
use qqslam::engine::pipeline::{run, Mode, RunOptions};
use std::path::{Path, PathBuf};

const SEGMENT: &str = "7scenes-redkitchen-600-799";
/// ATE RMSE bound, metres (measured: 1.09 cm).
const MAX_ATE: f64 = 0.013;
/// Bound on |Sim(3) scale - 1| (measured: scale 1.0129).
const MAX_SCALE_ERROR: f64 = 0.02;

fn segment() -> Option<PathBuf> {
    let root = std::env::var_os("QQSLAM_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    let dir = root.join(SEGMENT);
    dir.is_dir().then_some(dir)
}

#[test]
fn redkitchen_100_frames_track_within_bounds() {
    let Some(dir) = segment() else {
        eprintln!(
            "SKIPPED: real-data regression test: {SEGMENT} not found in ../shared/data \
             (set QQSLAM_SHARED_DATA to run it)"
        );
        return;
    };
    let cfg = Config::resolve(
        Some("7scenes"),
        None,
        &["dataset.max_frames=100".to_string()],
    )
    .expect("the 7scenes preset resolves");
    let out = tempfile::tempdir().unwrap();
    let opts = RunOptions {
        out: out.path().join("run"),
        threads: 2,
        force: false,
        quiet: true,
        no_mesh: true,
        mesh_raw: false,
        no_map: true,
        identity_start: false,
        first_pose: None,
        gt_keyframes: false,
    };
    let s = run(&cfg, &dir, Mode::Slam, &opts).expect("SLAM on the real segment");
    assert_eq!(s.frames, 100);
    let ate = s.ate.as_ref().expect("the segment has ground truth");
    eprintln!(
        "{SEGMENT}, 100 frames: ATE {:.2} cm, Sim(3) scale {:.4}, first tracked frame {:.1} s, {:.2} fps",
        ate.rmse * 100.0,
        ate.sim3_scale,
        s.first_tracked_seconds.unwrap_or(f64::NAN),
        s.fps
    );
    assert!(
        ate.rmse < MAX_ATE,
        "ATE {:.2} cm above the bound {:.2} cm",
        ate.rmse * 100.0,
        MAX_ATE * 100.0
    );
    assert!(
        (ate.sim3_scale - 1.0).abs() < MAX_SCALE_ERROR,
        "Sim(3) scale {:.4} outside 1 +- {MAX_SCALE_ERROR}",
        ate.sim3_scale
    );
    assert_eq!(s.fallbacks, 0, "no frame should fall back");
}
