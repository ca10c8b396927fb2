//! A small deterministic random number generator (SplitMix64), so that every
//! generated sequence and every sample set is reproducible from its seed.

/// The core's SplitMix64, seeded apart from the core's own generators, with
/// the f64 and normal draws the runtime needs.
#[derive(Clone, Debug)]
pub struct Rng(qqslam_core::rng::SplitMix64);

impl Rng {
    /// A generator from `seed`.
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self(qqslam_core::rng::SplitMix64::new(
            seed ^ 0x9E37_79B9_7F4A_7C15,
        ))
    }

    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }

    /// Uniform in [0, 1), f64.
    pub fn uniform_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [0, 1), f32.
    pub fn uniform(&mut self) -> f32 {
        self.0.next_f32()
    }

    /// Standard normal (Box-Muller).
    pub fn normal(&mut self) -> f32 {
        let u1 = self.uniform_f64().max(1e-300);
        let u2 = self.uniform_f64();
        ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
    }
}
