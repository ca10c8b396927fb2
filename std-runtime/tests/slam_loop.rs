//! The whole SLAM loop on the bundled synthetic fixture: an ATE bound, every
//! output written, and bit-identical trajectories from two runs with one seed,
//! under both schedules (ray-parallel and concurrent tracking/mapping).

use qqslam::config::{Config, Schedule};
use qqslam::dataset::trajectory::Trajectory;
use qqslam::engine::pipeline::{run, Mode, RunOptions};
use qqslam::mesh::ply::read_ply;
use qqslam::report::summary::RunSummary;
use std::path::{Path, PathBuf};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/synthetic-tum")
}

/// The synthetic preset, scaled down so a debug-profile test stays short.
fn small_config() -> Config {
    let overrides: Vec<String> = [
        "mapping.first_iterations=60",
        "mapping.rays=768",
        "mapping.first_rays=768",
        "tracking.rays=512",
        "tracking.iterations=10",
        "tsdf.resolution=64",
        "encoding.hash_log2_table_size=14",
        "encoding.voxel=0.04",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    Config::resolve(Some("synthetic"), None, &overrides).unwrap()
}

fn options(out: &Path) -> RunOptions {
    RunOptions {
        out: out.to_path_buf(),
        threads: 2,
        force: true,
        quiet: true,
        no_mesh: true,
        mesh_raw: false,
        no_map: false,
        identity_start: false,
        first_pose: None,
        gt_keyframes: false,
    }
}

/// The run's profile accounts for its loop: every phase and every stage of the
/// evaluations measured, the evaluations inside their phases, and with one
/// thread of control (`serial`) the phases inside the loop.
fn check_profile(s: &RunSummary, threads: usize, serial: bool) {
    let p = &s.profile;
    eprintln!("{p:#?}");
    assert_eq!(p.tracking.batches, s.tracking_evaluations);
    assert_eq!(p.mapping.batches, s.mapping_evaluations);
    let ph = &p.phases;
    for (name, t) in [
        ("tracking", ph.tracking),
        ("fusion", ph.fusion),
        ("keyframe store", ph.keyframe_store),
        ("mapping", ph.mapping),
        ("decode", p.decode_seconds),
        ("optimiser", p.mapping.optimizer_seconds),
    ] {
        assert!(t > 0.0, "{name} not measured");
    }
    for (kind, b, stages) in [
        ("tracking", &p.tracking, 6),
        // Mapping's pose gradients come from keyframe poses, which the
        // initialisation does not optimise: they may be near zero, not missing.
        ("mapping", &p.mapping, 5),
    ] {
        for (name, t) in b.stages.rows().iter().take(stages) {
            assert!(*t > 0.0, "{kind}: stage {name} not measured");
        }
        // Each thread's stages lie inside its batches.
        assert!(
            b.stages.total() <= threads as f64 * b.seconds * (1.0 + 1e-9),
            "{kind}: {} thread-s of stages in {} s of batches on {threads} threads",
            b.stages.total(),
            b.seconds
        );
    }
    assert!(ph.tracking >= p.tracking.seconds);
    assert!(ph.mapping >= p.mapping.seconds + p.mapping.optimizer_seconds);
    if serial {
        let phases = ph.tracking + ph.fusion + ph.keyframe_store + ph.mapping;
        assert!(phases + p.refusion_seconds <= s.loop_seconds);
    }
}

#[test]
fn slam_on_the_fixture_tracks_within_bound_and_is_deterministic() {
    let mut cfg = small_config();
    cfg.runtime.schedule = Schedule::RayParallel;
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let s = run(&cfg, &fixture(), Mode::Slam, &options(&a)).unwrap();
    let ate = s.ate.as_ref().expect("the fixture has ground truth");
    eprintln!(
        "ATE {:.2} cm over {} frames, {:.2} fps",
        ate.rmse * 100.0,
        s.frames,
        s.fps
    );
    assert_eq!(s.frames, 20);
    assert!(ate.rmse < 0.03, "ATE {} m", ate.rmse);
    assert_eq!(s.fallbacks, 0);
    check_profile(&s, 2, true);
    for f in ["trajectory.txt", "metrics.json", "frames.json"] {
        assert!(a.join(f).is_file(), "{f} missing");
    }
    // Depth is measured at held-out views only: never at a keyframe (every 5th).
    assert!(s.depth_views > 0);
    let previews: Vec<String> = std::fs::read_dir(&a)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("preview_"))
        .collect();
    assert!(!previews.is_empty());
    for p in &previews {
        let frame: usize = p["preview_".len()..p.len() - 4].parse().unwrap();
        assert_ne!(frame % 5, 0, "{p} is a keyframe");
    }
    let traj = std::fs::read_to_string(a.join("trajectory.txt")).unwrap();
    assert!(!traj.contains("NaN") && !traj.contains("nan"));
    // Same input, configuration and seed: the same trajectory, bit for bit.
    run(&cfg, &fixture(), Mode::Slam, &options(&b)).unwrap();
    assert_eq!(
        traj,
        std::fs::read_to_string(b.join("trajectory.txt")).unwrap()
    );
}

#[test]
fn reconstruct_delivers_the_measured_surface_and_the_raw_mesh_on_request() {
    let mut cfg = small_config();
    cfg.mesh.voxel = 0.05;
    let dir = tempfile::tempdir().unwrap();
    let mut o = options(dir.path());
    o.no_mesh = false;
    o.mesh_raw = true;
    o.no_map = true;
    let s = run(&cfg, &fixture(), Mode::Reconstruct, &o).unwrap();
    let c = s.mesh_cull.expect("mesh.ply is culled by default");
    let raw = read_ply(&dir.path().join("mesh_raw.ply")).unwrap();
    let mesh = read_ply(&dir.path().join("mesh.ply")).unwrap();
    assert_eq!(
        (c.faces_kept, c.faces_total),
        (mesh.faces.len(), raw.faces.len())
    );
    assert_eq!(s.mesh, Some((mesh.vertices.len(), mesh.faces.len())));
    assert_eq!(c.views, 4, "frames 0, 5, 10, 15");
    assert!(c.tsdf);
    assert_eq!(
        mesh.colors.as_ref().map(Vec::len),
        Some(mesh.vertices.len()),
        "network colours stay"
    );
    // This scaled-down map is too coarse to score (tests/mesh_cull.rs scores
    // the culling itself); the culled mesh is a subset of the raw one.
    assert!(c.faces_kept <= c.faces_total && c.area_kept_m2 <= c.area_total_m2);
    assert!(mesh.vertices.iter().all(|v| raw.vertices.contains(v)));
}

#[test]
fn existing_outputs_are_not_overwritten_without_force() {
    let cfg = small_config();
    // Each is refused up front (map.qqm because this run writes it).
    for name in ["trajectory.txt", "map.qqm"] {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(name), "keep me").unwrap();
        let mut o = options(dir.path());
        o.force = false;
        let e = run(&cfg, &fixture(), Mode::Slam, &o).unwrap_err();
        assert!(format!("{e:#}").contains(name), "{e:#}");
        assert_eq!(
            std::fs::read_to_string(dir.path().join(name)).unwrap(),
            "keep me"
        );
    }
}

#[test]
fn concurrent_schedule_tracks_within_bound_and_is_deterministic() {
    let mut cfg = small_config();
    cfg.runtime.schedule = Schedule::Concurrent;
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let s = run(&cfg, &fixture(), Mode::Slam, &options(&a)).unwrap();
    let ate = s.ate.as_ref().expect("the fixture has ground truth");
    let c = s.concurrent.expect("concurrent timings");
    eprintln!(
        "concurrent: ATE {:.2} cm over {} frames, {:.2} fps, {c:?}",
        ate.rmse * 100.0,
        s.frames,
        s.fps
    );
    assert_eq!(s.schedule, Schedule::Concurrent);
    assert_eq!(s.frames, 20);
    assert!(ate.rmse < 0.03, "ATE {} m", ate.rmse);
    assert_eq!(s.fallbacks, 0);
    // Initialisation, then keyframes 5, 10, 15 (10 iterations each); after the
    // initialisation's map, maps 5 and 10 are copied (for frames 11 and 16).
    assert_eq!(s.mapping_evaluations, 60 + 3 * 10);
    assert_eq!(c.copies, 2);
    // Frame 1 runs the 30 warm-up iterations, frames 2..19 ten each.
    assert_eq!(s.tracking_evaluations, 30 + 18 * 10);
    check_profile(&s, 2, false);
    assert_eq!(s.profile.snapshot_copy_seconds, c.copy_seconds);
    let traj = std::fs::read_to_string(a.join("trajectory.txt")).unwrap();
    assert!(!traj.contains("NaN") && !traj.contains("nan"));
    run(&cfg, &fixture(), Mode::Slam, &options(&b)).unwrap();
    assert_eq!(
        traj,
        std::fs::read_to_string(b.join("trajectory.txt")).unwrap()
    );
}

#[test]
fn track_check_pulls_an_offset_pose_back_on_a_ground_truth_map() {
    let cfg = small_config();
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rec");
    run(&cfg, &fixture(), Mode::Reconstruct, &options(&out)).unwrap();
    let set = [
        "tracking.rays=256",
        "tracking.iterations=20",
        "tracking.lr_rotation=2e-3",
        "tracking.lr_translation=2e-3",
    ];
    let args = qqslam::app::track_check::TrackCheckArgs {
        map: out.join("map.qqm"),
        force: false,
        dataset: fixture(),
        frames: 4,
        max_frames: 0,
        offset_cm: 3.0,
        offset_deg: 1.5,
        iterations: None,
        threads: 2,
        seed: 0,
        gradient_check: false,
        poses_out: Some(dir.path().join("tracked.txt")),
        source: qqslam::app::cli::ConfigSource {
            preset: Some("synthetic".into()),
            config: None,
            method: None,
            set: set.iter().map(|s| s.to_string()).collect(),
        },
    };
    let r = qqslam::app::track_check::check(&args, false).unwrap();
    eprintln!("{r:?}");
    assert_eq!(r.frames, 4);
    assert!(r.from_offset_cm < 1.5, "{r:?}");
    assert!(r.from_offset_deg < 1.0, "{r:?}");
    assert!(r.from_gt_cm < 1.5 && r.from_gt_deg < 1.0, "{r:?}");
    // The written poses are the tracked ones: their unaligned error against the
    // ground truth is the report's mean.
    let tracked = Trajectory::read_tum(&dir.path().join("tracked.txt")).unwrap();
    assert_eq!(tracked.poses.len(), 4);
    let gt = qqslam::dataset::open(&fixture(), Default::default())
        .unwrap()
        .gt_trajectory();
    let a = qqslam::eval::ate::ate(&gt, &tracked, 1e-3, false).unwrap();
    assert_eq!(a.pairs, 4);
    assert!(
        (a.mean * 100.0 - f64::from(r.from_offset_cm)).abs() < 1e-3,
        "{} vs {r:?}",
        a.mean * 100.0
    );
    // A second run does not overwrite them.
    assert!(qqslam::app::track_check::check(&args, false).is_err());
}
