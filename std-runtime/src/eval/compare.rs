//! `qqslam eval`'s comparisons: a trajectory against ground truth (ATE) and a
//! mesh against a ground-truth mesh (accuracy, completion), optionally culled
//! to what the dataset's cameras saw.

use crate::dataset::trajectory::Trajectory;
use crate::dataset::{self, Dataset, Format, LoadOptions, NOMINAL_FPS};
use crate::eval::ate::{ate, AteResult, EVO_MAX_DT};
use crate::eval::mesh_metrics::{mesh_metrics, MeshMetrics};
use crate::mesh::cull::{cull_mesh, cull_points, CullParams, DepthRule, View};
use crate::mesh::ply::read_ply;
use anyhow::{bail, Context};
use glam::Vec3;
use std::path::PathBuf;

/// What to evaluate; [`Default`] is `qqslam eval`'s defaults with nothing given.
#[derive(Clone, Debug)]
pub struct EvalRequest {
    /// Dataset for ground-truth poses and culling cameras.
    pub dataset: Option<PathBuf>,
    /// Its layout (detected when `None`).
    pub format: Option<Format>,
    /// Reference trajectory (else the dataset's ground truth).
    pub gt: Option<PathBuf>,
    /// Estimated trajectory.
    pub est: Option<PathBuf>,
    /// Largest timestamp difference of an associated pose pair, s.
    pub max_dt: f64,
    /// Align the estimate to the reference (SE(3)) before the error.
    pub align: bool,
    /// Reconstructed mesh.
    pub mesh: Option<PathBuf>,
    /// Ground-truth mesh.
    pub gt_mesh: Option<PathBuf>,
    /// Cull the reconstruction to the cameras' frusta.
    pub cull: bool,
    /// Cull the reconstruction to what the cameras' depth saw.
    pub cull_depth: bool,
    /// Cull the ground truth alike.
    pub cull_gt: bool,
    /// Every how many frames a culling camera is taken.
    pub cull_stride: usize,
    /// Surface samples per mesh.
    pub samples: usize,
    /// Distance threshold of precision and completion ratio, m.
    pub threshold: f64,
    /// Seed of the surface sampling.
    pub seed: u64,
}

impl Default for EvalRequest {
    fn default() -> Self {
        Self {
            dataset: None,
            format: None,
            gt: None,
            est: None,
            max_dt: EVO_MAX_DT,
            align: true,
            mesh: None,
            gt_mesh: None,
            cull: false,
            cull_depth: false,
            cull_gt: false,
            cull_stride: 1,
            samples: 200_000,
            threshold: 0.05,
            seed: 0,
        }
    }
}

/// Everything `qqslam eval` computed.
#[derive(Debug, serde::Serialize)]
pub struct EvalReport {
    /// Trajectory error, if trajectories were given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ate: Option<AteResult>,
    /// Mesh metrics, if meshes were given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub mesh: Option<MeshMetrics>,
    /// Faces kept by culling / total, if culled.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub culled_faces: Option<(usize, usize)>,
}

fn samples_of(
    path: &std::path::Path,
    n: usize,
    seed: u64,
) -> anyhow::Result<(crate::mesh::Mesh, Vec<Vec3>)> {
    let m = read_ply(path)?;
    let pts = if m.faces.is_empty() {
        m.vertices.clone()
    } else {
        m.sample_surface(n, seed)
    };
    Ok((m, pts))
}

/// Evaluates what `a` names. `progress(done, total)` follows the loading of
/// the culling views' depth, the slow part.
pub fn evaluate(
    a: &EvalRequest,
    progress: &mut dyn FnMut(usize, usize),
) -> anyhow::Result<EvalReport> {
    let ds: Option<Box<dyn Dataset>> = match &a.dataset {
        Some(d) => Some(dataset::open(
            d,
            LoadOptions {
                format: a.format,
                ..LoadOptions::default()
            },
        )?),
        None => None,
    };
    let mut report = EvalReport {
        ate: None,
        mesh: None,
        culled_faces: None,
    };
    if let Some(est) = &a.est {
        let reference = match (&a.gt, &ds) {
            (Some(g), _) => Trajectory::read_any(g, NOMINAL_FPS)?,
            (None, Some(d)) => {
                let t = d.gt_trajectory();
                if t.is_empty() {
                    bail!(
                        "{}: this {} dataset has no ground-truth poses, which ATE needs (give a reference trajectory with --gt)",
                        d.root().display(),
                        d.format()
                    );
                }
                t
            }
            (None, None) => bail!("--est needs --gt or --dataset"),
        };
        let estimate = Trajectory::read_any(est, NOMINAL_FPS)?;
        report.ate = Some(
            ate(&reference, &estimate, a.max_dt, a.align)
                .with_context(|| format!("ATE of {}", est.display()))?,
        );
    }
    if let Some(rec_path) = &a.mesh {
        let Some(gt_path) = &a.gt_mesh else {
            bail!("--mesh needs --gt-mesh");
        };
        if !(a.threshold.is_finite() && a.threshold > 0.0) {
            bail!(
                "--threshold {}: must be a positive distance in metres",
                a.threshold
            );
        }
        let mut rec = read_ply(rec_path)?;
        let (_, mut gt_pts) = samples_of(gt_path, a.samples, a.seed ^ 1)?;
        if a.cull || a.cull_depth || a.cull_gt {
            let Some(d) = &ds else {
                bail!("--cull needs --dataset (cameras to cull with)");
            };
            if (0..d.len()).all(|i| d.gt_pose(i).is_none()) {
                bail!(
                    "{}: this {} dataset has no ground-truth poses, which culling needs (the cameras to cull with)",
                    d.root().display(),
                    d.format()
                );
            }
            let idx: Vec<usize> = (0..d.len()).step_by(a.cull_stride.max(1)).collect();
            let mut depths = Vec::new();
            let mut poses = Vec::new();
            for &i in &idx {
                let Some(p) = d.gt_pose(i) else { continue };
                poses.push(p);
                if a.cull_depth {
                    depths.push(d.frame(i)?.depth);
                }
                progress(poses.len(), idx.len());
            }
            let views: Vec<View<'_>> = poses
                .iter()
                .enumerate()
                .map(|(j, &pose)| View {
                    pose,
                    depth: depths.get(j).map(|v| v.as_slice()),
                })
                .collect();
            let c = CullParams {
                intrinsics: d.intrinsics(),
                near: 0.01,
                far: 12.0,
                rule: DepthRule::NotOccluded { tolerance: 0.05 },
            };
            if a.cull_gt {
                gt_pts = cull_points(&gt_pts, &views, &c);
            }
            if !(a.cull || a.cull_depth) {
                // only the ground truth is culled
            } else if rec.faces.is_empty() {
                rec.vertices = cull_points(&rec.vertices, &views, &c);
            } else {
                let before = rec.faces.len();
                rec = cull_mesh(&rec, &views, &c);
                report.culled_faces = Some((rec.faces.len(), before));
            }
        }
        let rec_pts = if rec.faces.is_empty() {
            rec.vertices.clone()
        } else {
            rec.sample_surface(a.samples, a.seed)
        };
        if gt_pts.is_empty() {
            bail!(
                "{}: no ground-truth points left to evaluate",
                gt_path.display()
            );
        }
        if rec_pts.is_empty() {
            bail!(
                "{}: no reconstruction points left to evaluate",
                rec_path.display()
            );
        }
        report.mesh = Some(mesh_metrics(&rec_pts, &gt_pts, a.threshold));
    }
    if report.ate.is_none() && report.mesh.is_none() {
        bail!(
            "nothing to evaluate: give --est (with --gt or --dataset) and/or --mesh with --gt-mesh"
        );
    }
    Ok(report)
}

/// The printed table of a report.
#[must_use]
pub fn report_table(r: &EvalReport) -> String {
    let mut s = format!("{:<28} {:>14}\n", "metric", "value");
    s.push_str(&format!("{:-<28} {:->14}\n", "", ""));
    if let Some(a) = &r.ate {
        s.push_str(&format!("{:<28} {:>14}\n", "ATE pairs", a.pairs));
        s.push_str(&format!("{:<28} {:>14.6}\n", "ATE RMSE [m]", a.rmse));
        s.push_str(&format!("{:<28} {:>14.6}\n", "ATE mean [m]", a.mean));
        s.push_str(&format!("{:<28} {:>14.6}\n", "ATE median [m]", a.median));
        s.push_str(&format!("{:<28} {:>14.6}\n", "ATE max [m]", a.max));
        s.push_str(&format!("{:<28} {:>14.5}\n", "Sim(3) scale", a.sim3_scale));
        s.push_str(&format!(
            "{:<28} {:>14.6}\n",
            "ATE RMSE, Sim(3) [m]", a.sim3_rmse
        ));
    }
    if let Some(m) = &r.mesh {
        s.push_str(&format!("{:<28} {:>14.6}\n", "accuracy [m]", m.accuracy));
        s.push_str(&format!(
            "{:<28} {:>14.6}\n",
            "completion [m]", m.completion
        ));
        s.push_str(&format!(
            "{:<28} {:>14.3}\n",
            format!("precision <{} m [%]", m.threshold),
            100.0 * m.precision_ratio
        ));
        s.push_str(&format!(
            "{:<28} {:>14.3}\n",
            format!("completion ratio <{} m [%]", m.threshold),
            100.0 * m.completion_ratio
        ));
        s.push_str(&format!(
            "{:<28} {:>14.4}\n",
            format!("F-score <{} m", m.threshold),
            m.f_score
        ));
    }
    if let Some((k, n)) = r.culled_faces {
        s.push_str(&format!(
            "{:<28} {:>14}\n",
            "faces kept by culling",
            format!("{k}/{n}")
        ));
    }
    s
}
