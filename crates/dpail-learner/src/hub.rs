//! What the learner's parts share: the iteration being collected, the accepted
//! subtrajectories, counters for status, and the channels snapshots and state go out on.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

use dpail_algo::StepStats;
use dpail_proto as proto;
use dpail_transport::{LearnerState, Phase, Reject, Snapshot, Subtrajectory};
use tokio::sync::watch;

/// Fixed facts of the run, told to every actor that registers.
#[derive(Clone, Debug)]
pub struct RunFacts {
    pub run_id: String,
    pub env: String,
    pub obs_dim: usize,
    pub act_dim: usize,
    pub seed: u64,
    pub model_json: String,
    /// What is trained (`learner.method`).
    pub method: String,
    /// The kind of policy the actors sample with ("diffusion", "gaussian").
    pub policy_kind: String,
    /// The Gaussian policy's shape as JSON (empty for a diffusion policy).
    pub gaussian_json: String,
    pub normalizer_json: String,
    pub max_subtrajectory_len: usize,
    pub shm_prefix: String,
    pub transitions_per_iteration: u64,
    pub updates_per_iteration: u64,
    pub max_version_lag: u64,
    /// Slots collected in lockstep (0: first come); see [`RunFacts::quota`].
    pub lockstep_actors: u32,
    /// The latent codes K of the actors' policy (0: none): each piece of a subtrajectory then
    /// carries its episode's code below K.
    pub latent_codes: usize,
}

impl RunFacts {
    /// The transitions slot `slot` owes each iteration in a lockstep run (its quota): an equal part of
    /// `transitions_per_iteration`, the remainder going to the lowest slots. 0 when the run
    /// takes the first transitions that come.
    pub fn quota(&self, slot: u32) -> u64 {
        let n = u64::from(self.lockstep_actors);
        if n == 0 || u64::from(slot) >= n {
            return 0;
        }
        let m = self.transitions_per_iteration;
        m / n + u64::from(u64::from(slot) < m % n)
    }
}

#[derive(Clone, Debug)]
pub struct ActorEntry {
    pub slot: u32,
    pub transport: String,
    pub host: String,
    pub pid: u32,
    pub num_envs: u32,
    pub transitions: u64,
    pub subtrajectories: u64,
    pub transitions_this_iteration: u64,
    pub surplus_transitions: u64,
    pub stale_transitions: u64,
    pub last_seen: Instant,
    pub registered: Instant,
    /// Its watch streams open now, and whether it ever opened one.
    pub watching: u32,
    pub watched: bool,
}

/// How long a registered actor holds its slot before its watch stream opens (registration
/// comes first); one that dies in between frees the slot after this.
const REGISTER_GRACE: Duration = Duration::from_secs(3);

/// Live actors one learner takes; a registration beyond is refused (RESOURCE_EXHAUSTED), so a
/// caller cannot grow the learner's tables without bound.
pub const MAX_LIVE_ACTORS: usize = 256;

impl ActorEntry {
    /// Whether this actor holds its slot: its watch stream (which every actor keeps open on
    /// either transport) is open, or it registered within [`REGISTER_GRACE`] and has not
    /// opened one yet. A killed actor's stream closes with its connection.
    pub fn holds_slot(&self) -> bool {
        self.watching > 0 || (!self.watched && self.registered.elapsed() < REGISTER_GRACE)
    }
}

/// Why a registration was refused.
#[derive(Debug, thiserror::Error)]
pub enum RegisterError {
    #[error(
        "this run trains {run_env} (obs {run_obs}, act {run_act}); the actor has {env} (obs {obs}, act {act})"
    )]
    WrongEnv {
        run_env: String,
        run_obs: usize,
        run_act: usize,
        env: String,
        obs: u32,
        act: u32,
    },
    #[error(
        "this run collects in lockstep from slots 0..{last} (learner.lockstep_actors); slot {slot} has no quota"
    )]
    NoQuota { slot: u32, last: u32 },
    #[error("unknown transport '{0}'")]
    UnknownTransport(String),
    /// Another live actor has the slot asked for (two actors with one slot would share a seed
    /// stream and send the same data).
    #[error("slot {slot} is held by live actor {actor_id} ({host}, pid {pid})")]
    SlotHeld {
        slot: u32,
        actor_id: u32,
        host: String,
        pid: u32,
    },
    #[error("every slot of this lockstep run (0..{last}) is held by a live actor")]
    NoFreeSlot { last: u32 },
    #[error("this learner already has {max} live actors")]
    TooManyActors { max: usize },
}

impl RegisterError {
    /// Whether trying again later can succeed (a slot or a place may come free).
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            Self::SlotHeld { .. } | Self::NoFreeSlot { .. } | Self::TooManyActors { .. }
        )
    }
}

#[derive(Clone, Debug, Default)]
pub struct Evaluation {
    pub version: u64,
    pub score: f64,
    pub entropy: f64,
    pub mmd: f64,
    pub episodes: u32,
}

/// Where the Diffusion-BC warm start stands, as `dpail status` reports it.
pub use proto::WarmStart;

/// Mutable state behind one lock, reached only through [`Hub`]'s methods, which keep its
/// invariants: the per-slot counts of an iteration sum to its `transitions_this_iteration`, a
/// lockstep iteration is full exactly when every slot has its quota, and every path into a
/// training batch goes through [`Hub::offer`].
struct HubState {
    state: LearnerState,
    snapshot_version: Option<u64>,
    /// Accepted this iteration (drained by the training loop).
    accepted: Vec<Subtrajectory>,
    transitions_this_iteration: u64,
    transitions_total: u64,
    surplus_transitions: u64,
    lagged_transitions: u64,
    actors: BTreeMap<u32, ActorEntry>,
    /// Transitions accepted this iteration per slot (a restarted actor keeps its slot's count).
    slot_transitions: BTreeMap<u32, u64>,
    rejected: BTreeMap<Reject, u64>,
    last_update: StepStats,
    transitions_per_s: f64,
    updates_per_s: f64,
    last_collect_s: f64,
    last_update_s: f64,
    last_evaluation: Option<Evaluation>,
    /// The Diffusion-BC warm start's progress, when the run has one.
    warm_start: Option<WarmStart>,
    /// Iterations finished (what `state.iteration` reads once the run is over).
    completed: u64,
    collect_started: Instant,
    next_actor_id: u32,
}

impl HubState {
    /// Drops the oldest departed actors once there are more than 4 × [`MAX_LIVE_ACTORS`]
    /// entries, so registrations cannot grow the table without bound; a departed actor's
    /// counts stay in the totals and its slot's counts in `slot_transitions`.
    fn forget_departed_actors(&mut self) {
        let excess = self.actors.len().saturating_sub(4 * MAX_LIVE_ACTORS);
        let departed: Vec<u32> = self
            .actors
            .iter()
            .filter(|(_, a)| !a.holds_slot())
            .map(|(&id, _)| id)
            .take(excess)
            .collect();
        for id in departed {
            self.actors.remove(&id);
        }
    }

    /// Whether `slot` has sent its lockstep quota of this iteration.
    fn has_quota(&self, f: &RunFacts, slot: u32) -> bool {
        self.slot_transitions.get(&slot).copied().unwrap_or(0) >= f.quota(slot)
    }
}

/// An iteration's counters as its metrics line reports them.
#[derive(Clone, Debug)]
pub struct IterationCounters {
    pub transitions: u64,
    pub transitions_total: u64,
    pub surplus_transitions: u64,
    pub rejected: BTreeMap<String, u64>,
    pub transitions_per_s: f64,
    pub updates_per_s: f64,
    pub last_evaluation: Option<Evaluation>,
}

/// How a subtrajectory fared.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Offer {
    /// In this iteration's data.
    Accepted,
    /// Valid, but the iteration already had its transitions (or the run is over).
    Surplus,
}

pub struct Hub {
    pub facts: RunFacts,
    inner: Mutex<HubState>,
    full: Condvar,
    stop: AtomicBool,
    state_tx: watch::Sender<LearnerState>,
    snapshot_tx: watch::Sender<Option<Arc<Snapshot>>>,
    pub started: Instant,
    /// Calls the token check refused (the interceptor in front of the service counts here).
    unauthenticated: Arc<AtomicU64>,
}

impl Hub {
    /// A hub in `state`, having accepted `transitions_total` transitions before (a resumed
    /// run's count; 0 for a new run).
    pub fn new(facts: RunFacts, state: LearnerState, transitions_total: u64) -> Arc<Self> {
        let now = Instant::now();
        Arc::new(Self {
            facts,
            inner: Mutex::new(HubState {
                state,
                snapshot_version: None,
                accepted: Vec::new(),
                transitions_this_iteration: 0,
                transitions_total,
                surplus_transitions: 0,
                lagged_transitions: 0,
                actors: BTreeMap::new(),
                slot_transitions: BTreeMap::new(),
                rejected: BTreeMap::new(),
                last_update: StepStats::default(),
                transitions_per_s: 0.0,
                updates_per_s: 0.0,
                last_collect_s: 0.0,
                last_update_s: 0.0,
                last_evaluation: None,
                warm_start: None,
                completed: state.iteration,
                collect_started: now,
                next_actor_id: 1,
            }),
            full: Condvar::new(),
            stop: AtomicBool::new(false),
            state_tx: watch::channel(state).0,
            snapshot_tx: watch::channel(None).0,
            started: now,
            unauthenticated: Arc::default(),
        })
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, HubState> {
        self.inner.lock().unwrap()
    }

    /// The learner's state as actors see it.
    pub fn state(&self) -> LearnerState {
        self.lock().state
    }

    /// Transitions accepted over the whole run.
    pub fn transitions_total(&self) -> u64 {
        self.lock().transitions_total
    }

    /// Actors registered so far.
    pub fn actor_count(&self) -> usize {
        self.lock().actors.len()
    }

    /// Drops the accepted subtrajectories without ending the iteration (a transport benchmark's
    /// drain; training takes them with [`Hub::wait_full`]).
    pub fn discard_accepted(&self) {
        self.lock().accepted.clear();
    }

    /// An evaluation an evaluator process reported, for status and the metrics.
    pub fn record_evaluation(&self, e: Evaluation) {
        self.lock().last_evaluation = Some(e);
    }

    /// Records that iteration `completed` ended with `updates` steps in `update_s` seconds
    /// whose mean statistics are `mean`; returns the iteration's counters for its metrics line.
    pub fn record_update(
        &self,
        completed: u64,
        mean: StepStats,
        updates: usize,
        update_s: f64,
    ) -> IterationCounters {
        let mut s = self.lock();
        s.completed = completed;
        s.last_update = mean;
        s.last_update_s = update_s;
        s.updates_per_s = updates as f64 / update_s.max(1e-9);
        IterationCounters {
            transitions: s.transitions_this_iteration,
            transitions_total: s.transitions_total,
            surplus_transitions: s.surplus_transitions,
            rejected: s
                .rejected
                .iter()
                .map(|(r, n)| (r.name().to_string(), *n))
                .collect(),
            transitions_per_s: s.transitions_per_s,
            updates_per_s: s.updates_per_s,
            last_evaluation: s.last_evaluation.clone(),
        }
    }

    pub fn subscribe_state(&self) -> watch::Receiver<LearnerState> {
        self.state_tx.subscribe()
    }

    pub fn subscribe_snapshots(&self) -> watch::Receiver<Option<Arc<Snapshot>>> {
        self.snapshot_tx.subscribe()
    }

    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::SeqCst);
        self.full.notify_all();
    }

    /// The counter the token check adds its refusals to.
    pub fn unauthenticated_counter(&self) -> Arc<AtomicU64> {
        self.unauthenticated.clone()
    }

    pub fn stopping(&self) -> bool {
        self.stop.load(Ordering::SeqCst)
    }

    /// A new actor, given its id and its slot (the one it asked for, or the lowest free one);
    /// refused when its environment is not the run's, its slot is held by a live actor or has
    /// no quota, or the learner has [`MAX_LIVE_ACTORS`].
    pub fn register(&self, req: &proto::RegisterRequest) -> Result<(u32, u32), RegisterError> {
        let f = &self.facts;
        if req.env != f.env
            || req.obs_dim as usize != f.obs_dim
            || req.act_dim as usize != f.act_dim
        {
            return Err(RegisterError::WrongEnv {
                run_env: f.env.clone(),
                run_obs: f.obs_dim,
                run_act: f.act_dim,
                env: req.env.clone(),
                obs: req.obs_dim,
                act: req.act_dim,
            });
        }
        let lockstep = f.lockstep_actors;
        if let Some(slot) = req.slot
            && lockstep > 0
            && slot >= lockstep
        {
            return Err(RegisterError::NoQuota {
                slot,
                last: lockstep - 1,
            });
        }
        if req.transport != "grpc" && req.transport != "shm" {
            return Err(RegisterError::UnknownTransport(req.transport.clone()));
        }
        let mut s = self.lock();
        let live: Vec<(u32, &ActorEntry)> = s
            .actors
            .iter()
            .filter(|(_, a)| a.holds_slot())
            .map(|(&id, a)| (id, a))
            .collect();
        if live.len() >= MAX_LIVE_ACTORS {
            return Err(RegisterError::TooManyActors {
                max: MAX_LIVE_ACTORS,
            });
        }
        let held = |slot: u32| live.iter().find(|(_, a)| a.slot == slot);
        let slot = match req.slot {
            Some(slot) => {
                if let Some((actor_id, a)) = held(slot) {
                    return Err(RegisterError::SlotHeld {
                        slot,
                        actor_id: *actor_id,
                        host: a.host.clone(),
                        pid: a.pid,
                    });
                }
                slot
            }
            None => {
                let free = (0..u32::MAX).find(|&k| held(k).is_none()).unwrap_or(0);
                if lockstep > 0 && free >= lockstep {
                    return Err(RegisterError::NoFreeSlot { last: lockstep - 1 });
                }
                free
            }
        };
        s.forget_departed_actors();
        let id = s.next_actor_id;
        s.next_actor_id += 1;
        let now = Instant::now();
        s.actors.insert(
            id,
            ActorEntry {
                slot,
                transport: req.transport.clone(),
                host: req.host.clone(),
                pid: req.pid,
                num_envs: req.num_envs,
                transitions: 0,
                subtrajectories: 0,
                transitions_this_iteration: 0,
                surplus_transitions: 0,
                stale_transitions: 0,
                last_seen: now,
                registered: now,
                watching: 0,
                watched: false,
            },
        );
        Ok((id, slot))
    }

    /// Actor `id` opened a watch stream: it holds its slot while one is open.
    pub fn watch_started(&self, id: u32) {
        if let Some(a) = self.lock().actors.get_mut(&id) {
            a.watching += 1;
            a.watched = true;
        }
    }

    /// One of actor `id`'s watch streams ended (it left, or its connection dropped).
    pub fn watch_ended(&self, id: u32) {
        if let Some(a) = self.lock().actors.get_mut(&id) {
            a.watching = a.watching.saturating_sub(1);
        }
    }

    pub fn count_reject(&self, reason: Reject) {
        *self.lock().rejected.entry(reason).or_default() += 1;
    }

    /// Checks a subtrajectory and, if it belongs to this iteration, keeps it.
    pub fn offer(&self, sub: Subtrajectory) -> Result<Offer, Reject> {
        let f = &self.facts;
        let checked = sub
            .validate(f.obs_dim, f.act_dim, f.max_subtrajectory_len)
            .and_then(|()| sub.validate_codes(f.latent_codes));
        let mut s = self.lock();
        let verdict = checked.and_then(|()| {
            if !s.actors.contains_key(&sub.actor_id) {
                return Err(Reject::UnknownActor);
            }
            match s.snapshot_version {
                Some(v) if sub.version <= v => {}
                _ => return Err(Reject::UnknownVersion),
            }
            if sub.version + f.max_version_lag < s.state.version {
                return Err(Reject::StaleVersion);
            }
            Ok(())
        });
        if let Err(r) = verdict {
            *s.rejected.entry(r).or_default() += 1;
            if r == Reject::StaleVersion
                && let Some(a) = s.actors.get_mut(&sub.actor_id)
            {
                a.stale_transitions += sub.len() as u64;
                a.last_seen = Instant::now();
            }
            return Err(r);
        }
        let n = sub.len() as u64;
        let phase = s.state.phase;
        let lagged = sub.version < s.state.version;
        let slot = s.actors[&sub.actor_id].slot;
        let lockstep = f.lockstep_actors > 0;
        let slot_done = lockstep && s.has_quota(f, slot);
        let a = s.actors.get_mut(&sub.actor_id).expect("checked above");
        a.last_seen = Instant::now();
        if phase != Phase::Collecting || slot_done {
            a.surplus_transitions += n;
            s.surplus_transitions += n;
            return Ok(Offer::Surplus);
        }
        a.transitions += n;
        a.subtrajectories += 1;
        a.transitions_this_iteration += n;
        if lagged {
            s.lagged_transitions += n;
        }
        s.transitions_this_iteration += n;
        s.transitions_total += n;
        *s.slot_transitions.entry(slot).or_default() += n;
        s.accepted.push(sub);
        let full = if lockstep {
            (0..f.lockstep_actors).all(|k| s.has_quota(f, k))
        } else {
            s.transitions_this_iteration >= f.transitions_per_iteration
        };
        if full {
            if lockstep {
                // Slot order, each slot's in the order it sent them: the batch no longer
                // depends on how the actors' messages interleaved.
                let HubState {
                    accepted, actors, ..
                } = &mut *s;
                accepted.sort_by_key(|x| actors.get(&x.actor_id).map_or(u32::MAX, |a| a.slot));
            }
            s.state.phase = Phase::Updating;
            let el = s.collect_started.elapsed().as_secs_f64();
            s.last_collect_s = el;
            s.transitions_per_s = s.transitions_this_iteration as f64 / el.max(1e-9);
            let st = s.state;
            drop(s);
            self.state_tx.send_replace(st);
            self.full.notify_all();
        }
        Ok(Offer::Accepted)
    }

    /// Opens collection for `state.version` (the newest published snapshot).
    pub fn begin_collection(&self, iteration: u64, iterations: u64) {
        let mut s = self.lock();
        s.state = LearnerState {
            phase: Phase::Collecting,
            version: s.snapshot_version.unwrap_or(0),
            iteration,
            iterations,
        };
        s.accepted.clear();
        s.transitions_this_iteration = 0;
        s.slot_transitions.clear();
        for a in s.actors.values_mut() {
            a.transitions_this_iteration = 0;
        }
        s.collect_started = Instant::now();
        let st = s.state;
        drop(s);
        self.state_tx.send_replace(st);
    }

    /// Waits until the iteration has its transitions; `None` when asked to stop first.
    pub fn wait_full(&self) -> Option<Vec<Subtrajectory>> {
        let mut s = self.lock();
        loop {
            if self.stopping() {
                return None;
            }
            if s.state.phase == Phase::Updating {
                return Some(std::mem::take(&mut s.accepted));
            }
            s = self
                .full
                .wait_timeout(s, Duration::from_millis(200))
                .unwrap()
                .0;
        }
    }

    /// Records warm-start progress; the phase is WarmStart until it is `done`.
    pub fn warm_start_progress(&self, progress: WarmStart) {
        let mut s = self.lock();
        s.warm_start = Some(progress);
        if !progress.done && s.state.phase != Phase::Finished {
            s.state.phase = Phase::WarmStart;
        } else if progress.done && s.state.phase == Phase::WarmStart {
            s.state.phase = Phase::Updating;
        } else {
            return;
        }
        let st = s.state;
        drop(s);
        self.state_tx.send_replace(st);
    }

    pub fn publish(&self, snapshot: Snapshot) {
        let mut s = self.lock();
        s.snapshot_version = Some(snapshot.version);
        drop(s);
        self.snapshot_tx.send_replace(Some(Arc::new(snapshot)));
    }

    pub fn finish(&self) {
        let mut s = self.lock();
        s.state.phase = Phase::Finished;
        s.state.iteration = s.completed;
        if let Some(v) = s.snapshot_version {
            s.state.version = v;
        }
        let st = s.state;
        drop(s);
        self.state_tx.send_replace(st);
    }

    pub fn status(&self) -> proto::StatusReply {
        let s = self.lock();
        let f = &self.facts;
        let mut rejected: Vec<proto::RejectCount> = s
            .rejected
            .iter()
            .map(|(r, &count)| proto::RejectCount {
                reason: r.name().into(),
                count,
            })
            .collect();
        if s.lagged_transitions > 0 {
            rejected.push(proto::RejectCount {
                reason: "lagged_transitions_accepted".into(),
                count: s.lagged_transitions,
            });
        }
        proto::StatusReply {
            run_id: f.run_id.clone(),
            env: f.env.clone(),
            method: f.method.clone(),
            policy_kind: f.policy_kind.clone(),
            state: Some(s.state.into()),
            snapshot_version: s.snapshot_version,
            transitions_this_iteration: s.transitions_this_iteration,
            transitions_per_iteration: f.transitions_per_iteration,
            transitions_total: s.transitions_total,
            surplus_transitions: s.surplus_transitions,
            actors: s
                .actors
                .iter()
                .map(|(&id, a)| proto::ActorStatus {
                    actor_id: id,
                    slot: a.slot,
                    transport: a.transport.clone(),
                    host: a.host.clone(),
                    pid: a.pid,
                    num_envs: a.num_envs,
                    transitions: a.transitions,
                    subtrajectories: a.subtrajectories,
                    transitions_this_iteration: a.transitions_this_iteration,
                    last_seen_s: a.last_seen.elapsed().as_secs_f64(),
                    surplus_transitions: a.surplus_transitions,
                    stale_transitions: a.stale_transitions,
                    quota: f.quota(a.slot),
                    live: a.holds_slot(),
                })
                .collect(),
            rejected,
            last_update: Some(step_stats_message(&s.last_update)),
            transitions_per_s: s.transitions_per_s,
            updates_per_s: s.updates_per_s,
            uptime_s: self.started.elapsed().as_secs_f64(),
            seed: f.seed,
            last_collect_s: s.last_collect_s,
            last_update_s: s.last_update_s,
            last_evaluation: s.last_evaluation.as_ref().map(|e| proto::Evaluation {
                version: e.version,
                score: e.score,
                entropy: e.entropy,
                mmd: e.mmd,
                episodes: e.episodes,
            }),
            updates_per_iteration: f.updates_per_iteration,
            warm_start: s.warm_start,
            lockstep_actors: f.lockstep_actors,
            unauthenticated_calls: self.unauthenticated.load(Ordering::Relaxed),
        }
    }
}

/// The status message's copy of the last update's statistics.
fn step_stats_message(s: &StepStats) -> proto::StepStats {
    proto::StepStats {
        loss: s.loss,
        l_expert: s.l_expert,
        l_generated: s.l_generated,
        gap_expert: s.gap_expert,
        gap_generated: s.gap_generated,
        grad_norm: s.grad_norm,
        arg_expert: s.terms.arg_expert.to_vec(),
        arg_generated: s.terms.arg_generated.to_vec(),
        saturated_expert: s.terms.saturated_expert,
        saturated_generated: s.terms.saturated_generated,
        grad_norm_expert: s.terms.grad_norm_expert,
        grad_norm_generated: s.terms.grad_norm_generated,
        kappa_generated: s.terms.kappa_generated,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts(lockstep_actors: u32, transitions_per_iteration: u64) -> RunFacts {
        RunFacts {
            run_id: "test".into(),
            env: "maze2d-medium-v1".into(),
            obs_dim: 4,
            act_dim: 2,
            seed: 0,
            model_json: String::new(),
            method: "dpail".into(),
            policy_kind: String::new(),
            gaussian_json: String::new(),
            normalizer_json: String::new(),
            max_subtrajectory_len: 4096,
            shm_prefix: String::new(),
            transitions_per_iteration,
            updates_per_iteration: 1,
            max_version_lag: 0,
            lockstep_actors,
            latent_codes: 0,
        }
    }

    fn register(hub: &Hub, slot: u32) -> Result<u32, String> {
        register_as(hub, Some(slot))
            .map(|(id, _)| id)
            .map_err(|e| e.to_string())
    }

    fn register_as(hub: &Hub, slot: Option<u32>) -> Result<(u32, u32), RegisterError> {
        hub.register(&proto::RegisterRequest {
            env: "maze2d-medium-v1".into(),
            obs_dim: 4,
            act_dim: 2,
            transport: "grpc".into(),
            num_envs: 1,
            host: "here".into(),
            pid: 1,
            slot,
        })
    }

    /// A subtrajectory of `t` transitions whose first state's x names it.
    fn sub(actor_id: u32, t: usize, tag: f32) -> Subtrajectory {
        let mut states = vec![0.0; t * 4];
        states[0] = tag;
        Subtrajectory {
            actor_id,
            version: 0,
            seed: 0,
            obs_dim: 4,
            act_dim: 2,
            states,
            actions: vec![0.0; t * 2],
            episode_starts: vec![],
            terminal_ends: vec![],
            episode_codes: vec![],
        }
    }

    fn collecting(f: RunFacts) -> Arc<Hub> {
        let hub = Hub::new(
            f,
            LearnerState {
                phase: Phase::Updating,
                version: 0,
                iteration: 0,
                iterations: 1,
            },
            0,
        );
        hub.publish(Snapshot {
            version: 0,
            bytes: vec![],
        });
        hub.begin_collection(0, 1);
        hub
    }

    #[test]
    fn the_learner_gives_free_slots_and_refuses_one_a_live_actor_holds() {
        let hub = collecting(facts(2, 100));
        let (a, slot_a) = register_as(&hub, None).unwrap();
        let (b, slot_b) = register_as(&hub, None).unwrap();
        assert_eq!((slot_a, slot_b), (0, 1));
        assert_ne!(a, b);
        // Both lockstep slots are held (registered moments ago, watch not open yet).
        assert!(matches!(
            register_as(&hub, None),
            Err(RegisterError::NoFreeSlot { last: 1 })
        ));
        let held = register_as(&hub, Some(0)).unwrap_err();
        assert!(matches!(held, RegisterError::SlotHeld { slot: 0, actor_id, .. } if actor_id == a));
        assert!(held.is_transient());
        // Actor a's watch stream opens, then ends (it died): its slot is free again, and the
        // next actor asking for no slot in particular gets it.
        hub.watch_started(a);
        assert!(register_as(&hub, Some(0)).is_err());
        hub.watch_ended(a);
        let (c, slot_c) = register_as(&hub, None).unwrap();
        assert_eq!(slot_c, 0);
        let status = hub.status();
        let live: Vec<(u32, bool)> = status.actors.iter().map(|x| (x.actor_id, x.live)).collect();
        assert_eq!(live, vec![(a, false), (b, true), (c, true)]);
        // Without lockstep, the lowest free slot of any number.
        let open = collecting(facts(0, 100));
        for want in 0..3 {
            assert_eq!(register_as(&open, None).unwrap().1, want);
        }
        assert!(!RegisterError::NoQuota { slot: 3, last: 1 }.is_transient());
    }

    #[test]
    fn quotas_split_the_iteration_evenly_and_sum_to_it() {
        let f = facts(3, 1000);
        assert_eq!((f.quota(0), f.quota(1), f.quota(2)), (334, 333, 333));
        assert_eq!(f.quota(3), 0, "a slot beyond the lockstep set owes nothing");
        assert_eq!(facts(0, 1000).quota(0), 0, "first come: no quotas");
        for (n, m) in [(1, 7), (2, 3000), (4, 5001), (7, 7)] {
            let f = facts(n, m);
            assert_eq!((0..n).map(|k| f.quota(k)).sum::<u64>(), m, "{n} slots, {m}");
        }
    }

    #[test]
    fn lockstep_waits_for_every_slot_and_orders_the_batch_by_slot() {
        let hub = collecting(facts(2, 100));
        assert!(register(&hub, 2).unwrap_err().contains("slots 0..1"));
        let b = register(&hub, 1).unwrap();
        let a = register(&hub, 0).unwrap();
        // Slot 1 runs ahead: once its 50 are in, more from it are surplus and the iteration
        // stays open until slot 0 has sent its quota.
        assert_eq!(hub.offer(sub(b, 32, 10.0)), Ok(Offer::Accepted));
        assert_eq!(hub.offer(sub(b, 32, 11.0)), Ok(Offer::Accepted));
        assert_eq!(hub.offer(sub(b, 32, 12.0)), Ok(Offer::Surplus));
        assert_eq!(hub.offer(sub(a, 32, 0.0)), Ok(Offer::Accepted));
        assert_eq!(hub.lock().state.phase, Phase::Collecting);
        assert_eq!(hub.offer(sub(a, 32, 1.0)), Ok(Offer::Accepted));
        assert_eq!(hub.lock().state.phase, Phase::Updating);
        let batch = hub.wait_full().unwrap();
        let tags: Vec<f32> = batch.iter().map(|s| s.states[0]).collect();
        assert_eq!(tags, [0.0, 1.0, 10.0, 11.0]);
        assert_eq!(hub.lock().surplus_transitions, 32);
        let st = hub.status();
        assert_eq!(st.lockstep_actors, 2);
        let quotas: Vec<(u32, u64, u64)> = st
            .actors
            .iter()
            .map(|a| (a.slot, a.quota, a.transitions_this_iteration))
            .collect();
        assert_eq!(quotas, [(1, 50, 64), (0, 50, 64)]);
    }

    #[test]
    fn first_come_takes_any_actor_until_the_iteration_is_full() {
        let hub = collecting(facts(0, 64));
        let b = register(&hub, 7).unwrap();
        let a = register(&hub, 0).unwrap();
        assert_eq!(hub.offer(sub(b, 32, 10.0)), Ok(Offer::Accepted));
        assert_eq!(hub.offer(sub(b, 32, 11.0)), Ok(Offer::Accepted));
        assert_eq!(hub.lock().state.phase, Phase::Updating);
        assert_eq!(hub.offer(sub(a, 32, 0.0)), Ok(Offer::Surplus));
        let tags: Vec<f32> = hub
            .wait_full()
            .unwrap()
            .iter()
            .map(|s| s.states[0])
            .collect();
        assert_eq!(tags, [10.0, 11.0]);
    }
}
