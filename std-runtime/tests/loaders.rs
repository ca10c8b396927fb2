//! Loader tests: the generator's fixtures in every layout, the real ICL-NUIM
//! frames, preprocessing, and the bad-input cases (each error must name the
//! file, line or key).

mod common;

use common::{copy_fixture, fixture};
use glam::Vec3;
use qqslam::dataset::{self, Dataset, Format, LoadOptions};
use qqslam::synth::{intrinsics, scene::Scene, trajectory, SynthParams};
use std::path::Path;

fn open(p: &Path) -> Box<dyn Dataset> {
    dataset::open(p, LoadOptions::default()).unwrap()
}

fn open_err(p: &Path, o: LoadOptions) -> String {
    match dataset::open(p, o).and_then(|d| {
        for f in d.frames() {
            f?;
        }
        Ok(())
    }) {
        Ok(()) => panic!("{} loaded although it is broken", p.display()),
        Err(e) => e.to_string(),
    }
}

/// Median |sdf| of the unprojected valid depths of every frame: small only when
/// depth scale, intrinsics and poses are all read back correctly.
fn median_surface_error(d: &dyn Dataset) -> f32 {
    let scene = Scene::room();
    let k = d.intrinsics();
    let mut errs = Vec::new();
    for f in d.frames() {
        let f = f.unwrap();
        let pose = f.gt_pose.expect("synthetic frames have poses");
        for v in (0..f.height).step_by(3) {
            for u in (0..f.width).step_by(3) {
                let z = f.depth[(v * f.width + u) as usize];
                if z > 0.0 {
                    let p = pose.transform_point(k.unproject(u as f32, v as f32, z));
                    errs.push(scene.sdf(p).abs());
                }
            }
        }
    }
    assert!(errs.len() > 100);
    errs.sort_by(f32::total_cmp);
    errs[errs.len() / 2]
}

fn check_synthetic(name: &str, format: Format, frames: usize, tol: f32) {
    let d = open(&fixture(name));
    assert_eq!(d.format(), format, "{name}");
    assert_eq!(d.len(), frames, "{name}");
    assert_eq!(d.intrinsics(), intrinsics(128, 96), "{name}");
    let truth = trajectory(&SynthParams {
        frames,
        ..SynthParams::default()
    });
    for (i, t) in truth.iter().enumerate() {
        let p = d.gt_pose(i).unwrap();
        let dt = (p.translation - t.translation).length();
        let dr = (p.rotation - t.rotation)
            .to_cols_array()
            .iter()
            .map(|x| x.abs())
            .fold(0.0, f32::max);
        assert!(dt < 1e-5 && dr < 1e-5, "{name} frame {i}: {dt} {dr}");
        // TUM lists keep 6 decimals.
        assert!(
            (d.timestamp(i) - i as f64 / 30.0).abs() < 1e-6,
            "{name} frame {i}"
        );
    }
    let f = d.frame(0).unwrap();
    assert_eq!((f.width, f.height), (128, 96));
    assert!(f.view().is_ok());
    let e = median_surface_error(d.as_ref());
    assert!(e < tol, "{name}: median surface error {e}");
}

#[test]
fn synthetic_tum_reads_back() {
    check_synthetic("synthetic-tum", Format::Tum, 20, 2e-4);
}

#[test]
fn synthetic_replica_reads_back() {
    // Depth noise of a few millimetres at 1-3 m.
    check_synthetic("synthetic-replica", Format::Replica, 20, 0.01);
}

#[test]
fn synthetic_scannet_reads_back() {
    check_synthetic("synthetic-scannet", Format::Scannet, 4, 1e-3);
}

#[test]
fn synthetic_7scenes_reads_back() {
    check_synthetic("synthetic-7scenes", Format::SevenScenes, 4, 1e-3);
}

#[test]
fn downscale_and_crop_keep_geometry_consistent() {
    let o = LoadOptions {
        downscale: 2,
        crop: 4,
        ..LoadOptions::default()
    };
    let d = dataset::open(&fixture("synthetic-tum"), o).unwrap();
    let k = d.intrinsics();
    assert_eq!((k.width, k.height), (56, 40));
    let f = d.frame(3).unwrap();
    assert_eq!((f.width, f.height), (56, 40));
    assert_eq!(f.rgb.len(), 3 * 56 * 40);
    let e = median_surface_error(d.as_ref());
    assert!(e < 5e-3, "median surface error {e}");
}

/// Median |z_predicted - z_observed| of frame `a`'s points seen in frame `b`.
fn reprojection_error(
    da: &qqslam::dataset::Frame,
    db: &qqslam::dataset::Frame,
    k: &qqslam_core::camera::Intrinsics,
    pa: qqslam_core::camera::Pose,
    pb: qqslam_core::camera::Pose,
) -> f32 {
    let to_b = pb.inverse().compose(&pa);
    let mut errs = Vec::new();
    for v in (0..da.height).step_by(8) {
        for u in (0..da.width).step_by(8) {
            let z = da.depth[(v * da.width + u) as usize];
            if z <= 0.0 {
                continue;
            }
            let q = to_b.transform_point(k.unproject(u as f32, v as f32, z));
            if let Some((x, y)) = k.project(q) {
                let (x, y) = (x.round(), y.round());
                if x >= 0.0 && y >= 0.0 && x < db.width as f32 && y < db.height as f32 {
                    let zb = db.depth[(y as u32 * db.width + x as u32) as usize];
                    if zb > 0.0 {
                        errs.push((zb - q.z).abs());
                    }
                }
            }
        }
    }
    assert!(errs.len() > 500, "too little overlap");
    errs.sort_by(f32::total_cmp);
    errs[errs.len() / 2]
}

#[test]
fn icl_nuim_real_frames_read_back_consistently() {
    let d = open(&fixture("icl-nuim-livingroom-5"));
    assert_eq!(d.format(), Format::Icl);
    assert_eq!(d.len(), 5);
    let k = d.intrinsics();
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (481.2, 480.0, 319.5, 239.5));
    assert_eq!((k.width, k.height), (640, 480));
    let frames: Vec<_> = d.frames().map(Result::unwrap).collect();
    // pose.txt line 1: t = (0.000466347, 0.00895357, -2.24935) -> y flipped.
    let p0 = frames[0].gt_pose.unwrap();
    assert!((p0.translation - Vec3::new(0.000466347, -0.00895357, -2.24935)).length() < 1e-6);
    for f in &frames {
        let r = f.gt_pose.unwrap().rotation;
        assert!((r.determinant() - 1.0).abs() < 1e-5);
        let valid = f.depth.iter().filter(|&&z| z > 0.0).count();
        assert!(valid > f.depth.len() / 2);
        assert!(f.depth.iter().all(|&z| z == 0.0 || (0.3..8.0).contains(&z)));
    }
    // Multi-view consistency: frame 1's depth seen from frame 5 (the pair with
    // the largest overlap) matches frame 5's depth.
    let (a, b) = (&frames[0], &frames[4]);
    let e = reprojection_error(a, b, &k, a.gt_pose.unwrap(), b.gt_pose.unwrap());
    println!("ICL frame 1 -> 5 median reprojected depth error {e} m");
    assert!(e < 0.015, "ICL reprojection error {e} m");
    // A wrong conversion (ignoring the negative fy) is detectably inconsistent.
    let naive = |i: usize| {
        let line = std::fs::read_to_string(fixture("icl-nuim-livingroom-5/pose.txt")).unwrap();
        let v: Vec<f32> = line
            .lines()
            .nth(i)
            .unwrap()
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        qqslam_core::camera::Pose::from_quat_translation(
            glam::Quat::from_xyzw(v[3], v[4], v[5], v[6]),
            Vec3::new(v[0], v[1], v[2]),
        )
    };
    let wrong = reprojection_error(a, b, &k, naive(0), naive(4));
    println!("ignoring the negative fy: {wrong} m");
    assert!(wrong > 5.0 * e.max(1e-3), "naive {wrong} vs converted {e}");
}

#[test]
fn real_7scenes_frames_if_present() {
    // `../shared/data` beside the repository (not part of it).
    let root =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/7scenes-redkitchen-600-799");
    if !root.exists() {
        eprintln!("skipped: {} not present", root.display());
        return;
    }
    let d = open(&root);
    assert_eq!(d.format(), Format::SevenScenes);
    assert_eq!(d.len(), 200);
    let k = d.intrinsics();
    assert_eq!(
        (k.fx, k.fy, k.cx, k.cy, k.width, k.height),
        (585.0, 585.0, 320.0, 240.0, 640, 480)
    );
    assert!((d.timestamp(0) - 600.0 / 30.0).abs() < 1e-9);
    let f = d.frame(0).unwrap();
    assert!(
        f.depth.iter().all(|&z| z < 65.0),
        "65535 must be invalid, not 65.535 m"
    );
    assert!((f.gt_pose.unwrap().rotation.determinant() - 1.0).abs() < 1e-5);

    // Colour comes resampled from the Kinect's wider colour camera (fx 525)
    // into the depth camera's pixels: depth pixel u sees colour pixel
    // 320 + (u - 320) 525 / 585, the centre stays where it is.
    let stored = dataset::open(
        &root,
        LoadOptions {
            register_color: false,
            ..LoadOptions::default()
        },
    )
    .unwrap()
    .frame(0)
    .unwrap();
    let at = |rgb: &[u8], u: usize, v: usize| -> [f32; 3] {
        let i = 3 * (v * 640 + u);
        [0, 1, 2].map(|c| f32::from(rgb[i + c]))
    };
    assert_eq!(at(&f.rgb, 320, 240), at(&stored.rgb, 320, 240));
    let mut moved = 0;
    for (u, v) in [(40, 100), (600, 400), (100, 240), (500, 60)] {
        let su = 320.0 + (u as f32 - 320.0) * 525.0 / 585.0;
        let sv = 240.0 + (v as f32 - 240.0) * 525.0 / 585.0;
        let (u0, v0) = (su.floor() as usize, sv.floor() as usize);
        let (a, b) = (su - u0 as f32, sv - v0 as f32);
        let (p00, p10) = (at(&stored.rgb, u0, v0), at(&stored.rgb, u0 + 1, v0));
        let (p01, p11) = (at(&stored.rgb, u0, v0 + 1), at(&stored.rgb, u0 + 1, v0 + 1));
        let got = at(&f.rgb, u, v);
        for c in 0..3 {
            let top = p00[c] * (1.0 - a) + p10[c] * a;
            let bottom = p01[c] * (1.0 - a) + p11[c] * a;
            let want = top * (1.0 - b) + bottom * b;
            assert!(
                (got[c] - want).abs() <= 1.0,
                "pixel ({u}, {v}) channel {c}: {} vs {want}",
                got[c]
            );
        }
        moved += usize::from(got != at(&stored.rgb, u, v));
    }
    assert!(
        moved >= 3,
        "the edge pixels should differ from the stored ones"
    );
}

#[test]
fn a_7scenes_folder_with_its_own_camera_keeps_its_colour() {
    // The synthetic folder names its own camera (not the Kinect's 585), and
    // its colour is rendered registered to depth: nothing is resampled.
    let path = fixture("synthetic-7scenes");
    let kept = LoadOptions {
        register_color: false,
        ..LoadOptions::default()
    };
    let a = open(&path).frame(1).unwrap();
    let b = dataset::open(&path, kept).unwrap().frame(1).unwrap();
    assert_eq!(a.rgb, b.rgb);
    // A colour camera given by hand is applied.
    let named = LoadOptions {
        color_intrinsics: Some([90.0, 90.0, 63.5, 47.5]),
        ..LoadOptions::default()
    };
    let c = dataset::open(&path, named).unwrap().frame(1).unwrap();
    assert_ne!(a.rgb, c.rgb);
}

// ---- bad inputs ------------------------------------------------------------

#[test]
fn missing_image_is_named() {
    let dir = copy_fixture("synthetic-replica");
    std::fs::remove_file(dir.path().join("results/depth000003.png")).unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains("depth000003.png"), "{e}");
}

#[test]
fn corrupt_image_is_named() {
    let dir = copy_fixture("synthetic-7scenes");
    std::fs::write(
        dir.path().join("frame-000002.color.png"),
        b"not a png at all",
    )
    .unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains("frame-000002.color.png"), "{e}");
    // A colour image where a 16-bit depth PNG belongs.
    let dir = copy_fixture("synthetic-scannet");
    std::fs::copy(
        dir.path().join("color/1.jpg"),
        dir.path().join("depth/1.png"),
    )
    .unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains("depth/1.png"), "{e}");
}

#[test]
fn truncated_trajectories_are_named_with_line() {
    let dir = copy_fixture("synthetic-tum");
    let gt = dir.path().join("groundtruth.txt");
    let text = std::fs::read_to_string(&gt).unwrap();
    let cut = &text[..text.len() - 30];
    std::fs::write(&gt, cut).unwrap();
    let lines = cut.lines().count();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains(&format!("groundtruth.txt:{lines}:")), "{e}");
    assert!(e.contains("truncated"), "{e}");

    let dir = copy_fixture("synthetic-replica");
    let traj = dir.path().join("traj.txt");
    let text = std::fs::read_to_string(&traj).unwrap();
    let keep: String = text.lines().take(12).map(|l| format!("{l}\n")).collect();
    std::fs::write(&traj, keep).unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains("traj.txt:12:") && e.contains("truncated"), "{e}");

    let dir = copy_fixture("synthetic-7scenes");
    std::fs::write(
        dir.path().join("frame-000001.pose.txt"),
        "1 0 0 0\n0 1 0 0\n0 0 1\n",
    )
    .unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(e.contains("frame-000001.pose.txt:3:"), "{e}");
}

#[test]
fn mismatched_sizes_name_both_files() {
    let dir = copy_fixture("synthetic-tum");
    let rgb_txt = std::fs::read_to_string(dir.path().join("rgb.txt")).unwrap();
    let first = rgb_txt.lines().find(|l| !l.starts_with('#')).unwrap();
    let file = first.split_whitespace().nth(1).unwrap();
    let small = image::RgbImage::new(64, 48);
    small.save(dir.path().join(file)).unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(
        e.contains(file) && e.contains("depth/") && e.contains("(64, 48)"),
        "{e}"
    );
}

#[test]
fn unassociable_timestamp_is_named_with_line() {
    let dir = copy_fixture("synthetic-tum");
    let p = dir.path().join("rgb.txt");
    let mut text = std::fs::read_to_string(&p).unwrap();
    let n = text.lines().count();
    text.push_str("99.000000 rgb/0.000000.png\n");
    std::fs::write(&p, text).unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(
        e.contains(&format!("rgb.txt:{}:", n + 1)) && e.contains("99.0"),
        "{e}"
    );
    assert!(e.contains("depth.txt"), "{e}");
    let o = LoadOptions {
        skip_unassociated: true,
        ..LoadOptions::default()
    };
    assert_eq!(dataset::open(dir.path(), o).unwrap().len(), 20);
    // A tolerance tighter than the 2 ms colour/depth offset fails on line 2.
    let dir = copy_fixture("synthetic-tum");
    let o = LoadOptions {
        max_dt: 0.001,
        ..LoadOptions::default()
    };
    let e = open_err(dir.path(), o);
    assert!(e.contains("rgb.txt:2:"), "{e}");
}

#[test]
fn unknown_layout_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let e = open_err(dir.path(), LoadOptions::default());
    assert!(
        e.contains(&dir.path().display().to_string()) && e.contains("layout"),
        "{e}"
    );
}

/// A freiburg 1 folder without `intrinsics.txt`: frames come undistorted with
/// the published lens (each pixel takes the stored pixel OpenCV's map names),
/// and as stored with `undistort` off.
#[test]
fn tum_freiburg1_frames_are_undistorted_on_load() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("rgbd_dataset_freiburg1_xyz");
    let src = copy_fixture("synthetic-tum");
    std::fs::rename(src.path(), &seq).unwrap();
    std::fs::remove_file(seq.join("intrinsics.txt")).unwrap();
    let first = |sub: &str| {
        let d = seq.join(sub);
        d.join(
            std::fs::read_dir(&d)
                .unwrap()
                .map(|e| e.unwrap().file_name())
                .min()
                .unwrap(),
        )
    };
    // Depth encodes the column: raw 1000 + 50 u (metres = raw / 5000).
    image::ImageBuffer::<image::Luma<u16>, _>::from_fn(640, 480, |u, _| {
        image::Luma([1000 + 50 * u as u16])
    })
    .save(first("depth"))
    .unwrap();
    image::RgbImage::from_pixel(640, 480, image::Rgb([90, 120, 150]))
        .save(first("rgb"))
        .unwrap();
    let stored = dataset::open(
        &seq,
        LoadOptions {
            undistort: false,
            ..LoadOptions::default()
        },
    )
    .unwrap()
    .frame(0)
    .unwrap();
    let undistorted = open(&seq).frame(0).unwrap();
    let at = |f: &dataset::Frame, u: usize, v: usize| f.depth[v * 640 + u];
    assert_eq!(at(&stored, 40, 40), (1000.0 + 50.0 * 40.0) / 5000.0);
    // OpenCV's map for fr1 (fixtures/undistort/opencv-maps.txt): output
    // (40, 40) samples x = 48.58, (320, 240) x = 321.40; the corner lies outside.
    let maps = std::fs::read_to_string(fixture("undistort/opencv-maps.txt")).unwrap();
    for (u, v) in [(40usize, 40usize), (320, 240), (600, 440)] {
        let row = maps
            .lines()
            .find(|l| l.starts_with(&format!("fr1 {u} {v} ")))
            .unwrap();
        let x: f32 = row.split_whitespace().nth(3).unwrap().parse().unwrap();
        let want = (1000.0 + 50.0 * x.round()) / 5000.0;
        assert!(
            (at(&undistorted, u, v) - want).abs() < 1e-6,
            "({u}, {v}): {} vs {want}",
            at(&undistorted, u, v)
        );
    }
    assert_eq!(at(&undistorted, 0, 0), 0.0);
    assert_eq!(
        &undistorted.rgb[3 * (240 * 640 + 320)..][..3],
        &[90, 120, 150]
    );
}

#[test]
fn tum_intrinsics_from_the_folder_name_when_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("rgbd_dataset_freiburg2_desk");
    let src = copy_fixture("synthetic-tum");
    std::fs::rename(src.path(), &seq).unwrap();
    std::fs::remove_file(seq.join("intrinsics.txt")).unwrap();
    // The published values are for 640x480: at the fixture's 128x96 they would
    // put the principal point off the image.
    let e = open_err(&seq, LoadOptions::default());
    assert!(
        e.contains("intrinsics.txt") && e.contains("128x96") && e.contains("640x480"),
        "{e}"
    );
    // The size is read from the first depth image.
    let first = seq.join("depth").join(
        std::fs::read_dir(seq.join("depth"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .min()
            .unwrap(),
    );
    image::ImageBuffer::<image::Luma<u16>, _>::new(640, 480)
        .save(&first)
        .unwrap();
    let d = open(&seq);
    let k = d.intrinsics();
    assert_eq!((k.fx, k.fy, k.cx, k.cy), (520.9, 521.0, 325.1, 249.7));
    let plain = dir.path().join("somewhere");
    std::fs::rename(&seq, &plain).unwrap();
    let e = open_err(&plain, LoadOptions::default());
    assert!(
        e.contains("intrinsics.txt") && e.contains("somewhere"),
        "{e}"
    );
}

#[test]
fn config_opens_its_dataset() {
    let c = qqslam::config::Config::resolve(
        Some("synthetic"),
        None,
        &["dataset.downscale = 2".to_string()],
    )
    .unwrap();
    let d = qqslam::dataset::open(&fixture("synthetic-scannet"), c.load_options()).unwrap();
    assert_eq!(d.format(), Format::Scannet);
    assert_eq!(d.intrinsics().width, 64);
}

/// The preset a command picks for a folder (no `--preset`, no `-c`) must open
/// that folder: each preset fixes the layout it reads.
#[test]
fn the_default_preset_of_every_fixture_layout_opens_it() {
    for name in [
        "synthetic-tum",
        "synthetic-replica",
        "synthetic-scannet",
        "synthetic-7scenes",
        "icl-nuim-livingroom-5",
    ] {
        let root = common::fixture(name);
        let preset = qqslam::app::commands::default_preset(&root, None).unwrap();
        let cfg = qqslam::config::Config::preset(preset).unwrap();
        let ds = qqslam::dataset::open(&root, cfg.load_options())
            .unwrap_or_else(|e| panic!("{name} with preset `{preset}`: {e}"));
        assert!(!ds.is_empty(), "{name}");
    }
}
