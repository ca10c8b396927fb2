//! End-to-end tests of the `qqslam` binary: synth -> eval scores ATE 0, config
//! errors name file and key, outputs are not overwritten without --force.

use std::path::{Path, PathBuf};
use std::process::Command;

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

#[test]
fn synth_then_eval_of_its_own_ground_truth_scores_ate_zero() {
    let dir = tempfile::tempdir().unwrap();
    for layout in ["tum", "replica", "scannet", "7scenes"] {
        let out = dir.path().join(layout);
        let (ok, _, err) = qqslam(&[
            "synth",
            "-q",
            "--out",
            s(&out),
            "--layout",
            layout,
            "--frames",
            "12",
            "--width",
            "64",
            "--height",
            "48",
            "--gt-voxel",
            "0.1",
            "--gt-samples",
            "5000",
            "--speed",
            "3",
        ]);
        assert!(ok, "{err}");
        let json = dir.path().join(format!("{layout}.json"));
        let gt_traj = out.join("gt_trajectory.txt");
        let (ok, stdout, err) = qqslam(&[
            "eval",
            "-q",
            "--dataset",
            s(&out),
            "--est",
            s(&gt_traj),
            "--json",
            s(&json),
        ]);
        assert!(ok, "{layout}: {err}");
        assert!(stdout.contains("ATE RMSE"), "{stdout}");
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        let rmse = v["ate"]["rmse"].as_f64().unwrap();
        assert_eq!(v["ate"]["pairs"].as_u64(), Some(12));
        assert!(rmse < 1e-6, "{layout}: ATE {rmse}");
        // A perturbed estimate is not scored 0.
        let text = std::fs::read_to_string(&gt_traj).unwrap();
        let shaken: String = text
            .lines()
            .enumerate()
            .map(|(i, l)| {
                if l.starts_with('#') {
                    return format!("{l}\n");
                }
                let mut v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
                v[1] += if i % 2 == 0 { 0.01 } else { -0.01 };
                v.iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(" ")
                    + "\n"
            })
            .collect();
        let est2 = dir.path().join(format!("{layout}-shaken.txt"));
        std::fs::write(&est2, shaken).unwrap();
        let (ok, stdout, _) = qqslam(&["eval", "--dataset", s(&out), "--est", s(&est2)]);
        assert!(ok && !stdout.contains(" 0.000000\n"), "{stdout}");
    }
    // The ground-truth mesh against the exact samples, culled to the cameras.
    let out = dir.path().join("tum");
    let (ok, stdout, err) = qqslam(&[
        "eval",
        "--dataset",
        s(&out),
        "--mesh",
        s(&out.join("gt_mesh.ply")),
        "--gt-mesh",
        s(&out.join("gt_samples.ply")),
        "--cull",
        "--samples",
        "20000",
    ]);
    assert!(ok, "{err}");
    assert!(
        stdout.contains("accuracy") && stdout.contains("faces kept by culling"),
        "{stdout}"
    );
    // Outputs are not overwritten without --force.
    let json = dir.path().join("tum.json");
    let (ok, _, err) = qqslam(&[
        "eval",
        "--dataset",
        s(&out),
        "--est",
        s(&out.join("gt_trajectory.txt")),
        "--json",
        s(&json),
    ]);
    assert!(
        !ok && err.contains("tum.json") && err.contains("--force"),
        "{err}"
    );
    let (ok, _, _) = qqslam(&[
        "eval",
        "--dataset",
        s(&out),
        "--est",
        s(&out.join("gt_trajectory.txt")),
        "--json",
        s(&json),
        "--force",
    ]);
    assert!(ok);
    let (ok, _, err) = qqslam(&["synth", "-q", "--out", s(&out), "--frames", "2"]);
    assert!(!ok && err.contains("--force"), "{err}");
}

#[test]
fn config_errors_name_file_line_and_key() {
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("run.toml");
    std::fs::write(
        &f,
        "preset = \"tum\"\n\n[tracking]\niterations = 12\nlearning_rate = 3\n",
    )
    .unwrap();
    let (ok, _, err) = qqslam(&["config", "-c", s(&f)]);
    assert!(!ok, "unknown key accepted");
    assert!(
        err.contains("run.toml") && err.contains("learning_rate") && err.contains("line 5"),
        "{err}"
    );

    std::fs::write(&f, "preset = \"tum\"\n[tracking]\niterations = 12\n").unwrap();
    let (ok, stdout, err) = qqslam(&["config", "-c", s(&f), "--set", "mapping.rays=4096"]);
    assert!(ok, "{err}");
    let c: qqslam::config::Config = toml::from_str(&stdout).unwrap();
    assert_eq!(c.tracking.iterations, 12);
    assert_eq!(c.mapping.rays, 4096);
    assert_eq!(c.dataset.crop, 8, "tum preset applied");

    std::fs::write(&f, "[tracking\niterations = 12\n").unwrap();
    let (ok, _, err) = qqslam(&["config", "-c", s(&f)]);
    assert!(
        !ok && err.contains("run.toml") && err.contains("line 1"),
        "{err}"
    );

    std::fs::write(&f, "[codebook]\nsize = \"many\"\n").unwrap();
    let (ok, _, err) = qqslam(&["config", "-c", s(&f)]);
    assert!(
        !ok && err.contains("run.toml") && err.contains("size"),
        "{err}"
    );

    std::fs::write(&f, "preset = \"kitti\"\n").unwrap();
    let (ok, _, err) = qqslam(&["config", "-c", s(&f)]);
    assert!(
        !ok && err.contains("run.toml") && err.contains("preset") && err.contains("kitti"),
        "{err}"
    );

    let (ok, _, err) = qqslam(&["config", "-c", s(&dir.path().join("missing.toml"))]);
    assert!(!ok && err.contains("missing.toml"), "{err}");

    let (ok, _, err) = qqslam(&["config", "--preset", "replica", "--set", "tracking.rayz=5"]);
    assert!(
        !ok && err.contains("rayz") && err.contains("<command line>"),
        "{err}"
    );
}

#[test]
fn eval_of_real_tum_pair_prints_evo_figure() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/tum-trajectory-pairs");
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("ate.json");
    let (ok, stdout, err) = qqslam(&[
        "eval",
        "--gt",
        s(&dir.join("fr2_desk_groundtruth.txt")),
        "--est",
        s(&dir.join("fr2_desk_ORB.txt")),
        "--json",
        s(&json),
    ]);
    assert!(ok, "{err}");
    assert!(stdout.contains("0.008119"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert!((v["ate"]["rmse"].as_f64().unwrap() - 0.008119).abs() < 1e-5);
}

#[test]
fn fusing_every_frame_in_the_concurrent_schedule_is_refused_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out");
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/synthetic-tum");
    let (ok, _, err) = qqslam(&[
        "run",
        fixture,
        "-q",
        "--out",
        s(&out),
        "--set",
        "tsdf.fuse_every_frame=true",
    ]);
    assert!(!ok, "accepted");
    assert!(
        err.contains("tsdf.fuse_every_frame") && err.contains("ray-parallel"),
        "{err}"
    );
    assert!(!out.exists(), "outputs were started");
}

/// Overrides that make a cell take seconds: the table's mechanics are under
/// test here, not its figures.
const SMALL_CELL: [&str; 10] = [
    "--set",
    "mapping.first_iterations=5",
    "--set",
    "mapping.first_rays=256",
    "--set",
    "mapping.rays=256",
    "--set",
    "mapping.iterations=2",
    "--set",
    "tracking.iterations=3",
];

fn metrics_ate(dir: &Path) -> f64 {
    let text = std::fs::read_to_string(dir.join("metrics.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v["ate"]["rmse"].as_f64().unwrap()
}

#[test]
fn ablate_jobs_run_from_anywhere_and_collect_into_the_table() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let (ok, _, err) = qqslam(&[
        "synth",
        "-q",
        "--out",
        s(&data),
        "--layout",
        "tum",
        "--frames",
        "4",
        "--width",
        "64",
        "--height",
        "48",
        "--gt-voxel",
        "0.1",
        "--gt-samples",
        "2000",
        "--speed",
        "3",
    ]);
    assert!(ok, "{err}");
    let root = dir.path().join("table");
    let jobs = dir.path().join("jobs.txt");
    let mut args = vec![
        "ablate",
        "-q",
        s(&data),
        "-o",
        s(&root),
        "--seeds",
        "2",
        "--jobs",
        s(&jobs),
    ];
    args.extend(SMALL_CELL);
    let (ok, stdout, err) = qqslam(&args);
    assert!(ok, "{err}");
    assert!(stdout.contains("20 commands"), "{stdout}");
    assert!(
        !root.join("full_model/seed-0/metrics.json").exists(),
        "--jobs ran a cell"
    );
    let lines: Vec<String> = std::fs::read_to_string(&jobs)
        .unwrap()
        .lines()
        .map(str::to_string)
        .collect();
    assert_eq!(lines.len(), 20, "10 rows x 2 seeds");
    let cell_line = |cell: &str| -> &String {
        let config = root.join(cell).join("config.toml");
        lines
            .iter()
            .find(|l| l.contains(s(&config)))
            .unwrap_or_else(|| panic!("no job line reads {}", config.display()))
    };
    // Each line runs on its own, from another directory.
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    for cell in [
        "full_model/seed-0",
        "full_model/seed-1",
        "co_slam/seed-0",
        "co_slam/seed-1",
    ] {
        let out = Command::new("sh")
            .arg("-c")
            .arg(cell_line(cell))
            .current_dir(&elsewhere)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{cell}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    // A cell's configuration file is the table's variant: the same run as
    // `qqslam run` with the same settings (the table turns mesh culling off).
    let direct = dir.path().join("direct");
    let mut args = vec![
        "run",
        "-q",
        s(&data),
        "--out",
        s(&direct),
        "--no-mesh",
        "--no-map",
        "--set",
        "mesh.cull=false",
    ];
    args.extend(SMALL_CELL);
    let (ok, _, err) = qqslam(&args);
    assert!(ok, "{err}");
    let trajectory = |d: &Path| std::fs::read_to_string(d.join("trajectory.txt")).unwrap();
    assert_eq!(
        trajectory(&direct),
        trajectory(&root.join("full_model/seed-0")),
        "the job line's run differs from qqslam run with the same settings"
    );

    let (ok, stdout, err) = qqslam(&["ablate", "--collect", s(&root)]);
    assert!(ok, "{err}");
    assert!(err.contains("16 of 20 cells"), "{err}");
    assert!(err.contains(s(&root.join("w_o_gridcor/seed-0"))), "{err}");
    assert!(stdout.contains("Full Model"), "{stdout}");
    let table: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("ablation.json")).unwrap())
            .unwrap();
    let rows = table.as_array().unwrap();
    assert_eq!(rows.len(), 10);
    for row in rows {
        let name = row["name"].as_str().unwrap();
        let finished = matches!(name, "Full Model" | "Co-SLAM");
        let runs = row["runs"].as_array().unwrap();
        assert_eq!(runs.len(), 2, "{name}");
        for (run, output) in runs.iter().zip(row["outputs"].as_array().unwrap()) {
            if finished {
                let ate = run["ate"]["rmse"].as_f64().unwrap();
                assert_eq!(
                    ate,
                    metrics_ate(Path::new(output.as_str().unwrap())),
                    "{name}"
                );
            } else {
                assert!(run.is_null(), "{name}: {run}");
            }
        }
    }
    // The table is not replaced without --force.
    let (ok, _, err) = qqslam(&["ablate", "--collect", s(&root)]);
    assert!(
        !ok && err.contains("ablation.json") && err.contains("--force"),
        "{err}"
    );
    // The plan fixes the table: options of a new plan are refused.
    let (ok, _, err) = qqslam(&["ablate", "--collect", s(&root), "--seeds", "3"]);
    assert!(!ok && err.contains("--seeds"), "{err}");
}

/// `qqslam localize`: a map of the `mcu` configuration made on the desktop from
/// every second fixture frame at its ground-truth pose, then all 20 frames
/// tracked on it (the other half never seen by the map) in the localizer's
/// arena, which is the tracking-only figure of `qqslam budget`. Bad input is
/// refused with the file named and nothing written: a corrupted map, a first
/// pose away from the map, a dataset without a first pose, existing outputs.
#[test]
fn localize_tracks_frames_the_map_never_saw_in_the_tracking_only_budget() {
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/../fixtures/synthetic-tum");
    let dir = tempfile::tempdir().unwrap();
    let map_dir = dir.path().join("map");
    let (ok, _, err) = qqslam(&[
        "reconstruct",
        fixture,
        "-q",
        "--preset",
        "mcu",
        "--stride",
        "2",
        "--no-mesh",
        "--threads",
        "2",
        "-o",
        s(&map_dir),
    ]);
    assert!(ok, "{err}");
    let map = map_dir.join("map.qqm");
    let out = dir.path().join("loc");
    let localize = |map: &Path, data: &str, out: &Path, extra: &[&str]| {
        let mut args = vec![
            "localize",
            s(map),
            data,
            "-q",
            "--preset",
            "mcu",
            "-o",
            s(out),
        ];
        args.extend_from_slice(extra);
        qqslam(&args)
    };
    let (ok, stdout, err) = localize(&map, fixture, &out, &[]);
    assert!(ok, "{err}");
    assert!(stdout.contains("19 frames tracked"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("localize.json")).unwrap()).unwrap();
    let (_, budget, _) = qqslam(&["budget", "--preset", "mcu"]);
    let row = |name: &str| -> u64 {
        budget
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|l| l.split_whitespace().next())
            .unwrap()
            .parse()
            .unwrap()
    };
    let (tracking_only, padding) = (row("tracking-only"), row("alignment padding"));
    assert_eq!(
        report["arena_bytes"].as_u64(),
        Some(tracking_only + padding)
    );
    assert_eq!(report["frames"].as_u64(), Some(19));
    let rmse = report["unaligned_rmse"].as_f64().unwrap();
    eprintln!(
        "localize on the fixture: {:.2} cm in the map's frame",
        rmse * 100.0
    );
    assert!(rmse < 0.02, "RMSE {rmse} m in the map's frame");
    let lines = std::fs::read_to_string(out.join("trajectory.txt")).unwrap();
    assert_eq!(lines.lines().filter(|l| !l.starts_with('#')).count(), 20);

    // Existing outputs are kept unless --force.
    let before = std::fs::read(out.join("trajectory.txt")).unwrap();
    let (ok, _, err) = localize(&map, fixture, &out, &[]);
    assert!(!ok && err.contains("already exists"), "{err}");
    assert_eq!(std::fs::read(out.join("trajectory.txt")).unwrap(), before);

    // A corrupted map names the file; nothing is written.
    let bad = dir.path().join("bad.qqm");
    let mut bytes = std::fs::read(&map).unwrap();
    bytes[300] ^= 1;
    std::fs::write(&bad, &bytes).unwrap();
    let none = dir.path().join("none");
    let (ok, _, err) = localize(&bad, fixture, &none, &[]);
    assert!(!ok && err.contains("bad.qqm"), "{err}");
    // A first pose where the map has nothing.
    let (ok, _, err) = localize(&map, fixture, &none, &["--first-pose", "5 5 5 0 0 0 1"]);
    assert!(!ok && err.contains("does not look like a map"), "{err}");
    // No ground truth and no --first-pose.
    let nogt = dir.path().join("nogt");
    let (ok, _, err) = qqslam(&[
        "synth",
        "-q",
        "--out",
        s(&nogt),
        "--frames",
        "3",
        "--width",
        "64",
        "--height",
        "48",
    ]);
    assert!(ok, "{err}");
    std::fs::remove_file(nogt.join("groundtruth.txt")).unwrap();
    std::fs::remove_file(nogt.join("gt_trajectory.txt")).unwrap();
    let (ok, _, err) = localize(&map, s(&nogt), &none, &[]);
    assert!(!ok && err.contains("--first-pose"), "{err}");
    assert!(
        !none.exists(),
        "a refused localisation wrote {}",
        none.display()
    );
}

#[test]
fn bench_forms_times_every_kernel_form_this_processor_runs() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("forms.json");
    let forms_once = ["bench", "-q", "--threads", "1", "--iters", "1", "--forms"];
    let (ok, stdout, err) = qqslam(&[&forms_once[..], &["--json", s(&json)]].concat());
    assert!(ok, "{err}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    let forms: Vec<&str> = rows.iter().map(|r| r["form"].as_str().unwrap()).collect();
    #[cfg(all(target_arch = "x86_64", target_feature = "fma"))]
    let wide = std::arch::is_x86_feature_detected!("avx512f");
    #[cfg(not(all(target_arch = "x86_64", target_feature = "fma")))]
    let wide = false;
    if wide {
        assert_eq!(forms, ["build target", "avx512f"], "{stdout}");
        assert!(stdout.contains("speed-up"), "{stdout}");
    } else {
        assert_eq!(forms, ["build target"], "{stdout}");
        assert!(stdout.contains("one kernel form to time"), "{stdout}");
    }
    for r in rows {
        for key in ["tracking_ms", "mapping_ms"] {
            let ms = r[key].as_f64().unwrap();
            assert!(ms.is_finite() && ms > 0.0, "{key} {ms}");
        }
    }
    // `--kernels build` leaves only the build's form, on any processor.
    let (ok, stdout, err) = qqslam(&[&["--kernels", "build"][..], &forms_once].concat());
    assert!(ok, "{err}");
    assert!(
        stdout.contains("one kernel form to time: build target"),
        "{stdout}"
    );
}
