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

/// The paper's ablation table (its Table "Ablation study"), row for row: name
/// and configuration overrides on the resolved configuration. "w/o TSDF" stops
/// feeding the prior to the network but keeps fusing it, so that the
/// observed-pixel mask (ablated on its own in [`ADDITIONS`]) stays as it is.
pub const VARIANTS: &[(&str, &[&str])] = &[
    ("w/o Gridcor", &["encoding.quantize_coordinates=false"]),
    ("w/o Codebook", &["codebook.enabled=false"]),
    ("w/o TSDF", &["tsdf.network_input=false"]),
    ("w/o TSDF1", &["tsdf.continuous=true"]),
    ("w/o tanh", &["tsdf.tanh=false"]),
    ("w/o Bernoulli", &["codebook.bernoulli_init=false"]),
    ("64 codes", &["codebook.size=64"]),
    ("256 codes", &["codebook.size=256"]),
    ("Full Model", &[]),
    // What the paper compares with: continuous coordinates and features, no
    // TSDF at all (so no observed-pixel mask either).
    (
        "Co-SLAM",
        &[
            "encoding.quantize_coordinates=false",
            "codebook.enabled=false",
            "tsdf.enabled=false",
        ],
    ),
];

/// The paper's loss rows (`--losses`): terms added in its order, `L_s'` being
/// the free-space term and `L_s` the near-surface one ("Full Model" above has
/// them all).
pub const LOSS_VARIANTS: &[(&str, &[&str])] = &[
    (
        "L_I",
        &[
            "loss.depth=0",
            "loss.quantization=0",
            "loss.diversity=0",
            "loss.sdf=0",
            "loss.free_space=0",
        ],
    ),
    (
        "L_I + L_D",
        &[
            "loss.quantization=0",
            "loss.diversity=0",
            "loss.sdf=0",
            "loss.free_space=0",
        ],
    ),
    (
        "L_I + L_D + L_g - L_e",
        &["loss.sdf=0", "loss.free_space=0"],
    ),
    ("L_I + L_D + L_g - L_e + L_s'", &["loss.sdf=0"]),
];

/// qqslam's additions (`--additions`): the paper's method, then each addition
/// on its own on top of it, then the full defaults without the mask.
pub const ADDITIONS: &[(&str, &[&str])] = &[
    ("paper", &["method=paper"]),
    (
        "paper + observed-pixel mask",
        &["method=paper", "tracking.observed_only=true"],
    ),
    (
        "paper + one ray set per frame",
        &["method=paper", "tracking.resample_rays=false"],
    ),
    (
        "paper + 30 warm-up iterations",
        &["method=paper", "tracking.warmup_iterations=30"],
    ),
    (
        "paper + divergence fallback",
        &["method=paper", "tracking.divergence_fallback=true"],
    ),
    (
        "paper + refined motion model",
        &["method=paper", "tracking.refined_motion_model=true"],
    ),
    (
        "paper + frame-interval steps",
        &[
            "method=paper",
            "tracking.reference_interval=0.033333335",
            "tracking.scale_iterations=true",
        ],
    ),
    (
        "paper + concurrent schedule",
        &["method=paper", "runtime.schedule=\"concurrent\""],
    ),
    (
        "paper + 100 first iterations",
        &["method=paper", "mapping.first_iterations=100"],
    ),
    ("w/o observed-pixel mask", &["tracking.observed_only=false"]),
];

/// Which groups of rows a table has besides [`VARIANTS`].
#[derive(Clone, Copy, Debug, Default)]
pub struct Rows {
    /// [`LOSS_VARIANTS`].
    pub losses: bool,
    /// [`ADDITIONS`].
    pub additions: bool,
}

/// One row of the table: a variant over every seed.
#[derive(Clone, Debug, Serialize)]
pub struct Row {
    /// Variant.
    pub name: String,
    /// Overrides applied.
    pub overrides: Vec<String>,
    /// The seeds, one run each.
    pub seeds: Vec<u64>,
    /// Each run's output folder, in the order of `seeds`.
    pub outputs: Vec<PathBuf>,
    /// Each run's summary, in the order of `seeds`.
    pub runs: Vec<RunSummary>,
    /// Each run's mesh accuracy, completion (m) and completion ratio (%), when
    /// ground truth exists.
    pub mesh: Vec<Option<(f64, f64, f64)>>,
}

/// Runs every variant on `a.dataset` with `seeds` seeds each and prints the
/// table (mean, and standard deviation over the seeds when there are several).
pub fn run(a: &RunArgs, mode: Mode, groups: Rows, seeds: u32, quiet: bool) -> Result<Vec<Row>> {
    let out_root = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join("ablate"));
    let first_pose = crate::app::commands::first_pose_arg(a, mode)?;
    // Refused before the first variant runs, not after all of them.
    let table = out_root.join("ablation.json");
    crate::io::check_writable(&table, crate::io::Overwrite(a.force))?;
    let figure = out_root.join("convergence_quantized_vs_coslam.png");
    for f in [figure.clone(), figure.with_extension("json")] {
        crate::io::check_writable(&f, crate::io::Overwrite(a.force))?;
    }
    let mut variants: Vec<(&str, &[&str])> = VARIANTS.to_vec();
    if groups.losses {
        variants.extend_from_slice(LOSS_VARIANTS);
    }
    if groups.additions {
        variants.extend_from_slice(ADDITIONS);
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
        let mut runs = Vec::new();
        for i in 0..u64::from(seeds) {
            let mut c = cfg.clone();
            c.seed = cfg.seed.wrapping_add(i);
            let dir = if seeds == 1 {
                out_root.join(slug(name))
            } else {
                out_root.join(slug(name)).join(format!("seed-{}", c.seed))
            };
            if !a.force {
                if let Some(existing) = existing_run_output(&dir)? {
                    return Err(crate::Error::Exists { path: existing }.into());
                }
            }
            runs.push((c, dir));
        }
        planned.push((name, overrides, runs));
    }
    let mut rows = Vec::new();
    for (name, overrides, runs) in planned {
        let mut row = Row {
            name: name.to_string(),
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
            seeds: Vec::new(),
            outputs: Vec::new(),
            runs: Vec::new(),
            mesh: Vec::new(),
        };
        for (cfg, dir) in runs {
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
            eprintln!("ablation: {name}, seed {}", cfg.seed);
            let summary = pipeline::run(&cfg, &a.dataset, mode, &opts)?;
            row.mesh.push(if mode == Mode::Reconstruct {
                mesh_metrics(&a.dataset, &dir)?
            } else {
                None
            });
            row.seeds.push(cfg.seed);
            row.outputs.push(dir);
            row.runs.push(summary);
        }
        rows.push(row);
    }
    print_table(&rows, mode);
    let no_ate = rows.iter().flat_map(|r| &r.runs).find(|s| s.ate.is_none());
    if let (Mode::Slam, Some(s)) = (mode, no_ate) {
        let note = crate::app::commands::no_ate_note(&a.dataset, s.ground_truth_poses);
        println!("{note}");
    }
    if mode == Mode::Slam {
        convergence_figure(&rows, &out_root, a.force)?;
    }
    let json = serde_json::to_string_pretty(&rows)?;
    crate::io::write_bytes(&table, crate::io::Overwrite(a.force), json.as_bytes())?;
    Ok(rows)
}

/// The paper's convergence comparison, quantized queries against Co-SLAM's
/// continuous ones: every seed's frames of the "Full Model" and "Co-SLAM" rows
/// pooled per row, at the threshold they share (`convergence_quantized_vs_coslam.png`).
fn convergence_figure(rows: &[Row], out_root: &Path, force: bool) -> Result<()> {
    use crate::eval::convergence::{convergence, shared_threshold, LossCurves};
    let pooled = |name: &str| -> Result<Option<LossCurves>> {
        let Some(row) = rows.iter().find(|r| r.name == name) else {
            return Ok(None);
        };
        let mut frames = Vec::new();
        for dir in &row.outputs {
            frames.extend(crate::app::convergence::read_curves(dir, name)?.frames);
        }
        Ok(Some(LossCurves {
            label: name.to_string(),
            frames,
        }))
    };
    let (Some(ours), Some(coslam)) = (pooled("Full Model")?, pooled("Co-SLAM")?) else {
        return Ok(());
    };
    let runs = [ours, coslam];
    let Some(threshold) = shared_threshold(&runs) else {
        return Ok(());
    };
    let stats: Vec<_> = runs.iter().map(|r| convergence(r, threshold)).collect();
    println!();
    crate::app::convergence::print_table(&stats, true);
    crate::app::convergence::write(
        &stats,
        &out_root.join("convergence_quantized_vs_coslam.png"),
        crate::io::Overwrite(force),
    )
}

/// Mean and sample standard deviation of the values present (`None` when
/// none is; the deviation `None` for a single value).
#[must_use]
pub fn mean_sd(values: impl IntoIterator<Item = Option<f64>>) -> Option<(f64, Option<f64>)> {
    let v: Vec<f64> = values.into_iter().flatten().collect();
    if v.is_empty() {
        return None;
    }
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = (v.len() > 1)
        .then(|| (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt());
    Some((mean, sd))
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
    // "mean" or "mean ± sd", scaled.
    let cell = |values: Vec<Option<f64>>, scale: f64| match mean_sd(values) {
        None => "-".to_string(),
        Some((m, None)) => format!("{:.2}", m * scale),
        Some((m, Some(sd))) => format!("{:.2} ± {:.2}", m * scale, sd * scale),
    };
    match mode {
        Mode::Slam => {
            println!(
                "{:<32} {:>15} {:>15} {:>13} {:>13} {:>12}",
                "variant", "ATE [cm]", "Sim(3) scale", "it. 90%", "conv. [%]", "fps"
            );
            for r in rows {
                let of = |f: &dyn Fn(&RunSummary) -> Option<f64>| r.runs.iter().map(f).collect();
                println!(
                    "{:<32} {:>15} {:>15} {:>13} {:>13} {:>12}",
                    r.name,
                    cell(of(&|s| s.ate.as_ref().map(|a| a.rmse)), 100.0),
                    cell(of(&|s| s.ate.as_ref().map(|a| a.sim3_scale)), 1.0),
                    cell(of(&|s| s.mean_iteration_to_90_percent), 1.0),
                    cell(of(&|s| s.converged_share), 100.0),
                    cell(of(&|s| Some(s.fps)), 1.0),
                );
            }
        }
        Mode::Reconstruct => {
            println!(
                "{:<32} {:>13} {:>13} {:>13} {:>14} {:>15}",
                "variant", "acc [cm]", "comp [cm]", "CR [%]", "depth L1 [cm]", "surface L1 [cm]"
            );
            for r in rows {
                let mesh = |i: usize| -> Vec<Option<f64>> {
                    r.mesh
                        .iter()
                        .map(|m| m.map(|(a, c, cr)| [a, c, cr][i]))
                        .collect()
                };
                let of = |f: &dyn Fn(&RunSummary) -> Option<f64>| r.runs.iter().map(f).collect();
                println!(
                    "{:<32} {:>13} {:>13} {:>13} {:>14} {:>15}",
                    r.name,
                    cell(mesh(0), 100.0),
                    cell(mesh(1), 100.0),
                    cell(mesh(2), 1.0),
                    cell(of(&|s| s.depth_l1), 100.0),
                    cell(of(&|s| s.surface_depth_l1), 100.0)
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sample_deviation() {
        assert_eq!(mean_sd([None, None]), None);
        assert_eq!(mean_sd([Some(2.0), None]), Some((2.0, None)));
        let (m, sd) = mean_sd([Some(1.0), Some(2.0), Some(3.0)]).unwrap();
        assert_eq!(m, 2.0);
        assert!((sd.unwrap() - 1.0).abs() < 1e-12);
    }

    /// Every row's overrides resolve on every dataset preset, so that a table
    /// fails before its first run, not in its tenth.
    #[test]
    fn every_row_resolves() {
        for preset in crate::config::PRESETS {
            for (name, set) in VARIANTS.iter().chain(LOSS_VARIANTS).chain(ADDITIONS) {
                let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
                crate::config::Config::resolve(Some(preset), None, &set)
                    .unwrap_or_else(|e| panic!("{preset} / {name}: {e}"));
            }
        }
    }
}
