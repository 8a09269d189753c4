//! The two links an actor needs — where its unrolls go ([`UnrollSink`]) and where its policy
//! comes from ([`PolicySource`]) — and their in-process implementations: the learner's
//! [`UnrollQueue`] and [`PolicyBoard`] used directly, without encoding anything.

use std::sync::Arc;
use std::time::Duration;

use envs::Unroll;
use nn::Policy;

use crate::TransportError;
use crate::board::{Head, PolicyBoard};
use crate::queue::{UnrollQueue, WhenFull};

/// A newer head and, when it came with one, its policy.
pub type PolicyUpdate = (Head, Option<Arc<dyn Policy>>);

/// Where an actor's unrolls go.
pub trait UnrollSink: Send {
    /// Sends one unroll collected in curriculum `position`. An error means the learner is
    /// gone or refused the stream; the actor should reconnect or stop.
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError>;
}

/// Where an actor's policy comes from.
pub trait PolicySource: Send {
    /// The newest head with a generation above `since`, waiting up to `wait`; `None` when
    /// nothing newer appeared. The policy is `None` only before the first publication.
    fn newer(&mut self, since: u64, wait: Duration)
    -> Result<Option<PolicyUpdate>, TransportError>;
}

impl UnrollSink for Arc<UnrollQueue> {
    fn send(&mut self, unroll: Unroll, position: u32) -> Result<(), TransportError> {
        if self.push(unroll, position, WhenFull::Block) {
            Ok(())
        } else {
            Err(TransportError::Closed("the learner's unroll queue"))
        }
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
}
