//! Adam on a camera pose in its tangent space.
//!
//! The update is `t <- t + delta_t`, `R <- exp(delta_omega) R` (rotation about
//! the camera centre, which decouples rotation from translation), and the
//! gradient is always taken at the current pose, so the parameterisation never
//! meets the axis-angle singularity: no Euler angles, no NaN at identity.

use crate::camera::Pose;
use crate::math;

/// Learning rates and moments of the pose optimiser.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PoseAdamConfig {
    /// Learning rate of the rotation (radians per step scale, 1e-3).
    pub lr_rotation: f32,
    /// Learning rate of the translation (metres per step scale, 1e-3).
    pub lr_translation: f32,
    /// First-moment decay (0.9).
    pub beta1: f32,
    /// Second-moment decay (0.999, PyTorch's default as Co-SLAM's tracker).
    pub beta2: f32,
    /// Denominator offset (1e-8).
    pub eps: f32,
}

impl Default for PoseAdamConfig {
    fn default() -> Self {
        Self {
            lr_rotation: 1e-3,
            lr_translation: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

impl PoseAdamConfig {
    /// Whether every field is in range.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        let lr = |v: f32| v.is_finite() && v >= 0.0;
        let b = |v: f32| (0.0..1.0).contains(&v);
        lr(self.lr_rotation)
            && lr(self.lr_translation)
            && b(self.beta1)
            && b(self.beta2)
            && self.eps > 0.0
    }
}

/// Adam state for one pose: `[translation (3), rotation (3)]`.
#[derive(Clone, Copy, Debug, Default, PartialEq, bytemuck::Pod, bytemuck::Zeroable)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[repr(C)]
pub struct PoseAdam {
    m: [f32; 6],
    v: [f32; 6],
    steps: u32,
}

impl PoseAdam {
    /// Fresh state.
    #[must_use]
    pub const fn new() -> Self {
        Self {
            m: [0.0; 6],
            v: [0.0; 6],
            steps: 0,
        }
    }

    /// Steps taken.
    #[must_use]
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// One step with gradient `[d t, d omega]`; non-finite gradients are ignored.
    pub fn step(&mut self, cfg: &PoseAdamConfig, pose: &mut Pose, grad: [f32; 6]) {
        if grad.iter().any(|g| !g.is_finite()) {
            return;
        }
        self.steps = self.steps.saturating_add(1);
        let t = self.steps as f32;
        let bc1 = 1.0 - libm::powf(cfg.beta1, t);
        let bc2 = 1.0 - libm::powf(cfg.beta2, t);
        let mut delta = [0.0f32; 6];
        for j in 0..6 {
            let g = grad[j];
            self.m[j] = cfg.beta1 * self.m[j] + (1.0 - cfg.beta1) * g;
            self.v[j] = cfg.beta2 * self.v[j] + (1.0 - cfg.beta2) * g * g;
            let lr = if j < 3 {
                cfg.lr_translation
            } else {
                cfg.lr_rotation
            };
            let denom = math::sqrt(self.v[j] / bc2) + cfg.eps;
            delta[j] = -lr * (self.m[j] / bc1) / denom;
        }
        pose.translation += crate::glam::Vec3::new(delta[0], delta[1], delta[2]);
        let rot = Pose::exp([0.0, 0.0, 0.0, delta[3], delta[4], delta[5]]).rotation;
        pose.rotation = orthonormal(rot * pose.rotation);
    }
}

/// Re-orthonormalises a rotation that accumulated rounding (Gram-Schmidt).
fn orthonormal(r: crate::glam::Mat3) -> crate::glam::Mat3 {
    let x = r.x_axis.normalize_or_zero();
    let y = (r.y_axis - x * x.dot(r.y_axis)).normalize_or_zero();
    let z = x.cross(y);
    if z.length_squared() > 0.5 {
        crate::glam::Mat3::from_cols(x, y, z)
    } else {
        r
    }
}
