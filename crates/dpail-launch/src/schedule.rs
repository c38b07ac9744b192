//! When a run evaluates its policy: every `every` iterations, on a policy file it has not
//! evaluated yet, one evaluation at a time, and once more at the end on a policy the schedule
//! has not seen.

use std::time::SystemTime;

/// The decision is pure: the caller passes the iteration the learner reports and the policy
/// file's modification time, and starts an evaluation when [`Self::take`] says so.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalSchedule {
    every: u64,
    last: Option<u64>,
    seen: Option<SystemTime>,
}

impl EvalSchedule {
    /// `every` = 0 turns evaluation during training off (and the final one).
    pub fn new(every: u64) -> Self {
        Self {
            every,
            ..Self::default()
        }
    }

    pub fn enabled(&self) -> bool {
        self.every > 0
    }

    /// Whether to evaluate now; a yes records the iteration and policy as evaluated. `busy`:
    /// an evaluation is still running (they never overlap).
    pub fn take(&mut self, iteration: u64, policy: Option<SystemTime>, busy: bool) -> bool {
        if !self.enabled() || busy || policy.is_none() || policy == self.seen {
            return false;
        }
        let due_at = self.last.map_or(self.every, |l| l + self.every);
        if iteration < due_at {
            return false;
        }
        self.last = Some(iteration);
        self.seen = policy;
        true
    }

    /// Whether the policy left at the end still needs its evaluation.
    pub fn final_due(&self, policy: Option<SystemTime>) -> bool {
        self.enabled() && policy.is_some() && policy != self.seen
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn t(s: u64) -> Option<SystemTime> {
        Some(SystemTime::UNIX_EPOCH + Duration::from_secs(s))
    }

    #[test]
    fn evaluates_every_n_iterations_on_new_policies_only() {
        let mut s = EvalSchedule::new(2);
        assert!(!s.take(0, None, false), "no policy yet");
        assert!(!s.take(1, t(1), false), "before the first due iteration");
        assert!(s.take(2, t(2), false));
        assert!(!s.take(2, t(2), false), "the same policy twice");
        assert!(!s.take(3, t(3), false), "next due at 4");
        assert!(!s.take(4, t(4), true), "an evaluation is still running");
        assert!(s.take(5, t(5), false), "due once the running one ended");
        assert!(!s.take(6, t(6), false), "counted from 5 now");
        assert!(s.final_due(t(6)));
        assert!(!s.final_due(t(5)), "the final policy was already evaluated");
        assert!(!s.final_due(None));
    }

    #[test]
    fn zero_turns_evaluation_off() {
        let mut s = EvalSchedule::new(0);
        assert!(!s.take(10, t(10), false));
        assert!(!s.final_due(t(10)));
    }
}
