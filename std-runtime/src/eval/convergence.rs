//! Tracking convergence as the paper plots it: per frame, the iteration at
//! which the colour loss `L_I` first falls below a threshold, and the integral
//! (running sum) of that iteration over the frames; with the mean `L_I`
//! against the iteration within a frame.
//!
//! The paper's threshold (2e-4) is one that real frames here never reach, so a
//! comparison may choose its own: [`shared_threshold`] takes the median over
//! every compared run's frames of their lowest `L_I`, which half the frames of
//! the pooled runs reach by construction and which is the same for every run.

use serde::Serialize;

/// The colour loss of each tracking iteration of each tracked frame of a run.
#[derive(Clone, Debug)]
pub struct LossCurves {
    /// Name of the run in tables and legends.
    pub label: String,
    /// Per tracked frame, its colour losses in iteration order.
    pub frames: Vec<Vec<f32>>,
}

/// A run's convergence at one threshold.
#[derive(Clone, Debug, Serialize)]
pub struct ConvergenceStats {
    /// Name of the run.
    pub label: String,
    /// The colour-loss threshold.
    pub threshold: f64,
    /// Frames tracked.
    pub frames: usize,
    /// Frames whose colour loss reached the threshold.
    pub reached: usize,
    /// Per frame, the 1-based iteration at which the loss first fell below the
    /// threshold, or the iterations it ran when it never did.
    pub iterations: Vec<usize>,
    /// Running sum of `iterations` over the frames (the paper's integral).
    pub integral: Vec<usize>,
    /// Mean over the frames that ran it of the colour loss at each iteration,
    /// up to the iterations at least half of the frames ran.
    pub mean_loss_per_iteration: Vec<f64>,
}

impl ConvergenceStats {
    /// Mean of [`Self::iterations`] (NaN without frames).
    #[must_use]
    pub fn mean_iterations(&self) -> f64 {
        self.iterations.iter().sum::<usize>() as f64 / self.iterations.len() as f64
    }
}

/// The median over every frame of every run of the frame's lowest colour loss
/// (`None` when no run tracked a frame with a finite loss).
#[must_use]
pub fn shared_threshold(runs: &[LossCurves]) -> Option<f64> {
    let mut minima: Vec<f64> = runs
        .iter()
        .flat_map(|r| &r.frames)
        .filter_map(|f| {
            f.iter()
                .copied()
                .filter(|v| v.is_finite())
                .map(f64::from)
                .min_by(f64::total_cmp)
        })
        .collect();
    median(&mut minima)
}

/// The median of `v` (sorted in place; `None` when empty).
pub fn median(v: &mut [f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    Some(if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    })
}

/// `run`'s convergence at `threshold` (a loss counts as below it when `<=`).
#[must_use]
pub fn convergence(run: &LossCurves, threshold: f64) -> ConvergenceStats {
    let iterations: Vec<usize> = run
        .frames
        .iter()
        .map(|f| {
            f.iter()
                .position(|&v| f64::from(v) <= threshold)
                .map_or(f.len(), |i| i + 1)
        })
        .collect();
    let reached = run
        .frames
        .iter()
        .filter(|f| f.iter().any(|&v| f64::from(v) <= threshold))
        .count();
    let integral = iterations
        .iter()
        .scan(0, |sum, &i| {
            *sum += i;
            Some(*sum)
        })
        .collect();
    // Iterations at least half of the frames ran: longer warm-up frames alone
    // would make the tail of the curve one frame's.
    let mut lengths: Vec<usize> = run.frames.iter().map(Vec::len).collect();
    lengths.sort_unstable();
    let typical = lengths.get(lengths.len() / 2).copied().unwrap_or(0);
    let mean_loss_per_iteration = (0..typical)
        .map(|it| {
            let v: Vec<f64> = run
                .frames
                .iter()
                .filter_map(|f| f.get(it))
                .filter(|v| v.is_finite())
                .map(|&v| f64::from(v))
                .collect();
            v.iter().sum::<f64>() / v.len() as f64
        })
        .collect();
    ConvergenceStats {
        label: run.label.clone(),
        threshold,
        frames: run.frames.len(),
        reached,
        iterations,
        integral,
        mean_loss_per_iteration,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(frames: &[&[f32]]) -> LossCurves {
        LossCurves {
            label: "r".into(),
            frames: frames.iter().map(|f| f.to_vec()).collect(),
        }
    }

    #[test]
    fn iterations_to_threshold_and_their_integral() {
        let r = run(&[
            &[0.5, 0.375, 0.125],
            &[0.25, 0.125, 0.0625],
            &[0.875, 0.75, 0.625],
        ]);
        let s = convergence(&r, 0.125);
        // Third iteration, second, never (counts the 3 it ran).
        assert_eq!(s.iterations, vec![3, 2, 3]);
        assert_eq!(s.integral, vec![3, 5, 8]);
        assert_eq!(s.reached, 2);
        assert_eq!(s.mean_loss_per_iteration[0], (0.5 + 0.25 + 0.875) / 3.0);
        assert!((s.mean_iterations() - 8.0 / 3.0).abs() < 1e-12);
        // A single longer frame does not extend the mean curve.
        let r = run(&[&[0.5, 0.3], &[0.2, 0.1], &[0.9, 0.8, 0.7, 0.6]]);
        assert_eq!(convergence(&r, 0.1).mean_loss_per_iteration.len(), 2);
    }

    #[test]
    fn the_shared_threshold_is_the_median_of_the_pooled_minima() {
        let a = run(&[&[0.5, 0.1], &[0.3, 0.2]]);
        let b = run(&[&[0.4, f32::NAN], &[]]);
        // Minima 0.1, 0.2, 0.4: median 0.2, reached by half the frames or more.
        let t = shared_threshold(&[a.clone(), b]).unwrap();
        assert!((t - 0.2).abs() < 1e-7);
        assert_eq!(convergence(&a, t).reached, 2);
        assert_eq!(shared_threshold(&[run(&[&[]])]), None);
    }
}
