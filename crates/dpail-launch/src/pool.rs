//! The actor slots of a run: one child per slot, restarted when it fails.

use std::process::{Child, ExitStatus};
use std::time::Duration;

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
