//! Every text file of every dataset layout, and the trajectory files, through
//! the parser its loader calls: the first input byte picks the parser, the
//! rest is the file's text. Parsed values go on into what the loaders do next
//! (intrinsics, poses, ATE, writing and re-reading): errors, never panics.

use qqslam::dataset::trajectory::{parse_pose_arg, Trajectory};
use qqslam::dataset::{icl, make_intrinsics, parse_matrix, parse_pose_file, replica, tum};
use qqslam::eval::ate::ate;
use std::path::Path;

/// Number of parsers the first byte chooses from.
pub const PARSERS: u8 = 12;

pub fn run(data: &[u8]) {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let text = String::from_utf8_lossy(rest);
    let text = text.as_ref();
    match which % PARSERS {
        0 => {
            if let Ok(list) = tum::parse_list(text, Path::new("seq/rgb.txt")) {
                assert!(!list.is_empty(), "an accepted list has entries");
                assert!(
                    list.windows(2).all(|w| w[0].1 < w[1].1),
                    "accepted timestamps increase"
                );
            }
        }
        1 => {
            let _ = tum::parse_intrinsics(text, Path::new("seq/intrinsics.txt"), 640, 480);
        }
        2 => trajectory(Trajectory::parse_tum(text, Path::new("groundtruth.txt"))),
        3 => trajectory(Trajectory::parse_replica(text, Path::new("traj.txt"), 30.0)),
        4 => trajectory(Trajectory::parse_any(text, Path::new("estimate.txt"), 30.0)),
        5 => {
            if let Ok(poses) = icl::parse_poses(text, Path::new("pose.txt")) {
                for p in poses {
                    assert!(p.rotation.is_finite() && p.translation.is_finite());
                }
            }
        }
        6 => pose_file(text, Path::new("frame-000000.pose.txt"), false),
        7 => pose_file(text, Path::new("pose/0.txt"), true),
        8 => {
            // 7-Scenes camera-intrinsics.txt, read as its loader reads it.
            let f = Path::new("camera-intrinsics.txt");
            if let Ok(m) = parse_matrix(text, f, 3, 3) {
                let _ = make_intrinsics(f, m[0], m[4], m[2], m[5], 640, 480);
            }
        }
        9 => {
            // ScanNet intrinsic/intrinsic_depth.txt.
            let f = Path::new("intrinsic/intrinsic_depth.txt");
            if let Ok(m) = parse_matrix(text, f, 4, 4) {
                let _ = make_intrinsics(f, m[0], m[5], m[2], m[6], 640, 480);
            }
        }
        10 => {
            let f = Path::new("cam_params.json");
            if let Ok((w, h, fx, fy, cx, cy, _)) = replica::parse_cam_params(text, f) {
                let _ = make_intrinsics(f, fx, fy, cx, cy, w, h);
            }
        }
        _ => {
            // `--first-pose`: only text with two or more numbers' worth of
            // tokens, since a single token is taken as a file name to open.
            let tokens = text
                .split(|c: char| c.is_whitespace() || c == ',')
                .filter(|s| !s.is_empty())
                .count();
            if tokens > 1 {
                if let Ok(p) = parse_pose_arg(text) {
                    let _ = p.to_pose();
                }
            }
        }
    }
}

fn pose_file(text: &str, path: &Path, infinite_marks_lost: bool) {
    if let Ok(Some(p)) = parse_pose_file(text, path, infinite_marks_lost) {
        assert!(p.rotation.is_finite() && p.translation.is_finite());
    }
}

/// What the evaluation does with a trajectory file: poses, ATE against itself,
/// and written in both formats, each of which must read back.
fn trajectory(parsed: qqslam::Result<Trajectory>) {
    let Ok(t) = parsed else {
        return;
    };
    for p in &t.poses {
        let _ = p.to_pose();
    }
    let _ = ate(&t, &t, 0.02, true);
    let path = Path::new("written.txt");
    let again = Trajectory::parse_tum(&t.to_tum_string(), path);
    assert!(again.is_ok(), "written TUM text reads back: {again:?}");
    let again = Trajectory::parse_replica(&t.to_replica_string(), path, 30.0);
    assert!(again.is_ok(), "written Replica text reads back: {again:?}");
}
