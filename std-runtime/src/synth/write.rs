//! Writing a generated sequence in one of the dataset layouts.

use super::render::{corrupt_depth, render};
use super::scene::Scene;
use super::{intrinsics, trajectory, SynthParams};
use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::error::{Error, Result};
use crate::io::image::{encode_depth_png, encode_jpeg, encode_png_rgb};
use crate::io::{write_bytes, Overwrite};
use crate::mesh::marching_cubes::{marching_cubes_par, McParams};
use crate::mesh::ply::{write_ply, write_points, PlyFormat};
use crate::rng::Rng;
use glam::Vec3;
use qqslam_core::camera::Pose;
use std::path::Path;

/// Dataset layout of a generated sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
pub enum Layout {
    /// TUM RGB-D: `rgb/`, `depth/` (u16 / 5000), `rgb.txt`, `depth.txt`,
    /// `groundtruth.txt`, plus `intrinsics.txt` (`fx fy cx cy width height`).
    Tum,
    /// NICE-SLAM Replica: `results/frameNNNNNN.jpg`, `results/depthNNNNNN.png`
    /// (u16 / 6553.5), `traj.txt`, plus `cam_params.json`.
    Replica,
    /// ScanNet: `color/N.jpg`, `depth/N.png` (u16 / 1000), `pose/N.txt`,
    /// `intrinsic/intrinsic_depth.txt`.
    Scannet,
    /// 7-Scenes: `frame-NNNNNN.color.png`, `.depth.png` (mm), `.pose.txt`,
    /// plus `camera-intrinsics.txt`.
    #[value(name = "7scenes")]
    SevenScenes,
}

/// Time offset of TUM depth timestamps after colour, seconds (exercises association).
pub const TUM_DEPTH_OFFSET: f64 = 0.002;

fn mat4_text(m: &glam::Mat4) -> String {
    let r = m.transpose().to_cols_array_2d(); // rows of m
    r.iter()
        .map(|row| {
            row.iter()
                .map(|v| format!("{v:.9}"))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect::<Vec<_>>()
        .join("\n")
        + "\n"
}

/// Generates a sequence into folder `out` (created; refused if it exists and is
/// not empty, unless `overwrite`). `progress(done, total)` is called per frame.
pub fn generate(
    out: &Path,
    layout: Layout,
    p: &SynthParams,
    overwrite: Overwrite,
    mut progress: impl FnMut(u64, u64),
) -> Result<()> {
    p.validate()?;
    if !overwrite.0 {
        if let Ok(mut d) = std::fs::read_dir(out) {
            if d.next().is_some() {
                return Err(Error::Exists {
                    path: out.to_path_buf(),
                });
            }
        }
    }
    // Frames are written into a staging folder and moved into `out` at the
    // end, so an error or an interrupt never leaves a partial sequence.
    let target = out;
    let staging = crate::io::Staging::new(target)?;
    let out = staging.dir();
    let ow = Overwrite(true); // the folder check above covers overwriting
    let scene = Scene::room();
    let k = intrinsics(p.width, p.height);
    let poses = trajectory(p);
    let mut rng = Rng::new(p.seed);
    let (w, h) = (p.width, p.height);
    let stamp = |i: usize| i as f64 / p.fps;
    let (mut rgb_list, mut depth_list) = (String::new(), String::new());
    for (i, pose) in poses.iter().enumerate() {
        let (rgb, mut depth, inc) = render(&scene, &k, pose);
        corrupt_depth(&mut depth, &inc, p.noise, p.holes, &mut rng);
        match layout {
            Layout::Tum => {
                let (tc, td) = (stamp(i), stamp(i) + TUM_DEPTH_OFFSET);
                let (fc, fd) = (format!("rgb/{tc:.6}.png"), format!("depth/{td:.6}.png"));
                write_bytes(&out.join(&fc), ow, &encode_png_rgb(w, h, &rgb))?;
                write_bytes(&out.join(&fd), ow, &encode_depth_png(w, h, &depth, 5000.0))?;
                rgb_list.push_str(&format!("{tc:.6} {fc}\n"));
                depth_list.push_str(&format!("{td:.6} {fd}\n"));
            }
            Layout::Replica => {
                let r = out.join("results");
                write_bytes(
                    &r.join(format!("frame{i:06}.jpg")),
                    ow,
                    &encode_jpeg(w, h, &rgb, 92),
                )?;
                write_bytes(
                    &r.join(format!("depth{i:06}.png")),
                    ow,
                    &encode_depth_png(w, h, &depth, 6553.5),
                )?;
            }
            Layout::Scannet => {
                write_bytes(
                    &out.join(format!("color/{i}.jpg")),
                    ow,
                    &encode_jpeg(w, h, &rgb, 92),
                )?;
                write_bytes(
                    &out.join(format!("depth/{i}.png")),
                    ow,
                    &encode_depth_png(w, h, &depth, 1000.0),
                )?;
                write_bytes(
                    &out.join(format!("pose/{i}.txt")),
                    ow,
                    mat4_text(&pose.to_mat4()).as_bytes(),
                )?;
            }
            Layout::SevenScenes => {
                let base = out.join(format!("frame-{i:06}"));
                let name = |s: &str| base.with_file_name(format!("frame-{i:06}.{s}"));
                write_bytes(&name("color.png"), ow, &encode_png_rgb(w, h, &rgb))?;
                write_bytes(
                    &name("depth.png"),
                    ow,
                    &encode_depth_png(w, h, &depth, 1000.0),
                )?;
                write_bytes(&name("pose.txt"), ow, mat4_text(&pose.to_mat4()).as_bytes())?;
            }
        }
        progress(i as u64 + 1, p.frames as u64);
    }
    let traj = Trajectory {
        poses: poses
            .iter()
            .enumerate()
            .map(|(i, q)| StampedPose::from_pose(stamp(i), q))
            .collect(),
    };
    let kmat = glam::Mat4::from_cols_array_2d(&[
        [k.fx, 0.0, 0.0, 0.0],
        [0.0, k.fy, 0.0, 0.0],
        [k.cx, k.cy, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ]);
    match layout {
        Layout::Tum => {
            let head = "# timestamp filename\n";
            write_bytes(
                &out.join("rgb.txt"),
                ow,
                format!("{head}{rgb_list}").as_bytes(),
            )?;
            write_bytes(
                &out.join("depth.txt"),
                ow,
                format!("{head}{depth_list}").as_bytes(),
            )?;
            traj.write_tum(&out.join("groundtruth.txt"), ow)?;
            let s = format!("{} {} {} {} {} {}\n", k.fx, k.fy, k.cx, k.cy, w, h);
            write_bytes(&out.join("intrinsics.txt"), ow, s.as_bytes())?;
        }
        Layout::Replica => {
            traj.write_replica(&out.join("traj.txt"), ow)?;
            let j = serde_json::json!({"camera": {"w": w, "h": h, "fx": k.fx, "fy": k.fy,
                "cx": k.cx, "cy": k.cy, "scale": 6553.5}});
            write_bytes(&out.join("cam_params.json"), ow, j.to_string().as_bytes())?;
        }
        Layout::Scannet => {
            let t = mat4_text(&kmat);
            write_bytes(&out.join("intrinsic/intrinsic_depth.txt"), ow, t.as_bytes())?;
            write_bytes(&out.join("intrinsic/intrinsic_color.txt"), ow, t.as_bytes())?;
        }
        Layout::SevenScenes => {
            let t = format!(
                "{:.6} 0 {:.6}\n0 {:.6} {:.6}\n0 0 1\n",
                k.fx, k.cx, k.fy, k.cy
            );
            write_bytes(&out.join("camera-intrinsics.txt"), ow, t.as_bytes())?;
        }
    }
    traj.write_tum(&out.join("gt_trajectory.txt"), ow)?;
    let meta = serde_json::json!({
        "generator": "qqslam synth",
        "layout": layout,
        "params": p,
        "intrinsics": {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "width": w, "height": h},
        "bound_min": scene.bound_min.to_array(),
        "bound_max": scene.bound_max.to_array(),
        "world": "z up, metres; poses camera-to-world, OpenCV camera axes",
    });
    write_bytes(
        &out.join("scene.json"),
        ow,
        serde_json::to_string_pretty(&meta).unwrap().as_bytes(),
    )?;
    if p.write_gt {
        let mesh = gt_mesh(&scene, p.gt_voxel);
        write_ply(
            &out.join("gt_mesh.ply"),
            &mesh,
            PlyFormat::BinaryLittleEndian,
            ow,
        )?;
        let samples = scene.surface_samples(p.gt_samples, p.seed ^ 0x5eed);
        write_points(
            &out.join("gt_samples.ply"),
            &samples,
            PlyFormat::BinaryLittleEndian,
            ow,
        )?;
    }
    staging.commit("scene.json", || {
        if overwrite.0 {
            remove_old_frames(target, layout, p.write_gt)?;
        }
        Ok(())
    })?;
    Ok(())
}

/// Removes what an earlier sequence in `out` left that this one will not
/// overwrite: the layout's frames (a shorter sequence would keep the older
/// frames beyond its end) and, without `write_gt`, the ground-truth meshes.
/// Files of other names stay.
fn remove_old_frames(out: &Path, layout: Layout, write_gt: bool) -> Result<()> {
    if !out.is_dir() {
        return Ok(());
    }
    let dirs: &[&str] = match layout {
        Layout::Tum => &["rgb", "depth"],
        Layout::Replica => &["results"],
        Layout::Scannet => &["color", "depth", "pose"],
        Layout::SevenScenes => &[],
    };
    for d in dirs {
        let dir = out.join(d);
        if dir.is_dir() {
            std::fs::remove_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        }
    }
    let mut files: Vec<std::path::PathBuf> = Vec::new();
    if layout == Layout::SevenScenes {
        for e in std::fs::read_dir(out).map_err(|e| Error::io(out, e))? {
            let e = e.map_err(|e| Error::io(out, e))?;
            let name = e.file_name().to_string_lossy().into_owned();
            let frame_file = name.strip_prefix("frame-").is_some_and(|r| {
                [".color.png", ".depth.png", ".pose.txt"]
                    .iter()
                    .any(|s| r.ends_with(s))
            });
            if frame_file {
                files.push(e.path());
            }
        }
    }
    if !write_gt {
        files.push(out.join("gt_mesh.ply"));
        files.push(out.join("gt_samples.ply"));
    }
    for f in files {
        if f.is_file() {
            std::fs::remove_file(&f).map_err(|e| Error::io(&f, e))?;
        }
    }
    Ok(())
}

/// The ground-truth mesh: marching cubes of the analytic SDF over the scene bound
/// (padded by two voxels) at `voxel`, coloured procedurally.
#[must_use]
pub fn gt_mesh(scene: &Scene, voxel: f32) -> crate::mesh::Mesh {
    let pad = Vec3::splat(2.0 * voxel);
    let params = McParams {
        min: scene.bound_min - pad,
        max: scene.bound_max + pad,
        voxel,
        chunk: 32,
    };
    let mut m = marching_cubes_par(|q| scene.sdf(q), &params, |_, _| {});
    m.colorize(|q| scene.color(q));
    m
}

/// Poses of the generator's trajectory (re-exported for tests).
#[must_use]
pub fn poses(p: &SynthParams) -> Vec<Pose> {
    trajectory(p)
}
