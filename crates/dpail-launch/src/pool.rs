//! The actor slots of a run: one child per slot, restarted when it fails.

use std::collections::{HashMap, HashSet};
use std::process::{Child, ExitStatus};
use std::time::{Duration, Instant};

use crate::LaunchError;
use crate::process::{ProcessSpec, terminate, wait_for_exit, wait_or_kill};

/// What happened to a slot during one [`ActorPool::poll`].
#[derive(Debug, PartialEq, Eq)]
pub enum PoolEvent {
    /// The actor exited with success: it saw the run finish. The slot stays empty.
    Finished { slot: usize },
    /// It failed and was started again; `restarts` counts this slot's restarts so far.
    Restarted {
        slot: usize,
        status: ExitStatus,
        restarts: u32,
    },
    /// It failed with the slot's restarts used up, or while the pool was stopping: the slot
    /// stays empty.
    GaveUp { slot: usize, status: ExitStatus },
}

struct Slot {
    spec: ProcessSpec,
    child: Option<Child>,
    restarts: u32,
}

/// The actor processes of a run. Invariants kept by its methods: a slot holds at most one
/// child; a slot is restarted at most `max_restarts` times; once [`Self::stop`] is called no
/// slot is started again.
pub struct ActorPool {
    slots: Vec<Slot>,
    max_restarts: u32,
    stopping: bool,
}

impl ActorPool {
    /// Starts one child per spec. If one fails to start, those already started are killed.
    pub fn start(specs: Vec<ProcessSpec>, max_restarts: u32) -> Result<Self, LaunchError> {
        let mut pool = Self {
            slots: Vec::with_capacity(specs.len()),
            max_restarts,
            stopping: false,
        };
        for spec in specs {
            match spec.spawn() {
                Ok(child) => pool.slots.push(Slot {
                    spec,
                    child: Some(child),
                    restarts: 0,
                }),
                Err(e) => {
                    pool.shutdown(Duration::ZERO);
                    return Err(e);
                }
            }
        }
        Ok(pool)
    }

    /// Reaps the actors that exited and restarts the failed ones (within their limit).
    pub fn poll(&mut self) -> Result<Vec<PoolEvent>, LaunchError> {
        let mut events = Vec::new();
        for (i, slot) in self.slots.iter_mut().enumerate() {
            let Some(child) = slot.child.as_mut() else {
                continue;
            };
            let exited = child.try_wait().map_err(|source| LaunchError::Wait {
                name: slot.spec.name.clone(),
                source,
            })?;
            let Some(status) = exited else { continue };
            slot.child = None;
            if status.success() {
                events.push(PoolEvent::Finished { slot: i });
            } else if self.stopping || slot.restarts >= self.max_restarts {
                events.push(PoolEvent::GaveUp { slot: i, status });
            } else {
                slot.child = Some(slot.spec.spawn()?);
                slot.restarts += 1;
                events.push(PoolEvent::Restarted {
                    slot: i,
                    status,
                    restarts: slot.restarts,
                });
            }
        }
        Ok(events)
    }

    /// No more restarts from now on (the run is ending).
    pub fn stop(&mut self) {
        self.stopping = true;
    }

    /// Stops every actor: waits up to `grace` for them to leave by themselves (they do once the
    /// run has finished), then sends SIGTERM and waits `grace` again before killing.
    pub fn shutdown(&mut self, grace: Duration) {
        self.stopping = true;
        for slot in &mut self.slots {
            if let Some(c) = slot.child.as_mut()
                && !wait_for_exit(c, grace)
            {
                terminate(c);
            }
        }
        for slot in &mut self.slots {
            if let Some(mut c) = slot.child.take() {
                wait_or_kill(&mut c, grace);
            }
        }
    }

    /// Restarts over all slots.
    pub fn restarts(&self) -> u32 {
        self.slots.iter().map(|s| s.restarts).sum()
    }

    /// Slots with a running child (as of the last poll).
    pub fn live(&self) -> usize {
        self.slots.iter().filter(|s| s.child.is_some()).count()
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }

    /// The pid of the child in `slot`, if one runs.
    pub fn pid(&self, slot: usize) -> Option<u32> {
        self.slots.get(slot)?.child.as_ref().map(Child::id)
    }

    /// Kills the child whose pid is `pid` (SIGKILL), so that the next [`Self::poll`] restarts
    /// its slot like any other failure; its slot, or `None` when no child has that pid.
    pub fn kill(&mut self, pid: u32) -> Option<usize> {
        let (i, slot) = self
            .slots
            .iter_mut()
            .enumerate()
            .find(|(_, s)| s.child.as_ref().map(Child::id) == Some(pid))?;
        let _ = slot.child.as_mut()?.kill();
        Some(i)
    }
}

/// Actors that still run but have lost the learner: a process frozen (SIGSTOP) or stuck keeps
/// its pid, while the learner's keepalive closes its connection and stops counting it as
/// holding its slot. [`Self::update`] names those that stayed so for longer than `grace`, for
/// the supervisor to kill and restart.
pub struct Stalls {
    grace: Duration,
    since: HashMap<u32, Instant>,
}

impl Stalls {
    pub fn new(grace: Duration) -> Self {
        Self {
            grace,
            since: HashMap::new(),
        }
    }

    /// `lost`: the pids of running actors the learner lists as not holding their slot now.
    /// Returns the ones lost for longer than the grace, each once (a pid seen live again, or
    /// named once, starts over).
    pub fn update(&mut self, lost: impl IntoIterator<Item = u32>, now: Instant) -> Vec<u32> {
        let lost: HashSet<u32> = lost.into_iter().collect();
        self.since.retain(|pid, _| lost.contains(pid));
        let mut due = Vec::new();
        for pid in lost {
            let t = *self.since.entry(pid).or_insert(now);
            if now.duration_since(t) > self.grace {
                due.push(pid);
            }
        }
        for pid in &due {
            self.since.remove(pid);
        }
        due.sort_unstable();
        due
    }
}

impl Drop for ActorPool {
    /// A pool dropped on an error path leaves no orphans behind.
    fn drop(&mut self) {
        for slot in &mut self.slots {
            if let Some(mut c) = slot.child.take() {
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stall_is_named_once_after_its_grace_and_recovery_starts_it_over() {
        let t0 = Instant::now();
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let mut s = Stalls::new(Duration::from_millis(100));
        assert!(s.update([7, 8], at(0)).is_empty());
        assert!(
            s.update([7, 8], at(100)).is_empty(),
            "not longer than the grace yet"
        );
        // 8 came back: its clock starts over when it is lost again.
        assert_eq!(s.update([7], at(150)), vec![7]);
        assert!(
            s.update([7, 8], at(160)).is_empty(),
            "7 named once; 8 starts over"
        );
        assert!(s.update([8], at(250)).is_empty());
        assert_eq!(s.update([8], at(261)), vec![8]);
    }
}
