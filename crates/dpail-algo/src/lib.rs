//! What trains and judges a diffusion policy: the DPAIL objective with its Diffusion-BC special
//! case and the θ_old snapshot it is taken against ([`objective`]), and evaluation of a policy
//! in its environment ([`eval`]). The policy itself is `dpail-model`'s.

pub mod eval;
pub mod objective;

pub use objective::{
    DpailConfig, ErrorSpace, GeneratedOldError, RestoreError, SATURATED_ARG, SnapshotUpdate,
    StepStats, TermDiagnostics, Trainer, TrainerState, WindowErrors,
};
