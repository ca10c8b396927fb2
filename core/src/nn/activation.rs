//! Element-wise activations and their derivatives, written in terms of the
//! activation's *output* so a layer only has to keep its output for backward.

use crate::math;

/// An element-wise activation function.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Activation {
    /// `y = x`.
    #[default]
    Identity,
    /// `y = max(x, 0)`.
    Relu,
    /// `y = 1 / (1 + e^-x)`.
    Sigmoid,
}

impl Activation {
    /// Applies the activation to one value.
    #[inline]
    #[must_use]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Self::Identity => x,
            Self::Relu => x.max(0.0),
            Self::Sigmoid => math::sigmoid(x),
        }
    }

    /// dy/dx expressed through the output `y`.
    #[inline]
    #[must_use]
    pub fn derivative_from_output(self, y: f32) -> f32 {
        match self {
            Self::Identity => 1.0,
            Self::Relu => {
                if y > 0.0 {
                    1.0
                } else {
                    0.0
                }
            }
            Self::Sigmoid => y * (1.0 - y),
        }
    }
}
