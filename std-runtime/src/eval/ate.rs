//! Absolute trajectory error: timestamp association as in evo, rigid Umeyama/Horn
//! alignment of the estimated translations onto the reference (no scale), RMSE of
//! the translation residuals. All in f64.

use crate::error::{Error, Result};
use crate::trajectory::Trajectory;
use nalgebra::{Matrix3, Vector3};
use serde::Serialize;

/// evo's default maximum timestamp difference for association, seconds.
pub const EVO_MAX_DT: f64 = 0.01;

/// Index pairs `(i_reference, i_estimate)` matched by timestamp, reproducing
/// `evo.core.sync.associate_trajectories` with `t_offset = 0`: the shorter
/// trajectory is walked in order and each of its stamps is matched to the
/// nearest stamp of the longer one (first on ties) if `|dt| <= max_dt`.
#[must_use]
pub fn associate(reference: &[f64], estimate: &[f64], max_dt: f64) -> Vec<(usize, usize)> {
    let est_longer = estimate.len() > reference.len();
    let (short, long) = if est_longer {
        (reference, estimate)
    } else {
        (estimate, reference)
    };
    // `long` is usually sorted; nearest search by binary search when it is, linear otherwise.
    let sorted = long.windows(2).all(|w| w[0] <= w[1]);
    let mut pairs = Vec::new();
    for (i_short, &t) in short.iter().enumerate() {
        let j = if sorted {
            let k = long.partition_point(|&x| x < t);
            let mut best = k.min(long.len().saturating_sub(1));
            if k > 0 && (long[k - 1] - t).abs() <= (long[best] - t).abs() {
                best = k - 1;
            }
            best
        } else {
            let mut best = 0;
            for (j, &x) in long.iter().enumerate() {
                if (x - t).abs() < (long[best] - t).abs() {
                    best = j;
                }
            }
            best
        };
        if long.is_empty() {
            break;
        }
        if (long[j] - t).abs() <= max_dt {
            pairs.push(if est_longer {
                (i_short, j)
            } else {
                (j, i_short)
            });
        }
    }
    pairs
}

/// Rigid transform `(R, t)` minimising `sum |dst_i - (R src_i + t)|^2`
/// (Umeyama 1991 without scale, equivalent to Horn's closed form).
#[must_use]
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> (Matrix3<f64>, Vector3<f64>) {
    assert_eq!(src.len(), dst.len());
    let n = src.len().max(1) as f64;
    let mu_s = src.iter().sum::<Vector3<f64>>() / n;
    let mu_d = dst.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    for (s, d) in src.iter().zip(dst) {
        cov += (d - mu_d) * (s - mu_s).transpose();
    }
    cov /= n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut sign = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        sign[(2, 2)] = -1.0;
    }
    let r = u * sign * vt;
    let t = mu_d - r * mu_s;
    (r, t)
}

/// ATE statistics of one trajectory pair.
#[derive(Clone, Debug, Serialize)]
pub struct AteResult {
    /// Number of associated pose pairs.
    pub pairs: usize,
    /// Root mean square translation error after alignment, metres.
    pub rmse: f64,
    /// Mean translation error, metres.
    pub mean: f64,
    /// Median translation error, metres.
    pub median: f64,
    /// Largest translation error, metres.
    pub max: f64,
    /// Alignment rotation (estimate to reference), row-major.
    pub rotation: [[f64; 3]; 3],
    /// Alignment translation, metres.
    pub translation: [f64; 3],
}

/// ATE of `estimate` against `reference`, associated with `max_dt` and aligned
/// rigidly when `align` (otherwise compared as they are).
pub fn ate(
    reference: &Trajectory,
    estimate: &Trajectory,
    max_dt: f64,
    align: bool,
) -> Result<AteResult> {
    let rs: Vec<f64> = reference.poses.iter().map(|p| p.timestamp).collect();
    let es: Vec<f64> = estimate.poses.iter().map(|p| p.timestamp).collect();
    let pairs = associate(&rs, &es, max_dt);
    if pairs.len() < 3 {
        return Err(Error::Invalid(format!(
            "only {} pose pairs associate within {max_dt} s (need at least 3)",
            pairs.len()
        )));
    }
    let dst: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|&(i, _)| reference.poses[i].translation)
        .collect();
    let src: Vec<Vector3<f64>> = pairs
        .iter()
        .map(|&(_, j)| estimate.poses[j].translation)
        .collect();
    let (r, t) = if align {
        umeyama(&src, &dst)
    } else {
        (Matrix3::identity(), Vector3::zeros())
    };
    let mut errs: Vec<f64> = src
        .iter()
        .zip(&dst)
        .map(|(s, d)| (d - (r * s + t)).norm())
        .collect();
    let n = errs.len() as f64;
    let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = errs.iter().sum::<f64>() / n;
    errs.sort_by(|a, b| a.total_cmp(b));
    let median = if errs.len() % 2 == 1 {
        errs[errs.len() / 2]
    } else {
        0.5 * (errs[errs.len() / 2 - 1] + errs[errs.len() / 2])
    };
    Ok(AteResult {
        pairs: pairs.len(),
        rmse,
        mean,
        median,
        max: *errs.last().unwrap(),
        rotation: [
            [r[(0, 0)], r[(0, 1)], r[(0, 2)]],
            [r[(1, 0)], r[(1, 1)], r[(1, 2)]],
            [r[(2, 0)], r[(2, 1)], r[(2, 2)]],
        ],
        translation: [t.x, t.y, t.z],
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, UnitQuaternion};

    #[test]
    fn umeyama_recovers_a_rigid_motion() {
        let r0 = Rotation3::from_euler_angles(0.3, -0.2, 1.1).into_inner();
        let t0 = Vector3::new(0.5, -1.0, 2.0);
        let src: Vec<_> = (0..20)
            .map(|i| {
                let f = i as f64;
                Vector3::new(f.sin(), (0.7 * f).cos(), 0.1 * f)
            })
            .collect();
        let dst: Vec<_> = src.iter().map(|s| r0 * s + t0).collect();
        let (r, t) = umeyama(&src, &dst);
        assert!((r - r0).norm() < 1e-9 && (t - t0).norm() < 1e-9);
    }

    #[test]
    fn association_respects_max_dt() {
        let p = associate(&[0.0, 1.0, 2.0, 3.0], &[0.005, 1.02, 2.0], 0.01);
        assert_eq!(p, vec![(0, 0), (2, 2)]);
        let _ = UnitQuaternion::<f64>::identity();
    }
}
