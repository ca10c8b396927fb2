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
