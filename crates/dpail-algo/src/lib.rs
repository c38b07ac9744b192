//! What trains and judges a policy: the DPAIL objective with its Diffusion-BC special case and
//! the θ_old snapshot it is taken against ([`objective`]), the BC baseline's maximum
//! likelihood on a Gaussian policy ([`bc`]), ASAF's structured discriminator on the same
//! policy ([`asaf`]), GAIL with PPO on it ([`gail`]), and evaluation of a policy of either kind in its
//! environment ([`eval`]). The policies themselves are `dpail-model`'s.

pub mod asaf;
pub mod bc;
pub mod discriminator;
pub mod eval;
pub mod gail;
pub mod objective;

pub use objective::{
    DpailConfig, EpisodeCodes, ErrorSpace, GeneratedOldError, LatentPosterior, RestoreError,
    SATURATED_ARG, SnapshotUpdate, StepStats, TermDiagnostics, Trainer, TrainerState, WindowErrors,
    WindowTag,
};

/// `[section] name` must be a positive, finite number (a learning rate).
pub(crate) fn check_positive(section: &str, name: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("[{section}] {name} {v} must be positive"))
    }
}

/// `[section] grad_clip`: 0 (no clip) or a positive, finite norm.
pub(crate) fn check_grad_clip(section: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(format!(
            "[{section}] grad_clip {v} must be 0 (none) or positive"
        ))
    }
}
