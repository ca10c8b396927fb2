//! Reconstruction accuracy, completion and completion ratio with a k-d tree
//! (`kiddo`): accuracy = mean distance from reconstruction samples to the
//! nearest ground-truth sample, completion = mean distance from ground-truth
//! samples to the nearest reconstruction sample, completion ratio = share of
//! ground-truth samples within `threshold` of the reconstruction.

use glam::Vec3;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use serde::Serialize;

/// Distance from every point of `from` to its nearest neighbour in `to`, metres.
#[must_use]
pub fn nearest_distances(from: &[Vec3], to: &[Vec3]) -> Vec<f64> {
    if to.is_empty() {
        return vec![f64::INFINITY; from.len()];
    }
    let pts: Vec<[f64; 3]> = to.iter().map(|p| p.as_dvec3().to_array()).collect();
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
    let mut out = vec![0.0; from.len()];
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let per = from.len().div_ceil(threads).max(1);
    std::thread::scope(|s| {
        for (f, o) in from.chunks(per).zip(out.chunks_mut(per)) {
            let tree = &tree;
            s.spawn(move || {
                for (p, d) in f.iter().zip(o) {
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
    /// Completion-ratio threshold, metres.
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
    MeshMetrics {
        accuracy: mean(&acc),
        completion: mean(&comp),
        completion_ratio: comp.iter().filter(|&&d| d < threshold).count() as f64
            / comp.len().max(1) as f64,
        threshold,
        reconstruction_samples: reconstruction.len(),
        ground_truth_samples: ground_truth.len(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    }
}
