//! Who may send the learner unrolls: the actors that joined, each under its live
//! incarnation (the SEED RL rule), acting with a policy the learner has published. Shared by
//! every ingress (gRPC streams, shared memory) so an actor id means the same everywhere.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

use proto::v1;

use crate::TransportError;

/// The learner's register of joined actors.
#[derive(Debug)]
pub struct Admission {
    next_id: AtomicU64,
    /// The live incarnation of each actor id.
    incarnations: Mutex<HashMap<u64, u64>>,
    /// Open gRPC unroll streams.
    pub(crate) streams: AtomicU32,
    /// Publishers on the shared-memory ingress.
    pub(crate) shm_publishers: AtomicU32,
    /// Distinguishes incarnations (and ingress names) across learner restarts.
    epoch: u64,
}

impl Default for Admission {
    fn default() -> Self {
        Self::new()
    }
}

impl Admission {
    pub fn new() -> Self {
        let epoch = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as u64);
        Self {
            next_id: AtomicU64::new(0),
            incarnations: Mutex::default(),
            streams: AtomicU32::new(0),
            shm_publishers: AtomicU32::new(0),
            epoch,
        }
    }

    /// This learner incarnation's epoch (nanoseconds since 1970 at start).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Registers a new actor: its id and incarnation.
    pub fn join(&self) -> (u64, u64) {
        let actor_id = self.next_id.fetch_add(1, Ordering::Relaxed);
        let incarnation = self.epoch.wrapping_add(actor_id);
        self.incarnations
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .insert(actor_id, incarnation);
        (actor_id, incarnation)
    }

    /// Actors streaming now, over either ingress.
    pub fn connected(&self) -> u32 {
        self.streams.load(Ordering::Relaxed) + self.shm_publishers.load(Ordering::Relaxed)
    }

    /// Checks an unroll's origin: a joined actor's live incarnation, acting with a version
    /// the learner has published (`published` is the newest).
    pub fn check(&self, msg: &v1::Unroll, published: u64) -> Result<(), TransportError> {
        let live = self
            .incarnations
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .get(&msg.actor_id)
            .copied();
        match live {
            None => Err(TransportError::invalid(
                "actor_id",
                msg.actor_id,
                "no actor joined with this id (Join first)",
            )),
            Some(live) if live != msg.incarnation => Err(TransportError::invalid(
                "incarnation",
                msg.incarnation,
                format!("actor {} is now incarnation {live}", msg.actor_id),
            )),
            Some(_) if msg.policy_version > published => Err(TransportError::invalid(
                "policy_version",
                msg.policy_version,
                format!("the learner has published versions up to {published}"),
            )),
            Some(_) => Ok(()),
        }
    }
}

/// Counts something live (a stream, a publisher) for as long as the guard lives.
pub(crate) struct Live<'a>(&'a AtomicU32);

impl<'a> Live<'a> {
    pub(crate) fn new(counter: &'a AtomicU32) -> Self {
        counter.fetch_add(1, Ordering::Relaxed);
        Self(counter)
    }
}

impl Drop for Live<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unroll(actor_id: u64, incarnation: u64, policy_version: u64) -> v1::Unroll {
        v1::Unroll {
            actor_id,
            incarnation,
            policy_version,
            ..v1::Unroll::default()
        }
    }

    #[test]
    fn only_the_live_incarnation_of_a_joined_actor_passes() {
        let a = Admission::new();
        let (id, inc) = a.join();
        assert!(a.check(&unroll(id, inc, 0), 0).is_ok());
        let err = a.check(&unroll(id + 1, inc, 0), 0).unwrap_err();
        assert!(err.to_string().contains("actor_id"), "{err}");
        let err = a.check(&unroll(id, inc + 7, 0), 0).unwrap_err();
        assert!(err.to_string().contains("incarnation"), "{err}");
        let err = a.check(&unroll(id, inc, 3), 2).unwrap_err();
        assert!(err.to_string().contains("policy_version = 3"), "{err}");
        let (id2, inc2) = a.join();
        assert_ne!((id, inc), (id2, inc2));
    }
}
