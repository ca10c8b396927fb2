//! Synthetic rays for timing the scene model without a dataset (the core's
//! `mapping` benchmark and the runtime's `qqslam bench`).

use super::Ray;
use crate::camera::Pose;
use crate::glam::Vec3;
use crate::rng::SplitMix64;

/// Fills `out` with the benchmarks' synthetic rays: all from one fixed camera
/// pose, through pixels uniform over a 640 x 480 image (focal length 600,
/// principal point at the centre), colours uniform in `[0, 1)`, depths uniform
/// in `[0.5, 3.5)` m with 5% invalid (0). Per ray it draws from `rng` the pixel
/// column and row, the validity, the depth (valid rays only) and the colour, in
/// that order, so equal seeds give equal batches.
pub fn synthetic_rays(rng: &mut SplitMix64, out: &mut [Ray]) {
    let pose = Pose::exp([0.2, -0.1, 0.3, 0.1, -0.2, 0.05]);
    for ray in out {
        let (u, v) = (rng.uniform(0.0, 640.0), rng.uniform(0.0, 480.0));
        let dir = pose.transform_vector(Vec3::new((u - 320.0) / 600.0, (v - 240.0) / 600.0, 1.0));
        let depth = if rng.next_f32() < 0.05 {
            0.0
        } else {
            rng.uniform(0.5, 3.5)
        };
        *ray = Ray {
            origin: pose.translation.into(),
            dir: dir.into(),
            rgb: [rng.next_f32(), rng.next_f32(), rng.next_f32()],
            depth,
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn equal_seeds_give_equal_rays_in_the_stated_ranges() {
        let (mut a, mut b) = ([Ray::default(); 256], [Ray::default(); 256]);
        synthetic_rays(&mut SplitMix64::new(3), &mut a);
        synthetic_rays(&mut SplitMix64::new(3), &mut b);
        assert_eq!(a, b);
        let origin = a[0].origin;
        for r in &a {
            assert_eq!(r.origin, origin);
            assert!(r.depth == 0.0 || (0.5..3.5).contains(&r.depth));
            assert!(r.rgb.iter().all(|c| (0.0..1.0).contains(c)));
        }
        let invalid = a.iter().filter(|r| r.depth == 0.0).count();
        assert!(invalid > 0 && invalid < 40, "{invalid} of 256 invalid");
    }
}
