//! `qqslam ablate`: the paper's ablations as one table. Every variant is the
//! resolved configuration plus a few overrides, run with `qqslam run` (tracking
//! ablations: ATE and convergence) or `qqslam reconstruct` (reconstruction
//! ablations: mesh accuracy / completion and depth L1).

use crate::app::cli::RunArgs;
use crate::engine::outputs::existing_run_output;
use crate::engine::pipeline::{self, RunOptions};
use crate::eval::compare::{evaluate, EvalRequest};
use crate::report::summary::Mode;
use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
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

/// Set on every row before the command line's `--set` and the row's own
/// overrides: the table's rows are relative to the paper's full model, and a
/// preset may switch one of its components off (the `7scenes` preset's codebook).
pub const PAPER_COMPONENTS: &[&str] = &["codebook.enabled=true"];

/// A row's `--set` list: [`PAPER_COMPONENTS`], then the command line's, then the row's.
fn row_set(command_line: &[String], overrides: &[&str]) -> Vec<String> {
    PAPER_COMPONENTS
        .iter()
        .map(|s| s.to_string())
        .chain(command_line.iter().cloned())
        .chain(overrides.iter().map(|s| s.to_string()))
        .collect()
}

/// The paper's figure for a row: ATE RMSE (cm) averaged over its four
/// ScanNet scenes (Table "Ablation study"), and the full model's figure in the
/// same table, so that a row's effect reads as a ratio on any dataset.
/// Co-SLAM is not in that table: its figure is from the paper's ScanNet
/// tracking table (six scenes), beside the paper's own figure there.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct PaperFigure {
    /// The row's ATE RMSE in the paper (cm).
    pub ate_cm: f64,
    /// The full model's ATE RMSE in the same table (cm).
    pub full_model_cm: f64,
}

/// The paper's figures by row name ([`PaperFigure`]).
pub const PAPER_FIGURES: &[(&str, f64, f64)] = &[
    ("w/o Gridcor", 9.15, 8.54),
    ("w/o Codebook", 10.49, 8.54),
    ("w/o TSDF", 9.87, 8.54),
    ("w/o TSDF1", 9.09, 8.54),
    ("w/o tanh", 10.48, 8.54),
    ("w/o Bernoulli", 9.80, 8.54),
    ("64 codes", 10.53, 8.54),
    ("256 codes", 10.26, 8.54),
    ("Full Model", 8.54, 8.54),
    ("Co-SLAM", 9.37, 8.49),
    ("L_I", 148.9, 8.54),
    ("L_I + L_D", 133.39, 8.54),
    ("L_I + L_D + L_g - L_e", 85.79, 8.54),
    ("L_I + L_D + L_g - L_e + L_s'", 9.92, 8.54),
];

/// The paper's figure for the row called `name`, if the paper has one.
#[must_use]
pub fn paper_figure(name: &str) -> Option<PaperFigure> {
    PAPER_FIGURES
        .iter()
        .find(|(n, _, _)| *n == name)
        .map(|&(_, ate_cm, full_model_cm)| PaperFigure {
            ate_cm,
            full_model_cm,
        })
}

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
        // The concurrent schedule fuses keyframes only.
        &[
            "method=paper",
            "runtime.schedule=\"concurrent\"",
            "tsdf.fuse_every_frame=false",
        ],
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

/// The plan's file in the output root: rows, cells and the dataset, written
/// before the first cell runs and read by `--collect`.
pub const PLAN_FILE: &str = "ablation-plan.json";

/// The resolved configuration of one cell, in the cell's own folder.
pub const CELL_CONFIG: &str = "config.toml";

/// Everything needed to run the table's cells anywhere and to collect them:
/// [`PLAN_FILE`] in the output root.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    /// `qqslam run` (tracking rows) or `qqslam reconstruct` (mapping rows).
    pub mode: Mode,
    /// The dataset every cell runs on (absolute).
    pub dataset: PathBuf,
    /// The rows in table order.
    pub rows: Vec<PlannedRow>,
}

/// One row of the plan: a variant and its cells, one per seed.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct PlannedRow {
    /// Variant.
    pub name: String,
    /// Overrides on the resolved configuration.
    pub overrides: Vec<String>,
    /// One cell per seed.
    pub cells: Vec<Cell>,
}

/// One cell: a variant at one seed, in its own folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Cell {
    /// The seed of this run.
    pub seed: u64,
    /// The cell's folder, relative to the plan's folder (so that a copied or
    /// moved output root still collects).
    pub dir: PathBuf,
}

/// The figures of one finished cell, read from its `metrics.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CellFigures {
    /// ATE, when the dataset has ground truth.
    pub ate: Option<AteFigures>,
    /// Mean iteration at which a frame's loss covers 90% of its drop.
    pub mean_iteration_to_90_percent: Option<f64>,
    /// Share of tracked frames that reached the colour-loss threshold.
    pub converged_share: Option<f64>,
    /// Frames per second over the whole loop (`None` when not a number).
    pub fps: Option<f64>,
    /// Depth L1 (m) at held-out views.
    pub depth_l1: Option<f64>,
    /// Depth L1 (m) over surface pixels at held-out views.
    pub surface_depth_l1: Option<f64>,
    /// Processed frames with a ground-truth pose.
    pub ground_truth_poses: usize,
}

/// The ATE figures the table shows.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct AteFigures {
    /// RMSE after SE(3) alignment (m).
    pub rmse: f64,
    /// Scale of the Sim(3) alignment.
    pub sim3_scale: f64,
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
    /// Each run's figures, in the order of `seeds`; `None` for a cell that has
    /// not finished (no `metrics.json`).
    pub runs: Vec<Option<CellFigures>>,
    /// Each run's mesh accuracy, completion (m) and completion ratio (%), when
    /// ground truth exists.
    pub mesh: Vec<Option<(f64, f64, f64)>>,
    /// The paper's figure for this row, when it has one.
    pub paper: Option<PaperFigure>,
}

/// What `qqslam ablate` does with the planned cells.
#[derive(Clone, Debug)]
pub enum Action {
    /// Run every cell here, one after the other, then collect the table.
    Local,
    /// Write one self-contained command per cell to this file and stop.
    Jobs(PathBuf),
}

/// Plans every variant on `a.dataset` with `seeds` seeds each, then either
/// runs the cells and prints the table (mean, and standard deviation over the
/// seeds when there are several) or writes their commands for other machines.
pub fn run(
    a: &RunArgs,
    mode: Mode,
    groups: Rows,
    seeds: u32,
    action: &Action,
    quiet: bool,
) -> Result<Option<Vec<Row>>> {
    let out_root = a
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("out").join("ablate"));
    let overwrite = crate::io::Overwrite(a.force);
    let first_pose = crate::app::commands::first_pose_arg(a, mode)?;
    // Refused before the first variant runs, not after all of them.
    let plan_path = out_root.join(PLAN_FILE);
    crate::io::check_writable(&plan_path, overwrite)?;
    match action {
        Action::Local => {
            for f in table_outputs(&out_root) {
                crate::io::check_writable(&f, overwrite)?;
            }
        }
        Action::Jobs(file) => crate::io::check_writable(file, overwrite)?,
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
    let mut rows = Vec::with_capacity(variants.len());
    let mut configs = Vec::new();
    // Each row's configuration at the first seed, to name rows that change
    // nothing on this preset (their overrides are its values already).
    let mut resolved: Vec<(&str, String)> = Vec::new();
    for (name, overrides) in variants {
        let mut source = a.source.clone();
        if source.preset.is_none() && source.config.is_none() {
            source.preset =
                Some(crate::app::commands::default_preset(&a.dataset, a.format)?.to_string());
        }
        source.set = row_set(&source.set, overrides);
        let mut cfg = source.resolve()?;
        if a.format.is_some() {
            cfg.dataset.format = a.format;
        }
        if let Some(s) = a.stride {
            cfg.dataset.stride = s;
        }
        if let Some(m) = a.max_frames {
            cfg.dataset.max_frames = m;
        }
        if let Some(s) = a.schedule {
            cfg.runtime.schedule = s;
        }
        // The table's mesh metrics cull every variant's mesh alike (ground-truth
        // cameras and depth, below), so each variant delivers its whole mesh.
        cfg.mesh.cull = false;
        cfg.validate(Path::new("<command line>"))?;
        pipeline::check_schedule(&cfg, mode, false)
            .with_context(|| format!("ablation row \"{name}\""))?;
        let mut cells = Vec::new();
        for i in 0..u64::from(seeds) {
            let mut c = cfg.clone();
            c.seed = cfg.seed.wrapping_add(i);
            let dir = if seeds == 1 {
                PathBuf::from(slug(name))
            } else {
                PathBuf::from(slug(name)).join(format!("seed-{}", c.seed))
            };
            let abs = out_root.join(&dir);
            if !a.force {
                if let Some(existing) = existing_run_output(&abs)? {
                    return Err(crate::Error::Exists { path: existing }.into());
                }
            }
            crate::io::check_writable(&abs.join(CELL_CONFIG), overwrite)?;
            configs.push((abs, c.to_toml()));
            cells.push(Cell { seed: c.seed, dir });
        }
        resolved.push((name, cfg.to_toml()));
        rows.push(PlannedRow {
            name: name.to_string(),
            overrides: overrides.iter().map(|s| s.to_string()).collect(),
            cells,
        });
    }
    if let Some((_, full)) = resolved.iter().find(|(n, _)| *n == "Full Model") {
        for (name, text) in &resolved {
            if *name != "Full Model" && text == full {
                eprintln!(
                    "note: row \"{name}\" is the full model's configuration on this preset (its overrides are the preset's values)"
                );
            }
        }
    }
    let dataset = absolute(&a.dataset)?;
    let plan = Plan {
        mode,
        dataset: dataset.clone(),
        rows,
    };
    for (dir, text) in &configs {
        crate::io::write_bytes(&dir.join(CELL_CONFIG), overwrite, text.as_bytes())?;
    }
    let json = serde_json::to_string_pretty(&plan)?;
    crate::io::write_bytes(&plan_path, overwrite, json.as_bytes())?;
    match action {
        Action::Jobs(file) => {
            let root = absolute(&out_root)?;
            let exe = std::env::current_exe().context("the path of this qqslam binary")?;
            let fixed = JobOptions {
                exe,
                threads: a.threads,
                identity_start: a.identity_start,
                first_pose: a.first_pose.as_deref().map(absolute_if_file),
                mesh_raw: a.mesh_raw,
                force: a.force,
            };
            let mut text = String::new();
            for row in &plan.rows {
                for cell in &row.cells {
                    text.push_str(&job_line(&plan, &root.join(&cell.dir), &fixed)?);
                    text.push('\n');
                }
            }
            crate::io::write_bytes(file, overwrite, text.as_bytes())?;
            let n = plan.rows.iter().map(|r| r.cells.len()).sum::<usize>();
            println!(
                "{n} commands in {}; then `qqslam ablate --collect {}`",
                file.display(),
                out_root.display()
            );
            Ok(None)
        }
        Action::Local => {
            for row in &plan.rows {
                for cell in &row.cells {
                    let dir = out_root.join(&cell.dir);
                    // The cell's own file, as the job line would read it.
                    let cfg =
                        crate::config::Config::resolve(None, Some(&dir.join(CELL_CONFIG)), &[])?;
                    let opts = RunOptions {
                        out: dir,
                        threads: a.threads,
                        force: a.force,
                        quiet,
                        no_mesh: mode == Mode::Slam,
                        mesh_raw: a.mesh_raw,
                        no_map: true,
                        identity_start: a.identity_start,
                        first_pose,
                        gt_keyframes: false,
                    };
                    eprintln!("ablation: {}, seed {}", row.name, cell.seed);
                    pipeline::run(&cfg, &plan.dataset, mode, &opts)?;
                }
            }
            collect(&out_root, a.force).map(Some)
        }
    }
}

/// The files the table writes into the output root.
fn table_outputs(out_root: &Path) -> [PathBuf; 3] {
    let figure = out_root.join("convergence_quantized_vs_coslam.png");
    [
        out_root.join("ablation.json"),
        figure.with_extension("json"),
        figure,
    ]
}

/// What every job line shares besides the plan.
struct JobOptions {
    exe: PathBuf,
    threads: usize,
    identity_start: bool,
    first_pose: Option<String>,
    mesh_raw: bool,
    force: bool,
}

/// One cell's command: the binary, the dataset, the cell's configuration file
/// and folder, all absolute, so that it runs from any directory.
fn job_line(plan: &Plan, dir: &Path, o: &JobOptions) -> Result<String> {
    let command = match plan.mode {
        Mode::Slam => "run",
        Mode::Reconstruct => "reconstruct",
    };
    let mut words = vec![
        sh_quote_path(&o.exe)?,
        command.to_string(),
        "-q".to_string(),
        sh_quote_path(&plan.dataset)?,
        "--config".to_string(),
        sh_quote_path(&dir.join(CELL_CONFIG))?,
        "--out".to_string(),
        sh_quote_path(dir)?,
        "--threads".to_string(),
        o.threads.to_string(),
        "--no-map".to_string(),
    ];
    if plan.mode == Mode::Slam {
        words.push("--no-mesh".to_string());
    }
    if o.mesh_raw {
        words.push("--mesh-raw".to_string());
    }
    if o.identity_start {
        words.push("--identity-start".to_string());
    }
    if let Some(p) = &o.first_pose {
        words.push("--first-pose".to_string());
        words.push(sh_quote(p));
    }
    if o.force {
        words.push("--force".to_string());
    }
    Ok(words.join(" "))
}

/// Reads the plan in `out_root`, every finished cell's `metrics.json` (and,
/// for reconstruction rows, scores its mesh), prints the table and writes
/// `ablation.json` and the convergence figure there. Cells without a
/// `metrics.json` are named on standard error and left out of the figures.
pub fn collect(out_root: &Path, force: bool) -> Result<Vec<Row>> {
    let plan_path = out_root.join(PLAN_FILE);
    let text = crate::io::read_text(&plan_path).with_context(|| {
        format!(
            "{}: not an output root planned by `qqslam ablate` (no {PLAN_FILE})",
            out_root.display()
        )
    })?;
    let plan: Plan = serde_json::from_str(&text).with_context(|| {
        format!(
            "{}: not an ablation plan (written by `qqslam ablate`)",
            plan_path.display()
        )
    })?;
    let overwrite = crate::io::Overwrite(force);
    for f in table_outputs(out_root) {
        crate::io::check_writable(&f, overwrite)?;
    }
    let mut rows = Vec::with_capacity(plan.rows.len());
    let mut missing = Vec::new();
    let mut cells = 0;
    for planned in &plan.rows {
        let mut row = Row {
            name: planned.name.clone(),
            overrides: planned.overrides.clone(),
            seeds: Vec::new(),
            outputs: Vec::new(),
            runs: Vec::new(),
            mesh: Vec::new(),
            paper: paper_figure(&planned.name),
        };
        for cell in &planned.cells {
            cells += 1;
            let dir = out_root.join(&cell.dir);
            let figures = read_figures(&dir)?;
            let mesh = match (&figures, plan.mode) {
                (Some(_), Mode::Reconstruct) => mesh_metrics(&plan.dataset, &dir)?,
                _ => None,
            };
            if figures.is_none() {
                missing.push(dir.clone());
            }
            row.seeds.push(cell.seed);
            row.outputs.push(dir);
            row.runs.push(figures);
            row.mesh.push(mesh);
        }
        rows.push(row);
    }
    if missing.len() == cells {
        bail!(
            "{}: none of the {cells} cells has finished (no metrics.json in any cell folder)",
            out_root.display()
        );
    }
    if !missing.is_empty() {
        eprintln!(
            "warning: {} of {cells} cells have not finished (no metrics.json) and are left out:",
            missing.len()
        );
        for d in &missing {
            eprintln!("  {}", d.display());
        }
    }
    print_table(&rows, plan.mode);
    let no_ate = rows
        .iter()
        .flat_map(|r| &r.runs)
        .flatten()
        .find(|s| s.ate.is_none());
    if let (Mode::Slam, Some(s)) = (plan.mode, no_ate) {
        let note = crate::app::commands::no_ate_note(&plan.dataset, s.ground_truth_poses);
        println!("{note}");
    }
    if plan.mode == Mode::Slam {
        convergence_figure(&rows, out_root, force)?;
    }
    let json = serde_json::to_string_pretty(&rows)?;
    crate::io::write_bytes(&out_root.join("ablation.json"), overwrite, json.as_bytes())?;
    Ok(rows)
}

/// A cell's figures; `None` when it has no `metrics.json` yet.
fn read_figures(dir: &Path) -> Result<Option<CellFigures>> {
    let path = dir.join("metrics.json");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(crate::Error::io(&path, e).into()),
    };
    let figures = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a qqslam metrics.json", path.display()))?;
    Ok(Some(figures))
}

/// `path` made absolute against the working directory (not resolving links,
/// so that a job line names what the user named).
fn absolute(path: &Path) -> Result<PathBuf> {
    std::path::absolute(path).with_context(|| format!("{}: no absolute path", path.display()))
}

/// `--first-pose` text: a file's path made absolute, numbers as they are.
fn absolute_if_file(text: &str) -> String {
    let p = Path::new(text);
    if p.is_file() {
        if let Ok(abs) = std::path::absolute(p) {
            return abs.to_string_lossy().into_owned();
        }
    }
    text.to_string()
}

/// `s` as one word of a POSIX shell command.
fn sh_quote(s: &str) -> String {
    let plain = !s.is_empty()
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"/._-+=:,@".contains(&b));
    if plain {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', r"'\''"))
    }
}

fn sh_quote_path(p: &Path) -> Result<String> {
    match p.to_str() {
        Some(s) => Ok(sh_quote(s)),
        None => bail!(
            "{}: not UTF-8, so it cannot go into a job line",
            p.display()
        ),
    }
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
        let finished = row
            .outputs
            .iter()
            .zip(&row.runs)
            .filter(|(_, r)| r.is_some());
        for (dir, _) in finished {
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
    // "mean" or "mean ± sd", scaled, with `places` decimals.
    let cell_to = |values: Vec<Option<f64>>, scale: f64, places: usize| match mean_sd(values) {
        None => "-".to_string(),
        Some((m, None)) => format!("{:.places$}", m * scale),
        Some((m, Some(sd))) => format!("{:.places$} ± {:.places$}", m * scale, sd * scale),
    };
    let cell = |values: Vec<Option<f64>>, scale: f64| cell_to(values, scale, 2);
    match mode {
        Mode::Slam => {
            let mean_ate = |r: &Row| {
                mean_sd(r.runs.iter().map(|c| c.as_ref()?.ate.map(|a| a.rmse))).map(|(m, _)| m)
            };
            let full = rows
                .iter()
                .find(|r| r.name == "Full Model")
                .and_then(mean_ate);
            println!(
                "{:<32} {:>15} {:>7} {:>19} {:>13} {:>13} {:>12} {:>11} {:>7}",
                "variant",
                "ATE [cm]",
                "/ full",
                "Sim(3) scale",
                "it. 90%",
                "conv. [%]",
                "fps",
                "paper [cm]",
                "/ full"
            );
            for r in rows {
                let of = |f: &dyn Fn(&CellFigures) -> Option<f64>| {
                    r.runs.iter().map(|c| c.as_ref().and_then(f)).collect()
                };
                let ratio = match (mean_ate(r), full) {
                    (Some(a), Some(f)) if f > 0.0 => format!("{:.3}", a / f),
                    _ => "-".to_string(),
                };
                let (paper, paper_ratio) = match r.paper {
                    Some(p) => (
                        format!("{:.2}", p.ate_cm),
                        format!("{:.3}", p.ate_cm / p.full_model_cm),
                    ),
                    None => ("-".to_string(), "-".to_string()),
                };
                println!(
                    "{:<32} {:>15} {:>7} {:>19} {:>13} {:>13} {:>12} {:>11} {:>7}",
                    r.name,
                    cell(of(&|s| s.ate.as_ref().map(|a| a.rmse)), 100.0),
                    ratio,
                    cell_to(of(&|s| s.ate.as_ref().map(|a| a.sim3_scale)), 1.0, 4),
                    cell(of(&|s| s.mean_iteration_to_90_percent), 1.0),
                    cell(of(&|s| s.converged_share), 100.0),
                    cell(of(&|s| s.fps), 1.0),
                    paper,
                    paper_ratio,
                );
            }
            println!(
                "paper: ATE RMSE on ScanNet (0050, 0059, 0106, 0207; Co-SLAM: the paper's six-scene tracking table), and its ratio to the full model of the same table"
            );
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
                let of = |f: &dyn Fn(&CellFigures) -> Option<f64>| {
                    r.runs.iter().map(|c| c.as_ref().and_then(f)).collect()
                };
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

    /// A shell reads each quoted word back as the text it was.
    #[test]
    fn quoted_words_reach_the_command_unchanged() {
        for word in [
            "plain/path-1.2",
            "with space",
            "it's",
            "$HOME `x` \\ \"q\"",
            "",
        ] {
            let out = std::process::Command::new("sh")
                .arg("-c")
                .arg(format!("printf %s {}", sh_quote(word)))
                .output()
                .unwrap();
            assert_eq!(String::from_utf8(out.stdout).unwrap(), word);
        }
    }

    /// Every row of the paper's table has its figure, spelled as the row is.
    #[test]
    fn every_paper_row_has_the_papers_figure() {
        for (name, _) in VARIANTS.iter().chain(LOSS_VARIANTS) {
            assert!(paper_figure(name).is_some(), "{name}");
        }
        for (name, _, _) in PAPER_FIGURES {
            assert!(
                VARIANTS.iter().chain(LOSS_VARIANTS).any(|(n, _)| n == name),
                "{name} is no row"
            );
        }
        assert_eq!(paper_figure("paper"), None);
    }

    /// On a preset that switches a paper component off (the `7scenes`
    /// codebook) the rows still start from the paper's full model, and the
    /// command line's keys still apply.
    #[test]
    fn rows_start_from_the_papers_components() {
        let resolve = |user: &[&str], row: &str| {
            let (_, overrides) = VARIANTS.iter().find(|(n, _)| *n == row).unwrap();
            let user: Vec<String> = user.iter().map(|s| s.to_string()).collect();
            crate::config::Config::resolve(Some("7scenes"), None, &row_set(&user, overrides))
                .unwrap()
        };
        let preset = crate::config::Config::resolve(Some("7scenes"), None, &[]).unwrap();
        assert!(!preset.codebook.enabled);
        let full = resolve(&[], "Full Model");
        assert!(full.codebook.enabled);
        assert!(!resolve(&[], "w/o Codebook").codebook.enabled);
        assert_eq!(resolve(&[], "64 codes").codebook.size, 64);
        assert!(resolve(&[], "64 codes").codebook.enabled);
        let user = resolve(
            &["codebook.size=256", "codebook.enabled=false"],
            "Full Model",
        );
        assert_eq!(user.codebook.size, 256);
        assert!(
            !user.codebook.enabled,
            "the command line overrides the base"
        );
        let paper = crate::config::Config::resolve(Some("7scenes"), None, &["method=paper".into()])
            .unwrap();
        assert!(
            paper.codebook.enabled,
            "--method paper restores the codebook"
        );
    }

    /// Every row's overrides resolve on every dataset preset into a
    /// configuration its schedule can run, so that a table
    /// fails before its first run, not in its tenth.
    #[test]
    fn every_row_resolves() {
        for preset in crate::config::PRESETS {
            for (name, set) in VARIANTS.iter().chain(LOSS_VARIANTS).chain(ADDITIONS) {
                let set: Vec<String> = set.iter().map(|s| s.to_string()).collect();
                let cfg = crate::config::Config::resolve(Some(preset), None, &set)
                    .unwrap_or_else(|e| panic!("{preset} / {name}: {e}"));
                pipeline::check_schedule(&cfg, Mode::Slam, false)
                    .unwrap_or_else(|e| panic!("{preset} / {name}: {e}"));
            }
        }
    }
}
