//! The plots a run writes beside its trajectory: trajectory, losses,
//! convergence.

use crate::dataset::trajectory::{StampedPose, Trajectory};
use crate::eval::ate::AteResult;
use crate::io::{write_bytes, Overwrite};
use crate::report::summary::FrameRecord;
use anyhow::{Context, Result};
use std::path::Path;

/// Writes `img` as a PNG file.
pub fn png(img: image::RgbImage, path: &Path, overwrite: Overwrite) -> Result<()> {
    let mut bytes = Vec::new();
    image::DynamicImage::ImageRgb8(img)
        .write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .context("encoding a plot")?;
    write_bytes(path, overwrite, &bytes)?;
    Ok(())
}

/// `trajectory.png`, `losses.png` and `convergence.png` (see [`crate::report::plot`]).
pub(crate) fn write_plots(
    records: &[FrameRecord],
    est: &Trajectory,
    gt: &Trajectory,
    ate: Option<&AteResult>,
    out: &Path,
    overwrite: Overwrite,
) -> Result<()> {
    use crate::report::plot::{
        convergence_plot, losses_plot, trajectory_plot, ConvergencePlot, TrajectoryPlot,
    };
    let align = |p: &StampedPose| {
        let t = p.translation;
        let v = [t.x, t.y, t.z];
        match ate {
            Some(a) => {
                let r = a.rotation;
                let mut o = a.translation;
                for i in 0..3 {
                    for j in 0..3 {
                        o[i] += r[i][j] * v[j];
                    }
                }
                o
            }
            None => v,
        }
    };
    let aligned: Vec<[f64; 3]> = est.poses.iter().map(align).collect();
    let gt_pts: Vec<[f64; 3]> = gt
        .poses
        .iter()
        .map(|p| [p.translation.x, p.translation.y, p.translation.z])
        .collect();
    let frames: Vec<f64> = records.iter().map(|r| r.dataset_index as f64).collect();
    // One estimated pose per record, so a frame's ground truth pairs with the
    // estimate at the same index (the ATE associates the same pairs).
    let errors: Vec<(f64, f64)> = if ate.is_some() {
        records
            .iter()
            .zip(&aligned)
            .filter_map(|(r, e)| {
                let g = StampedPose::from_pose(r.timestamp, &r.gt?).translation;
                let d = [e[0] - g.x, e[1] - g.y, e[2] - g.z];
                Some((
                    r.dataset_index as f64,
                    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt(),
                ))
            })
            .collect()
    } else {
        Vec::new()
    };
    let map = TrajectoryPlot {
        estimate: &aligned,
        ground_truth: &gt_pts,
        ate,
        errors: &errors,
    };
    png(
        trajectory_plot(&map).context("trajectory.png")?,
        &out.join("trajectory.png"),
        overwrite,
    )?;
    let loss_at = |r: &FrameRecord, i: usize| r.losses.get(i).map_or(f64::NAN, |&v| f64::from(v));
    let first: Vec<f64> = records.iter().map(|r| loss_at(r, 0)).collect();
    let best: Vec<f64> = records
        .iter()
        .map(|r| loss_at(r, r.best_iteration))
        .collect();
    png(
        losses_plot(&frames, &first, &best).context("losses.png")?,
        &out.join("losses.png"),
        overwrite,
    )?;
    let tracked = |r: &FrameRecord, v: usize| if r.iterations > 0 { v as f64 } else { f64::NAN };
    let reached: Vec<f64> = records
        .iter()
        .map(|r| r.converged_at.map_or(f64::NAN, |c| c as f64))
        .collect();
    let best_it: Vec<f64> = records
        .iter()
        .map(|r| tracked(r, r.best_iteration))
        .collect();
    let last: Vec<f64> = records
        .iter()
        .map(|r| tracked(r, r.iterations.saturating_sub(1)))
        .collect();
    let conv = ConvergencePlot {
        frames: &frames,
        best: &best_it,
        reached: &reached,
        last: &last,
    };
    png(
        convergence_plot(&conv).context("convergence.png")?,
        &out.join("convergence.png"),
        overwrite,
    )?;
    Ok(())
}
