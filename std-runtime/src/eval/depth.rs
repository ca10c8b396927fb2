//! Depth L1: mean absolute difference between a rendered depth map and the
//! ground-truth depth over the pixels with valid (positive, finite) ground truth.

use serde::Serialize;

/// Depth L1 of one or more frames.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct DepthL1 {
    /// Sum of absolute errors, metres.
    pub sum_abs: f64,
    /// Number of pixels compared.
    pub pixels: u64,
}

impl DepthL1 {
    /// Adds one frame (`predicted` and `ground_truth` of equal length; non-finite
    /// predictions count as 0 m).
    pub fn add(&mut self, predicted: &[f32], ground_truth: &[f32]) {
        assert_eq!(
            predicted.len(),
            ground_truth.len(),
            "depth maps differ in size"
        );
        for (&p, &g) in predicted.iter().zip(ground_truth) {
            if g.is_finite() && g > 0.0 {
                let p = if p.is_finite() { p } else { 0.0 };
                self.sum_abs += (p as f64 - g as f64).abs();
                self.pixels += 1;
            }
        }
    }

    /// Mean absolute error, metres (`None` without valid pixels).
    #[must_use]
    pub fn mean(&self) -> Option<f64> {
        (self.pixels > 0).then(|| self.sum_abs / self.pixels as f64)
    }
}

/// Depth L1 of one frame, metres.
#[must_use]
pub fn depth_l1(predicted: &[f32], ground_truth: &[f32]) -> Option<f64> {
    let mut d = DepthL1::default();
    d.add(predicted, ground_truth);
    d.mean()
}

#[cfg(test)]
mod tests {
    #[test]
    fn ignores_invalid_ground_truth() {
        let e = super::depth_l1(&[1.0, 2.0, 5.0], &[1.5, 0.0, 4.0]).unwrap();
        assert!((e - 0.75).abs() < 1e-9);
        assert!(super::depth_l1(&[1.0], &[0.0]).is_none());
    }
}
