//! Runs with more keyframes than the keyframe store has slots: the oldest slots
//! are given to new keyframes, and a frame tracked against a retired keyframe
//! must keep its own pose, not take the pose of whichever keyframe holds its
//! old slot now.

mod common;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;

/// Positions of a TUM trajectory file by timestamp (milliseconds).
fn positions(path: &Path) -> BTreeMap<i64, [f64; 3]> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            ((v[0] * 1e3).round() as i64, [v[1], v[2], v[3]])
        })
        .collect()
}

#[test]
fn frames_tracked_against_retired_keyframes_keep_their_poses() {
    let fixture = common::fixture("synthetic-tum");
    let gt = positions(&fixture.join("gt_trajectory.txt"));
    for schedule in ["concurrent", "ray-parallel"] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("out");
        // 6 keyframes through 3 slots: 3 are retired before the end.
        let o = Command::new(env!("CARGO_BIN_EXE_qqslam"))
            .args(["run", "-q", fixture.to_str().unwrap(), "-o"])
            .arg(&out)
            .args([
                "--max-frames",
                "12",
                "--no-mesh",
                "--no-map",
                "--schedule",
                schedule,
            ])
            .args(["--set", "mapping.max_keyframes=3"])
            .args([
                "--set",
                "mapping.keyframe_every=2",
                "--set",
                "mapping.every=2",
            ])
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let est = positions(&out.join("trajectory.txt"));
        assert_eq!(est.len(), 12);
        for (t, p) in &est {
            let g = gt[t];
            let err = (0..3).map(|d| (p[d] - g[d]).powi(2)).sum::<f64>().sqrt();
            // The room's camera moves about 6 cm between these keyframes.
            assert!(
                err < 0.03,
                "{schedule}: frame at {t} ms is {:.1} cm from the ground truth",
                err * 100.0
            );
        }
    }
}
