//! `qqslam convergence`: tracking convergence of several runs side by side, as
//! the paper compares quantized queries with Co-SLAM (see
//! [`crate::eval::convergence`]): a table and `convergence_compare.png`.

use crate::eval::convergence::{convergence, shared_threshold, ConvergenceStats, LossCurves};
use crate::io::Overwrite;
use anyhow::{bail, Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};

/// `qqslam convergence`.
#[derive(Debug, Args)]
pub struct ConvergenceArgs {
    /// Output folders of `qqslam run` (each holds `frames.json`).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// A name per run, in order (default: the folder names).
    #[arg(long = "label")]
    pub labels: Vec<String>,
    /// Colour-loss threshold (default: the median over every run's frames of
    /// their lowest colour loss, shared by all runs).
    #[arg(long)]
    pub threshold: Option<f64>,
    /// The figure (a JSON file of the figures is written beside it).
    #[arg(long, default_value = "convergence_compare.png")]
    pub out: PathBuf,
    /// Overwrite existing outputs.
    #[arg(long)]
    pub force: bool,
}

/// The colour losses of every tracked frame of the run in `dir`.
pub fn read_curves(dir: &Path, label: &str) -> Result<LossCurves> {
    let path = dir.join("frames.json");
    let text = crate::io::read_text(&path)?;
    let frames: Vec<serde_json::Value> = serde_json::from_str(&text)
        .with_context(|| format!("{}: not a frames.json", path.display()))?;
    let mut curves = Vec::new();
    for (i, f) in frames.iter().enumerate() {
        let Some(losses) = f.get("rgb_losses").and_then(|v| v.as_array()) else {
            bail!("{}: frame {i} has no `rgb_losses` list", path.display());
        };
        if losses.is_empty() {
            continue;
        }
        let mut v = Vec::with_capacity(losses.len());
        for l in losses {
            match l.as_f64() {
                Some(x) => v.push(x as f32),
                None => bail!(
                    "{}: frame {i}: `rgb_losses` holds {l}, not a number",
                    path.display()
                ),
            }
        }
        curves.push(v);
    }
    Ok(LossCurves {
        label: label.to_string(),
        frames: curves,
    })
}

/// Convergence of the runs in `dirs` at `threshold` (or the shared one).
pub fn compare(
    dirs: &[PathBuf],
    labels: &[String],
    threshold: Option<f64>,
) -> Result<Vec<ConvergenceStats>> {
    if !labels.is_empty() && labels.len() != dirs.len() {
        bail!(
            "{} labels for {} runs: give one `--label` per run or none",
            labels.len(),
            dirs.len()
        );
    }
    let runs = dirs
        .iter()
        .enumerate()
        .map(|(i, d)| {
            let label = labels.get(i).cloned().unwrap_or_else(|| {
                d.file_name().map_or_else(
                    || d.display().to_string(),
                    |n| n.to_string_lossy().into_owned(),
                )
            });
            read_curves(d, &label)
        })
        .collect::<Result<Vec<_>>>()?;
    let threshold = match threshold {
        Some(t) if t.is_finite() && t > 0.0 => t,
        Some(t) => bail!("--threshold {t}: must be finite and > 0"),
        None => shared_threshold(&runs).context("no run tracked a frame: nothing to compare")?,
    };
    Ok(runs.iter().map(|r| convergence(r, threshold)).collect())
}

/// Prints the table of `stats`.
pub fn print_table(stats: &[ConvergenceStats], chosen: bool) {
    if let Some(first) = stats.first() {
        let how = if chosen {
            "the median over all compared frames of their lowest L_I"
        } else {
            "given"
        };
        println!("colour-loss threshold {:.4e} ({how})", first.threshold);
    }
    println!(
        "{:<32} {:>8} {:>10} {:>16} {:>10}",
        "run", "frames", "reach [%]", "mean iterations", "integral"
    );
    for s in stats {
        println!(
            "{:<32} {:>8} {:>10.1} {:>16.2} {:>10}",
            s.label,
            s.frames,
            100.0 * s.reached as f64 / s.frames.max(1) as f64,
            s.mean_iterations(),
            s.integral.last().copied().unwrap_or(0)
        );
    }
}

/// Writes the figure to `out` and the figures as JSON beside it.
pub fn write(stats: &[ConvergenceStats], out: &Path, overwrite: Overwrite) -> Result<()> {
    let json = out.with_extension("json");
    crate::io::check_writable(out, overwrite)?;
    crate::io::check_writable(&json, overwrite)?;
    let img = crate::report::plot::convergence_compare_plot(stats).context("convergence figure")?;
    crate::report::run_plots::png(img, out, overwrite)?;
    crate::io::write_bytes(
        &json,
        overwrite,
        serde_json::to_string_pretty(stats)?.as_bytes(),
    )?;
    Ok(())
}

/// `qqslam convergence`.
pub fn run(a: &ConvergenceArgs) -> Result<()> {
    let overwrite = Overwrite(a.force);
    // Refused before reading anything.
    crate::io::check_writable(&a.out, overwrite)?;
    crate::io::check_writable(&a.out.with_extension("json"), overwrite)?;
    let stats = compare(&a.runs, &a.labels, a.threshold)?;
    print_table(&stats, a.threshold.is_none());
    write(&stats, &a.out, overwrite)?;
    println!("figure: {}", a.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_dir(root: &Path, name: &str, frames: &str) -> PathBuf {
        let d = root.join(name);
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(d.join("frames.json"), frames).unwrap();
        d
    }

    #[test]
    fn compares_runs_and_names_a_bad_file() {
        let tmp = tempfile::tempdir().unwrap();
        let a = run_dir(
            tmp.path(),
            "a",
            r#"[{"rgb_losses": []}, {"rgb_losses": [0.4, 0.2]}, {"rgb_losses": [0.3, 0.1]}]"#,
        );
        let b = run_dir(tmp.path(), "b", r#"[{"rgb_losses": [0.5, 0.45]}]"#);
        let stats = compare(&[a.clone(), b.clone()], &[], None).unwrap();
        // Untracked frames are left out; minima 0.2, 0.1, 0.45: threshold 0.2.
        assert_eq!(stats[0].label, "a");
        assert_eq!(stats[0].frames, 2);
        assert!((stats[0].threshold - 0.2).abs() < 1e-6);
        assert_eq!(stats[0].iterations, vec![2, 2]);
        assert_eq!(stats[1].reached, 0);
        let out = tmp.path().join("c.png");
        write(&stats, &out, Overwrite(false)).unwrap();
        assert!(out.is_file() && out.with_extension("json").is_file());
        // Nothing is overwritten without --force.
        assert!(write(&stats, &out, Overwrite(false)).is_err());

        let bad = run_dir(tmp.path(), "bad", r#"[{"rgb_losses": ["x"]}]"#);
        let e = compare(&[bad], &[], None).unwrap_err().to_string();
        assert!(
            e.contains("bad") && e.contains("frames.json") && e.contains("\"x\""),
            "{e}"
        );
        let e = compare(&[a, b], &["one".into()], None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("1 labels for 2 runs"), "{e}");
    }
}
