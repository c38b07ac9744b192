//! What trains and judges a policy: the DPAIL objective with its Diffusion-BC special case and
//! the θ_old snapshot it is taken against ([`objective`]), the BC baseline's maximum
//! likelihood on a Gaussian policy ([`bc`]), ASAF's structured discriminator on the same
//! policy ([`asaf`]), and evaluation of a policy of either kind in its
//! environment ([`eval`]). The policies themselves are `dpail-model`'s.

pub mod asaf;
pub mod bc;
pub mod eval;
pub mod objective;

pub use objective::{
    DpailConfig, ErrorSpace, GeneratedOldError, RestoreError, SATURATED_ARG, SnapshotUpdate,
    StepStats, TermDiagnostics, Trainer, TrainerState, WindowErrors,
};
