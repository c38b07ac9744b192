//! The gRPC face of the learner: registration, subtrajectory ingest, snapshot and state
//! watch, status.

use std::pin::Pin;
use std::sync::Arc;

use dpail_proto::{self as proto, learner_server::Learner, watch_event::Event};
use dpail_transport::{Phase, Reject, Subtrajectory};
use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use crate::hub::{Hub, Offer};

pub struct LearnerService {
    pub hub: Arc<Hub>,
    pub chunk_bytes: usize,
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send + 'static>>;

/// The status a refused subtrajectory ends its stream with: the reason's stable name first.
fn refusal(r: Reject, sub: &Subtrajectory) -> Status {
    let msg = format!(
        "subtrajectory refused: {}: actor {}, version {}, {} transitions",
        r.name(),
        sub.actor_id,
        sub.version,
        sub.len()
    );
    match r {
        Reject::UnknownActor => Status::failed_precondition(msg),
        Reject::Oversized | Reject::TooLong => Status::out_of_range(msg),
        _ => Status::invalid_argument(msg),
    }
}

/// Actor `id`'s open watch stream, as the hub counts it.
struct Watcher {
    hub: Arc<Hub>,
    id: u32,
}

impl Watcher {
    fn new(hub: Arc<Hub>, id: u32) -> Self {
        hub.watch_started(id);
        Self { hub, id }
    }
}

impl Drop for Watcher {
    fn drop(&mut self) {
        self.hub.watch_ended(self.id);
    }
}

#[tonic::async_trait]
impl Learner for LearnerService {
    async fn register(
        &self,
        req: Request<proto::RegisterRequest>,
    ) -> Result<Response<proto::RegisterReply>, Status> {
        let req = req.into_inner();
        let (id, slot) = self.hub.register(&req).map_err(|e| {
            tracing::warn!(host = %req.host, pid = req.pid, "registration refused: {e}");
            if e.is_transient() {
                Status::resource_exhausted(e.to_string())
            } else {
                Status::failed_precondition(e.to_string())
            }
        })?;
        tracing::info!(
            actor = id,
            slot,
            host = %req.host,
            pid = req.pid,
            transport = %req.transport,
            envs = req.num_envs,
            "actor registered"
        );
        let f = &self.hub.facts;
        Ok(Response::new(proto::RegisterReply {
            actor_id: id,
            run_id: f.run_id.clone(),
            seed: f.seed,
            model_json: f.model_json.clone(),
            normalizer_json: f.normalizer_json.clone(),
            policy_kind: f.policy_kind.clone(),
            gaussian_json: f.gaussian_json.clone(),
            max_subtrajectory_len: f.max_subtrajectory_len as u32,
            shm_prefix: f.shm_prefix.clone(),
            quota: f.quota(slot),
            slot,
        }))
    }

    type PushSubtrajectoriesStream = BoxStream<proto::PushAck>;

    async fn push_subtrajectories(
        &self,
        req: Request<Streaming<proto::SubtrajectoryMessage>>,
    ) -> Result<Response<Self::PushSubtrajectoriesStream>, Status> {
        let mut inbound = req.into_inner();
        let hub = self.hub.clone();
        let (tx, rx) = mpsc::channel(4);
        tokio::spawn(async move {
            loop {
                let msg = match inbound.message().await {
                    Ok(Some(m)) => m,
                    Ok(None) => return,
                    Err(status) => {
                        // Too big for the decoder: tonic refuses it before we see it.
                        if matches!(
                            status.code(),
                            tonic::Code::ResourceExhausted | tonic::Code::OutOfRange
                        ) {
                            hub.count_reject(Reject::Oversized);
                            let _ = tx
                                .send(Err(Status::out_of_range(format!(
                                    "subtrajectory refused: oversized: {}",
                                    status.message()
                                ))))
                                .await;
                        }
                        return;
                    }
                };
                let sub = Subtrajectory::from(msg);
                let ack = match hub.offer(sub.clone()) {
                    Ok(offer) => proto::PushAck {
                        accepted: offer == Offer::Accepted,
                        reject_reason: if offer == Offer::Surplus {
                            "surplus".into()
                        } else {
                            String::new()
                        },
                        state: Some(hub.state().into()),
                    },
                    // A race at a version change, not a broken actor: acknowledge and go on.
                    Err(Reject::StaleVersion) => proto::PushAck {
                        accepted: false,
                        reject_reason: Reject::StaleVersion.name().into(),
                        state: Some(hub.state().into()),
                    },
                    Err(r) => {
                        tracing::warn!(
                            actor = sub.actor_id,
                            reason = r.name(),
                            "subtrajectory refused"
                        );
                        let _ = tx.send(Err(refusal(r, &sub))).await;
                        return;
                    }
                };
                if tx.send(Ok(ack)).await.is_err() {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    type WatchStream = BoxStream<proto::WatchEvent>;

    async fn watch(
        &self,
        req: Request<proto::WatchRequest>,
    ) -> Result<Response<Self::WatchStream>, Status> {
        let req = req.into_inner();
        let mut state_rx = self.hub.subscribe_state();
        let mut snap_rx = self.hub.subscribe_snapshots();
        let chunk_bytes = self.chunk_bytes;
        let (tx, rx) = mpsc::channel(8);
        // An actor holds its slot while this stream is open; the guard lets it go however the
        // task ends (the actor left, its connection dropped, the run finished).
        let watcher = (req.actor_id != 0).then(|| Watcher::new(self.hub.clone(), req.actor_id));
        tokio::spawn(async move {
            let _watcher = watcher;
            let mut have = req.have_version;
            loop {
                let state = *state_rx.borrow_and_update();
                let ev = proto::WatchEvent {
                    event: Some(Event::State(state.into())),
                };
                if tx.send(Ok(ev)).await.is_err() {
                    return;
                }
                if req.snapshots {
                    let snap = snap_rx.borrow_and_update().clone();
                    if let Some(snap) = snap
                        && have.is_none_or(|h| snap.version > h)
                    {
                        for c in dpail_transport::convert::snapshot_chunks(&snap, chunk_bytes) {
                            let ev = proto::WatchEvent {
                                event: Some(Event::Chunk(c)),
                            };
                            if tx.send(Ok(ev)).await.is_err() {
                                return;
                            }
                        }
                        have = Some(snap.version);
                    }
                }
                if state.phase == Phase::Finished {
                    return;
                }
                tokio::select! {
                    r = state_rx.changed() => if r.is_err() { return },
                    r = snap_rx.changed(), if req.snapshots => if r.is_err() { return },
                    _ = tx.closed() => return,
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn report_evaluation(
        &self,
        req: Request<proto::Evaluation>,
    ) -> Result<Response<proto::ReportReply>, Status> {
        let e = req.into_inner();
        if !(e.score.is_finite() && e.entropy.is_finite() && e.mmd.is_finite()) {
            return Err(Status::invalid_argument(
                "evaluation figures must be finite",
            ));
        }
        tracing::info!(
            version = e.version,
            score = e.score,
            entropy = e.entropy,
            "evaluation reported"
        );
        self.hub.record_evaluation(crate::hub::Evaluation {
            version: e.version,
            score: e.score,
            entropy: e.entropy,
            mmd: e.mmd,
            episodes: e.episodes,
        });
        Ok(Response::new(proto::ReportReply {}))
    }

    async fn status(
        &self,
        _req: Request<proto::StatusRequest>,
    ) -> Result<Response<proto::StatusReply>, Status> {
        Ok(Response::new(self.hub.status()))
    }
}
