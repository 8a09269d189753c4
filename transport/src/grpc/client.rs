//! Blocking clients of the learner's endpoint, for actor and evaluator processes whose own
//! loops are synchronous: a small runtime drives the RPCs, the unroll stream runs as a task
//! on it, and calls block the caller's thread.

use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::runtime::Runtime;
use tokio::sync::{mpsc, oneshot};
use tokio_stream::wrappers::ReceiverStream;
use tonic::metadata::{Ascii, MetadataValue};
use tonic::service::Interceptor;
use tonic::service::interceptor::InterceptedService;
use tonic::transport::Channel;
use tonic::{Request, Status};

use crate::Unroll;
use nn::Policy;
use proto::v1::{self, learner_client::LearnerClient};

use crate::TransportError;
use crate::board::{EvalJob, NextEval};
use crate::codec::{self, Stamp};
use crate::grpc::security::ClientSecurity;
use crate::grpc::{MAX_MESSAGE, head_from_wire};
use crate::link::{EvalSource, EvalWork, PolicySource, PolicyUpdate, UnrollSink};
use crate::tape::TaskTape;

/// Turns `nn::wire` bytes into a policy the actor can act with.
pub type DecodePolicy =
    Box<dyn Fn(&[u8]) -> Result<Arc<dyn Policy>, String> + Send + Sync + 'static>;

/// Adds the bearer token to every request.
#[derive(Clone)]
pub struct Bearer(Option<MetadataValue<Ascii>>);

impl Bearer {
    pub fn new(token: Option<&str>) -> Result<Self, TransportError> {
        token
            .map(|t| {
                format!("Bearer {t}")
                    .parse::<MetadataValue<Ascii>>()
                    .map_err(|e| TransportError::invalid("token", "<hidden>", e))
            })
            .transpose()
            .map(Bearer)
    }
}

impl Interceptor for Bearer {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        if let Some(v) = &self.0 {
            req.metadata_mut().insert("authorization", v.clone());
        }
        Ok(req)
    }
}

type Client = LearnerClient<InterceptedService<Channel, Bearer>>;

/// A connection to a learner: one HTTP/2 connection for control RPCs, one for unrolls.
pub struct LearnerLink {
    runtime: Arc<Runtime>,
    control: Client,
    data: Client,
    addr: String,
}

impl LearnerLink {
    /// Connects to `addr` (`host:port` or `http://host:port`), retrying for up to
    /// `patience` while the learner is not up yet.
    pub fn connect(
        addr: &str,
        security: &ClientSecurity,
        patience: Duration,
    ) -> Result<Self, TransportError> {
        let connect_err = |reason: String| TransportError::Connect {
            addr: addr.to_owned(),
            reason,
        };
        let bearer = Bearer::new(security.token.as_deref())?;
        let endpoint = security
            .endpoint(addr)?
            .initial_stream_window_size(16 << 20)
            .initial_connection_window_size(64 << 20)
            .tcp_nodelay(true)
            .connect_timeout(Duration::from_secs(2));
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("learner-link")
            .enable_all()
            .build()?;
        let deadline = Instant::now() + patience;
        let mut backoff = Duration::from_millis(50);
        let channels = loop {
            let tried = runtime.block_on(async {
                Ok::<_, tonic::transport::Error>((
                    endpoint.connect().await?,
                    endpoint.connect().await?,
                ))
            });
            match tried {
                Ok(c) => break c,
                Err(e) if Instant::now() + backoff < deadline => {
                    tracing::debug!(addr, error = %e, "learner not reachable yet, retrying");
                    std::thread::sleep(backoff);
                    backoff = (backoff * 2).min(Duration::from_secs(1));
                }
                Err(e) => return Err(connect_err(format!("{e} (gave up after {patience:?})"))),
            }
        };
        let client = |ch: Channel| {
            LearnerClient::with_interceptor(ch, bearer.clone())
                .max_decoding_message_size(MAX_MESSAGE)
                .max_encoding_message_size(MAX_MESSAGE)
        };
        Ok(Self {
            control: client(channels.0),
            data: client(channels.1),
            runtime: Arc::new(runtime),
            addr: addr.to_owned(),
        })
    }

    pub fn addr(&self) -> &str {
        &self.addr
    }

    pub fn join(&self, name: &str, transport: &str) -> Result<v1::JoinReply, TransportError> {
        let mut c = self.control.clone();
        let req = v1::JoinRequest {
            name: name.to_owned(),
            protocol_version: proto::PROTOCOL_VERSION,
            transport: transport.to_owned(),
        };
        self.runtime
            .block_on(c.join(req))
            .map(tonic::Response::into_inner)
            .map_err(|s| TransportError::rpc("Join", s))
    }

    pub fn status(&self) -> Result<v1::LearnerStatus, TransportError> {
        let mut c = self.control.clone();
        self.runtime
            .block_on(c.status(v1::StatusRequest {}))
            .map(tonic::Response::into_inner)
            .map_err(|s| TransportError::rpc("Status", s))
    }

    /// Starts the unroll stream of a joined actor.
    pub fn unroll_sink(&self, join: &v1::JoinReply) -> GrpcUnrollSink {
        let (tx, rx) = mpsc::channel::<v1::Unroll>(4);
        let (done_tx, done_rx) = oneshot::channel();
        let mut data = self.data.clone();
        self.runtime.spawn(async move {
            let result = data.stream_unrolls(ReceiverStream::new(rx)).await;
            let _ = done_tx.send(result.map(tonic::Response::into_inner));
        });
        GrpcUnrollSink {
            tx: Some(tx),
            done: Some(done_rx),
            ended: None,
            stamp: Stamp::new(join),
        }
    }

    /// A policy source that decodes weights with `decode`.
    pub fn policy_source(&self, decode: DecodePolicy) -> GrpcPolicySource {
        GrpcPolicySource {
            runtime: self.runtime.clone(),
            client: self.control.clone(),
            decode,
        }
    }

    /// An evaluator's source of eval points that decodes their weights with `decode`.
    pub fn eval_source(&self, decode: DecodePolicy) -> GrpcEvalSource {
        GrpcEvalSource {
            link: LearnerLink {
                runtime: self.runtime.clone(),
                control: self.control.clone(),
                data: self.data.clone(),
                addr: self.addr.clone(),
            },
            decode,
        }
    }

    /// The next eval job after `after` (waiting up to `wait` on the learner).
    pub fn next_eval(
        &self,
        after: Option<u64>,
        wait: Duration,
    ) -> Result<NextEval, TransportError> {
        let mut c = self.control.clone();
        let req = v1::NextEvalRequest {
            after_index: after.map_or(-1, |a| a as i64),
            wait_ms: wait.as_millis() as u32,
        };
        let job = self
            .runtime
            .block_on(c.next_eval(req))
            .map_err(|s| TransportError::rpc("NextEval", s))?
            .into_inner();
        Ok(if job.ready {
            NextEval::Job(EvalJob {
                eval_index: job.eval_index,
                global_step: job.global_step,
                iteration: job.iteration,
                train_task: job.train_task as usize,
                cycle: job.cycle,
                policy_version: job.policy_version,
                weights: job.weights,
                epoch: job.epoch,
            })
        } else if job.finished {
            NextEval::Finished
        } else {
            NextEval::NotYet
        })
    }

    pub fn ack_eval(&self, eval_index: u64) -> Result<u32, TransportError> {
        let mut c = self.control.clone();
        self.runtime
            .block_on(c.ack_eval(v1::AckEvalRequest { eval_index }))
            .map(|r| r.into_inner().pending)
            .map_err(|s| TransportError::rpc("AckEval", s))
    }
}

/// An actor's unroll stream.
pub struct GrpcUnrollSink {
    tx: Option<mpsc::Sender<v1::Unroll>>,
    done: Option<oneshot::Receiver<Result<v1::UnrollSummary, Status>>>,
    /// The summary of a stream the learner ended early (the run finished), kept for
    /// [`GrpcUnrollSink::finish`].
    ended: Option<v1::UnrollSummary>,
    stamp: Stamp,
}

impl GrpcUnrollSink {
    /// Tags every unroll with PPO shard `shard`.
    pub fn with_shard(mut self, shard: u32) -> Self {
        self.stamp = self.stamp.with_shard(shard);
        self
    }

    /// Ends the stream and returns the learner's summary of it.
    pub fn finish(mut self) -> Result<v1::UnrollSummary, TransportError> {
        self.tx.take();
        match self.ended.take() {
            Some(summary) => Ok(summary),
            None => self.wait_done(),
        }
    }

    fn wait_done(&mut self) -> Result<v1::UnrollSummary, TransportError> {
        let done = self
            .done
            .take()
            .ok_or(TransportError::Closed("the unroll stream"))?;
        match done.blocking_recv() {
            Ok(Ok(summary)) => Ok(summary),
            Ok(Err(status)) => Err(TransportError::rpc("StreamUnrolls", status)),
            Err(_) => Err(TransportError::Closed("the unroll stream")),
        }
    }
}

impl UnrollSink for GrpcUnrollSink {
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError> {
        let msg = codec::encode(unroll, self.stamp.next(position));
        let tx = self
            .tx
            .as_ref()
            .ok_or(TransportError::Closed("the unroll stream"))?;
        if tx.blocking_send(msg).is_err() {
            // The stream task ended: report why.
            self.tx.take();
            return Err(match self.wait_done() {
                Ok(summary) if summary.run_finished => {
                    self.ended = Some(summary);
                    TransportError::RunFinished
                }
                Ok(summary) => TransportError::Invalid {
                    field: "stream",
                    value: format!("{} rejected", summary.rejected),
                    reason: format!("the learner closed the stream: {}", summary.last_error),
                },
                Err(e) => e,
            });
        }
        Ok(())
    }
}

/// Long-polls `GetPolicy` and decodes what arrives.
pub struct GrpcPolicySource {
    runtime: Arc<Runtime>,
    client: Client,
    decode: DecodePolicy,
}

impl PolicySource for GrpcPolicySource {
    fn newer(
        &mut self,
        since: u64,
        wait: Duration,
    ) -> Result<Option<PolicyUpdate>, TransportError> {
        let req = v1::PolicyRequest {
            since_generation: since,
            wait_ms: wait.as_millis() as u32,
        };
        let reply = self
            .runtime
            .block_on(self.client.get_policy(req))
            .map_err(|s| TransportError::rpc("GetPolicy", s))?
            .into_inner();
        if !reply.changed {
            return Ok(None);
        }
        let head = head_from_wire(&reply.version.unwrap_or_default());
        let policy = if reply.weights.is_empty() {
            None
        } else {
            Some(
                (self.decode)(&reply.weights).map_err(|reason| TransportError::Policy {
                    generation: head.generation,
                    reason,
                })?,
            )
        };
        Ok(Some((head, policy)))
    }

    fn tape(&mut self, position: u32, shard: u32) -> Result<Option<TaskTape>, TransportError> {
        let reply = self
            .runtime
            .block_on(self.client.get_tape(v1::TapeRequest { position, shard }))
            .map_err(|s| TransportError::rpc("GetTape", s))?
            .into_inner();
        reply
            .present
            .then(|| TaskTape::from_bytes(&reply.tape))
            .transpose()
    }
}

/// Eval jobs over `NextEval`/`AckEval`, their weights decoded on the template network.
pub struct GrpcEvalSource {
    link: LearnerLink,
    decode: DecodePolicy,
}

impl EvalSource for GrpcEvalSource {
    fn next(&mut self, after: Option<u64>, wait: Duration) -> Result<EvalWork, TransportError> {
        Ok(match self.link.next_eval(after, wait)? {
            NextEval::Job(job) => {
                let policy =
                    (self.decode)(&job.weights).map_err(|reason| TransportError::Invalid {
                        field: "eval_job.weights",
                        value: format!("eval point {}", job.eval_index),
                        reason,
                    })?;
                EvalWork::Job(job, policy)
            }
            NextEval::NotYet => EvalWork::NotYet,
            NextEval::Finished => EvalWork::Finished,
        })
    }

    fn still_current(&mut self, job: &EvalJob) -> Result<bool, TransportError> {
        Ok(self.link.status()?.epoch == job.epoch)
    }

    fn ack(&mut self, eval_index: u64) -> Result<(), TransportError> {
        self.link.ack_eval(eval_index).map(drop)
    }
}
