//! Optimisers over flat parameter slices, allocation-free: their state lives in
//! arena memory.

use crate::arena::{Arena, ArenaPlan};
use crate::error::{check_len, ArenaError, ShapeError};
use crate::math;
use core::fmt;

/// Hyper-parameters of Adam (PyTorch `torch.optim.Adam` semantics).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f32,
    /// Decay of the first-moment estimate.
    pub beta1: f32,
    /// Decay of the second-moment estimate.
    pub beta2: f32,
    /// Added to the denominator for stability.
    pub eps: f32,
    /// L2 penalty added to the gradient (`g += weight_decay * p`, as PyTorch's Adam).
    pub weight_decay: f32,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// Why an [`AdamConfig`] was rejected.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum AdamConfigError {
    /// The learning rate is negative or not finite.
    LearningRate,
    /// A beta is outside `[0, 1)`.
    Beta,
    /// `eps` is not positive and finite.
    Epsilon,
    /// The weight decay is negative or not finite.
    WeightDecay,
}

impl fmt::Display for AdamConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::LearningRate => "Adam learning rate must be finite and >= 0",
            Self::Beta => "Adam betas must lie in [0, 1)",
            Self::Epsilon => "Adam eps must be finite and > 0",
            Self::WeightDecay => "Adam weight decay must be finite and >= 0",
        })
    }
}

impl core::error::Error for AdamConfigError {}

impl AdamConfig {
    /// Adam with learning rate `lr` and the other settings at their defaults.
    #[must_use]
    pub fn with_lr(lr: f32) -> Self {
        Self {
            lr,
            ..Self::default()
        }
    }

    /// Checks every field.
    pub fn validate(&self) -> Result<(), AdamConfigError> {
        if !(self.lr.is_finite() && self.lr >= 0.0) {
            return Err(AdamConfigError::LearningRate);
        }
        let beta_ok = |b: f32| (0.0..1.0).contains(&b);
        if !(beta_ok(self.beta1) && beta_ok(self.beta2)) {
            return Err(AdamConfigError::Beta);
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(AdamConfigError::Epsilon);
        }
        if !(self.weight_decay.is_finite() && self.weight_decay >= 0.0) {
            return Err(AdamConfigError::WeightDecay);
        }
        Ok(())
    }
}

/// Adam moment estimates for one parameter group of fixed length.
#[derive(Debug)]
pub struct Adam<'a> {
    m: &'a mut [f32],
    v: &'a mut [f32],
    steps: u32,
}

impl<'a> Adam<'a> {
    /// Arena memory for a group of `len` parameters.
    #[must_use]
    pub const fn plan(len: usize) -> ArenaPlan {
        ArenaPlan::new().with::<f32>(len).with::<f32>(len)
    }

    /// Zeroed state for `len` parameters, carved from `arena`.
    pub fn new(len: usize, arena: &mut Arena<'a>) -> Result<Self, ArenaError> {
        Ok(Self {
            m: arena.alloc(len)?,
            v: arena.alloc(len)?,
            steps: 0,
        })
    }

    /// Number of parameters this state covers.
    #[inline]
    #[must_use]
    pub fn len(&self) -> usize {
        self.m.len()
    }

    /// True for a zero-length group.
    #[inline]
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.m.is_empty()
    }

    /// Steps taken so far.
    #[inline]
    #[must_use]
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Forgets all moments (as a freshly constructed optimiser).
    pub fn reset(&mut self) {
        self.m.fill(0.0);
        self.v.fill(0.0);
        self.steps = 0;
    }

    /// One Adam step: `params -= lr * m_hat / (sqrt(v_hat) + eps)`.
    /// Non-finite gradients are treated as zero so one bad sample cannot poison the
    /// parameters.
    pub fn step(
        &mut self,
        cfg: &AdamConfig,
        params: &mut [f32],
        grads: &[f32],
    ) -> Result<(), ShapeError> {
        check_len(params, self.m.len())?;
        check_len(grads, self.m.len())?;
        let (step, m, v) = self.begin_step(cfg);
        step.apply(params, grads, m, v)
    }

    /// Advances the step count and returns that step's constants with the
    /// moment buffers, so that a caller can apply the step to disjoint ranges
    /// (e.g. on several threads) with [`AdamStep::apply`]; applied to every
    /// element, this is exactly [`Self::step`].
    pub fn begin_step(&mut self, cfg: &AdamConfig) -> (AdamStep, &mut [f32], &mut [f32]) {
        self.steps = self.steps.saturating_add(1);
        let t = self.steps as f32;
        let bc1 = 1.0 - libm::powf(cfg.beta1, t);
        let bc2 = 1.0 - libm::powf(cfg.beta2, t);
        let step = AdamStep {
            step_size: cfg.lr / bc1,
            inv_sqrt_bc2: 1.0 / math::sqrt(bc2),
            beta1: cfg.beta1,
            beta2: cfg.beta2,
            eps: cfg.eps,
            weight_decay: cfg.weight_decay,
        };
        (step, &mut *self.m, &mut *self.v)
    }
}

/// The constants of one Adam step (bias corrections folded in), from
/// [`Adam::begin_step`]; elementwise, so any split of a group gives the same result.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct AdamStep {
    step_size: f32,
    inv_sqrt_bc2: f32,
    beta1: f32,
    beta2: f32,
    eps: f32,
    weight_decay: f32,
}

impl AdamStep {
    /// Updates `params` and their moments `m`, `v` (all the same length) with `grads`.
    pub fn apply(
        &self,
        params: &mut [f32],
        grads: &[f32],
        m: &mut [f32],
        v: &mut [f32],
    ) -> Result<(), ShapeError> {
        check_len(grads, params.len())?;
        check_len(m, params.len())?;
        check_len(v, params.len())?;
        let (b1, b2, eps, wd) = (self.beta1, self.beta2, self.eps, self.weight_decay);
        let (step_size, inv_sqrt_bc2) = (self.step_size, self.inv_sqrt_bc2);
        for (((p, &g), m), v) in params
            .iter_mut()
            .zip(grads)
            .zip(m.iter_mut())
            .zip(v.iter_mut())
        {
            let g = if g.is_finite() { g } else { 0.0 };
            let g = g + wd * *p;
            *m = b1 * *m + (1.0 - b1) * g;
            *v = b2 * *v + (1.0 - b2) * g * g;
            let denom = math::sqrt(*v) * inv_sqrt_bc2 + eps;
            *p -= step_size * *m / denom;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_step_moves_by_lr_in_the_gradient_sign() {
        let mut buf = [0u8; 1024];
        let mut arena = Arena::new(&mut buf);
        let mut adam = Adam::new(3, &mut arena).unwrap();
        let mut p = [1.0f32, -2.0, 0.5];
        adam.step(&AdamConfig::with_lr(0.1), &mut p, &[3.0, -0.5, 0.0])
            .unwrap();
        assert!((p[0] - 0.9).abs() < 1e-6 && (p[1] + 1.9).abs() < 1e-6 && p[2] == 0.5);
    }

    #[test]
    fn config_validation() {
        assert!(AdamConfig::default().validate().is_ok());
        let bad = AdamConfig {
            beta1: 1.0,
            ..AdamConfig::default()
        };
        assert_eq!(bad.validate(), Err(AdamConfigError::Beta));
        let bad = AdamConfig {
            lr: f32::NAN,
            ..AdamConfig::default()
        };
        assert_eq!(bad.validate(), Err(AdamConfigError::LearningRate));
    }

    #[test]
    fn wrong_lengths_are_errors() {
        let mut buf = [0u8; 1024];
        let mut arena = Arena::new(&mut buf);
        let mut adam = Adam::new(3, &mut arena).unwrap();
        let mut p = [0.0f32; 2];
        assert!(adam
            .step(&AdamConfig::default(), &mut p, &[0.0; 2])
            .is_err());
    }
}
