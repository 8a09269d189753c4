//! What the learner publishes: the acting policy with its head ([`Head`]), and the eval
//! boundaries' pinned snapshots waiting for an external evaluator ([`EvalBoard`]).
//!
//! Both are shared by the learner thread (synchronous: a `Condvar`) and the gRPC server
//! (asynchronous: a `watch` channel of the generation), so either side can wait.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::sync::watch;

use nn::Policy;

use crate::tape::TaskTape;
use crate::{TransportError, Unroll};

/// Where the run is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum RunState {
    /// Nothing published yet.
    #[default]
    Starting,
    Training,
    /// Between tasks (consolidation, checkpoint).
    Switching,
    Finished,
}

/// The learner's head: bumped (`generation`) on every publication.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Head {
    pub generation: u64,
    pub version: u64,
    pub state: RunState,
    pub task: usize,
    /// The visit's place in the curriculum (cycles included).
    pub position: u32,
}

/// A publication: the head, the in-process snapshot, and its wire encoding (empty when no
/// remote actor needs it).
#[derive(Clone)]
pub struct Published {
    pub head: Head,
    pub policy: Option<Arc<dyn Policy>>,
    pub weights: Bytes,
}

/// The acting policy board, and the tapes of the PPO visit being trained (one per shard) that
/// an actor opening the visit replays.
pub struct PolicyBoard {
    current: Mutex<Published>,
    changed: Condvar,
    generation: watch::Sender<u64>,
    tapes: Mutex<BTreeMap<u32, TaskTape>>,
}

impl Default for PolicyBoard {
    fn default() -> Self {
        Self {
            current: Mutex::new(Published {
                head: Head::default(),
                policy: None,
                weights: Bytes::new(),
            }),
            changed: Condvar::new(),
            generation: watch::Sender::new(0),
            tapes: Mutex::default(),
        }
    }
}

impl PolicyBoard {
    /// Appends shard `shard`'s rollout of the visit at `position` to its tape (a new visit
    /// drops the old visit's tapes).
    pub fn record_tape(
        &self,
        position: u32,
        shard: u32,
        unroll: &Unroll,
    ) -> Result<(), TransportError> {
        let mut tapes = lock(&self.tapes);
        tapes.retain(|_, t| t.position == position);
        tapes
            .entry(shard)
            .or_insert_with(|| TaskTape::new(position, shard, unroll.n_envs as u32))
            .record(unroll)
    }

    /// The tape of shard `shard` in the visit at `position`, if it has one.
    pub fn tape(&self, position: u32, shard: u32) -> Option<TaskTape> {
        lock(&self.tapes)
            .get(&shard)
            .filter(|t| t.position == position)
            .cloned()
    }

    /// Every shard's tape (for a checkpoint).
    pub fn tapes(&self) -> Vec<TaskTape> {
        lock(&self.tapes).values().cloned().collect()
    }

    /// Replaces the tapes (a resume within a task; empty: a new visit).
    pub fn set_tapes(&self, tapes: Vec<TaskTape>) {
        *lock(&self.tapes) = tapes.into_iter().map(|t| (t.shard, t)).collect();
    }

    /// Publishes a new head (its generation is set here) with its policy and encoding.
    pub fn publish(&self, mut head: Head, policy: Option<Arc<dyn Policy>>, weights: Bytes) {
        let generation = {
            let mut current = lock(&self.current);
            head.generation = current.head.generation + 1;
            *current = Published {
                head,
                policy,
                weights,
            };
            head.generation
        };
        self.changed.notify_all();
        self.generation.send_replace(generation);
    }

    /// Publishes a state change (switching, finished) that keeps the current policy.
    pub fn set_state(&self, state: RunState) {
        let current = self.latest();
        self.publish(
            Head {
                state,
                ..current.head
            },
            current.policy,
            current.weights,
        );
    }

    pub fn latest(&self) -> Published {
        lock(&self.current).clone()
    }

    pub fn head(&self) -> Head {
        lock(&self.current).head
    }

    /// Blocks until the generation exceeds `since` or `timeout` passes.
    pub fn wait_newer(&self, since: u64, timeout: Duration) -> Option<Published> {
        let deadline = Instant::now() + timeout;
        let mut current = lock(&self.current);
        while current.head.generation <= since {
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            current = self
                .changed
                .wait_timeout(current, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        Some(current.clone())
    }

    /// Waits (asynchronously) until the generation exceeds `since` or `timeout` passes.
    pub async fn wait_newer_async(&self, since: u64, timeout: Duration) -> Option<Published> {
        let mut rx = self.generation.subscribe();
        let _ = tokio::time::timeout(timeout, rx.wait_for(|&g| g > since)).await;
        let latest = self.latest();
        (latest.head.generation > since).then_some(latest)
    }

    /// A receiver of every new generation (for `WatchPolicy`).
    pub fn subscribe(&self) -> watch::Receiver<u64> {
        self.generation.subscribe()
    }
}

/// One eval boundary's pinned snapshot for an external evaluator.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalJob {
    pub eval_index: u64,
    pub global_step: u64,
    pub iteration: u64,
    pub train_task: usize,
    pub cycle: u32,
    pub policy_version: u64,
    /// Every curriculum task's weights (`nn::wire` bytes).
    pub weights: Bytes,
    /// The epoch of the learner that handed the job out (0 inside the learner).
    pub epoch: u64,
}

#[derive(Default)]
struct EvalState {
    /// Submitted and not acknowledged, by eval index, with the in-process snapshot when the
    /// learner gave one (an evaluator thread uses it without decoding).
    pending: BTreeMap<u64, (EvalJob, Option<Arc<dyn Policy>>)>,
    finished: bool,
    /// Why the evaluator of this board stopped for good (an in-process one that failed).
    failed: Option<String>,
}

/// Eval boundaries the learner keeps until the evaluator acknowledges them.
pub struct EvalBoard {
    state: Mutex<EvalState>,
    changed: Condvar,
    generation: watch::Sender<u64>,
    capacity: usize,
}

/// The answer to "the next eval job after index i".
#[derive(Clone, Debug, PartialEq)]
pub enum NextEval {
    Job(EvalJob),
    /// Nothing yet; ask again.
    NotYet,
    /// The run is done and nothing is pending.
    Finished,
}

impl EvalBoard {
    /// A board that makes the learner wait once `capacity` snapshots are unacknowledged.
    pub fn new(capacity: usize) -> Self {
        Self {
            state: Mutex::default(),
            changed: Condvar::new(),
            generation: watch::Sender::new(0),
            capacity: capacity.max(1),
        }
    }

    /// Adds an eval job (with its in-process snapshot, if any); blocks while `capacity` jobs
    /// are waiting for acknowledgement. An error: the evaluator failed (see [`Self::fail`]).
    pub fn submit(&self, job: EvalJob, policy: Option<Arc<dyn Policy>>) -> Result<(), String> {
        let mut state = lock(&self.state);
        while state.pending.len() >= self.capacity && state.failed.is_none() {
            state = self.changed.wait(state).unwrap_or_else(|e| e.into_inner());
        }
        if let Some(why) = &state.failed {
            return Err(why.clone());
        }
        state.pending.insert(job.eval_index, (job, policy));
        drop(state);
        self.bump();
        Ok(())
    }

    /// The evaluator stopped for good: submitting and waiting fail from now on.
    pub fn fail(&self, why: String) {
        lock(&self.state).failed.get_or_insert(why);
        self.bump();
    }

    /// Why the evaluator stopped for good, if it did.
    pub fn failure(&self) -> Option<String> {
        lock(&self.state).failed.clone()
    }

    pub fn pending(&self) -> usize {
        lock(&self.state).pending.len()
    }

    /// Removes job `eval_index` (stored by the evaluator) and every older one. Returns how
    /// many remain.
    pub fn ack(&self, eval_index: u64) -> usize {
        let remaining = {
            let mut state = lock(&self.state);
            state.pending = state.pending.split_off(&(eval_index + 1));
            state.pending.len()
        };
        self.bump();
        remaining
    }

    /// Blocks until every submitted job is acknowledged, or `timeout`; true when none is left.
    pub fn wait_all_acked(&self, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut state = lock(&self.state);
        while !state.pending.is_empty() && state.failed.is_none() {
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            state = self
                .changed
                .wait_timeout(state, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        state.pending.is_empty()
    }

    /// No more jobs will come.
    pub fn finish(&self) {
        lock(&self.state).finished = true;
        self.bump();
    }

    /// The oldest pending job with an index above `after` (`None`: any).
    pub fn next_after(&self, after: Option<u64>) -> NextEval {
        match self.next_with_policy(after) {
            (NextEval::Job(job), _) => NextEval::Job(job),
            (other, _) => other,
        }
    }

    /// As [`Self::next_after`], with the job's in-process snapshot, waiting up to `timeout`.
    pub fn wait_next(
        &self,
        after: Option<u64>,
        timeout: Duration,
    ) -> (NextEval, Option<Arc<dyn Policy>>) {
        let deadline = Instant::now() + timeout;
        loop {
            let next = self.next_with_policy(after);
            let now = Instant::now();
            if !matches!(next.0, NextEval::NotYet) || now >= deadline {
                return next;
            }
            let state = lock(&self.state);
            // Re-checked under the lock, so a submit between the two is not missed.
            let from = after.map_or(0, |a| a + 1);
            if state.pending.range(from..).next().is_none() && !state.finished {
                drop(
                    self.changed
                        .wait_timeout(state, deadline - now)
                        .unwrap_or_else(|e| e.into_inner()),
                );
            }
        }
    }

    fn next_with_policy(&self, after: Option<u64>) -> (NextEval, Option<Arc<dyn Policy>>) {
        let state = lock(&self.state);
        let from = after.map_or(0, |a| a + 1);
        match state.pending.range(from..).next() {
            Some((_, (job, policy))) => (NextEval::Job(job.clone()), policy.clone()),
            None if state.finished && state.pending.is_empty() => (NextEval::Finished, None),
            None => (NextEval::NotYet, None),
        }
    }

    /// As [`Self::next_after`], waiting up to `timeout` for a job to appear.
    pub async fn next_after_async(&self, after: Option<u64>, timeout: Duration) -> NextEval {
        let mut rx = self.generation.subscribe();
        let deadline = tokio::time::Instant::now() + timeout;
        loop {
            rx.mark_unchanged();
            match self.next_after(after) {
                NextEval::NotYet => {}
                done => return done,
            }
            if tokio::time::timeout_at(deadline, rx.changed())
                .await
                .is_err()
            {
                return self.next_after(after);
            }
        }
    }

    fn bump(&self) {
        self.changed.notify_all();
        self.generation.send_modify(|g| *g += 1);
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // Both boards hold plain values that a panic elsewhere cannot leave half-written.
    m.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn job(i: u64) -> EvalJob {
        EvalJob {
            eval_index: i,
            global_step: i * 10,
            iteration: i,
            train_task: 0,
            cycle: 0,
            policy_version: i,
            weights: Bytes::new(),
            epoch: 0,
        }
    }

    #[test]
    fn eval_jobs_are_kept_until_acknowledged() {
        let board = EvalBoard::new(4);
        board.submit(job(0), None).unwrap();
        board.submit(job(1), None).unwrap();
        assert_eq!(board.next_after(None), NextEval::Job(job(0)));
        // An evaluator that restarts after storing point 0 asks again from there.
        assert_eq!(board.next_after(Some(0)), NextEval::Job(job(1)));
        assert_eq!(board.ack(0), 1);
        assert_eq!(board.next_after(None), NextEval::Job(job(1)));
        board.finish();
        assert_eq!(board.next_after(Some(1)), NextEval::NotYet);
        board.ack(1);
        assert_eq!(board.next_after(Some(1)), NextEval::Finished);
        assert!(board.wait_all_acked(Duration::ZERO));
    }

    /// A failed evaluator releases a learner waiting on a full board, and every later
    /// submit or wait says why.
    #[test]
    fn a_failed_evaluator_stops_the_waiting_learner() {
        let board = Arc::new(EvalBoard::new(1));
        board.submit(job(0), None).unwrap();
        let failing = board.clone();
        let evaluator = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            failing.fail("the evaluator thread stopped".into());
        });
        let err = board.submit(job(1), None).unwrap_err();
        assert!(err.contains("stopped"), "{err}");
        evaluator.join().unwrap();
        assert!(!board.wait_all_acked(Duration::from_millis(10)));
        assert_eq!(
            board.failure().as_deref(),
            Some("the evaluator thread stopped")
        );
    }

    #[test]
    fn generations_grow_with_every_publication() {
        let board = PolicyBoard::default();
        assert!(board.wait_newer(0, Duration::ZERO).is_none());
        board.publish(
            Head {
                version: 3,
                state: RunState::Training,
                ..Head::default()
            },
            None,
            Bytes::new(),
        );
        board.set_state(RunState::Finished);
        let p = board.wait_newer(1, Duration::ZERO).unwrap();
        assert_eq!((p.head.generation, p.head.version), (2, 3));
        assert_eq!(p.head.state, RunState::Finished);
    }
}
