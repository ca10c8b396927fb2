//! The `qqslam` command line: the clap definitions. Each subcommand's work lives
//! in [`crate::app::commands`]; add new subcommands (`run`, `reconstruct`, `bench`)
//! to [`Command`] and dispatch them in [`run`].

use crate::dataset::Format;
use crate::synth::Layout;
use clap::{Args, Parser, Subcommand};
use std::path::PathBuf;

/// qqslam: Query Quantized Neural SLAM on the CPU.
#[derive(Debug, Parser)]
#[command(name = "qqslam", version, about)]
pub struct Cli {
    /// No progress bars.
    #[arg(long, short, global = true)]
    pub quiet: bool,
    /// Kernel forms: the widest this processor runs (AVX-512F where it has
    /// it), or only the build's own (8-lane AVX2) ones. Results are the same
    /// bits either way; only the speed differs.
    #[arg(long, global = true, value_enum, default_value_t = Kernels::Widest)]
    pub kernels: Kernels,
    /// The subcommand.
    #[command(subcommand)]
    pub command: Command,
}

/// `--kernels`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// The widest form the processor runs.
    Widest,
    /// The build's own form only.
    Build,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Generate a synthetic RGB-D sequence of the analytic room with ground truth.
    Synth(SynthArgs),
    /// Evaluate a trajectory (ATE) and/or a mesh (accuracy, completion).
    Eval(EvalArgs),
    /// Print the resolved configuration (preset + file + overrides) as TOML.
    Config(ConfigArgs),
    /// Print the memory budget (arena bytes per part) of a configuration.
    Budget(BudgetArgs),
    /// Show a dataset's layout, frame count, intrinsics and ground truth.
    Info(InfoArgs),
    /// SLAM: track every frame and map; writes trajectory, mesh, previews, metrics.
    Run(RunArgs),
    /// Multi-view reconstruction with the dataset's ground-truth poses.
    Reconstruct(RunArgs),
    /// Time tracking and mapping iterations (the setting of torch_step_bench.py).
    Bench(BenchArgs),
    /// The paper's ablations as one table (tracking by default, --reconstruct for mapping).
    Ablate(AblateArgs),
    /// Compare the fixed-point (FPU-free) map in a map.qqm with its f32 map.
    FixedEval(crate::app::fixed_eval::FixedEvalArgs),
    /// How precisely the tracker finds ground-truth poses on a saved map.
    TrackCheck(crate::app::track_check::TrackCheckArgs),
    /// Tracking only: localise a dataset's frames on a saved map, in the
    /// memory a device needs for it; the map is not changed.
    Localize(crate::app::localize::LocalizeArgs),
    /// Tracking convergence of several runs side by side (iterations to a
    /// colour-loss threshold and their integral over frames).
    Convergence(crate::app::convergence::ConvergenceArgs),
}

/// `qqslam ablate`.
#[derive(Debug, Args)]
pub struct AblateArgs {
    /// Dataset, output root (default out/ablate), threads, configuration.
    #[command(flatten)]
    pub run: RunArgs,
    /// Reconstruction ablations with ground-truth poses (mesh metrics, depth L1).
    #[arg(long)]
    pub reconstruct: bool,
    /// Also add the loss terms one by one, as the paper's table does.
    #[arg(long)]
    pub losses: bool,
    /// Also the paper's method with each of qqslam's additions on its own, and
    /// the observed-pixel mask removed from the full model.
    #[arg(long)]
    pub additions: bool,
    /// Run every row with this many seeds (the configuration's seed, +1, ...)
    /// and report mean and standard deviation.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub seeds: u32,
    /// Plan the table and write one self-contained command per cell to FILE
    /// (one line each, outputs in their own folders under the output root),
    /// for GNU parallel or a job array, instead of running the cells here.
    #[arg(long, value_name = "FILE")]
    pub jobs: Option<PathBuf>,
    /// Build the table from the cells finished so far, in the folder given in
    /// place of the dataset (an output root planned by `qqslam ablate`:
    /// `qqslam ablate --collect out/ablate`); with `--force` to replace an
    /// earlier table.
    #[arg(
        long,
        conflicts_with_all = [
            "jobs", "reconstruct", "losses", "additions", "seeds", "out", "format",
            "threads", "stride", "max_frames", "no_mesh", "mesh_raw", "no_map",
            "identity_start", "first_pose", "gt_keyframes", "schedule", "preset",
            "config", "method", "set",
        ]
    )]
    pub collect: bool,
}

/// `qqslam bench`.
#[derive(Debug, Args)]
pub struct BenchArgs {
    /// Thread counts to measure.
    #[arg(long, num_args = 1.., default_values_t = [1usize, 2])]
    pub threads: Vec<usize>,
    /// Timed iterations per measurement (median reported).
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// Time every kernel form this processor runs (the build's 8-lane vectors
    /// and, with AVX-512F, the 16-lane ones), alternating iteration by
    /// iteration, and print their ratio: a comparison the machine's drift
    /// cannot bias.
    #[arg(long)]
    pub forms: bool,
    /// PyTorch tracking iteration, ms (from torch_step_bench.py), to print ratios.
    #[arg(long)]
    pub torch_tracking_ms: Option<f64>,
    /// PyTorch mapping iteration, ms.
    #[arg(long)]
    pub torch_mapping_ms: Option<f64>,
    /// Also write the figures as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Overwrite an existing JSON output.
    #[arg(long)]
    pub force: bool,
}

/// `qqslam run` and `qqslam reconstruct`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Dataset folder (TUM, Replica, ScanNet, 7-Scenes or ICL-NUIM layout).
    pub dataset: PathBuf,
    /// Dataset layout (auto-detected if omitted).
    #[arg(long, value_enum)]
    pub format: Option<Format>,
    /// Output folder (default: `out/<dataset name>`).
    #[arg(long, short)]
    pub out: Option<PathBuf>,
    /// Worker threads.
    #[arg(long, default_value_t = 2)]
    pub threads: usize,
    /// Use every n-th frame (overrides `dataset.stride`).
    #[arg(long, value_parser = frame_stride)]
    pub stride: Option<usize>,
    /// Process at most n frames (overrides `dataset.max_frames`).
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Do not extract a mesh.
    #[arg(long)]
    pub no_mesh: bool,
    /// Also write the unculled mesh as `mesh_raw.ply` (`mesh.ply` keeps only the
    /// surface the cameras measured; `--set mesh.cull=false` turns that off).
    #[arg(long, conflicts_with = "no_mesh")]
    pub mesh_raw: bool,
    /// Do not write the trained map `map.qqm`.
    #[arg(long)]
    pub no_map: bool,
    /// Start from the identity pose instead of the first ground-truth pose
    /// (without ground truth the start is the identity anyway).
    #[arg(long)]
    pub identity_start: bool,
    /// Start from this camera-to-world pose instead: `"tx ty tz qx qy qz qw"`
    /// (TUM order), or a file whose first line holds it (a TUM trajectory works;
    /// its timestamp is ignored).
    #[arg(long, value_name = "POSE|FILE", conflicts_with_all = ["identity_start", "gt_keyframes"])]
    pub first_pose: Option<String>,
    /// Diagnostic: map keyframes at their ground-truth poses and track every
    /// frame on that map (tracking error without map drift; ray-parallel).
    #[arg(long)]
    pub gt_keyframes: bool,
    /// SLAM schedule (overrides `runtime.schedule`).
    #[arg(long, value_enum)]
    pub schedule: Option<crate::config::Schedule>,
    /// Overwrite existing outputs.
    #[arg(long)]
    pub force: bool,
    /// Preset, file and overrides (the preset defaults to the dataset's layout).
    #[command(flatten)]
    pub source: ConfigSource,
}

/// `qqslam synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Output folder (created; must be empty unless --force).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Dataset layout to write.
    #[arg(long, value_enum, default_value = "tum")]
    pub layout: Layout,
    /// Number of frames.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Image width, pixels.
    #[arg(long, default_value_t = 320)]
    pub width: u32,
    /// Image height, pixels.
    #[arg(long, default_value_t = 240)]
    pub height: u32,
    /// Frame rate, Hz.
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    /// Motion speed factor (1 = about 0.5 rad/s, 0.15 m/s).
    #[arg(long, default_value_t = 1.0)]
    pub speed: f32,
    /// Add Kinect-like axial depth noise.
    #[arg(long)]
    pub noise: bool,
    /// Fraction of depth pixels dropped (plus grazing-angle holes) when > 0.
    #[arg(long, default_value_t = 0.0)]
    pub holes: f32,
    /// Random seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Voxel size of the ground-truth mesh, metres.
    #[arg(long, default_value_t = 0.02)]
    pub gt_voxel: f32,
    /// Number of exact ground-truth surface samples.
    #[arg(long, default_value_t = 200_000)]
    pub gt_samples: usize,
    /// Do not write gt_mesh.ply / gt_samples.ply.
    #[arg(long)]
    pub no_gt: bool,
    /// Overwrite a non-empty output folder.
    #[arg(long)]
    pub force: bool,
}

/// `qqslam eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Dataset folder: ground-truth poses (and intrinsics / depth for culling).
    #[arg(long)]
    pub dataset: Option<PathBuf>,
    /// Dataset layout (auto-detected if omitted).
    #[arg(long, value_enum)]
    pub format: Option<Format>,
    /// Ground-truth trajectory file (TUM, or Replica traj.txt), instead of --dataset.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Estimated trajectory file (TUM, or Replica traj.txt with frame i at i/30 s).
    #[arg(long)]
    pub est: Option<PathBuf>,
    /// Maximum timestamp difference for association, seconds (evo's default).
    #[arg(long, default_value_t = crate::eval::ate::EVO_MAX_DT)]
    pub max_dt: f64,
    /// Compare trajectories without rigid alignment.
    #[arg(long)]
    pub no_align: bool,
    /// Reconstructed mesh (PLY).
    #[arg(long)]
    pub mesh: Option<PathBuf>,
    /// Ground-truth mesh (PLY with faces: sampled) or point samples (PLY without faces).
    #[arg(long)]
    pub gt_mesh: Option<PathBuf>,
    /// Cull the reconstruction to the frustums of the dataset's ground-truth cameras.
    #[arg(long)]
    pub cull: bool,
    /// Also require points not to lie behind the observed depth (loads depth maps).
    #[arg(long)]
    pub cull_depth: bool,
    /// Cull the ground-truth samples with the same cameras (completion over the observed region only).
    #[arg(long)]
    pub cull_gt: bool,
    /// Use every n-th frame for culling.
    #[arg(long, default_value_t = 1)]
    pub cull_stride: usize,
    /// Points sampled on each mesh.
    #[arg(long, default_value_t = 200_000)]
    pub samples: usize,
    /// Threshold of the precision and completion ratios (and F-score), metres.
    #[arg(long, default_value_t = 0.05)]
    pub threshold: f64,
    /// Seed of the surface sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Overwrite an existing JSON output.
    #[arg(long)]
    pub force: bool,
}

impl EvalArgs {
    /// The evaluation these arguments ask for.
    #[must_use]
    pub fn request(&self) -> crate::eval::compare::EvalRequest {
        crate::eval::compare::EvalRequest {
            dataset: self.dataset.clone(),
            format: self.format,
            gt: self.gt.clone(),
            est: self.est.clone(),
            max_dt: self.max_dt,
            align: !self.no_align,
            mesh: self.mesh.clone(),
            gt_mesh: self.gt_mesh.clone(),
            cull: self.cull,
            cull_depth: self.cull_depth,
            cull_gt: self.cull_gt,
            cull_stride: self.cull_stride,
            samples: self.samples,
            threshold: self.threshold,
            seed: self.seed,
        }
    }
}

/// Where a run's configuration comes from; flatten this into any subcommand
/// that needs a [`crate::config::Config`] (`run`, `reconstruct`, `bench`).
#[derive(Debug, Args, Clone, Default)]
pub struct ConfigSource {
    /// Start from this preset (replica, tum, icl, scannet, 7scenes, synthetic, mcu, desktop).
    #[arg(long)]
    pub preset: Option<String>,
    /// TOML configuration file (may itself name a `preset`).
    #[arg(long, short)]
    pub config: Option<PathBuf>,
    /// `paper`: the paper's method without qqslam's additions, on top of the
    /// preset (the file's keys and `--set` still apply after it).
    #[arg(long, value_enum)]
    pub method: Option<crate::config::Method>,
    /// Override one key, e.g. `--set tracking.iterations=20` (value in TOML syntax).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
}

impl ConfigSource {
    /// Resolves preset, method, file and overrides (see [`crate::config`]).
    pub fn resolve(&self) -> crate::Result<crate::config::Config> {
        let mut set = Vec::with_capacity(self.set.len() + 1);
        if let Some(m) = self.method {
            let name = toml::Value::try_from(m).expect("a method serialises");
            set.push(format!("method={name}"));
        }
        set.extend(self.set.iter().cloned());
        crate::config::Config::resolve(self.preset.as_deref(), self.config.as_deref(), &set)
    }
}

/// `qqslam config`.
#[derive(Debug, Args)]
pub struct ConfigArgs {
    /// Preset, file and overrides.
    #[command(flatten)]
    pub source: ConfigSource,
    /// Print the core's configuration that the runtime's turns into (derived
    /// sizes, per-level scale, seeds) instead of the runtime's keys.
    #[arg(long)]
    pub core: bool,
    /// Write the resolved configuration here instead of printing it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Overwrite an existing output.
    #[arg(long)]
    pub force: bool,
}

/// `qqslam budget`.
#[derive(Debug, Args)]
pub struct BudgetArgs {
    /// TOML configuration file (same as `--config`).
    #[arg(conflicts_with = "config")]
    pub file: Option<PathBuf>,
    /// Preset, file and overrides.
    #[command(flatten)]
    pub source: ConfigSource,
    /// One Markdown table with every preset as a column instead.
    #[arg(long, conflicts_with_all = ["file", "config", "preset"])]
    pub all_presets: bool,
}

/// `qqslam info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Dataset folder.
    pub dataset: PathBuf,
    /// Dataset layout (auto-detected if omitted).
    #[arg(long, value_enum)]
    pub format: Option<Format>,
    /// Also load the first frame and report its depth range.
    #[arg(long)]
    pub load: bool,
}

/// Runs a parsed command line.
pub fn run(cli: Cli) -> anyhow::Result<()> {
    let q = cli.quiet;
    if cli.kernels == Kernels::Build {
        qqslam_core::isa::limit(qqslam_core::isa::Isa::Build);
    }
    match cli.command {
        Command::Synth(a) => crate::app::commands::synth(&a, q),
        Command::Eval(a) => crate::app::commands::eval(&a, q),
        Command::Config(a) => crate::app::commands::config(&a),
        Command::Budget(a) => crate::app::commands::budget(&a),
        Command::Info(a) => crate::app::commands::info(&a),
        Command::Run(a) => crate::app::commands::run(&a, q, crate::engine::pipeline::Mode::Slam),
        Command::Reconstruct(a) => {
            crate::app::commands::run(&a, q, crate::engine::pipeline::Mode::Reconstruct)
        }
        Command::Ablate(a) => {
            let mode = if a.reconstruct {
                crate::engine::pipeline::Mode::Reconstruct
            } else {
                crate::engine::pipeline::Mode::Slam
            };
            if a.collect {
                return crate::app::ablate::collect(&a.run.dataset, a.run.force).map(|_| ());
            }
            let rows = crate::app::ablate::Rows {
                losses: a.losses,
                additions: a.additions,
            };
            let action = match &a.jobs {
                Some(file) => crate::app::ablate::Action::Jobs(file.clone()),
                None => crate::app::ablate::Action::Local,
            };
            crate::app::ablate::run(&a.run, mode, rows, a.seeds, &action, q).map(|_| ())
        }
        Command::FixedEval(a) => crate::app::fixed_eval::run(&a, q),
        Command::TrackCheck(a) => crate::app::track_check::run(&a),
        Command::Localize(a) => crate::app::localize::run(&a, q).map(|_| ()),
        Command::Convergence(a) => crate::app::convergence::run(&a),
        Command::Bench(a) => {
            // Refused before the measurements, not after them.
            if let Some(p) = &a.json {
                crate::io::check_writable(p, crate::io::Overwrite(a.force))?;
            }
            let r = crate::app::bench::run(
                &a.threads,
                a.iters.max(1),
                a.forms,
                a.torch_tracking_ms,
                a.torch_mapping_ms,
            )?;
            if let Some(p) = &a.json {
                crate::io::write_bytes(
                    p,
                    crate::io::Overwrite(a.force),
                    serde_json::to_string_pretty(&r)?.as_bytes(),
                )?;
            }
            Ok(())
        }
    }
}

/// `--stride`: a whole number of at least 1.
pub(crate) fn frame_stride(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if n >= 1 => Ok(n),
        _ => Err("must be a whole number of at least 1 (1 takes every frame)".into()),
    }
}
