/// What the learner is doing, as actors need to know it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    /// Diffusion-BC warm start before the first snapshot: nothing to generate yet.
    WarmStart,
    /// Accepting subtrajectories generated with `version`.
    Collecting,
    /// The iteration has its transitions; θ is being updated.
    Updating,
    /// The run is over or shutting down.
    Finished,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LearnerState {
    pub phase: Phase,
    /// The snapshot version actors should generate with.
    pub version: u64,
    pub iteration: u64,
    pub iterations: u64,
}
