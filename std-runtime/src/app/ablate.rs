//! `qqslam ablate`: the paper's ablations as one table. Every variant is the
//! resolved configuration plus a few overrides, run with `qqslam run` (tracking
//! ablations: ATE and convergence) or `qqslam reconstruct` (reconstruction
//! ablations: mesh accuracy / completion and depth L1).

use crate::app::cli::RunArgs;
use crate::engine::outputs::existing_run_output;
use crate::engine::pipeline::{self, Mode, RunOptions};
use crate::eval::compare::{evaluate, EvalRequest};
use crate::report::summary::RunSummary;
use anyhow::Result;
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The paper's ablations (Tables 4-6): name and configuration overrides.
pub const VARIANTS: &[(&str, &[&str])] = &[
    ("full model", &[]),
    (
        "w/o coordinate quantization",
        &["encoding.quantize_coordinates=false"],
    ),
    ("w/o codebook", &["codebook.enabled=false"]),
    ("w/o TSDF prior", &["tsdf.enabled=false"]),
    ("continuous TSDF lookup", &["tsdf.continuous=true"]),
    ("w/o tanh", &["tsdf.tanh=false"]),
    ("uniform code init", &["codebook.bernoulli_init=false"]),
    ("64 codes", &["codebook.size=64"]),
    ("256 codes", &["codebook.size=256"]),
];

/// Loss terms added one by one (tracking ablation).
pub const LOSS_VARIANTS: &[(&str, &[&str])] = &[
    (
        "L_I + L_D",
        &[
            "loss.sdf=0",
            "loss.free_space=0",
            "loss.quantization=0",
            "loss.diversity=0",
        ],
    ),
    ("+ L_s + L_s'", &["loss.quantization=0", "loss.diversity=0"]),
    ("+ L_g", &["loss.diversity=0"]),
    ("+ L_e (full)", &[]),
];

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// Variant.
    pub name: String,
    /// Overrides applied.
    pub overrides: Vec<String>,
    /// The run's summary.
    pub summary: RunSummary,
    /// Mesh accuracy, completion (m) and completion ratio (%), when ground truth exists.
    pub mesh: Option<(f64, f64, f64)>,
}

/// Runs every variant on `a.dataset` and prints the table.
pub fn run(a: &RunArgs, mode: Mode, with_losses: bool, quiet: bool) -> Result<Vec<Row>> {
    let out_root = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join("ablate"));
    let first_pose = crate::app::commands::first_pose_arg(a, mode)?;
    // Refused before the first variant runs, not after all of them.
    let table = out_root.join("ablation.json");
    crate::io::check_writable(&table, crate::io::Overwrite(a.force))?;
    let mut rows = Vec::new();
    let mut variants: Vec<(&str, &[&str])> = VARIANTS.to_vec();
    if with_losses {
        variants.extend_from_slice(LOSS_VARIANTS);
    }
    // Every variant's configuration and output folder is checked before the
    // first one runs, not when its turn comes hours later.
    let mut planned = Vec::with_capacity(variants.len());
    for (name, overrides) in variants {
        let mut source = a.source.clone();
        if source.preset.is_none() && source.config.is_none() {
            source.preset =
                Some(crate::app::commands::default_preset(&a.dataset, a.format)?.to_string());
        }
        source.set.extend(overrides.iter().map(|s| s.to_string()));
        let mut cfg = source.resolve()?;
        if let Some(s) = a.stride {
            cfg.dataset.stride = s;
        }
        if let Some(m) = a.max_frames {
            cfg.dataset.max_frames = m;
        }
        // The table's mesh metrics cull every variant's mesh alike (ground-truth
        // cameras and depth, below), so each variant delivers its whole mesh.
        cfg.mesh.cull = false;
        let dir = out_root.join(slug(name));
        if !a.force {
            if let Some(existing) = existing_run_output(&dir)? {
                return Err(crate::Error::Exists { path: existing }.into());
            }
        }
        planned.push((name, overrides, cfg, dir));
    }
    for (name, overrides, cfg, dir) in planned {
        let opts = RunOptions {
            out: dir.clone(),
            threads: a.threads,
            force: a.force,
            quiet,
            no_mesh: mode == Mode::Slam,
            mesh_raw: a.mesh_raw,
            // The table needs no map, and writing one per variant costs time.
            no_map: true,
            identity_start: a.identity_start,
            first_pose,
            gt_keyframes: false,
        };
        eprintln!("ablation: {name}");
        let summary = pipeline::run(&cfg, &a.dataset, mode, &opts)?;
        let mesh = if mode == Mode::Reconstruct {
            mesh_metrics(&a.dataset, &dir)?
        } else {
            None
        };
        rows.push(Row {
            name: name.to_string(),
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
            summary,
            mesh,
        });
    }
    print_table(&rows, mode);
    let no_ate = rows.iter().find(|r| r.summary.ate.is_none());
    if let (Mode::Slam, Some(r)) = (mode, no_ate) {
        let note = crate::app::commands::no_ate_note(&a.dataset, r.summary.ground_truth_poses);
        println!("{note}");
    }
    let json = serde_json::to_string_pretty(&rows)?;
    crate::io::write_bytes(&table, crate::io::Overwrite(a.force), json.as_bytes())?;
    Ok(rows)
}

fn slug(name: &str) -> String {
    name.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect()
}

fn mesh_metrics(dataset: &Path, dir: &Path) -> Result<Option<(f64, f64, f64)>> {
    let gt = dataset.join("gt_samples.ply");
    if !gt.is_file() {
        return Ok(None);
    }
    let request = EvalRequest {
        dataset: Some(dataset.to_path_buf()),
        mesh: Some(dir.join("mesh.ply")),
        gt_mesh: Some(gt),
        cull: true,
        cull_depth: true,
        cull_gt: true,
        cull_stride: 5,
        ..EvalRequest::default()
    };
    let r = evaluate(&request, &mut |_, _| {})?;
    Ok(r.mesh
        .map(|m| (m.accuracy, m.completion, m.completion_ratio * 100.0)))
}

fn print_table(rows: &[Row], mode: Mode) {
    let f = |v: Option<f64>, scale: f64| v.map_or("-".to_string(), |x| format!("{:.2}", x * scale));
    match mode {
        Mode::Slam => {
            println!(
                "{:<30} {:>9} {:>8} {:>11} {:>10} {:>8}",
                "variant", "ATE [cm]", "it. 90%", "conv. iter", "conv. [%]", "fps"
            );
            for r in rows {
                let s = &r.summary;
                println!(
                    "{:<30} {:>9} {:>8} {:>11} {:>10} {:>8.2}",
                    r.name,
                    f(s.ate.as_ref().map(|a| a.rmse), 100.0),
                    f(s.mean_iteration_to_90_percent, 1.0),
                    f(s.mean_convergence_iteration, 1.0),
                    f(s.converged_share, 100.0),
                    s.fps
                );
            }
        }
        Mode::Reconstruct => {
            println!(
                "{:<30} {:>9} {:>10} {:>9} {:>12}",
                "variant", "acc [cm]", "comp [cm]", "CR [%]", "depth L1 [cm]"
            );
            for r in rows {
                let (acc, comp, cr) = match r.mesh {
                    Some((a, c, cr)) => (Some(a), Some(c), Some(cr)),
                    None => (None, None, None),
                };
                println!(
                    "{:<30} {:>9} {:>10} {:>9} {:>14} {:>15}",
                    r.name,
                    f(acc, 100.0),
                    f(comp, 100.0),
                    f(cr, 1.0),
                    f(r.summary.depth_l1, 100.0),
                    f(r.summary.surface_depth_l1, 100.0)
                );
            }
        }
    }
}
