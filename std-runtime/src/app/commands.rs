//! Implementations of the `qqslam` subcommands (argument types in [`crate::app::cli`]).

use crate::app::cli::{BudgetArgs, ConfigArgs, EvalArgs, InfoArgs, SynthArgs};
use crate::dataset::{self, LoadOptions};
use crate::eval::compare::{evaluate, report_table};
use crate::io::{write_bytes, Overwrite};
use crate::report::progress::progress_bar;
use crate::synth::{generate, SynthParams};
use anyhow::{bail, Context};

/// `qqslam synth`.
pub fn synth(a: &SynthArgs, quiet: bool) -> anyhow::Result<()> {
    let p = SynthParams {
        frames: a.frames,
        width: a.width,
        height: a.height,
        fps: a.fps,
        speed: a.speed,
        noise: a.noise,
        holes: a.holes,
        seed: a.seed,
        gt_voxel: a.gt_voxel,
        gt_samples: a.gt_samples,
        write_gt: !a.no_gt,
    };
    let pb = progress_bar(p.frames as u64, "rendering", quiet);
    generate(&a.out, a.layout, &p, Overwrite(a.force), |d, _| {
        pb.set_position(d)
    })?;
    pb.finish_and_clear();
    println!(
        "wrote {} frames ({}x{}, {:?} layout) to {}",
        p.frames,
        p.width,
        p.height,
        a.layout,
        a.out.display()
    );
    Ok(())
}

/// `qqslam eval`.
pub fn eval(a: &EvalArgs, quiet: bool) -> anyhow::Result<()> {
    if let Some(j) = &a.json {
        crate::io::check_writable(j, Overwrite(a.force))?;
    }
    // Loading the frames' depth for culling is the slow part worth a bar.
    let pb = progress_bar(0, "culling", quiet || !a.cull_depth);
    let r = evaluate(&a.request(), &mut |done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    })?;
    pb.finish_and_clear();
    print!("{}", report_table(&r));
    if let Some(j) = &a.json {
        let text = serde_json::to_string_pretty(&r)?;
        write_bytes(j, Overwrite(a.force), text.as_bytes())?;
        println!("wrote {}", j.display());
    }
    Ok(())
}

/// `qqslam config`.
pub fn config(a: &ConfigArgs) -> anyhow::Result<()> {
    let c = a.source.resolve()?;
    let text = if a.core {
        let slam = crate::config::slam::slam_config(&c, c.bound.configured())?;
        let note = if c.bound.auto {
            "# over bound.min / bound.max; a run estimates the bound from its first frame\n"
        } else {
            ""
        };
        format!(
            "# The core's SlamConfig (qqslam_core::slam), as the run passes it\n{note}{}",
            toml::to_string(&slam)?
        )
    } else {
        c.to_toml()
    };
    match &a.out {
        Some(p) => {
            write_bytes(p, Overwrite(a.force), text.as_bytes())?;
            println!("wrote {}", p.display());
        }
        None => print!("{text}"),
    }
    Ok(())
}

/// The core's memory budget of a runtime configuration (over its `bound.min`/`max`;
/// an auto bound is estimated only at run time, and changes only the dense
/// hash levels).
pub fn config_budget(c: &crate::config::Config) -> anyhow::Result<qqslam_core::Budget> {
    let slam = crate::config::slam::slam_config(c, c.bound.configured())?;
    qqslam_core::Budget::for_config(&slam)
        .map_err(|e| anyhow::anyhow!("configuration rejected by the core: {e}"))
}

fn kib(bytes: usize) -> String {
    format!("{:.1}", bytes as f64 / 1024.0)
}

/// KiB below 1 MiB, else MiB.
fn human(bytes: usize) -> String {
    let b = bytes as f64;
    if b < 1024.0 * 1024.0 {
        format!("{:.1} KiB", b / 1024.0)
    } else {
        format!("{:.1} MiB", b / (1024.0 * 1024.0))
    }
}

/// `qqslam budget`.
pub fn budget(a: &BudgetArgs) -> anyhow::Result<()> {
    if a.all_presets {
        let budgets = crate::config::PRESETS
            .iter()
            .map(|p| config_budget(&crate::config::Config::preset(p)?))
            .collect::<anyhow::Result<Vec<_>>>()?;
        println!("| part | {} |", crate::config::PRESETS.join(" | "));
        println!("|---|{}", "---:|".repeat(budgets.len()));
        let rows = qqslam_core::Budget::PARTS;
        for i in 0..rows {
            let name = budgets[0].parts()[i].0;
            let cells: Vec<String> = budgets.iter().map(|b| human(b.parts()[i].1)).collect();
            println!("| {name} | {} |", cells.join(" | "));
        }
        let cells: Vec<String> = budgets.iter().map(|b| human(b.total())).collect();
        println!("| **total** | {} |", cells.join(" | "));
        let cells: Vec<String> = budgets.iter().map(|b| human(b.inference())).collect();
        println!("| inference-only map | {} |", cells.join(" | "));
        let cells: Vec<String> = budgets.iter().map(|b| human(b.tracking_only())).collect();
        println!("| tracking-only | {} |", cells.join(" | "));
        return Ok(());
    }
    let mut source = a.source.clone();
    if a.file.is_some() {
        source.config.clone_from(&a.file);
    }
    let c = source.resolve()?;
    let b = config_budget(&c)?;
    println!("{:<20} {:>14} {:>12}", "part", "bytes", "KiB");
    for (name, bytes) in b.parts() {
        println!("{name:<20} {bytes:>14} {:>12}", kib(bytes));
    }
    println!("{:<20} {:>14} {:>12}", "total", b.total(), kib(b.total()));
    println!(
        "{:<20} {:>14} {:>12}",
        "inference-only map",
        b.inference(),
        kib(b.inference())
    );
    println!(
        "{:<20} {:>14} {:>12}",
        "tracking-only",
        b.tracking_only(),
        kib(b.tracking_only())
    );
    if c.bound.auto {
        println!("(bound.auto: sized over bound.min/max; the run estimates the bound from the first frame)");
    }
    Ok(())
}

/// `qqslam info`.
pub fn info(a: &InfoArgs) -> anyhow::Result<()> {
    let d = dataset::open(
        &a.dataset,
        LoadOptions {
            format: a.format,
            ..LoadOptions::default()
        },
    )?;
    let k = d.intrinsics();
    println!("layout      {:?}", d.format());
    println!("frames      {}", d.len());
    println!(
        "intrinsics  fx {} fy {} cx {} cy {} ({}x{})",
        k.fx, k.fy, k.cx, k.cy, k.width, k.height
    );
    println!(
        "gt poses    {}",
        (0..d.len()).filter(|&i| d.gt_pose(i).is_some()).count()
    );
    if a.load {
        let f = d.frame(0)?;
        let valid: Vec<f32> = f.depth.iter().copied().filter(|&z| z > 0.0).collect();
        let lo = valid.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = valid.iter().copied().fold(0.0, f32::max);
        println!(
            "frame 0     t {:.6} depth {lo:.3}..{hi:.3} m, {} of {} valid",
            f.timestamp,
            valid.len(),
            f.depth.len()
        );
    }
    Ok(())
}

/// The preset a dataset folder implies: `synthetic` for `qqslam synth` output
/// (it writes `scene.json`), else its layout's.
pub fn default_preset(
    dataset: &std::path::Path,
    format: Option<dataset::Format>,
) -> crate::Result<&'static str> {
    if dataset.join("scene.json").is_file() {
        return Ok("synthetic");
    }
    let f = match format {
        Some(f) => f,
        None => dataset::Format::detect(dataset)?,
    };
    Ok(match f {
        dataset::Format::Tum => "tum",
        dataset::Format::Icl => "icl",
        dataset::Format::Replica => "replica",
        dataset::Format::Scannet => "scannet",
        dataset::Format::SevenScenes => "7scenes",
    })
}

/// `--first-pose` of `a`, parsed and validated (SLAM only).
pub fn first_pose_arg(
    a: &crate::app::cli::RunArgs,
    mode: crate::engine::pipeline::Mode,
) -> anyhow::Result<Option<qqslam_core::camera::Pose>> {
    let Some(text) = &a.first_pose else {
        return Ok(None);
    };
    if mode != crate::engine::pipeline::Mode::Slam {
        bail!("--first-pose is an option of `qqslam run` (reconstruction uses the ground-truth poses)");
    }
    let p = crate::dataset::trajectory::parse_pose_arg(text).context("--first-pose")?;
    Ok(Some(p.to_pose()))
}

/// The summary line of a run without ATE: why there is none.
#[must_use]
pub fn no_ate_note(dataset: &std::path::Path, ground_truth_poses: usize) -> String {
    if ground_truth_poses == 0 {
        format!("no ground truth in {}: ATE not computed", dataset.display())
    } else {
        format!(
            "only {ground_truth_poses} processed frames of {} have ground truth: ATE not computed (needs 3)",
            dataset.display()
        )
    }
}

/// `qqslam run` / `qqslam reconstruct`.
pub fn run(
    a: &crate::app::cli::RunArgs,
    quiet: bool,
    mode: crate::engine::pipeline::Mode,
) -> anyhow::Result<()> {
    if a.gt_keyframes && mode != crate::engine::pipeline::Mode::Slam {
        anyhow::bail!("--gt-keyframes is a diagnostic of `qqslam run`");
    }
    let first_pose = first_pose_arg(a, mode)?;
    let mut source = a.source.clone();
    if source.preset.is_none() && source.config.is_none() {
        source.preset = Some(default_preset(&a.dataset, a.format)?.to_string());
    }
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
    cfg.validate(std::path::Path::new("<command line>"))?;
    let name = a
        .dataset
        .file_name()
        .map_or_else(|| "run".into(), |n| n.to_string_lossy().into_owned());
    let out = a
        .out
        .clone()
        .unwrap_or_else(|| std::path::PathBuf::from("out").join(name));
    let opts = crate::engine::pipeline::RunOptions {
        out: out.clone(),
        threads: a.threads,
        force: a.force,
        quiet,
        no_mesh: a.no_mesh,
        mesh_raw: a.mesh_raw,
        no_map: a.no_map,
        identity_start: a.identity_start,
        first_pose,
        gt_keyframes: a.gt_keyframes,
    };
    let s = crate::engine::pipeline::run(&cfg, &a.dataset, mode, &opts)?;
    println!(
        "{} frames in {:.1} s: {:.2} frames/s on {} threads",
        s.frames, s.loop_seconds, s.fps, s.threads
    );
    if let Some(t) = s.first_tracked_seconds {
        let what = match s.mode {
            crate::engine::pipeline::Mode::Slam => "first tracked frame",
            crate::engine::pipeline::Mode::Reconstruct => "second frame mapped",
        };
        println!("  {what} {t:.1} s after the start");
    }
    println!(
        "  tracking {:.1} s over {} iterations ({:.1} ms each), mapping {:.1} s over {} iterations ({:.1} ms each)",
        s.tracking_seconds,
        s.tracking_evaluations,
        1e3 * s.tracking_seconds / s.tracking_evaluations.max(1) as f64,
        s.mapping_seconds,
        s.mapping_evaluations,
        1e3 * s.mapping_seconds / s.mapping_evaluations.max(1) as f64
    );
    if let Some(c) = &s.concurrent {
        println!(
            "  concurrent: initialisation {:.1} s; tracking thread busy {:.1} s, waiting {:.1} s, {} snapshot copies {:.2} s; mapping thread busy {:.1} s",
            c.init_seconds,
            c.tracking_busy_seconds,
            c.tracking_wait_seconds,
            c.copies,
            c.copy_seconds,
            c.mapping_busy_seconds
        );
    }
    if let Some(r) = &s.refusion {
        println!(
            "  TSDF prior: {} re-fusions of keyframes moved by later adjustments ({:.2} s; {} deferred by the per-keyframe budget; up to {} keyframes kept)",
            r.refusions, r.seconds, r.deferred, r.kept_max
        );
    }
    if s.ate.is_none() {
        println!("  {}", no_ate_note(&a.dataset, s.ground_truth_poses));
    }
    if let Some(ate) = &s.ate {
        println!(
            "  ATE RMSE {:.2} cm over {} poses (rigid alignment); with a similarity alignment {:.2} cm at scale {:.4} (scale drift {:+.1}%)",
            ate.rmse * 100.0,
            ate.pairs,
            ate.sim3_rmse * 100.0,
            ate.sim3_scale,
            (1.0 / ate.sim3_scale - 1.0) * 100.0
        );
    }
    if let (Some(n), Some(b)) = (s.mean_iteration_to_90_percent, s.mean_best_iteration) {
        println!(
            "  tracking loss: 90% of each frame's drop by iteration {n:.2} on average (0-based; lowest loss at {b:.2})"
        );
    }
    if let (Some(m), Some(c)) = (s.mean_convergence_iteration, s.converged_share) {
        println!("  convergence (colour loss below threshold): {:.0}% of frames, at iteration {m:.2} on average", c * 100.0);
    }
    if let Some(d) = s.depth_errors {
        println!(
            "  depth L1 at {} held-out views {:.2} cm (volume rendering; median {:.2} cm, {:.1}% of pixels off by > 10 cm)",
            s.depth_views,
            d.mean * 100.0,
            d.median * 100.0,
            d.over_10cm * 100.0
        );
    }
    if let (Some(d), Some(h)) = (s.surface_depth_errors, s.surface_hit_rate) {
        println!(
            "  depth L1 of the SDF's zero crossing {:.2} cm (median {:.2} cm; {:.1}% of pixels hit a surface)",
            d.mean * 100.0,
            d.median * 100.0,
            h * 100.0
        );
    }
    if let (Some(d), Some(h)) = (s.mesh_depth_errors, s.mesh_depth_hit_rate) {
        println!(
            "  depth L1 of the mesh {:.2} cm (median {:.2} cm, {:.1}% of pixels off by > 10 cm; mesh covers {:.1}% of pixels)",
            d.mean * 100.0,
            d.median * 100.0,
            d.over_10cm * 100.0,
            h * 100.0
        );
    }
    if let Some(c) = &s.mesh_cull {
        println!(
            "  mesh.ply: {} of {} faces kept ({:.1}%), {:.2} of {:.2} m2: the surface {} views (frame stride {}) measured within {} m{}; culled in {:.2} s",
            c.faces_kept,
            c.faces_total,
            100.0 * c.faces_kept as f64 / c.faces_total.max(1) as f64,
            c.area_kept_m2,
            c.area_total_m2,
            c.views,
            c.stride,
            c.band,
            if c.tsdf { ", in the TSDF's observed region" } else { "" },
            c.seconds
        );
    }
    if s.fallbacks > 0 {
        println!(
            "  {} frames fell back to the constant-velocity pose",
            s.fallbacks
        );
    }
    if let Some(first) = s.frames_without_depth.first() {
        println!(
            "  warning: {} of {} frames had no valid depth (the first: frame {first}; all in frames_without_depth of metrics.json)",
            s.frames_without_depth.len(),
            s.frames
        );
    }
    println!("  where the loop's time went (wall time per phase, summed over threads):");
    for line in s.profile.lines() {
        println!("    {line}");
    }
    let o = &s.output_seconds;
    println!(
        "  outputs written in {:.1} s: trajectory and plots {:.1} s, depth evaluation {:.1} s, mesh extraction {:.1} s, culling {:.1} s, mesh files and renders {:.1} s, map {:.1} s",
        o.total,
        o.trajectory_and_plots,
        o.depth_evaluation,
        o.mesh_extraction,
        o.mesh_cull,
        o.mesh_write_and_render,
        o.map
    );
    println!("  outputs in {}", out.display());
    Ok(())
}
