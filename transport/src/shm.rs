//! Same-host actors' unrolls through iceoryx2 shared memory: the same `Unroll` messages as
//! the gRPC stream (prost-encoded, one per sample), without the TCP and HTTP/2 work. Actors
//! still join, and long-poll their policy, over gRPC: those are small and rare, and keeping
//! them there means one admission and one policy path for both transports.
//!
//! The learner's [`Ingress`] owns the only subscriber. It is created before the learner
//! accepts joins, so an actor's publisher always finds it connected.
//!
//! Backpressure works as over gRPC. When the learner's queue is full the ingress waits up
//! to its patience for room for each sample it took, and only then drops the oldest; it
//! takes what every publisher has waiting before it looks again, so actors take turns.
//! Meanwhile each publisher's few buffer slots fill and its `send` waits: sleeping, so that
//! actors on a learner-bound host leave the cores to the learner instead of
//! collecting unrolls that would be thrown away. A publisher waits at most
//! [`SEND_PATIENCE`] for one sample (a SIGKILLed learner still looks subscribed until its
//! files are cleaned up) and then discards it; the ingress counts what was lost from the
//! gaps in each actor's sequence numbers.
//!
//! Dead nodes' files (a SIGKILLed actor's) are removed when any node is created and every
//! few seconds by the ingress. Files are created 0600: every process runs as one user.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::{Node, NodeBuilder};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::BackpressureStrategy;
use iceoryx2::prelude::{AllocationStrategy, LogLevel, ServiceName, SignalHandlingMode};
use iceoryx2::prelude::{NodeName, PortFactory as _};
use iceoryx2::service::port_factory::{event, publish_subscribe};
use iceoryx2::service::{Service, ipc, ipc_threadsafe};
use prost::Message;

use crate::Unroll;
use proto::v1;

use crate::TransportError;
use crate::admission::Admission;
use crate::board::PolicyBoard;
use crate::codec::{self, Origin, Stamp, UnrollShape};
use crate::link::UnrollSink;
use crate::queue::{UnrollQueue, WhenFull};

/// Same-host actors the service admits at once.
const MAX_PUBLISHERS: usize = 256;
/// Samples waiting in the ingress's buffer per publisher before its `send` waits. The
/// ingress drains into the learner's queue as they arrive, so this only absorbs bursts;
/// what waits here while the queue is full adds to the policy lag.
const BUFFER: usize = 2;
/// The longest a publisher waits for a slot before it discards its sample. Longer than
/// the learner's room patience (1 s), so a live ingress always makes room first.
pub const SEND_PATIENCE: Duration = Duration::from_secs(2);
/// How long a waiting publisher sleeps between its first looks at its buffer; the sleeps
/// double up to [`SEND_POLL_MAX`], so that many actors waiting out a long learner step wake
/// a few hundred times a second, not tens of thousands.
const SEND_POLL: Duration = Duration::from_micros(50);
const SEND_POLL_MAX: Duration = Duration::from_millis(2);
/// The longest the ingress sleeps between looks at its buffer, woken or not.
const WAKE_TIMEOUT: Duration = Duration::from_millis(20);
const CLEANUP_EVERY: Duration = Duration::from_secs(5);

fn shm_err(what: &'static str) -> impl Fn(String) -> TransportError {
    move |reason| TransportError::Shm { what, reason }
}

/// iceoryx2's own messages, in this process's `tracing` logs (its default logger prints
/// to stderr, and warns about a missing config file the defaults stand in for).
struct ToTracing;

impl iceoryx2_log::Log for ToTracing {
    fn log(&self, level: LogLevel, origin: std::fmt::Arguments, message: std::fmt::Arguments) {
        match level {
            LogLevel::Trace | LogLevel::Debug => {
                tracing::trace!(target: "iceoryx2", %origin, "{message}")
            }
            LogLevel::Info => tracing::debug!(target: "iceoryx2", %origin, "{message}"),
            LogLevel::Warn => tracing::info!(target: "iceoryx2", %origin, "{message}"),
            LogLevel::Error | LogLevel::Fatal => {
                tracing::warn!(target: "iceoryx2", %origin, "{message}")
            }
        }
    }
}

fn node<S: Service>(name: &str) -> Result<Node<S>, TransportError> {
    static LOGGER: std::sync::Once = std::sync::Once::new();
    LOGGER.call_once(|| {
        iceoryx2::prelude::set_logger(&ToTracing);
        iceoryx2::prelude::set_log_level(LogLevel::Info);
    });
    let name = NodeName::new(name).map_err(|e| shm_err("node name")(format!("{name:?}: {e:?}")))?;
    NodeBuilder::new()
        .name(&name)
        // The processes handle their own signals (Ctrl-C in `maskrl launch`).
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<S>()
        .map_err(|e| shm_err("node")(format!("{e:?}")))
}

fn service_name(service: &str, part: &str) -> Result<ServiceName, TransportError> {
    let name = format!("{service}/{part}");
    ServiceName::new(&name).map_err(|e| shm_err("service name")(format!("{name:?}: {e:?}")))
}

/// Both ends open the services with these settings (iceoryx2 refuses mismatches).
fn unroll_service<S: Service>(
    node: &Node<S>,
    service: &str,
) -> Result<publish_subscribe::PortFactory<S, [u8], ()>, TransportError> {
    node.service_builder(&service_name(service, "unrolls")?)
        .publish_subscribe::<[u8]>()
        .max_publishers(MAX_PUBLISHERS)
        .max_subscribers(1)
        .max_nodes(MAX_PUBLISHERS + 1)
        .subscriber_max_buffer_size(BUFFER)
        .subscriber_max_borrowed_samples(1)
        .history_size(0)
        // A full buffer makes the publisher wait (see the module's documentation).
        .enable_safe_overflow(false)
        .open_or_create()
        .map_err(|e| shm_err("unroll service")(format!("{service}: {e:?}")))
}

fn wake_service<S: Service>(
    node: &Node<S>,
    service: &str,
) -> Result<event::PortFactory<S>, TransportError> {
    node.service_builder(&service_name(service, "wake")?)
        .event()
        .max_notifiers(MAX_PUBLISHERS)
        .max_listeners(1)
        .max_nodes(MAX_PUBLISHERS + 1)
        .open_or_create()
        .map_err(|e| shm_err("wake service")(format!("{service}: {e:?}")))
}

/// What the ingress feeds and checks against.
#[derive(Clone)]
pub struct IngressTarget {
    pub queue: Arc<UnrollQueue>,
    pub policy: Arc<PolicyBoard>,
    pub admission: Arc<Admission>,
    pub shape: UnrollShape,
    /// How long the ingress waits for room in a full queue before it drops the oldest
    /// (the gRPC ingress's `room_patience`).
    pub room_patience: Duration,
}

/// The learner's shared-memory ingress: a thread that moves published unrolls into the
/// learner's queue. Stops when dropped.
pub struct Ingress {
    service: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Ingress {
    /// Opens the ingress of run `run_id` for this learner incarnation and starts its thread.
    pub fn start(run_id: &str, target: IngressTarget) -> Result<Self, TransportError> {
        // The epoch keeps two learners of one run (a restart, two output folders) apart.
        let service = format!("maskrl/{run_id}/{}", target.admission.epoch());
        let stop = Arc::new(AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel(1);
        let thread = {
            let (service, stop) = (service.clone(), stop.clone());
            std::thread::Builder::new()
                .name("shm-ingress".into())
                .spawn(move || {
                    // Ports are not `Send`: everything lives on this thread.
                    let ports = IngressPorts::open(&service);
                    let ports = match ports {
                        Ok(p) => {
                            let _ = ready_tx.send(Ok(()));
                            p
                        }
                        Err(e) => {
                            let _ = ready_tx.send(Err(e));
                            return;
                        }
                    };
                    ports.serve(&target, &stop);
                })?
        };
        match ready_rx.recv() {
            Ok(Ok(())) => {}
            Ok(Err(e)) => return Err(e),
            Err(_) => return Err(shm_err("ingress")("its thread died while opening".into())),
        }
        tracing::info!(service, "shared-memory ingress open");
        Ok(Self {
            service,
            stop,
            thread: Some(thread),
        })
    }

    /// The name actors open ([`ShmUnrollSink::open`]); sent to them in `JoinReply`.
    pub fn service(&self) -> &str {
        &self.service
    }
}

impl Drop for Ingress {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

struct IngressPorts {
    node: Node<ipc::Service>,
    unrolls: publish_subscribe::PortFactory<ipc::Service, [u8], ()>,
    subscriber: iceoryx2::port::subscriber::Subscriber<ipc::Service, [u8], ()>,
    listener: iceoryx2::port::listener::Listener<ipc::Service>,
}

impl IngressPorts {
    fn open(service: &str) -> Result<Self, TransportError> {
        let node = node::<ipc::Service>(&format!("maskrl-learner-{}", std::process::id()))?;
        let unrolls = unroll_service(&node, service)?;
        let subscriber = unrolls
            .subscriber_builder()
            .create()
            .map_err(|e| shm_err("subscriber")(format!("{e:?}")))?;
        let listener = wake_service(&node, service)?
            .listener_builder()
            .create()
            .map_err(|e| shm_err("listener")(format!("{e:?}")))?;
        Ok(Self {
            node,
            unrolls,
            subscriber,
            listener,
        })
    }

    fn serve(&self, target: &IngressTarget, stop: &AtomicBool) {
        let mut seqs = SeqCheck::default();
        let mut last_cleanup = Instant::now();
        let publishers = &target.admission.shm_publishers;
        // Once the learner's queue closes (the run ended), samples are still taken and
        // dropped until the ingress is stopped, so that a publisher waiting on a full buffer
        // sees its unroll go instead of a vanished ingress, and learns of the end from the
        // policy board as a gRPC actor does.
        let mut closed = false;
        let mut taken = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            if let Err(e) = self.listener.timed_wait(|_| {}, WAKE_TIMEOUT) {
                tracing::warn!(error = ?e, "shared-memory wake-up failed");
                std::thread::sleep(WAKE_TIMEOUT);
            }
            while !stop.load(Ordering::Relaxed) {
                // Everything the publishers have waiting is taken before any of it goes
                // into the queue: iceoryx2's `receive` always looks at the first
                // publisher's buffer first, so taking one sample per room made on a
                // learner-bound queue let the first actor refill and win every time, and
                // the others' unrolls waited out their patience and were discarded. The
                // pass is bounded by what the buffers hold.
                let n = self.unrolls.dynamic_config().number_of_publishers();
                publishers.store(n as u32, Ordering::Relaxed);
                while taken.len() < (n * BUFFER).max(1) {
                    match self.subscriber.receive() {
                        Ok(Some(_)) if closed => {}
                        Ok(Some(sample)) => {
                            taken.extend(check(sample.payload(), target, &mut seqs));
                        }
                        Ok(None) => break,
                        Err(e) => {
                            tracing::warn!(error = ?e, "shared-memory receive failed");
                            break;
                        }
                    }
                }
                if taken.is_empty() {
                    break;
                }
                for (unroll, origin) in taken.drain(..) {
                    if stop.load(Ordering::Relaxed) {
                        break;
                    }
                    if !closed && !enter(unroll, origin, target) {
                        closed = true;
                        tracing::debug!("the learner's queue closed; draining");
                    }
                }
            }
            if last_cleanup.elapsed() > CLEANUP_EVERY {
                let _ = self.node.try_cleanup_dead_nodes();
                last_cleanup = Instant::now();
            }
        }
        publishers.store(0, Ordering::Relaxed);
    }
}

/// Per actor: its incarnation and the next sequence number expected from it.
#[derive(Default)]
struct SeqCheck(HashMap<u64, (u64, u64)>);

impl SeqCheck {
    /// How many unrolls were lost before `msg`, or an error for one already seen.
    fn gap(&mut self, msg: &v1::Unroll) -> Result<u64, TransportError> {
        let next = self
            .0
            .entry(msg.actor_id)
            .or_insert((msg.incarnation, msg.seq));
        if next.0 != msg.incarnation {
            *next = (msg.incarnation, msg.seq);
        }
        if msg.seq < next.1 {
            return Err(TransportError::invalid(
                "seq",
                msg.seq,
                format!("already past it: the next sequence number is {}", next.1),
            ));
        }
        let gap = msg.seq - next.1;
        next.1 = msg.seq + 1;
        Ok(gap)
    }
}

/// Decodes and checks one published message; a rejected one is counted and logged.
fn check(bytes: &[u8], target: &IngressTarget, seqs: &mut SeqCheck) -> Option<(Unroll, Origin)> {
    let checked = v1::Unroll::decode(bytes)
        .map_err(|e| TransportError::invalid("unroll", format!("{} bytes", bytes.len()), e))
        .and_then(|msg| {
            target.admission.check(&msg, target.policy.head().version)?;
            let lost = seqs.gap(&msg)?;
            Ok((codec::decode(&msg, &target.shape)?, lost))
        });
    match checked {
        Ok((unroll, lost)) => {
            if lost > 0 {
                target.queue.count_dropped_oldest(lost);
            }
            Some(unroll)
        }
        Err(e) => {
            target.queue.reject();
            tracing::warn!(error = %e, "shared-memory unroll rejected");
            None
        }
    }
}

/// Puts a checked unroll into the learner's queue; false once the queue is closed.
fn enter(unroll: Unroll, origin: Origin, target: &IngressTarget) -> bool {
    let when_full = WhenFull::Wait(target.room_patience);
    target
        .queue
        .push_from(unroll, origin.position, origin.shard, when_full)
}

/// An actor's end: publishes each unroll and wakes the ingress.
pub struct ShmUnrollSink {
    service: String,
    unrolls: publish_subscribe::PortFactory<ipc_threadsafe::Service, [u8], ()>,
    publisher: Publisher<ipc_threadsafe::Service, [u8], ()>,
    notifier: Notifier<ipc_threadsafe::Service>,
    // Dropped last: the ports above belong to it.
    _node: Node<ipc_threadsafe::Service>,
    stamp: Stamp,
    buf: Vec<u8>,
    undelivered: u64,
}

impl ShmUnrollSink {
    /// Tags every unroll with PPO shard `shard`.
    pub fn with_shard(mut self, shard: u32) -> Self {
        self.stamp = self.stamp.with_shard(shard);
        self
    }

    /// How many unrolls no ingress took (the learner was gone or stuck past the patience).
    pub fn undelivered(&self) -> u64 {
        self.undelivered
    }

    /// Opens the ingress the learner named in `join` (`shm_service`).
    pub fn open(join: &v1::JoinReply) -> Result<Self, TransportError> {
        if join.shm_service.is_empty() {
            return Err(TransportError::invalid(
                "shm_service",
                "\"\"",
                "the learner has no shared-memory ingress (start it with --shm)",
            ));
        }
        let service = join.shm_service.clone();
        let node = node::<ipc_threadsafe::Service>(&format!("maskrl-actor-{}", join.actor_id))?;
        let unrolls = unroll_service(&node, &service)?;
        let publisher = unrolls
            .publisher_builder()
            .initial_max_slice_len(64 << 10)
            // Unrolls are all one size; the first one grows the slots to it.
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .max_loaned_samples(1)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(wait_for_a_slot)
            .create()
            .map_err(|e| shm_err("publisher")(format!("{e:?}")))?;
        let notifier = wake_service(&node, &service)?
            .notifier_builder()
            .create()
            .map_err(|e| shm_err("notifier")(format!("{e:?}")))?;
        Ok(Self {
            service,
            unrolls,
            publisher,
            notifier,
            _node: node,
            stamp: Stamp::new(join),
            buf: Vec::new(),
            undelivered: 0,
        })
    }

    /// Publishes `self.buf` once; how many subscribers took it.
    fn publish(&self) -> Result<usize, TransportError> {
        let sample = self
            .publisher
            .loan_slice_uninit(self.buf.len())
            .map_err(|e| shm_err("loan")(format!("{} bytes: {e:?}", self.buf.len())))?;
        sample
            .write_from_slice(&self.buf)
            .send()
            .map_err(|e| shm_err("send")(format!("{e:?}")))
    }

    fn wake_ingress(&self) {
        if let Err(e) = self.notifier.notify() {
            tracing::debug!(error = ?e, "waking the ingress failed");
        }
    }
}

/// A publisher's wait for a slot in the ingress's buffer. iceoryx2 asks after every failed
/// try; sleeping here keeps its wait from spinning, or yielding in a loop, on the cores
/// the learner needs.
fn wait_for_a_slot(info: &BackpressureInfo) -> BackpressureAction {
    if info.elapsed_time >= SEND_PATIENCE {
        return BackpressureAction::DiscardData;
    }
    std::thread::sleep(poll_sleep(info.retries));
    BackpressureAction::Retry
}

/// The sleep before look `retries` + 1 at a full buffer.
fn poll_sleep(retries: u64) -> Duration {
    SEND_POLL
        .saturating_mul(1 << retries.min(16))
        .min(SEND_POLL_MAX)
}

impl UnrollSink for ShmUnrollSink {
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError> {
        let msg = codec::encode(unroll, self.stamp.next(position));
        self.buf.clear();
        msg.encode(&mut self.buf)
            .map_err(|e| shm_err("encoding")(e.to_string()))?;
        let start = Instant::now();
        loop {
            if self.publish()? > 0 {
                self.wake_ingress();
                return Ok(());
            }
            // Nobody took it. A full buffer whose subscriber has not yet connected to this
            // (new) publisher refuses at once instead of waiting: the ingress connects on its
            // next look, so wake it and try again. With no subscriber the learner is gone
            // (the policy link notices and rejoins); after the patience it is stuck.
            let subscribed = self.unrolls.dynamic_config().number_of_subscribers() > 0;
            if !subscribed || start.elapsed() >= SEND_PATIENCE {
                break;
            }
            self.wake_ingress();
            std::thread::sleep(SEND_POLL_MAX);
        }
        self.undelivered += 1;
        if self.undelivered.is_power_of_two() {
            tracing::warn!(
                service = self.service,
                undelivered = self.undelivered,
                "the shared-memory ingress took no unroll"
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn msg(actor_id: u64, incarnation: u64, seq: u64) -> v1::Unroll {
        v1::Unroll {
            actor_id,
            incarnation,
            seq,
            ..v1::Unroll::default()
        }
    }

    #[test]
    fn a_waiting_publisher_sleeps_longer_and_longer_up_to_the_cap() {
        assert_eq!(poll_sleep(0), SEND_POLL);
        assert_eq!(poll_sleep(1), SEND_POLL * 2);
        assert_eq!(poll_sleep(5), SEND_POLL_MAX.min(SEND_POLL * 32));
        assert_eq!(poll_sleep(u64::MAX), SEND_POLL_MAX);
    }

    #[test]
    fn sequence_gaps_count_losses_and_replays_are_refused() {
        let mut s = SeqCheck::default();
        assert_eq!(s.gap(&msg(1, 10, 0)).unwrap(), 0);
        assert_eq!(s.gap(&msg(1, 10, 1)).unwrap(), 0);
        assert_eq!(s.gap(&msg(1, 10, 5)).unwrap(), 3);
        assert!(s.gap(&msg(1, 10, 5)).is_err());
        // Another actor, and a new incarnation, start their own count.
        assert_eq!(s.gap(&msg(2, 20, 0)).unwrap(), 0);
        assert_eq!(s.gap(&msg(1, 11, 0)).unwrap(), 0);
    }

    #[test]
    fn garbage_and_misshapen_messages_are_refused_and_counted() {
        use crate::admission::Admission;
        let target = IngressTarget {
            queue: Arc::new(UnrollQueue::new(4)),
            policy: Arc::new(PolicyBoard::default()),
            admission: Arc::new(Admission::new()),
            shape: UnrollShape {
                unroll_len: 2,
                n_envs: 1,
                obs_len: 3,
                n_tasks: 2,
                n_actions: 3,
                action_dim: 0,
            },
            room_patience: Duration::ZERO,
        };
        let (actor_id, incarnation) = target.admission.join();
        let mut seqs = SeqCheck::default();
        assert!(check(b"\xff\xff\xff not protobuf", &target, &mut seqs).is_none());
        let empty = v1::Unroll {
            actor_id,
            incarnation,
            ..v1::Unroll::default()
        };
        assert!(check(&empty.encode_to_vec(), &target, &mut seqs).is_none());
        let c = &target.queue.counters;
        assert_eq!(c.rejected.load(Ordering::Relaxed), 2);
        assert_eq!(c.accepted.load(Ordering::Relaxed), 0);
    }
}
