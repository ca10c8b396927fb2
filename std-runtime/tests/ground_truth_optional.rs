//! Datasets without ground truth (a user's own recording): every layout loads
//! and is detected without its ground-truth files, `qqslam run` works on one
//! end to end, the commands that need poses refuse it early and clearly, and a
//! ground-truth file that exists but is damaged is still an error naming the
//! file and line.

mod common;

use common::copy_fixture;
use qqslam::dataset::{self, Dataset, Format, LoadOptions};
use std::path::Path;
use std::process::Command;

/// Each layout's fixture and the ground-truth files its loader reads.
const LAYOUTS: &[(&str, Format, &[&str])] = &[
    ("synthetic-tum", Format::Tum, &["groundtruth.txt"]),
    ("synthetic-replica", Format::Replica, &["traj.txt"]),
    ("synthetic-scannet", Format::Scannet, &["pose"]),
    (
        "synthetic-7scenes",
        Format::SevenScenes,
        &[
            "frame-000000.pose.txt",
            "frame-000001.pose.txt",
            "frame-000002.pose.txt",
            "frame-000003.pose.txt",
        ],
    ),
    ("icl-nuim-livingroom-5", Format::Icl, &["pose.txt"]),
];

fn remove(root: &Path, name: &str) {
    let p = root.join(name);
    if p.is_dir() {
        std::fs::remove_dir_all(&p).unwrap();
    } else {
        std::fs::remove_file(&p).unwrap();
    }
}

/// A copy of `fixture` without the ground-truth files its loader reads.
fn without_gt(fixture: &str) -> tempfile::TempDir {
    let (_, _, files) = LAYOUTS.iter().find(|l| l.0 == fixture).unwrap();
    let dir = copy_fixture(fixture);
    for f in *files {
        remove(dir.path(), f);
    }
    dir
}

fn load_err(root: &Path) -> String {
    match dataset::open(root, LoadOptions::default()) {
        Ok(_) => panic!(
            "{} loaded although its ground truth is damaged",
            root.display()
        ),
        Err(e) => e.to_string(),
    }
}

fn check_no_gt(d: &dyn Dataset, with_gt: &dyn Dataset, name: &str) {
    assert_eq!(d.len(), with_gt.len(), "{name}");
    assert_eq!(d.intrinsics(), with_gt.intrinsics(), "{name}");
    for i in 0..d.len() {
        assert!(d.gt_pose(i).is_none(), "{name} frame {i}");
        assert_eq!(d.timestamp(i), with_gt.timestamp(i), "{name} frame {i}");
    }
    assert!(d.gt_trajectory().is_empty(), "{name}");
    let f = d.frame(0).unwrap();
    let g = with_gt.frame(0).unwrap();
    assert!(f.gt_pose.is_none() && g.gt_pose.is_some(), "{name}");
    assert_eq!(
        (f.rgb, f.depth),
        (g.rgb, g.depth),
        "{name}: the images are the same"
    );
}

/// Loads `name` without its ground truth, detected and with `--format`.
fn loads_and_is_detected_without_gt(name: &str) {
    let &(_, format, _) = LAYOUTS.iter().find(|l| l.0 == name).unwrap();
    let with_gt = dataset::open(&common::fixture(name), LoadOptions::default()).unwrap();
    let dir = without_gt(name);
    assert_eq!(Format::detect(dir.path()).unwrap(), format, "{name}");
    let d =
        dataset::open(dir.path(), LoadOptions::default()).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(d.format(), format, "{name}");
    check_no_gt(d.as_ref(), with_gt.as_ref(), name);
    // --format skips the detection and must not need ground truth either.
    let forced = LoadOptions {
        format: Some(format),
        ..LoadOptions::default()
    };
    let d = dataset::open(dir.path(), forced).unwrap_or_else(|e| panic!("{name}: {e}"));
    check_no_gt(d.as_ref(), with_gt.as_ref(), name);
}

#[test]
fn tum_without_groundtruth_txt() {
    loads_and_is_detected_without_gt("synthetic-tum");
}

#[test]
fn replica_without_traj_txt() {
    loads_and_is_detected_without_gt("synthetic-replica");
}

#[test]
fn scannet_without_pose_folder() {
    loads_and_is_detected_without_gt("synthetic-scannet");
}

#[test]
fn sevenscenes_without_pose_files() {
    loads_and_is_detected_without_gt("synthetic-7scenes");
}

#[test]
fn icl_nuim_without_pose_txt() {
    loads_and_is_detected_without_gt("icl-nuim-livingroom-5");
}

#[test]
fn some_pose_files_missing_is_an_error_naming_the_first() {
    let dir = copy_fixture("synthetic-7scenes");
    remove(dir.path(), "frame-000002.pose.txt");
    remove(dir.path(), "frame-000003.pose.txt");
    let e = load_err(dir.path());
    assert!(
        e.contains("frame-000002.pose.txt")
            && !e.contains("frame-000003")
            && e.contains("or for none"),
        "{e}"
    );
    assert!(e.contains("2 of the 4 frames"), "{e}");
    let dir = copy_fixture("synthetic-scannet");
    remove(dir.path(), "pose/1.txt");
    let e = load_err(dir.path());
    assert!(e.contains("pose/1.txt") && e.contains("or for none"), "{e}");
    // An empty pose/ folder is no ground truth at all.
    let dir = without_gt("synthetic-scannet");
    std::fs::create_dir(dir.path().join("pose")).unwrap();
    let d = dataset::open(dir.path(), LoadOptions::default()).unwrap();
    assert!((0..d.len()).all(|i| d.gt_pose(i).is_none()));
}

/// Replaces line `line` (1-based) of `path` with `with`.
fn replace_line(path: &Path, line: usize, with: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    let out: String = text
        .lines()
        .enumerate()
        .map(|(i, l)| format!("{}\n", if i + 1 == line { with } else { l }))
        .collect();
    std::fs::write(path, out).unwrap();
}

#[test]
fn damaged_ground_truth_is_an_error_naming_file_and_line() {
    // TUM: a NaN on line 4 (after the header comment).
    let dir = copy_fixture("synthetic-tum");
    let gt = dir.path().join("groundtruth.txt");
    let text = std::fs::read_to_string(&gt).unwrap();
    let n = text.lines().position(|l| !l.starts_with('#')).unwrap() + 3;
    replace_line(&gt, n, "0.1 nan 0 0 0 0 0 1");
    let e = load_err(dir.path());
    assert!(
        e.contains(&format!("groundtruth.txt:{n}:")) && e.contains("non-finite"),
        "{e}"
    );

    // Replica: a NaN entry on line 5 of traj.txt.
    let dir = copy_fixture("synthetic-replica");
    replace_line(
        &dir.path().join("traj.txt"),
        5,
        "1 0 0 nan 0 1 0 0 0 0 1 0 0 0 0 1",
    );
    let e = load_err(dir.path());
    assert!(e.contains("traj.txt:5:"), "{e}");

    // 7-Scenes: NaN or infinity in a pose file (no "lost frame" convention there).
    for bad in ["nan", "inf", "-inf"] {
        let dir = copy_fixture("synthetic-7scenes");
        let p = dir.path().join("frame-000001.pose.txt");
        replace_line(&p, 2, &format!("0 1 0 {bad}"));
        let e = load_err(dir.path());
        assert!(
            e.contains("frame-000001.pose.txt:2:") && e.contains("non-finite"),
            "{bad}: {e}"
        );
    }

    // ScanNet: NaN is damage; an all -inf matrix is its mark of a lost frame.
    let dir = copy_fixture("synthetic-scannet");
    replace_line(&dir.path().join("pose/2.txt"), 3, "0 0 1 NaN");
    let e = load_err(dir.path());
    assert!(
        e.contains("pose/2.txt:3:") && e.contains("non-finite"),
        "{e}"
    );
    let lost = "-inf -inf -inf -inf\n".repeat(4);
    std::fs::write(dir.path().join("pose/2.txt"), lost).unwrap();
    let d = dataset::open(dir.path(), LoadOptions::default()).unwrap();
    assert!(d.gt_pose(2).is_none() && d.gt_pose(1).is_some() && d.gt_pose(3).is_some());

    // ICL-NUIM: NaN, a wrong count, a zero quaternion, too few poses.
    for (line, says) in [
        ("0 0 -2 0 0 0 nan", "non-finite"),
        ("0 0 -2 0 0 1", "found 6 numbers"),
        ("0 0 -2 0 0 0 0", "zero quaternion"),
    ] {
        let dir = copy_fixture("icl-nuim-livingroom-5");
        replace_line(&dir.path().join("pose.txt"), 3, line);
        let e = load_err(dir.path());
        assert!(e.contains("pose.txt:3:") && e.contains(says), "{line}: {e}");
    }
    let dir = copy_fixture("icl-nuim-livingroom-5");
    let p = dir.path().join("pose.txt");
    let keep: String = std::fs::read_to_string(&p)
        .unwrap()
        .lines()
        .take(3)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&p, keep).unwrap();
    let e = load_err(dir.path());
    assert!(e.contains("pose.txt:3:") && e.contains("truncated"), "{e}");
}

fn qqslam(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_qqslam"))
        .args(args)
        .output()
        .expect("run qqslam");
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Settings that keep a debug-build run short.
const SMALL: &[&str] = &[
    "--set",
    "mapping.first_iterations=30",
    "--set",
    "mapping.iterations=5",
    "--set",
    "mapping.rays=512",
    "--set",
    "mapping.first_rays=512",
    "--set",
    "tracking.rays=256",
    "--set",
    "tracking.iterations=5",
    "--set",
    "tracking.warmup_iterations=5",
    "--set",
    "tsdf.resolution=32",
    "--set",
    "encoding.hash_log2_table_size=12",
    "--set",
    "encoding.voxel=0.08",
];

#[test]
fn run_without_ground_truth_writes_everything_but_ate() {
    let data = without_gt("synthetic-7scenes");
    let out = tempfile::tempdir().unwrap();
    let mut args = vec![
        "run",
        s(data.path()),
        "--out",
        s(out.path()),
        "-q",
        "--no-map",
        "--force",
        "--first-pose",
        "0.5 -0.25 1 0 0 0 1",
    ];
    args.extend_from_slice(SMALL);
    let (ok, stdout, err) = qqslam(&args);
    assert!(ok, "{err}");
    let note = format!(
        "no ground truth in {}: ATE not computed",
        data.path().display()
    );
    assert_eq!(stdout.matches(&note).count(), 1, "{stdout}");
    assert!(!stdout.contains("ATE RMSE"), "{stdout}");
    let traj =
        qqslam::dataset::trajectory::Trajectory::read_tum(&out.path().join("trajectory.txt"))
            .unwrap();
    assert_eq!(traj.len(), 4);
    assert!(traj
        .poses
        .iter()
        .all(|p| p.translation.iter().all(|x| x.is_finite())));
    // The run started at the given pose, not at the identity.
    let t0 = traj.poses[0].translation;
    assert!(
        (t0 - nalgebra::Vector3::new(0.5, -0.25, 1.0)).norm() < 0.05,
        "{t0}"
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("metrics.json")).unwrap())
            .unwrap();
    assert!(m.get("ate").is_some_and(|a| a.is_null()), "{m}");
    assert_eq!(m["ground_truth_poses"].as_u64(), Some(0));
    assert_eq!(m["frames"].as_u64(), Some(4));
    for f in [
        "frames.json",
        "trajectory.png",
        "losses.png",
        "mesh.ply",
        "mesh_view.png",
    ] {
        assert!(out.path().join(f).is_file(), "{f} missing");
    }
    // The plot shows the estimate (red) and no ground truth (green).
    let plot = image::open(out.path().join("trajectory.png"))
        .unwrap()
        .to_rgb8();
    let has = |c: [u8; 3]| plot.pixels().any(|p| p.0 == c);
    let rgb = |c: plotters::style::RGBColor| [c.0, c.1, c.2];
    assert!(has(rgb(qqslam::report::plot::EST)) && !has(rgb(qqslam::report::plot::GT)));
}

#[test]
fn commands_that_need_poses_refuse_a_dataset_without_them_early() {
    let data = without_gt("synthetic-tum");
    let d = s(data.path());
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out");
    let o = s(&out);
    let (ok, _, err) = qqslam(&["reconstruct", d, "--out", o, "-q"]);
    assert!(
        !ok && err.contains(d) && err.contains("no ground-truth poses"),
        "{err}"
    );
    assert!(err.contains("reconstruct"), "{err}");
    let (ok, _, err) = qqslam(&["run", d, "--out", o, "-q", "--gt-keyframes"]);
    assert!(
        !ok && err.contains(d) && err.contains("--gt-keyframes"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written before the refusal");
    let est = common::fixture("synthetic-tum/gt_trajectory.txt");
    let (ok, _, err) = qqslam(&["eval", "--dataset", d, "--est", s(&est)]);
    assert!(
        !ok && err.contains("no ground-truth poses") && err.contains("--gt"),
        "{err}"
    );
    let mesh = common::fixture("synthetic-tum/gt_mesh.ply");
    let (ok, _, err) = qqslam(&[
        "eval",
        "--dataset",
        d,
        "--mesh",
        s(&mesh),
        "--gt-mesh",
        s(&mesh),
        "--cull",
    ]);
    assert!(
        !ok && err.contains("no ground-truth poses") && err.contains("cull"),
        "{err}"
    );
    // track-check refuses before it reads the map (which does not even exist here).
    let (ok, _, err) = qqslam(&["track-check", "/nonexistent/map.qqm", d]);
    assert!(
        !ok && err.contains("no ground-truth poses") && err.contains(d),
        "{err}"
    );
    // A bad --first-pose is refused before anything runs.
    let (ok, _, err) = qqslam(&["run", d, "--out", o, "-q", "--first-pose", "0 0 0 0 0 0 0"]);
    assert!(
        !ok && err.contains("--first-pose") && err.contains("zero"),
        "{err}"
    );
    let (ok, _, err) = qqslam(&["run", d, "--out", o, "-q", "--first-pose", "1 2 3"]);
    assert!(
        !ok && err.contains("--first-pose") && err.contains("found 3"),
        "{err}"
    );
    let (ok, _, err) = qqslam(&[
        "reconstruct",
        d,
        "--out",
        o,
        "--first-pose",
        "0 0 0 0 0 0 1",
    ]);
    assert!(!ok && err.contains("--first-pose"), "{err}");
    assert!(!out.exists(), "nothing is written before the refusal");
    // Ground truth for the first 12 of the 20 frames only (TUM allows it).
    let part = copy_fixture("synthetic-tum");
    let gt = part.path().join("groundtruth.txt");
    let keep: String = std::fs::read_to_string(&gt)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .take(12)
        .map(|l| format!("{l}\n"))
        .collect();
    std::fs::write(&gt, keep).unwrap();
    let (ok, _, err) = qqslam(&["reconstruct", s(part.path()), "--out", o, "-q"]);
    assert!(
        !ok && err.contains("8 of the 20 frames have no ground-truth pose (the first: frame 12"),
        "{err}"
    );
    assert!(!out.exists(), "nothing is written before the refusal");
}

#[test]
fn a_missing_file_is_reported_with_the_os_reason_once() {
    let dir = copy_fixture("synthetic-scannet");
    remove(dir.path(), "intrinsic/intrinsic_depth.txt");
    let (ok, _, err) = qqslam(&["info", s(dir.path())]);
    let os = std::fs::read(dir.path().join("intrinsic/intrinsic_depth.txt"))
        .unwrap_err()
        .to_string();
    assert!(!ok && err.contains("intrinsic_depth.txt"), "{err}");
    assert_eq!(err.matches(&os).count(), 1, "{err}");
}
