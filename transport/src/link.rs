//! The links between the learner and the others — where an actor's unrolls go
//! ([`UnrollSink`]), where its policy comes from ([`PolicySource`]), where an evaluator's
//! eval points come from ([`EvalSource`]) — and their in-process implementations: the
//! learner's [`UnrollQueue`], [`PolicyBoard`] and [`EvalBoard`] used directly, without
//! encoding anything.

use std::sync::Arc;
use std::time::Duration;

use crate::Unroll;
use nn::Policy;

use crate::TransportError;
use crate::board::{EvalBoard, EvalJob, Head, NextEval, PolicyBoard};
use crate::queue::UnrollQueue;
use crate::tape::TaskTape;

/// A newer head and, when it came with one, its policy.
pub type PolicyUpdate = (Head, Option<Arc<dyn Policy>>);

/// Where an actor's unrolls go.
pub trait UnrollSink: Send {
    /// Sends one unroll collected in curriculum `position`. An error means the learner is
    /// gone or refused the stream; the actor should reconnect or stop.
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError>;

    /// Waits for room for the next unroll before it is collected (the in-process queue:
    /// [`UnrollQueue::reserve`]); the next [`UnrollSink::send`] uses it. Links that cannot
    /// hold a slot across the wire return at once.
    fn reserve(&mut self) -> Result<(), TransportError> {
        Ok(())
    }

    /// Gives back the room [`UnrollSink::reserve`] took when no unroll will fill it (the
    /// actor stops or fails first).
    fn release(&mut self) {}
}

/// Where an actor's policy comes from.
pub trait PolicySource: Send {
    /// The newest head with a generation above `since`, waiting up to `wait`; `None` when
    /// nothing newer appeared. The policy is `None` only before the first publication.
    fn newer(&mut self, since: u64, wait: Duration)
    -> Result<Option<PolicyUpdate>, TransportError>;
    /// The tape of PPO shard `shard` in the visit at `position` so far (`None`: nothing
    /// recorded yet), for an actor that opens the visit after it began.
    fn tape(&mut self, position: u32, shard: u32) -> Result<Option<TaskTape>, TransportError>;
}

/// What an evaluator is handed: an eval job with the policy to evaluate, or why there is none.
pub enum EvalWork {
    Job(EvalJob, Arc<dyn Policy>),
    /// Nothing yet; ask again.
    NotYet,
    /// The run is done and every point is acknowledged.
    Finished,
}

/// Where an evaluator's eval points come from.
pub trait EvalSource: Send {
    /// The oldest eval job after index `after` (`None`: any), waiting up to `wait`.
    fn next(&mut self, after: Option<u64>, wait: Duration) -> Result<EvalWork, TransportError>;
    /// Whether `job`'s outcome may still be stored: the learner that handed it out is still
    /// the learner (a restarted one truncated the store and hands the point out again).
    fn still_current(&mut self, job: &EvalJob) -> Result<bool, TransportError>;
    /// The point `eval_index` (and every older one) is stored.
    fn ack(&mut self, eval_index: u64) -> Result<(), TransportError>;
}

impl UnrollSink for Arc<UnrollQueue> {
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError> {
        push_blocking(self, unroll, position, 0)
    }

    fn reserve(&mut self) -> Result<(), TransportError> {
        reserve(self)
    }

    fn release(&mut self) {
        self.unreserve();
    }
}

/// An in-process push into the slot the actor holds (or, without one, waiting for room);
/// fails only once the learner closed its queue.
fn push_blocking(
    queue: &UnrollQueue,
    unroll: Unroll,
    position: u32,
    shard: u32,
) -> Result<(), TransportError> {
    unless_closed(queue.push_reserved(unroll, position, shard))
}

fn reserve(queue: &UnrollQueue) -> Result<(), TransportError> {
    unless_closed(queue.reserve())
}

/// The queue's answer as a link's: false means the learner closed it.
fn unless_closed(taken: bool) -> Result<(), TransportError> {
    if taken {
        Ok(())
    } else {
        Err(TransportError::Closed("the learner's unroll queue"))
    }
}

/// An in-process actor's sink for PPO shard `shard`: the learner's queue, each unroll tagged
/// with the shard (`Arc<UnrollQueue>` itself sends as shard 0).
pub struct ShardSink {
    pub queue: Arc<UnrollQueue>,
    pub shard: u32,
}

impl UnrollSink for ShardSink {
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError> {
        push_blocking(&self.queue, unroll, position, self.shard)
    }

    fn reserve(&mut self) -> Result<(), TransportError> {
        reserve(&self.queue)
    }

    fn release(&mut self) {
        self.queue.unreserve();
    }
}

impl PolicySource for Arc<PolicyBoard> {
    fn newer(
        &mut self,
        since: u64,
        wait: Duration,
    ) -> Result<Option<PolicyUpdate>, TransportError> {
        Ok(self.wait_newer(since, wait).map(|p| (p.head, p.policy)))
    }

    fn tape(&mut self, position: u32, shard: u32) -> Result<Option<TaskTape>, TransportError> {
        Ok(PolicyBoard::tape(self, position, shard))
    }
}

impl EvalSource for Arc<EvalBoard> {
    fn next(&mut self, after: Option<u64>, wait: Duration) -> Result<EvalWork, TransportError> {
        Ok(match self.wait_next(after, wait) {
            (NextEval::Job(job), Some(policy)) => EvalWork::Job(job, policy),
            (NextEval::Job(job), None) => {
                return Err(TransportError::Invalid {
                    field: "eval_index",
                    value: job.eval_index.to_string(),
                    reason: "an in-process eval job came without its snapshot".into(),
                });
            }
            (NextEval::NotYet, _) => EvalWork::NotYet,
            (NextEval::Finished, _) => EvalWork::Finished,
        })
    }

    fn still_current(&mut self, _job: &EvalJob) -> Result<bool, TransportError> {
        Ok(true)
    }

    fn ack(&mut self, eval_index: u64) -> Result<(), TransportError> {
        EvalBoard::ack(self, eval_index);
        Ok(())
    }
}
