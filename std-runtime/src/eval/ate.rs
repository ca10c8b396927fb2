//! Absolute trajectory error: timestamp association as in evo, rigid Umeyama/Horn
//! alignment of the estimated translations onto the reference (no scale), RMSE of
//! the translation residuals. All in f64.

use crate::dataset::trajectory::Trajectory;
use crate::error::{Error, Result};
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
    let (_, r, t) = umeyama_impl(src, dst, false);
    (r, t)
}

/// Similarity `(s, R, t)` minimising `sum |dst_i - (s R src_i + t)|^2`
/// (Umeyama 1991 with scale; evo's `--correct_scale`).
#[must_use]
pub fn umeyama_sim3(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
) -> (f64, Matrix3<f64>, Vector3<f64>) {
    umeyama_impl(src, dst, true)
}

fn umeyama_impl(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    with_scale: bool,
) -> (f64, Matrix3<f64>, Vector3<f64>) {
    assert_eq!(src.len(), dst.len());
    let n = src.len().max(1) as f64;
    let mu_s = src.iter().sum::<Vector3<f64>>() / n;
    let mu_d = dst.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        cov += (d - mu_d) * (s - mu_s).transpose();
        var_s += (s - mu_s).norm_squared();
    }
    cov /= n;
    var_s /= n;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u.unwrap(), svd.v_t.unwrap());
    let mut sign = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        sign[(2, 2)] = -1.0;
    }
    let r = u * sign * vt;
    let scale = if with_scale && var_s > 0.0 {
        (Matrix3::from_diagonal(&svd.singular_values) * sign).trace() / var_s
    } else {
        1.0
    };
    let t = mu_d - scale * (r * mu_s);
    (scale, r, t)
}

/// `|dst_i - (scale R src_i + t)|` for each pair.
fn residuals(
    src: &[Vector3<f64>],
    dst: &[Vector3<f64>],
    scale: f64,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
) -> Vec<f64> {
    src.iter()
        .zip(dst)
        .map(|(s, d)| (d - (scale * (r * s) + t)).norm())
        .collect()
}

fn root_mean_square(v: &[f64]) -> f64 {
    (v.iter().map(|e| e * e).sum::<f64>() / v.len().max(1) as f64).sqrt()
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
    /// Scale of the best similarity alignment (estimate to reference): below 1
    /// when the estimate overstates the motion. A scale-drift diagnostic; the
    /// ATE above stays rigid, as the evaluation protocol asks.
    pub sim3_scale: f64,
    /// RMSE after that similarity alignment, metres (evo's `-as`): what is
    /// left once a uniform scale error is taken out.
    pub sim3_rmse: f64,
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
    let mut errs = residuals(&src, &dst, 1.0, &r, &t);
    let rmse = root_mean_square(&errs);
    let (sim3_scale, sr, st) = umeyama_sim3(&src, &dst);
    let sim3_rmse = root_mean_square(&residuals(&src, &dst, sim3_scale, &sr, &st));
    let n = errs.len() as f64;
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
        sim3_scale,
        sim3_rmse,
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
    fn umeyama_sim3_recovers_a_similarity_and_rigid_alignment_cannot() {
        let r0 = Rotation3::from_euler_angles(-0.4, 0.9, 0.2).into_inner();
        let t0 = Vector3::new(-0.3, 0.8, 1.5);
        let src: Vec<_> = (0..40)
            .map(|i| {
                let f = 0.15 * i as f64;
                Vector3::new(f.cos(), f.sin(), 0.05 * f)
            })
            .collect();
        // The estimate overstates the motion by 2%: dst = R src / 1.02 + t.
        let dst: Vec<_> = src.iter().map(|s| r0 * s / 1.02 + t0).collect();
        let (s, r, t) = umeyama_sim3(&src, &dst);
        assert!((s - 1.0 / 1.02).abs() < 1e-9, "scale {s}");
        assert!((r - r0).norm() < 1e-9 && (t - t0).norm() < 1e-9);
        let to_traj = |v: &[Vector3<f64>]| Trajectory {
            poses: v
                .iter()
                .enumerate()
                .map(|(i, p)| crate::dataset::trajectory::StampedPose {
                    timestamp: i as f64 / 30.0,
                    translation: *p,
                    rotation: UnitQuaternion::identity(),
                })
                .collect(),
        };
        let a = ate(&to_traj(&dst), &to_traj(&src), 0.01, true).unwrap();
        assert!((a.sim3_scale - 1.0 / 1.02).abs() < 1e-9);
        assert!(a.sim3_rmse < 1e-9, "similarity residual {}", a.sim3_rmse);
        assert!(
            a.rmse > 1e-3,
            "rigid alignment leaves the scale error: {}",
            a.rmse
        );
    }

    #[test]
    fn association_respects_max_dt() {
        let p = associate(&[0.0, 1.0, 2.0, 3.0], &[0.005, 1.02, 2.0], 0.01);
        assert_eq!(p, vec![(0, 0), (2, 2)]);
        let _ = UnitQuaternion::<f64>::identity();
    }
}
