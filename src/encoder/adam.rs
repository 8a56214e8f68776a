//! Adam (Kingma & Ba 2015) as burn's `AdamConfig` computes it, in f32 for the native
//! trainer's weights and in f64 for variable projection's parameters: the one hand-written
//! Adam. burn's own trains the network on a GPU, with the same constants
//! ([`burn_adam`]); a test of the native trainer checks that the two give the same loss
//! trajectory.
//!
//! ```text
//! m_t = β₁ m + (1 − β₁) g,   v_t = β₂ v + (1 − β₂) g²,
//! θ  -= lr · m_t · √(1 − β₂ᵗ) / (1 − β₁ᵗ) / (√v_t + ε √(1 − β₂ᵗ))
//! ```
//!
//! which is PyTorch's `m̂ / (√v̂ + ε)` with the bias corrections moved out of the square root.

use num_traits::Float;

/// β₁, β₂: burn's and PyTorch's defaults.
pub const BETA_1: f64 = 0.9;
pub const BETA_2: f64 = 0.999;

/// ε: PyTorch's default (burn's is 1e-5), as in the reference runs.
pub const EPSILON: f64 = 1e-8;

/// burn's Adam with bkde's constants, for the burn trainer.
pub fn burn_adam() -> burn::optim::AdamConfig {
    burn::optim::AdamConfig::new()
        .with_beta_1(BETA_1 as f32)
        .with_beta_2(BETA_2 as f32)
        .with_epsilon(EPSILON as f32)
}

/// Adam's moments over a list of parameter tensors.
#[derive(Debug, Clone, Default)]
pub struct Adam<T> {
    m: Vec<Vec<T>>,
    v: Vec<Vec<T>>,
    t: i32,
}

impl<T: Float> Adam<T> {
    /// One step on every tensor of `params` whose `trained` flag is set, with its gradient
    /// of `grads`, at learning rate `lr`.
    pub fn step(&mut self, params: &mut [Vec<T>], grads: &[Vec<T>], trained: &[bool], lr: T) {
        let c = |v: f64| T::from(v).unwrap_or_else(T::zero);
        let (beta_1, beta_2, one) = (c(BETA_1), c(BETA_2), T::one());
        if self.m.is_empty() {
            self.m = grads.iter().map(|g| vec![T::zero(); g.len()]).collect();
            self.v = self.m.clone();
        }
        self.t += 1;
        let bc2 = (one - beta_2.powi(self.t)).sqrt();
        let factor = bc2 / (one - beta_1.powi(self.t));
        let eps = c(EPSILON) * bc2;
        for k in 0..params.len() {
            if !trained[k] {
                continue;
            }
            let (p, g, m, v) = (&mut params[k], &grads[k], &mut self.m[k], &mut self.v[k]);
            for i in 0..p.len() {
                m[i] = m[i] * beta_1 + g[i] * (one - beta_1);
                v[i] = v[i] * beta_2 + g[i] * g[i] * (one - beta_2);
                let update = m[i] * factor / (v[i].sqrt() + eps);
                p[i] = p[i] - update * lr;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f32 trainer's constants are the f32 literals burn uses (no double rounding
    /// through f64 changes them), and one step is the formula above.
    #[test]
    fn constants_round_to_burns_and_a_step_follows_the_formula() {
        assert_eq!(BETA_1 as f32, 0.9f32);
        assert_eq!(BETA_2 as f32, 0.999f32);
        assert_eq!(EPSILON as f32, 1e-8f32);
        let mut adam = Adam::<f64>::default();
        let mut p = vec![vec![1.0, -2.0]];
        adam.step(&mut p, &[vec![0.5, -4.0]], &[true], 0.1);
        // First step: m = 0.1 g, v = 0.001 g², the bias corrections make it lr · g / |g|.
        for (x, want) in p[0].iter().zip([1.0 - 0.1, -2.0 + 0.1]) {
            assert!((x - want).abs() < 1e-7, "{x} vs {want}");
        }
        let frozen = p.clone();
        adam.step(&mut p, &[vec![1.0, 1.0]], &[false], 0.1);
        assert_eq!(p, frozen);
    }
}
