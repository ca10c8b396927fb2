//! Hostile input to the `qqslam` binary: each case must end in a clear error
//! naming the file, key or value at fault, never a panic, a hang or silently
//! wrong output.

mod common;

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What one run of the binary did.
struct Outcome {
    /// Exit code, `None` when it was killed for taking too long.
    code: Option<i32>,
    stdout: String,
    stderr: String,
}

/// Runs `qqslam args`, killing it after `limit` (a hang is a failure, not a stuck test).
fn qqslam_within(args: &[&str], limit: Duration) -> Outcome {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qqslam"))
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("run qqslam");
    let start = Instant::now();
    let killed = loop {
        if child.try_wait().expect("wait for qqslam").is_some() {
            break false;
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            break true;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let out = child.wait_with_output().expect("collect qqslam output");
    Outcome {
        code: if killed { None } else { out.status.code() },
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

fn qqslam(args: &[&str]) -> Outcome {
    qqslam_within(args, Duration::from_secs(60))
}

/// Asserts a clean failure (exit 1, not a panic's 101 or a kill) whose message
/// contains every one of `needles`.
fn assert_error(o: &Outcome, needles: &[&str]) {
    assert_eq!(
        o.code,
        Some(1),
        "expected exit 1 (None = killed after the time limit)\nstdout: {}\nstderr: {}",
        o.stdout,
        o.stderr
    );
    for n in needles {
        assert!(o.stderr.contains(n), "stderr lacks `{n}`:\n{}", o.stderr);
    }
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A binary little-endian PLY point cloud of `points`.
fn write_points_ply(path: &Path, points: &[[f32; 3]]) {
    let mut b = format!(
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nend_header\n",
        points.len()
    )
    .into_bytes();
    for p in points {
        for c in p {
            b.extend_from_slice(&c.to_le_bytes());
        }
    }
    std::fs::write(path, b).unwrap();
}

#[test]
fn eval_rejects_a_mesh_with_a_non_finite_vertex_naming_file_index_and_value() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.ply");
    write_points_ply(&good, &[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]);
    for (name, bad_value, shown) in [
        ("nan.ply", f32::NAN, "NaN"),
        ("inf.ply", f32::INFINITY, "inf"),
        ("neginf.ply", f32::NEG_INFINITY, "-inf"),
    ] {
        let bad = dir.path().join(name);
        write_points_ply(
            &bad,
            &[[0.0, 0.0, 0.0], [1.0, bad_value, 0.0], [0.0, 1.0, 0.0]],
        );
        for (mesh, gt) in [(&bad, &good), (&good, &bad)] {
            let o = qqslam(&["eval", "-q", "--mesh", s(mesh), "--gt-mesh", s(gt)]);
            assert_error(&o, &[name, "vertex 1", shown, "y"]);
        }
    }
}

/// `qqslam synth` into a fresh folder with small images and `extra` arguments
/// (which replace the defaults of the same flags).
fn synth_with(extra: &[&str]) -> (Outcome, tempfile::TempDir) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seq");
    let mut args = vec!["synth", "-q", "--out", s(&out), "--no-gt"];
    for (flag, value) in [("--frames", "3"), ("--width", "32"), ("--height", "24")] {
        if !extra.iter().any(|a| a.split('=').next() == Some(flag)) {
            args.extend_from_slice(&[flag, value]);
        }
    }
    args.extend_from_slice(extra);
    let o = qqslam_within(&args, Duration::from_secs(20));
    (o, dir)
}

#[test]
fn synth_rejects_out_of_range_arguments_naming_flag_value_and_range() {
    for (flag, value) in [
        ("--fps", "0"),
        ("--fps", "-30"),
        ("--fps", "nan"),
        ("--fps", "inf"),
        ("--speed", "nan"),
        ("--speed", "inf"),
        ("--holes", "2"),
        ("--holes", "-0.5"),
        ("--holes", "nan"),
        ("--gt-voxel", "0"),
        ("--gt-voxel", "nan"),
        ("--gt-samples", "0"),
        ("--frames", "0"),
        ("--width", "4"),
        ("--height", "100000"),
    ] {
        // `--flag=value`: a separate "-30" would be taken for a flag.
        let (o, dir) = synth_with(&[&format!("{flag}={value}")]);
        assert_error(&o, &[flag, "allowed"]);
        assert!(
            o.stderr.to_lowercase().contains(value),
            "stderr lacks the value {value}: {}",
            o.stderr
        );
        assert!(
            !dir.path().join("seq").exists(),
            "{flag} {value}: nothing may be written"
        );
    }
    // The ground-truth settings are checked whether or not they are used.
    let (o, _dir) = synth_with(&["--gt-voxel=-1"]);
    assert_error(&o, &["--gt-voxel", "-1"]);
}

#[test]
fn synth_accepts_the_edges_of_the_allowed_ranges() {
    for extra in [
        &["--fps", "1", "--speed", "0"][..],
        &["--holes", "0.5", "--speed=-2"][..],
        &["--width", "8", "--height", "8"][..],
    ] {
        let (o, _dir) = synth_with(extra);
        assert_eq!(o.code, Some(0), "{extra:?}: {}", o.stderr);
    }
}

/// A copy of `fixtures/<name>` in a temporary folder, with its path.
fn fixture_copy(name: &str) -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = common::copy_fixture(name);
    let root = dir.path().to_path_buf();
    (dir, root)
}

/// Replaces line `line` (1-based) of the text file `path` with `text`.
fn replace_line(path: &Path, line: usize, text: &str) {
    let old = std::fs::read_to_string(path).unwrap();
    let mut lines: Vec<String> = old.lines().map(str::to_string).collect();
    lines[line - 1] = text.to_string();
    std::fs::write(path, lines.join("\n") + "\n").unwrap();
}

#[test]
fn a_nan_in_a_7scenes_pose_file_is_an_error_naming_file_and_line() {
    let (_dir, root) = fixture_copy("synthetic-7scenes");
    let pose = root.join("frame-000002.pose.txt");
    replace_line(&pose, 2, "0 1 nan 0.5");
    let o = qqslam(&["info", s(&root)]);
    assert_error(&o, &["frame-000002.pose.txt:2", "NaN"]);
}

#[test]
fn seven_scenes_without_intrinsics_at_a_non_kinect_size_asks_for_them() {
    let (_dir, root) = fixture_copy("synthetic-7scenes");
    std::fs::remove_file(root.join("camera-intrinsics.txt")).unwrap();
    // The fixture's frames are 128x96: the Kinect defaults (640x480) do not apply.
    let o = qqslam(&["info", s(&root)]);
    assert_error(&o, &["camera-intrinsics.txt", "128x96", "640x480"]);
}

#[test]
fn a_principal_point_outside_the_image_is_an_error() {
    let (_dir, root) = fixture_copy("synthetic-7scenes");
    let kf = root.join("camera-intrinsics.txt");
    std::fs::write(&kf, "102.4 0 500\n0 102.4 47.5\n0 0 1\n").unwrap();
    let o = qqslam(&["info", s(&root)]);
    assert_error(&o, &["camera-intrinsics.txt", "cx", "500", "128"]);
    let (_dir, root) = fixture_copy("synthetic-tum");
    std::fs::write(root.join("intrinsics.txt"), "102.4 102.4 63.5 -3 128 96\n").unwrap();
    let o = qqslam(&["info", s(&root)]);
    assert_error(&o, &["intrinsics.txt", "cy", "-3", "96"]);
}

#[test]
fn tum_lists_with_duplicate_or_decreasing_timestamps_name_file_and_line() {
    for list in ["rgb.txt", "depth.txt"] {
        let (_dir, root) = fixture_copy("synthetic-tum");
        let path = root.join(list);
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        // Line 1 is the header comment; content lines 2 and 3 swapped: decreasing.
        let mut swapped = lines.clone();
        swapped.swap(1, 2);
        std::fs::write(&path, swapped.join("\n") + "\n").unwrap();
        let o = qqslam(&["info", s(&root)]);
        assert_error(&o, &[&format!("{list}:3"), "timestamp"]);
        // Line 3 repeats line 2's timestamp.
        let mut dup = lines.clone();
        dup[2] = lines[1];
        std::fs::write(&path, dup.join("\n") + "\n").unwrap();
        let o = qqslam(&["info", s(&root)]);
        assert_error(&o, &[&format!("{list}:3"), "timestamp"]);
    }
}

#[test]
fn a_utf8_bom_at_the_start_of_rgb_txt_is_accepted() {
    let (_dir, root) = fixture_copy("synthetic-tum");
    let path = root.join("rgb.txt");
    let mut bytes = b"\xEF\xBB\xBF".to_vec();
    bytes.extend(std::fs::read(&path).unwrap());
    std::fs::write(&path, bytes).unwrap();
    let o = qqslam(&["info", s(&root)]);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert!(o.stdout.contains("frames      20"), "{}", o.stdout);
    // Also when the BOM sits on a content line (no header comment).
    let text = std::fs::read_to_string(&path).unwrap();
    let body: String = text.lines().skip(1).map(|l| format!("{l}\n")).collect();
    std::fs::write(&path, format!("\u{feff}{body}")).unwrap();
    let o = qqslam(&["info", s(&root)]);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
}

#[test]
fn config_rejects_bad_values_naming_key_value_range_and_origin() {
    for (set, key, value) in [
        ("mesh.voxel=nan", "mesh.voxel", "NaN"),
        ("mesh.voxel=0", "mesh.voxel", "0"),
        ("encoding.voxel=-1", "encoding.voxel", "-1"),
        ("mapping.rays=0", "mapping.rays", "0"),
        ("mapping.lr=-1", "mapping.lr", "-1"),
        ("rendering.truncation=0", "rendering.truncation", "0"),
        ("network.sdf_hidden=0", "network.sdf_hidden", "0"),
        (
            "network.color_hidden=100000",
            "network.color_hidden",
            "100000",
        ),
        ("tsdf.resolution=0", "tsdf.resolution", "0"),
        ("tsdf.truncation_voxels=-2", "tsdf.truncation_voxels", "-2"),
        ("codebook.size=0", "codebook.size", "0"),
        ("codebook.size=5000", "codebook.size", "5000"),
        ("codebook.commitment=-1", "codebook.commitment", "-1"),
        (
            "dataset.color_intrinsics=[0.0, 525.0, 320.0, 240.0]",
            "dataset.color_intrinsics",
            "0.0",
        ),
    ] {
        let o = qqslam(&["config", "--set", set]);
        assert_error(&o, &[key, value, "--set", "must"]);
        // Another key must not take the blame.
        if key == "mesh.voxel" {
            assert!(!o.stderr.contains("encoding.voxel"), "{}", o.stderr);
        }
    }
}

#[test]
fn a_bad_bound_given_with_set_blames_the_override_not_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("run.toml");
    std::fs::write(&file, "[tracking]\niterations = 5\n").unwrap();
    let o = qqslam(&[
        "config",
        "-c",
        s(&file),
        "--set",
        "bound.min=[5.0, 0.0, 0.0]",
    ]);
    assert_error(&o, &["bound", "--set"]);
    assert!(!o.stderr.contains("run.toml"), "{}", o.stderr);
    // The same bound in the file blames the file.
    std::fs::write(&file, "[bound]\nmin = [5.0, 0.0, 0.0]\n").unwrap();
    let o = qqslam(&["config", "-c", s(&file)]);
    assert_error(&o, &["run.toml", "bound"]);
}

#[test]
fn config_validates_as_run_does() {
    // The core refuses these; `qqslam config` must not print them as valid.
    for set in [
        "encoding.hash_features_per_level=3",
        "network.color_hidden_layers=3",
        "mapping.every=3",
    ] {
        let o = qqslam(&["config", "--set", set]);
        let key = set.split('=').next().unwrap();
        assert_error(&o, &[key]);
    }
}

#[test]
fn a_missing_dataset_path_is_said_not_to_exist() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-sequence");
    let o = qqslam(&["info", s(&missing)]);
    assert_error(&o, &["no-such-sequence", "does not exist"]);
    assert!(!o.stderr.contains("not a folder"), "{}", o.stderr);
    // A file is still "not a folder".
    let file = dir.path().join("file.txt");
    std::fs::write(&file, "x").unwrap();
    let o = qqslam(&["info", s(&file)]);
    assert_error(&o, &["file.txt", "not a folder"]);
}

#[test]
fn format_7scenes_on_a_tum_folder_says_what_was_expected_and_found() {
    let o = qqslam(&[
        "info",
        s(&common::fixture("synthetic-tum")),
        "--format",
        "7scenes",
    ]);
    assert_error(&o, &["frame-", ".color.png", "rgb.txt", "TUM RGB-D"]);
}

/// Overwrites every depth PNG of the TUM folder `root` with zeros (no valid depth).
fn zero_all_depth(root: &Path) {
    for e in std::fs::read_dir(root.join("depth")).unwrap() {
        let p = e.unwrap().path();
        let (w, h) = image::image_dimensions(&p).unwrap();
        image::ImageBuffer::<image::Luma<u16>, _>::new(w, h)
            .save(&p)
            .unwrap();
    }
}

#[test]
fn a_run_on_depth_that_is_all_zero_is_an_error() {
    let (dir, root) = fixture_copy("synthetic-tum");
    zero_all_depth(&root);
    let out = dir.path().join("out");
    let o = qqslam_within(
        &["run", "-q", s(&root), "-o", s(&out), "--max-frames", "3"],
        Duration::from_secs(120),
    );
    assert_error(&o, &["no valid depth"]);
    assert!(
        !out.join("trajectory.txt").exists(),
        "no trajectory may be written from no depth"
    );
}

#[test]
fn bench_json_does_not_overwrite_an_existing_file_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("bench.json");
    std::fs::write(&json, "keep").unwrap();
    let o = qqslam_within(
        &[
            "bench",
            "-q",
            "--threads",
            "1",
            "--iters",
            "1",
            "--json",
            s(&json),
        ],
        Duration::from_secs(120),
    );
    assert_error(&o, &["bench.json", "--force"]);
    assert_eq!(std::fs::read_to_string(&json).unwrap(), "keep");
}

#[test]
fn ablate_does_not_overwrite_an_existing_table_without_force() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ablate");
    std::fs::create_dir_all(&out).unwrap();
    let table = out.join("ablation.json");
    std::fs::write(&table, "keep").unwrap();
    let o = qqslam_within(
        &[
            "ablate",
            "-q",
            s(&common::fixture("synthetic-tum")),
            "-o",
            s(&out),
            "--max-frames",
            "2",
        ],
        Duration::from_secs(120),
    );
    assert_error(&o, &["ablation.json", "--force"]);
    assert_eq!(std::fs::read_to_string(&table).unwrap(), "keep");
}

#[test]
fn track_check_iterations_out_of_range_names_the_flag() {
    let dir = tempfile::tempdir().unwrap();
    for value in ["0", "65"] {
        let o = qqslam(&[
            "track-check",
            s(&dir.path().join("map.qqm")),
            s(&common::fixture("synthetic-tum")),
            "--iterations",
            value,
        ]);
        assert_error(&o, &["--iterations", value, "1..=64"]);
    }
}

fn count_entries(dir: &Path, pred: impl Fn(&str) -> bool) -> usize {
    std::fs::read_dir(dir)
        .unwrap()
        .filter(|e| pred(&e.as_ref().unwrap().file_name().to_string_lossy()))
        .count()
}

#[test]
fn synth_force_over_an_older_output_leaves_no_old_frames() {
    let dir = tempfile::tempdir().unwrap();
    for (layout, frame_dir, is_frame) in [
        (
            "tum",
            "rgb",
            (|n: &str| n.ends_with(".png")) as fn(&str) -> bool,
        ),
        ("7scenes", "", |n: &str| n.starts_with("frame-")),
        ("replica", "results", |n: &str| n.starts_with("frame")),
        ("scannet", "color", |n: &str| n.ends_with(".jpg")),
    ] {
        let out = dir.path().join(layout);
        let run = |frames: &str, force: bool| {
            let mut args = vec![
                "synth",
                "-q",
                "--out",
                s(&out),
                "--layout",
                layout,
                "--frames",
                frames,
                "--width",
                "32",
                "--height",
                "24",
                "--no-gt",
            ];
            if force {
                args.push("--force");
            }
            let o = qqslam(&args);
            assert_eq!(o.code, Some(0), "{layout}: {}", o.stderr);
        };
        run("5", false);
        std::fs::write(out.join("notes.txt"), "mine").unwrap();
        run("2", true);
        let d = out.join(frame_dir);
        let kind = if layout == "7scenes" { 3 } else { 1 };
        assert_eq!(
            count_entries(&d, is_frame),
            2 * kind,
            "{layout}: old frames left in {}",
            d.display()
        );
        assert_eq!(
            std::fs::read_to_string(out.join("notes.txt")).unwrap(),
            "mine"
        );
    }
}

#[test]
fn run_force_removes_the_outputs_of_an_earlier_run_that_this_run_does_not_write() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    for stale in [
        "map.qqm",
        "mesh.ply",
        "mesh_raw.ply",
        "preview_000999.png",
        "trajectory.txt",
    ] {
        std::fs::write(out.join(stale), "old").unwrap();
    }
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let o = qqslam_within(
        &[
            "run",
            "-q",
            s(&common::fixture("synthetic-tum")),
            "-o",
            s(&out),
            "--max-frames",
            "2",
            "--no-map",
            "--no-mesh",
            "--force",
            "--set",
            "mapping.first_iterations=5",
            "--set",
            "tracking.iterations=2",
        ],
        Duration::from_secs(300),
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    for stale in ["map.qqm", "mesh.ply", "mesh_raw.ply", "preview_000999.png"] {
        assert!(
            !out.join(stale).exists(),
            "{stale} of the earlier run is still there"
        );
    }
    assert_ne!(
        std::fs::read_to_string(out.join("trajectory.txt")).unwrap(),
        "old"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "mine"
    );
}

#[test]
fn a_run_names_the_frames_that_had_no_valid_depth() {
    let (dir, root) = fixture_copy("synthetic-tum");
    let mut depths: Vec<_> = std::fs::read_dir(root.join("depth"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    depths.sort();
    // Frames 2, 3 and 4 of the six processed have blank depth.
    for p in &depths[2..5] {
        let (w, h) = image::image_dimensions(p).unwrap();
        image::ImageBuffer::<image::Luma<u16>, _>::new(w, h)
            .save(p)
            .unwrap();
    }
    let out = dir.path().join("out");
    let o = qqslam_within(
        &[
            "run",
            "-q",
            s(&root),
            "-o",
            s(&out),
            "--max-frames",
            "6",
            "--no-map",
            "--no-mesh",
            "--set",
            "mapping.first_iterations=5",
            "--set",
            "tracking.iterations=2",
        ],
        Duration::from_secs(300),
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert!(
        o.stdout
            .contains("3 of 6 frames had no valid depth (the first: frame 2;"),
        "{}",
        o.stdout
    );
    let metrics = std::fs::read_to_string(out.join("metrics.json")).unwrap();
    assert!(
        metrics.contains("\"frames_without_depth\": [\n    2,\n    3,\n    4\n  ]"),
        "{metrics}"
    );
}

/// A small map of the synthetic room (4 frames, reconstructed at the
/// ground-truth poses), built once for the tests that need one.
fn room_map() -> &'static Path {
    static MAP: std::sync::OnceLock<(tempfile::TempDir, std::path::PathBuf)> =
        std::sync::OnceLock::new();
    let (_, map) = MAP.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("room");
        let o = qqslam_within(
            &[
                "reconstruct",
                "-q",
                s(&common::fixture("synthetic-tum")),
                "-o",
                s(&out),
                "--max-frames",
                "4",
                "--no-mesh",
                "--set",
                "mapping.first_iterations=30",
            ],
            Duration::from_secs(300),
        );
        assert_eq!(o.code, Some(0), "{}", o.stderr);
        let map = out.join("map.qqm");
        (dir, map)
    });
    map
}

#[cfg(target_os = "linux")]
#[test]
fn an_output_folder_that_cannot_be_written_is_refused_before_any_work() {
    // /proc refuses new entries even to root, who may write anywhere else.
    let start = Instant::now();
    let o = qqslam(&[
        "run",
        "-q",
        s(&common::fixture("synthetic-tum")),
        "-o",
        "/proc",
    ]);
    assert_error(&o, &["/proc", "not writable"]);
    assert!(
        start.elapsed() < Duration::from_secs(20),
        "refused only after {:?}: after the work",
        start.elapsed()
    );
}

#[test]
fn track_check_poses_out_is_refused_up_front_and_replaced_with_force() {
    let map = room_map();
    let dir = tempfile::tempdir().unwrap();
    let poses = dir.path().join("tracked.txt");
    std::fs::write(&poses, "mine").unwrap();
    let args = |force: bool| {
        let mut a = vec![
            "track-check".to_string(),
            s(map).into(),
            s(&common::fixture("synthetic-tum")).into(),
            "--frames".into(),
            "2".into(),
            "--iterations".into(),
            "2".into(),
            "--poses-out".into(),
            s(&poses).into(),
        ];
        if force {
            a.push("--force".into());
        }
        a
    };
    let refuse = args(false);
    let refuse: Vec<&str> = refuse.iter().map(String::as_str).collect();
    let o = qqslam(&refuse);
    assert_error(&o, &["tracked.txt", "already exists", "--force"]);
    assert!(o.stdout.is_empty(), "refused after tracking:\n{}", o.stdout);
    assert_eq!(std::fs::read_to_string(&poses).unwrap(), "mine");
    let force = args(true);
    let force: Vec<&str> = force.iter().map(String::as_str).collect();
    let o = qqslam(&force);
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    assert_eq!(
        std::fs::read_to_string(&poses)
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#'))
            .count(),
        2,
        "one pose per checked frame"
    );
}

#[test]
fn track_check_warns_when_the_map_is_of_another_scene() {
    let map = room_map();
    let check = |dataset: &Path, extra: &[&str]| {
        let mut a = vec![
            "track-check",
            s(map),
            s(dataset),
            "--frames",
            "2",
            "--iterations",
            "1",
        ];
        a.extend_from_slice(extra);
        let o = qqslam(&a);
        assert_eq!(o.code, Some(0), "{}", o.stderr);
        o.stderr
    };
    let same = check(&common::fixture("synthetic-tum"), &[]);
    assert!(!same.contains("warning"), "{same}");
    // The real ICL-NUIM living room, with the synthetic room's map.
    let other = check(&common::fixture("icl-nuim-livingroom-5"), &[]);
    assert!(
        other.contains("warning") && other.contains("does not look like a map of"),
        "{other}"
    );
}

#[test]
fn a_failed_fixed_eval_leaves_no_partial_outputs() {
    let map = room_map();
    let (dir, root) = fixture_copy("synthetic-tum");
    // Read only after the fixed-point mesh is extracted and culled.
    std::fs::write(root.join("gt_mesh.ply"), "ply\nformat nonsense\n").unwrap();
    let out = dir.path().join("fixed");
    let o = qqslam(&[
        "fixed-eval",
        s(map),
        s(&root),
        "-o",
        s(&out),
        "--points",
        "2000",
        "--views",
        "1",
        "--voxel",
        "0.1",
    ]);
    assert_error(&o, &["gt_mesh.ply"]);
    assert!(!out.exists(), "{out:?} was left behind");
}

#[cfg(unix)]
#[test]
fn output_into_a_closed_pipe_ends_quietly_not_in_a_panic() {
    let mut child = Command::new(env!("CARGO_BIN_EXE_qqslam"))
        .args(["budget", "--all-presets"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // The reader goes away before the table is printed (like `| head -0`).
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert_ne!(out.status.code(), Some(101), "{err}");
}

#[test]
fn a_stride_of_zero_is_blamed_on_the_flag() {
    let o = qqslam(&["run", s(&common::fixture("synthetic-tum")), "--stride", "0"]);
    assert_eq!(o.code, Some(2), "a usage error\n{}", o.stderr);
    assert!(
        o.stderr.contains("--stride") && o.stderr.contains("at least 1"),
        "{}",
        o.stderr
    );
    assert!(!o.stderr.contains("dataset.stride"), "{}", o.stderr);
}

#[test]
fn ablate_refuses_a_later_variants_existing_outputs_before_the_first_runs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ablate");
    let later = out.join("w_o_codebook");
    std::fs::create_dir_all(&later).unwrap();
    std::fs::write(later.join("trajectory.txt"), "keep").unwrap();
    let o = qqslam_within(
        &[
            "ablate",
            s(&common::fixture("synthetic-tum")),
            "-o",
            s(&out),
            "--max-frames",
            "2",
        ],
        Duration::from_secs(120),
    );
    assert_error(&o, &["w_o_codebook", "trajectory.txt", "--force"]);
    assert!(
        !o.stderr.contains("ablation: full model"),
        "the first variant ran before the refusal:\n{}",
        o.stderr
    );
    assert!(!out.join("full_model").exists());
}

#[test]
fn ablate_collect_names_a_missing_plan_and_a_broken_cell() {
    let dir = tempfile::tempdir().unwrap();
    let o = qqslam(&["ablate", "--collect", s(dir.path())]);
    assert_error(&o, &["ablation-plan.json", "not an output root planned"]);

    let root = dir.path().join("table");
    let o = qqslam_within(
        &[
            "ablate",
            s(&common::fixture("synthetic-tum")),
            "-o",
            s(&root),
            "--jobs",
            s(&dir.path().join("jobs.txt")),
        ],
        Duration::from_secs(60),
    );
    assert_eq!(o.code, Some(0), "{}", o.stderr);
    let o = qqslam(&["ablate", "--collect", s(&root)]);
    assert_error(&o, &["none of the 10 cells has finished"]);
    let broken = root.join("full_model").join("metrics.json");
    std::fs::write(&broken, "{ not json").unwrap();
    let o = qqslam(&["ablate", "--collect", s(&root)]);
    assert_error(&o, &[s(&broken), "not a qqslam metrics.json"]);
    assert!(!root.join("ablation.json").exists());
}
