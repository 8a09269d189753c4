//! The learner's gRPC endpoint: decodes and checks unrolls into the ingress queue, serves
//! the boards, and counts what it refuses. One tokio runtime on its own threads, so the
//! learner's own loop stays synchronous.

use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use proto::v1::{self, learner_server};

use crate::TransportError;
use crate::admission::{Admission, Live};
use crate::board::{EvalBoard, NextEval, PolicyBoard, RunState};
use crate::codec::{self, UnrollShape};
use crate::grpc::security::ServerTls;
use crate::grpc::{BearerCheck, Server, StandardRoutes, head_to_wire, tuned_server};
use crate::queue::UnrollQueue;

/// The longest a long-poll RPC waits before answering "nothing new".
const MAX_WAIT: Duration = Duration::from_secs(30);

/// How long an unroll stream waits for room in a full queue (holding its actor back through
/// HTTP/2 flow control) before the queue's oldest unroll is dropped for it: a learner that
/// pauses (checkpoint, eval hand-off) for longer gets fresh unrolls when it comes back.
pub const DEFAULT_ROOM_PATIENCE: Duration = Duration::from_secs(1);

/// What the learner tells a joining actor.
#[derive(Clone, Debug)]
pub struct JoinInfo {
    pub config_toml: String,
    pub envs_per_actor: usize,
    pub unroll_len: usize,
    pub run_id: String,
    /// The shared-memory ingress actors on this host may publish to
    /// ([`crate::shm::Ingress::service`]).
    pub shm_service: Option<String>,
    /// PPO's shards (0: IMPALA); see `JoinReply.ppo_shards`.
    pub ppo_shards: u32,
}

/// Numbers the learner loop updates for `Status`.
#[derive(Debug, Default)]
pub struct LearnerGauges {
    pub global_step: AtomicU64,
    /// f64 bits.
    frames_per_s: AtomicU64,
}

impl LearnerGauges {
    pub fn set_frames_per_s(&self, fps: f64) {
        self.frames_per_s.store(fps.to_bits(), Ordering::Relaxed);
    }

    pub fn frames_per_s(&self) -> f64 {
        f64::from_bits(self.frames_per_s.load(Ordering::Relaxed))
    }
}

/// Everything the endpoint serves.
#[derive(Clone)]
pub struct LearnerEndpoint {
    pub queue: Arc<UnrollQueue>,
    pub policy: Arc<PolicyBoard>,
    pub evals: Arc<EvalBoard>,
    pub gauges: Arc<LearnerGauges>,
    /// Who may stream; shared with the shared-memory ingress.
    pub admission: Arc<Admission>,
    pub shape: UnrollShape,
    pub join: JoinInfo,
    /// Clients must send `authorization: Bearer <token>` when set.
    pub token: Option<String>,
    /// Serve TLS with this certificate when set.
    pub tls: Option<ServerTls>,
    /// The latest checkpoint directory (for the `Checkpoint` RPC).
    pub checkpoint: Arc<Mutex<Option<String>>>,
    /// How long a stream waits for room in a full queue before the oldest unroll is dropped
    /// ([`DEFAULT_ROOM_PATIENCE`]; zero drops at once).
    pub room_patience: Duration,
}

impl LearnerEndpoint {
    /// What the `Status` RPC answers (and the metrics endpoint renders).
    pub fn status(&self) -> v1::LearnerStatus {
        let c = &self.queue.counters;
        v1::LearnerStatus {
            version: Some(head_to_wire(self.policy.head())),
            global_step: self.gauges.global_step.load(Ordering::Relaxed),
            frames_per_s: self.gauges.frames_per_s(),
            queue_depth: self.queue.len() as u32,
            queue_capacity: self.queue.capacity() as u32,
            unrolls_accepted: c.accepted.load(Ordering::Relaxed),
            unrolls_rejected: c.rejected.load(Ordering::Relaxed),
            dropped_oldest: c.dropped_oldest.load(Ordering::Relaxed),
            dropped_stale: c.dropped_stale.load(Ordering::Relaxed),
            actors_connected: self.admission.connected(),
            evals_pending: self.evals.pending() as u32,
            mean_policy_lag: c.mean_policy_lag(),
            epoch: self.admission.epoch(),
        }
    }
}

/// The service state behind the endpoint.
struct Service {
    endpoint: LearnerEndpoint,
}

/// Starts the endpoint on `addr` (port 0 picks a free one; see [`Server::addr`]).
pub fn serve(endpoint: LearnerEndpoint, addr: SocketAddr) -> Result<Server, TransportError> {
    let check = BearerCheck::new(endpoint.token.clone());
    let server = tuned_server(endpoint.tls.as_ref())?;
    let service = Service { endpoint };
    let svc = learner_server::LearnerServer::new(service)
        .max_decoding_message_size(crate::grpc::MAX_MESSAGE)
        .max_encoding_message_size(crate::grpc::MAX_MESSAGE);
    let svc = tonic::service::interceptor::InterceptedService::new(svc, move |r| check.check(r));
    let routes = StandardRoutes::new(
        tonic::service::Routes::new(svc),
        <learner_server::LearnerServer<Service> as tonic::server::NamedService>::NAME,
    )?;
    Server::start("learner", addr, move |incoming, shutdown| {
        Box::pin(routes.serve(server, incoming, shutdown))
    })
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl learner_server::Learner for Service {
    async fn join(&self, req: Request<v1::JoinRequest>) -> Result<Response<v1::JoinReply>, Status> {
        let req = req.into_inner();
        if req.protocol_version != proto::PROTOCOL_VERSION {
            return Err(Status::failed_precondition(format!(
                "protocol_version {} is not the learner's {}",
                req.protocol_version,
                proto::PROTOCOL_VERSION
            )));
        }
        let (actor_id, incarnation) = self.endpoint.admission.join();
        tracing::info!(
            actor_id,
            name = req.name,
            transport = req.transport,
            "actor joined"
        );
        let join = &self.endpoint.join;
        Ok(Response::new(v1::JoinReply {
            protocol_version: proto::PROTOCOL_VERSION,
            actor_id,
            incarnation,
            config_toml: join.config_toml.clone(),
            envs_per_actor: join.envs_per_actor as u32,
            unroll_len: join.unroll_len as u32,
            run_id: join.run_id.clone(),
            shm_service: join.shm_service.clone().unwrap_or_default(),
            ppo_shards: join.ppo_shards,
        }))
    }

    async fn stream_unrolls(
        &self,
        req: Request<Streaming<v1::Unroll>>,
    ) -> Result<Response<v1::UnrollSummary>, Status> {
        let mut stream = req.into_inner();
        let _live = Live::new(&self.endpoint.admission.streams);
        let queue = &self.endpoint.queue;
        let mut summary = v1::UnrollSummary::default();
        let mut next_seq: Option<(u64, u64, u64)> = None;
        while let Some(msg) = stream.next().await {
            let msg = msg?;
            let checked = self
                .check_origin(&msg, &mut next_seq)
                .and_then(|()| codec::decode(&msg, &self.endpoint.shape));
            match checked {
                Ok((unroll, origin)) => {
                    if !queue
                        .push_async(
                            unroll,
                            origin.position,
                            origin.shard,
                            self.endpoint.room_patience,
                        )
                        .await
                    {
                        // The queue closes as the curriculum ends (the run is over: end the
                        // stream cleanly, the summary says so) or as a failed learner goes.
                        if !self.run_finished() {
                            return Err(Status::unavailable("the learner is shutting down"));
                        }
                        break;
                    }
                    summary.accepted += 1;
                }
                Err(e) => {
                    queue.reject();
                    summary.rejected += 1;
                    tracing::warn!(actor_id = msg.actor_id, error = %e, "unroll rejected");
                    summary.last_error = e.to_string();
                }
            }
        }
        summary.run_finished = self.run_finished();
        Ok(Response::new(summary))
    }

    async fn get_policy(
        &self,
        req: Request<v1::PolicyRequest>,
    ) -> Result<Response<v1::Policy>, Status> {
        let req = req.into_inner();
        let wait = Duration::from_millis(u64::from(req.wait_ms)).min(MAX_WAIT);
        let board = &self.endpoint.policy;
        Ok(Response::new(
            match board.wait_newer_async(req.since_generation, wait).await {
                Some(p) => v1::Policy {
                    version: Some(head_to_wire(p.head)),
                    changed: true,
                    weights: p.weights,
                },
                None => v1::Policy {
                    version: Some(head_to_wire(board.head())),
                    changed: false,
                    weights: Default::default(),
                },
            },
        ))
    }

    async fn get_tape(&self, req: Request<v1::TapeRequest>) -> Result<Response<v1::Tape>, Status> {
        let req = req.into_inner();
        Ok(Response::new(
            match self.endpoint.policy.tape(req.position, req.shard) {
                Some(tape) => v1::Tape {
                    present: true,
                    tape: tape.to_bytes().into(),
                },
                None => v1::Tape::default(),
            },
        ))
    }

    type WatchPolicyStream = BoxStream<v1::PolicyVersion>;

    async fn watch_policy(
        &self,
        _req: Request<v1::WatchRequest>,
    ) -> Result<Response<Self::WatchPolicyStream>, Status> {
        let board = self.endpoint.policy.clone();
        let generations = tokio_stream::wrappers::WatchStream::new(board.subscribe());
        let heads = generations.map(move |_| Ok(head_to_wire(board.head())));
        Ok(Response::new(Box::pin(heads)))
    }

    async fn next_eval(
        &self,
        req: Request<v1::NextEvalRequest>,
    ) -> Result<Response<v1::EvalJob>, Status> {
        let req = req.into_inner();
        let after = u64::try_from(req.after_index).ok();
        let wait = Duration::from_millis(u64::from(req.wait_ms)).min(MAX_WAIT);
        let next = self.endpoint.evals.next_after_async(after, wait).await;
        Ok(Response::new(match next {
            NextEval::Job(job) => v1::EvalJob {
                ready: true,
                eval_index: job.eval_index,
                global_step: job.global_step,
                iteration: job.iteration,
                train_task: job.train_task as u32,
                cycle: job.cycle,
                policy_version: job.policy_version,
                weights: job.weights,
                finished: false,
                epoch: self.endpoint.admission.epoch(),
            },
            NextEval::NotYet => v1::EvalJob {
                epoch: self.endpoint.admission.epoch(),
                ..v1::EvalJob::default()
            },
            NextEval::Finished => v1::EvalJob {
                finished: true,
                epoch: self.endpoint.admission.epoch(),
                ..v1::EvalJob::default()
            },
        }))
    }

    async fn ack_eval(
        &self,
        req: Request<v1::AckEvalRequest>,
    ) -> Result<Response<v1::AckEvalReply>, Status> {
        let pending = self.endpoint.evals.ack(req.into_inner().eval_index);
        Ok(Response::new(v1::AckEvalReply {
            pending: pending as u32,
        }))
    }

    async fn status(
        &self,
        _req: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::LearnerStatus>, Status> {
        Ok(Response::new(self.endpoint.status()))
    }

    async fn checkpoint(
        &self,
        _req: Request<v1::CheckpointRequest>,
    ) -> Result<Response<v1::CheckpointReply>, Status> {
        let dir = self
            .endpoint
            .checkpoint
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .clone();
        match dir {
            Some(directory) => Ok(Response::new(v1::CheckpointReply { directory })),
            None => Err(Status::not_found("no checkpoint written yet")),
        }
    }
}

impl Service {
    /// Whether the learner has announced the end of its curriculum.
    fn run_finished(&self) -> bool {
        self.endpoint.policy.head().state == RunState::Finished
    }

    /// The SEED RL rule ([`Admission::check`]), and sequence numbers that run without gaps
    /// within one stream (HTTP/2 loses nothing, so a gap is a broken actor).
    fn check_origin(
        &self,
        msg: &v1::Unroll,
        next_seq: &mut Option<(u64, u64, u64)>,
    ) -> Result<(), TransportError> {
        let endpoint = &self.endpoint;
        endpoint
            .admission
            .check(msg, endpoint.policy.head().version)?;
        if let Some((actor, incarnation, seq)) = *next_seq
            && actor == msg.actor_id
            && incarnation == msg.incarnation
            && seq != msg.seq
        {
            return Err(TransportError::invalid(
                "seq",
                msg.seq,
                format!("the stream's next sequence number is {seq}"),
            ));
        }
        *next_seq = Some((msg.actor_id, msg.incarnation, msg.seq + 1));
        Ok(())
    }
}
