//! The learner's Prometheus metrics: `GET /metrics` on `--metrics-listen`, in the Prometheus
//! text format (prometheus-client's encoder). The figures are read from the hub at each scrape,
//! the same ones `dpail status` shows, so the two never disagree and nothing in the training
//! loop is instrumented twice.

use std::fmt;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use prometheus_client::collector::Collector;
use prometheus_client::encoding::{DescriptorEncoder, EncodeMetric};
use prometheus_client::metrics::counter::ConstCounter;
use prometheus_client::metrics::gauge::ConstGauge;
use prometheus_client::registry::Registry;
use tokio::net::TcpListener;

use crate::hub::Hub;

/// Reads the hub's status at each scrape.
struct HubCollector {
    hub: Arc<Hub>,
    unauthenticated: Arc<AtomicU64>,
}

impl fmt::Debug for HubCollector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("HubCollector").finish_non_exhaustive()
    }
}

fn gauge<N>(enc: &mut DescriptorEncoder, name: &str, help: &str, v: N) -> fmt::Result
where
    ConstGauge<N>: EncodeMetric,
{
    let g = ConstGauge::new(v);
    g.encode(enc.encode_descriptor(name, help, None, g.metric_type())?)
}

/// A counter (the encoder appends `_total` to the name).
fn counter(enc: &mut DescriptorEncoder, name: &str, help: &str, v: u64) -> fmt::Result {
    let c = ConstCounter::new(v);
    c.encode(enc.encode_descriptor(name, help, None, c.metric_type())?)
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
        {
            let c = ConstCounter::new(0u64);
            let mut fam = e.encode_descriptor(
                "dpail_learner_subtrajectories_refused",
                "Subtrajectories refused, by reason",
                None,
                c.metric_type(),
            )?;
            for r in &s.rejected {
                ConstCounter::new(r.count)
                    .encode(fam.encode_family(&[("reason", r.reason.as_str())])?)?;
            }
        }
        counter(
            e,
            "dpail_learner_unauthenticated_calls",
            "Calls refused for a missing or wrong bearer token",
            self.unauthenticated.load(Ordering::Relaxed),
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
        {
            let c = ConstCounter::new(0u64);
            let mut fam = e.encode_descriptor(
                "dpail_learner_actor_transitions",
                "Transitions accepted per actor",
                None,
                c.metric_type(),
            )?;
            for a in s.actors.iter().filter(|a| a.live) {
                let (id, slot) = (a.actor_id.to_string(), a.slot.to_string());
                ConstCounter::new(a.transitions).encode(
                    fam.encode_family(&[("actor_id", id.as_str()), ("slot", slot.as_str())])?,
                )?;
            }
        }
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
pub fn registry(hub: Arc<Hub>, unauthenticated: Arc<AtomicU64>) -> Registry {
    let mut r = Registry::default();
    r.register_collector(Box::new(HubCollector {
        hub,
        unauthenticated,
    }));
    r
}

/// The text of one scrape.
pub fn scrape(registry: &Registry) -> String {
    let mut out = String::new();
    // Writing into a String cannot fail; a collector error would leave a partial page.
    if let Err(e) = prometheus_client::encoding::prometheus_text::encode(&mut out, registry) {
        tracing::warn!("encoding the metrics: {e}");
    }
    out
}

/// Serves `GET /metrics` on `listener` until `stop` resolves.
pub async fn serve(
    listener: TcpListener,
    registry: Registry,
    stop: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let registry = Arc::new(registry);
    let app = axum::Router::new().route(
        "/metrics",
        axum::routing::get(move || {
            let registry = registry.clone();
            async move {
                (
                    [(
                        axum::http::header::CONTENT_TYPE,
                        "text/plain; version=0.0.4; charset=utf-8",
                    )],
                    scrape(&registry),
                )
            }
        }),
    );
    axum::serve(listener, app)
        .with_graceful_shutdown(stop)
        .await
}
