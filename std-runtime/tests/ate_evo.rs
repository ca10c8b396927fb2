//! ATE on real TUM trajectory pairs matches evo (`evo_ape tum GT EST -a`).

use qqslam::dataset::trajectory::Trajectory;
use qqslam::eval::ate::{ate, EVO_MAX_DT};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../fixtures/tum-trajectory-pairs")
        .join(name)
}

/// The aligned ATE of a fixture pair, with evo's association window.
fn aligned(gt: &str, est: &str) -> qqslam::eval::ate::AteResult {
    let g = Trajectory::read_tum(&fixture(gt)).unwrap();
    let e = Trajectory::read_tum(&fixture(est)).unwrap();
    ate(&g, &e, EVO_MAX_DT, true).unwrap()
}

fn check(gt: &str, est: &str, evo: f64) {
    let r = aligned(gt, est);
    println!(
        "{est}: rmse {:.8} m over {} pairs (evo {evo})",
        r.rmse, r.pairs
    );
    assert!(
        (r.rmse - evo).abs() < 1e-5,
        "{est}: {} vs evo {evo}",
        r.rmse
    );
}

#[test]
fn fr1_xyz_rgbdslam_matches_evo() {
    check(
        "freiburg1_xyz-groundtruth.txt",
        "freiburg1_xyz-rgbdslam.txt",
        0.013470,
    );
}

#[test]
fn fr2_desk_orb_matches_evo() {
    check("fr2_desk_groundtruth.txt", "fr2_desk_ORB.txt", 0.008119);
}

/// evo 1.38.1, `evo_ape tum GT EST -as -v` (Umeyama with scale): the scale
/// correction and the RMSE after it.
fn check_sim3(gt: &str, est: &str, evo_scale: f64, evo_rmse: f64) {
    let r = aligned(gt, est);
    println!(
        "{est}: Sim(3) scale {:.8}, rmse {:.8} m (evo {evo_scale}, {evo_rmse})",
        r.sim3_scale, r.sim3_rmse
    );
    assert!(
        (r.sim3_scale - evo_scale).abs() < 1e-6,
        "{est}: scale {} vs evo {evo_scale}",
        r.sim3_scale
    );
    assert!(
        (r.sim3_rmse - evo_rmse).abs() < 1e-5,
        "{est}: {} vs evo {evo_rmse}",
        r.sim3_rmse
    );
}

#[test]
fn similarity_alignment_matches_evo_with_scale_correction() {
    check_sim3(
        "freiburg1_xyz-groundtruth.txt",
        "freiburg1_xyz-rgbdslam.txt",
        1.008_001_389_9,
        0.013389,
    );
    check_sim3(
        "fr2_desk_groundtruth.txt",
        "fr2_desk_ORB.txt",
        0.996_969_830_8,
        0.006123,
    );
}

#[test]
fn unaligned_ate_is_larger_than_aligned() {
    let g = Trajectory::read_tum(&fixture("fr2_desk_groundtruth.txt")).unwrap();
    let e = Trajectory::read_tum(&fixture("fr2_desk_ORB.txt")).unwrap();
    let a = ate(&g, &e, EVO_MAX_DT, true).unwrap();
    let u = ate(&g, &e, EVO_MAX_DT, false).unwrap();
    assert!(u.rmse > a.rmse);
}
