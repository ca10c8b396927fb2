//! Reconstruction accuracy, completion, precision and completion ratios with a
//! k-d tree (`kiddo`): accuracy = mean distance from reconstruction samples to
//! the nearest ground-truth sample, completion = mean distance from
//! ground-truth samples to the nearest reconstruction sample, precision ratio
//! = share of reconstruction samples closer than `threshold` to the ground
//! truth, completion ratio = share of ground-truth samples closer than
//! `threshold` to the reconstruction, F-score = their harmonic mean (Tanks and
//! Temples; GO-SLAM reports the same figures).

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::Serialize;

/// Distance from every point of `from` to its nearest neighbour in `to`, metres.
/// A non-finite point is nobody's neighbour, and its own distance is infinite
/// (it counts as missed by every threshold); the k-d tree is never given one.
#[must_use]
pub fn nearest_distances(from: &[Vec3], to: &[Vec3]) -> Vec<f64> {
    let pts: Vec<[f64; 3]> = to
        .iter()
        .filter(|p| p.is_finite())
        .map(|p| p.as_dvec3().to_array())
        .collect();
    if pts.is_empty() {
        return vec![f64::INFINITY; from.len()];
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
    let mut out = vec![0.0; from.len()];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = from.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (f, o) in from.chunks(per).zip(out.chunks_mut(per)) {
            let tree = &tree;
            s.spawn(move || {
                for (p, d) in f.iter().zip(o) {
                    if !p.is_finite() {
                        *d = f64::INFINITY;
                        continue;
                    }
                    *d = tree
                        .nearest_one::<SquaredEuclidean>(&p.as_dvec3().to_array())
                        .distance
                        .sqrt();
                }
            });
        }
    });
    out
}

/// Mesh quality figures (metres, ratio in [0, 1]).
#[derive(Clone, Debug, Serialize)]
pub struct MeshMetrics {
    /// Mean reconstruction → ground-truth distance.
    pub accuracy: f64,
    /// Mean ground-truth → reconstruction distance.
    pub completion: f64,
    /// Share of ground-truth samples closer than `threshold` to the reconstruction.
    pub completion_ratio: f64,
    /// Share of reconstruction samples closer than `threshold` to the ground truth.
    pub precision_ratio: f64,
    /// Harmonic mean of `precision_ratio` and `completion_ratio` (0 when both are 0).
    pub f_score: f64,
    /// Threshold of the ratios, metres.
    pub threshold: f64,
    /// Number of reconstruction samples.
    pub reconstruction_samples: usize,
    /// Number of ground-truth samples.
    pub ground_truth_samples: usize,
}

/// Compares two point samplings of surfaces.
#[must_use]
pub fn mesh_metrics(reconstruction: &[Vec3], ground_truth: &[Vec3], threshold: f64) -> MeshMetrics {
    let acc = nearest_distances(reconstruction, ground_truth);
    let comp = nearest_distances(ground_truth, reconstruction);
    let mean = |v: &[f64]| {
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let within =
        |v: &[f64]| v.iter().filter(|&&d| d < threshold).count() as f64 / v.len().max(1) as f64;
    let (precision_ratio, completion_ratio) = (within(&acc), within(&comp));
    let sum = precision_ratio + completion_ratio;
    MeshMetrics {
        accuracy: mean(&acc),
        completion: mean(&comp),
        completion_ratio,
        precision_ratio,
        f_score: if sum > 0.0 {
            2.0 * precision_ratio * completion_ratio / sum
        } else {
            0.0
        },
        threshold,
        reconstruction_samples: reconstruction.len(),
        ground_truth_samples: ground_truth.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_points_are_missed_not_a_panic() {
        let gt: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new(i as f32 * 0.01, 0.0, 0.0))
            .collect();
        let mut rec = gt.clone();
        rec[3] = Vec3::new(f32::NAN, 0.0, 0.0);
        rec[7] = Vec3::splat(f32::INFINITY);
        let m = mesh_metrics(&rec, &gt, 0.005);
        assert!((m.precision_ratio - 0.98).abs() < 1e-12, "{m:?}");
        assert!(
            m.completion_ratio >= 0.98 && m.completion_ratio < 1.0,
            "{m:?}"
        );
        let d = nearest_distances(&gt, &[Vec3::splat(f32::NAN)]);
        assert!(d.iter().all(|d| d.is_infinite()));
    }

    #[test]
    fn shifted_cloud_has_the_shift_as_error() {
        let gt: Vec<Vec3> = (0..400)
            .map(|i| Vec3::new((i % 20) as f32 * 0.01, (i / 20) as f32 * 0.01, 0.0))
            .collect();
        let rec: Vec<Vec3> = gt.iter().map(|p| *p + Vec3::Z * 0.03).collect();
        let m = mesh_metrics(&rec, &gt, 0.05);
        assert!((m.accuracy - 0.03).abs() < 1e-6 && (m.completion - 0.03).abs() < 1e-6);
        assert_eq!(m.completion_ratio, 1.0);
        let m = mesh_metrics(&rec[..200], &gt, 0.02);
        assert!(m.completion_ratio < 0.01);
        assert_eq!((m.precision_ratio, m.f_score), (0.0, 0.0));
    }

    #[test]
    fn precision_counts_outliers_and_f_score_is_the_harmonic_mean() {
        // A 20 x 20 grid, 10 cm apart: at a 5 cm threshold only coinciding
        // points count. The reconstruction holds 300 of the 400 grid points and
        // 200 floaters a metre above: precision 300/500, completion ratio
        // 300/400, F = 2 * 0.6 * 0.75 / 1.35 = 2/3.
        let gt: Vec<Vec3> = (0..400)
            .map(|i| Vec3::new((i % 20) as f32 * 0.1, (i / 20) as f32 * 0.1, 0.0))
            .collect();
        let mut rec = gt[..300].to_vec();
        rec.extend((0..200).map(|i| Vec3::new((i % 20) as f32 * 0.1, (i / 20) as f32 * 0.1, 1.0)));
        let m = mesh_metrics(&rec, &gt, 0.05);
        assert!(
            (m.precision_ratio - 0.6).abs() < 1e-12,
            "{}",
            m.precision_ratio
        );
        assert!(
            (m.completion_ratio - 0.75).abs() < 1e-12,
            "{}",
            m.completion_ratio
        );
        assert!((m.f_score - 2.0 / 3.0).abs() < 1e-12, "{}", m.f_score);
        // Floaters 1 m away from the plane, nearest grid point straight below.
        assert!((m.accuracy - 200.0 / 500.0).abs() < 1e-6, "{}", m.accuracy);
        // The 100 missing grid points are 10, 20, ..., 50 cm (rows 15..19) from row 14.
        assert!(
            (m.completion - 0.1 * 15.0 * 20.0 / 400.0).abs() < 1e-6,
            "{}",
            m.completion
        );
    }
}
