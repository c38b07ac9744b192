//! The learner's Prometheus metrics: `GET /metrics` on `--metrics-listen`, in the Prometheus
//! text format (prometheus-client's encoder). The figures are read from the hub at each scrape,
//! the same ones `dpail status` shows, so the two never disagree and nothing in the training
//! loop is instrumented twice.

use std::fmt;
use std::sync::Arc;

use dpail_metrics::{counter, counter_family, gauge};
use prometheus_client::collector::Collector;
use prometheus_client::encoding::DescriptorEncoder;
use prometheus_client::registry::Registry;

use crate::hub::Hub;

/// Reads the hub's status at each scrape.
struct HubCollector {
    hub: Arc<Hub>,
}

impl fmt::Debug for HubCollector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HubCollector").finish_non_exhaustive()
    }
}

impl Collector for HubCollector {
    fn encode(&self, mut enc: DescriptorEncoder) -> fmt::Result {
        let s = self.hub.status();
        let st = s.state.unwrap_or_default();
        let e = &mut enc;
        gauge(
            e,
            "dpail_learner_iteration",
            "Iterations done",
            st.iteration as i64,
        )?;
        gauge(
            e,
            "dpail_learner_iterations",
            "Iterations of the run",
            st.iterations as i64,
        )?;
        gauge(
            e,
            "dpail_learner_snapshot_version",
            "Newest published snapshot version (-1: none yet)",
            s.snapshot_version.map_or(-1, |v| v as i64),
        )?;
        gauge(
            e,
            "dpail_learner_phase",
            "0 starting, 1 warm start, 2 collecting, 3 updating, 4 finished",
            phase_code(st.phase),
        )?;
        counter(
            e,
            "dpail_learner_transitions_accepted",
            "Transitions accepted into training batches",
            s.transitions_total,
        )?;
        counter(
            e,
            "dpail_learner_surplus_transitions",
            "Valid transitions that came after their iteration was full",
            s.surplus_transitions,
        )?;
        counter_family(
            e,
            "dpail_learner_subtrajectories_refused",
            "Subtrajectories refused, by reason",
            s.rejected
                .iter()
                .map(|r| (vec![("reason", r.reason.clone())], r.count)),
        )?;
        counter(
            e,
            "dpail_learner_unauthenticated_calls",
            "Calls refused for a missing or wrong bearer token",
            s.unauthenticated_calls,
        )?;
        gauge(
            e,
            "dpail_learner_last_collect_seconds",
            "Wall-clock of the last iteration's collection",
            s.last_collect_s,
        )?;
        gauge(
            e,
            "dpail_learner_last_update_seconds",
            "Wall-clock of the last iteration's updates",
            s.last_update_s,
        )?;
        gauge(
            e,
            "dpail_learner_updates_per_second",
            "Update steps per second in the last iteration",
            s.updates_per_s,
        )?;
        gauge(
            e,
            "dpail_learner_transitions_per_second",
            "Transitions accepted per second in the last collection",
            s.transitions_per_s,
        )?;
        let live = s.actors.iter().filter(|a| a.live).count() as i64;
        gauge(
            e,
            "dpail_learner_actors_connected",
            "Actors holding a slot (watch stream open)",
            live,
        )?;
        counter_family(
            e,
            "dpail_learner_actor_transitions",
            "Transitions accepted per actor",
            s.actors.iter().filter(|a| a.live).map(|a| {
                let labels = vec![
                    ("actor_id", a.actor_id.to_string()),
                    ("slot", a.slot.to_string()),
                ];
                (labels, a.transitions)
            }),
        )?;
        if let Some(u) = s.last_update {
            gauge(
                e,
                "dpail_learner_loss",
                "Mean loss of the last iteration's updates",
                u.loss,
            )?;
        }
        Ok(())
    }
}

fn phase_code(p: i32) -> i64 {
    use dpail_proto::Phase;
    match Phase::try_from(p).unwrap_or(Phase::Unspecified) {
        Phase::Unspecified => 0,
        Phase::WarmStart => 1,
        Phase::Collecting => 2,
        Phase::Updating => 3,
        Phase::Finished => 4,
    }
}

/// The registry a scrape encodes.
pub fn registry(hub: Arc<Hub>) -> Registry {
    let mut r = Registry::default();
    r.register_collector(Box::new(HubCollector { hub }));
    r
}

pub use dpail_metrics::{scrape, serve};
