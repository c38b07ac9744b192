//! DDPM schedule and the two diffusion operations everything else uses: noising a batch
//! (q_sample) and one reverse step (posterior mean from ε, Ho et al. 2020).

use serde::{Deserialize, Serialize};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BetaSchedule {
    /// Nichol & Dhariwal's cosine schedule (s = 0.008, β clipped at 0.999), as Diffuser.
    Cosine,
    /// Ho et al.'s linear β from 1e-4 to 2e-2.
    Linear,
}

/// What the network's output is. Everything outside the network speaks ε (the DPAIL bound is
/// written in noise errors), so with `Sample` the ε the network implies is derived from its
/// x0, ε̂ = (x_t − √ᾱ·x̂0) / √(1 − ᾱ), and a noise error is the x0 error times ᾱ / (1 − ᾱ).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Prediction {
    /// The noise ε (DDPM; the DPAIL authors' code).
    #[default]
    Epsilon,
    /// The clean window x0 (Diffuser's configs, `predict_epsilon = False`): each denoising
    /// step regresses the window itself, so the first action is a direct function of the given
    /// state at every noise level, which expert actions that alternate from step to step need.
    Sample,
}

/// Per-step constants, computed in f64.
#[derive(Clone, Debug, PartialEq)]
pub struct Schedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    /// sqrt(ᾱ_i), sqrt(1 − ᾱ_i): q_sample.
    pub sqrt_acp: Vec<f64>,
    pub sqrt_1m_acp: Vec<f64>,
    /// x0 from ε: x0 = recip·x − recipm1·ε.
    pub recip: Vec<f64>,
    pub recipm1: Vec<f64>,
    /// Posterior mean coefficients: μ = c1·x0 + c2·x.
    pub c1: Vec<f64>,
    pub c2: Vec<f64>,
    /// Posterior standard deviation (log-variance clamped at 1e-20).
    pub sigma: Vec<f64>,
}

impl Schedule {
    pub fn new(kind: BetaSchedule, n: usize) -> Self {
        let betas: Vec<f64> = match kind {
            BetaSchedule::Cosine => {
                let s = 0.008;
                let steps = n + 1;
                let f = |x: f64| {
                    (((x / steps as f64) + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2)
                        .cos()
                        .powi(2)
                };
                // linspace(0, steps, steps) as Diffuser does
                let xs: Vec<f64> = (0..steps)
                    .map(|k| k as f64 * steps as f64 / (steps as f64 - 1.0))
                    .collect();
                let ac: Vec<f64> = xs.iter().map(|&x| f(x) / f(0.0)).collect();
                (0..n)
                    .map(|i| (1.0 - ac[i + 1] / ac[i]).clamp(0.0, 0.999))
                    .collect()
            }
            BetaSchedule::Linear => (0..n)
                .map(|i| 1e-4 + (2e-2 - 1e-4) * i as f64 / (n.max(2) - 1) as f64)
                .collect(),
        };
        let mut acp = Vec::with_capacity(n);
        let mut prod = 1.0;
        for b in &betas {
            prod *= 1.0 - b;
            acp.push(prod);
        }
        let acp_prev: Vec<f64> = std::iter::once(1.0)
            .chain(acp[..n - 1].iter().copied())
            .collect();
        let post_var: Vec<f64> = (0..n)
            .map(|i| betas[i] * (1.0 - acp_prev[i]) / (1.0 - acp[i]))
            .collect();
        Self {
            sqrt_acp: acp.iter().map(|a| a.sqrt()).collect(),
            sqrt_1m_acp: acp.iter().map(|a| (1.0 - a).sqrt()).collect(),
            recip: acp.iter().map(|a| (1.0 / a).sqrt()).collect(),
            recipm1: acp.iter().map(|a| (1.0 / a - 1.0).sqrt()).collect(),
            c1: (0..n)
                .map(|i| betas[i] * acp_prev[i].sqrt() / (1.0 - acp[i]))
                .collect(),
            c2: (0..n)
                .map(|i| (1.0 - acp_prev[i]) * (1.0 - betas[i]).sqrt() / (1.0 - acp[i]))
                .collect(),
            sigma: post_var
                .iter()
                .map(|v| (0.5 * v.max(1e-20).ln()).exp())
                .collect(),
            betas,
            alphas_cumprod: acp,
        }
    }

    pub fn len(&self) -> usize {
        self.betas.len()
    }
    pub fn is_empty(&self) -> bool {
        self.betas.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cosine_matches_diffusers_table() {
        // reference.md C.2: N = 50 → β0 1.7475e-3, β1 3.6890e-3, β_last 0.999, ᾱ_last 9.71e-7.
        let s = Schedule::new(BetaSchedule::Cosine, 50);
        assert!((s.betas[0] - 1.7475e-3).abs() < 1e-7, "{}", s.betas[0]);
        assert!((s.betas[1] - 3.6890e-3).abs() < 1e-7, "{}", s.betas[1]);
        assert!((s.betas[49] - 0.999).abs() < 1e-12);
        assert!(
            (s.alphas_cumprod[49] - 9.71e-7).abs() < 1e-9,
            "{}",
            s.alphas_cumprod[49]
        );
        let s20 = Schedule::new(BetaSchedule::Cosine, 20);
        assert!((s20.betas[0] - 7.9927e-3).abs() < 1e-7);
    }
}
