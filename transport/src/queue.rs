//! The learner's ingress: one bounded FIFO of unrolls that every link (in-process actor
//! threads, gRPC streams) feeds, and the counters `Status` reports.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::{Duration, Instant};

use crate::Unroll;

/// What a push does when the queue is full.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WhenFull {
    /// The producer waits (in-process actors: torchbeast's backpressure).
    Block,
    /// The oldest queued unroll is dropped and counted (remote actors must never stall
    /// the learner's network threads).
    DropOldest,
    /// The producer waits up to this long for room, then drops the oldest (the
    /// shared-memory ingress: its actors wait behind it, but a learner that stopped
    /// consuming must not hold them forever).
    Wait(Duration),
}

/// Counters of everything the ingress saw, for `Status` and the logs.
#[derive(Debug, Default)]
pub struct IngressCounters {
    pub accepted: AtomicU64,
    pub rejected: AtomicU64,
    pub dropped_oldest: AtomicU64,
    pub dropped_stale: AtomicU64,
    /// Σ policy lag of consumed unrolls, and how many were consumed.
    lag_sum: AtomicU64,
    consumed: AtomicU64,
}

impl IngressCounters {
    pub fn mean_policy_lag(&self) -> f64 {
        let n = self.consumed.load(Ordering::Relaxed);
        if n == 0 {
            0.0
        } else {
            self.lag_sum.load(Ordering::Relaxed) as f64 / n as f64
        }
    }

    fn count(counter: &AtomicU64) {
        counter.fetch_add(1, Ordering::Relaxed);
    }
}

#[derive(Debug)]
struct Queued {
    unroll: Unroll,
    position: u32,
    shard: u32,
}

/// The bounded unroll queue; consumers take the oldest first.
#[derive(Debug)]
pub struct UnrollQueue {
    items: Mutex<State>,
    changed: Condvar,
    /// Wakes async producers ([`UnrollQueue::push_async`]): the longest waiting one for each
    /// unroll consumed, all of them on a clear or a close.
    room: tokio::sync::Notify,
    capacity: usize,
    pub counters: IngressCounters,
}

#[derive(Debug, Default)]
struct State {
    queue: VecDeque<Queued>,
    /// Slots producers hold for unrolls they are still collecting ([`UnrollQueue::reserve`]).
    reserved: usize,
    closed: bool,
}

/// Why a pop returned nothing.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PopError {
    Timeout,
    /// [`UnrollQueue::close`] was called and the queue is empty.
    Closed,
}

impl UnrollQueue {
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "an unroll queue holds at least one unroll");
        Self {
            items: Mutex::new(State::default()),
            changed: Condvar::new(),
            room: tokio::sync::Notify::new(),
            capacity,
            counters: IngressCounters::default(),
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn len(&self) -> usize {
        self.lock().queue.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Adds an unroll collected in curriculum `position`. Returns false when the queue is
    /// closed (the learner is gone) and the unroll was not taken.
    pub fn push(&self, unroll: Unroll, position: u32, when_full: WhenFull) -> bool {
        self.push_from(unroll, position, 0, when_full)
    }

    /// [`UnrollQueue::push`] of an unroll from PPO shard `shard`.
    pub fn push_from(
        &self,
        unroll: Unroll,
        position: u32,
        shard: u32,
        when_full: WhenFull,
    ) -> bool {
        let mut state = self.lock();
        if let WhenFull::Wait(patience) = when_full {
            state = self
                .changed
                .wait_timeout_while(state, patience, |s| !s.closed && self.full(s))
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
        while self.full(&state) && !state.closed {
            match when_full {
                WhenFull::Block => {
                    state = self.changed.wait(state).unwrap_or_else(|e| e.into_inner());
                }
                WhenFull::DropOldest | WhenFull::Wait(_) => {
                    // Held slots alone fill it: nothing queued to drop, the unroll goes in.
                    if state.queue.pop_front().is_none() {
                        break;
                    }
                    IngressCounters::count(&self.counters.dropped_oldest);
                }
            }
        }
        self.enqueue(state, unroll, position, shard)
    }

    /// Holds a slot for an unroll not yet collected, waiting until one is free: queued
    /// unrolls and held slots together stay within the capacity. An in-process actor takes
    /// its slot before it collects, as torchbeast's actors take a free buffer before they
    /// step, so a full queue holds an actor back before its unroll starts, not after it was
    /// collected (where it would age while it waits). Returns false when the queue is closed.
    /// The slot is used by [`UnrollQueue::push_reserved`].
    pub fn reserve(&self) -> bool {
        let mut state = self.lock();
        while !state.closed && self.full(&state) {
            state = self.changed.wait(state).unwrap_or_else(|e| e.into_inner());
        }
        if state.closed {
            return false;
        }
        state.reserved += 1;
        true
    }

    /// Gives back a slot taken by [`UnrollQueue::reserve`] and not filled (an actor that
    /// stops or fails before its unroll is sent), so the queue keeps its whole capacity for
    /// the actors that go on. Without a held slot it does nothing.
    pub fn unreserve(&self) {
        let mut state = self.lock();
        if state.reserved == 0 {
            return;
        }
        state.reserved -= 1;
        drop(state);
        self.changed.notify_all();
        self.room.notify_one();
    }

    /// [`UnrollQueue::push_from`] into a slot taken by [`UnrollQueue::reserve`]: never
    /// waits. Without a held slot it is a blocking push.
    pub fn push_reserved(&self, unroll: Unroll, position: u32, shard: u32) -> bool {
        let mut state = self.lock();
        if state.reserved == 0 {
            drop(state);
            return self.push_from(unroll, position, shard, WhenFull::Block);
        }
        state.reserved -= 1;
        self.enqueue(state, unroll, position, shard)
    }

    /// [`UnrollQueue::push_from`] for a network stream: waits, without holding the
    /// runtime's thread, up to `patience` for room, and only then drops the oldest. A remote
    /// actor whose stream is not read is held back by HTTP/2 flow control, as torchbeast's
    /// actors wait for a free buffer, instead of its unrolls being collected and thrown away.
    pub async fn push_async(
        &self,
        unroll: Unroll,
        position: u32,
        shard: u32,
        patience: Duration,
    ) -> bool {
        let deadline = tokio::time::Instant::now() + patience;
        loop {
            // Registered before the check, so a pop between the check and the wait wakes it.
            let room = self.room.notified();
            {
                let state = self.lock();
                if state.closed || !self.full(&state) {
                    return self.enqueue(state, unroll, position, shard);
                }
            }
            if tokio::time::timeout_at(deadline, room).await.is_err() {
                return self.push_from(unroll, position, shard, WhenFull::DropOldest);
            }
        }
    }

    /// Appends to a queue with room (or refuses when it is closed).
    fn enqueue(
        &self,
        mut state: std::sync::MutexGuard<'_, State>,
        unroll: Unroll,
        position: u32,
        shard: u32,
    ) -> bool {
        if state.closed {
            return false;
        }
        state.queue.push_back(Queued {
            unroll,
            position,
            shard,
        });
        IngressCounters::count(&self.counters.accepted);
        drop(state);
        self.changed.notify_all();
        true
    }

    /// The oldest unroll of curriculum `position` whose policy is at most `max_lag` versions
    /// behind `current_version`. Unrolls of other positions or staler policies are dropped
    /// and counted as stale on the way.
    pub fn pop(
        &self,
        position: u32,
        current_version: u64,
        max_lag: u64,
        timeout: Duration,
    ) -> Result<Unroll, PopError> {
        self.pop_from(position, current_version, max_lag, timeout)
            .map(|(unroll, _)| unroll)
    }

    /// [`UnrollQueue::pop`], with the PPO shard the unroll came from.
    pub fn pop_from(
        &self,
        position: u32,
        current_version: u64,
        max_lag: u64,
        timeout: Duration,
    ) -> Result<(Unroll, u32), PopError> {
        let deadline = Instant::now() + timeout;
        let mut state = self.lock();
        loop {
            let mut freed = 0;
            while let Some(q) = state.queue.pop_front() {
                freed += 1;
                let lag = current_version.saturating_sub(q.unroll.policy_version);
                if q.position != position || lag > max_lag {
                    IngressCounters::count(&self.counters.dropped_stale);
                    continue;
                }
                drop(state);
                self.made_room(freed);
                self.counters.lag_sum.fetch_add(lag, Ordering::Relaxed);
                IngressCounters::count(&self.counters.consumed);
                return Ok((q.unroll, q.shard));
            }
            self.wake();
            if state.closed {
                return Err(PopError::Closed);
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(PopError::Timeout);
            }
            state = self
                .changed
                .wait_timeout(state, deadline - now)
                .unwrap_or_else(|e| e.into_inner())
                .0;
        }
    }

    /// Counts an unroll a link refused before it reached the queue.
    pub fn reject(&self) {
        IngressCounters::count(&self.counters.rejected);
    }

    /// Counts `n` unrolls a link lost before they reached the queue (a shared-memory
    /// publisher that waited out its patience), with those the queue itself dropped.
    pub fn count_dropped_oldest(&self, n: u64) {
        self.counters.dropped_oldest.fetch_add(n, Ordering::Relaxed);
    }

    /// Drops everything queued (a task switch) and returns how many were dropped.
    pub fn clear(&self) -> usize {
        let n = {
            let mut state = self.lock();
            let n = state.queue.len();
            state.queue.clear();
            n
        };
        self.wake();
        n
    }

    /// Wakes every waiter; pushes fail from now on and pops fail once the queue is empty.
    pub fn close(&self) {
        self.lock().closed = true;
        self.wake();
    }

    /// Wakes blocked producers and consumers, and all async producers: something left.
    fn wake(&self) {
        self.changed.notify_all();
        self.room.notify_waiters();
    }

    /// Wakes blocked producers and consumers, and as many async producers as slots were
    /// freed, longest waiting first (`Notify::notify_one` is FIFO). Waking them all let the
    /// runtime run the last woken first, so one flooding stream took every slot while
    /// another's unrolls waited out their patience.
    fn made_room(&self, freed: usize) {
        self.changed.notify_all();
        for _ in 0..freed {
            self.room.notify_one();
        }
    }

    /// No room for another unroll: queued ones and held slots fill the capacity, whichever
    /// producer asks (in-process, network or shared memory).
    fn full(&self, state: &State) -> bool {
        state.queue.len() + state.reserved >= self.capacity
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // The state is a plain VecDeque: a panic while holding the lock cannot leave it torn.
        self.items.lock().unwrap_or_else(|e| e.into_inner())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unroll(version: u64) -> Unroll {
        Unroll::with_capacity(0, version, 1, 1, 1)
    }

    const NOW: Duration = Duration::from_millis(1);

    #[test]
    fn held_slots_count_against_the_capacity() {
        let q = std::sync::Arc::new(UnrollQueue::new(2));
        assert!(q.reserve());
        assert!(q.push(unroll(0), 0, WhenFull::DropOldest));
        // One queued and one held: a third producer waits until the learner takes one.
        let q2 = q.clone();
        let waiter = std::thread::spawn(move || q2.reserve());
        std::thread::sleep(Duration::from_millis(50));
        assert!(!waiter.is_finished());
        assert_eq!(q.pop(0, 0, 10, NOW).unwrap().policy_version, 0);
        assert!(waiter.join().unwrap());
        // Both held slots push without waiting; the queue then holds two.
        assert!(q.push_reserved(unroll(1), 0, 0));
        assert!(q.push_reserved(unroll(2), 0, 0));
        assert_eq!(q.len(), 2);
        // A close wakes a producer waiting for a slot and refuses it.
        let q3 = q.clone();
        let waiter = std::thread::spawn(move || q3.reserve());
        std::thread::sleep(Duration::from_millis(20));
        q.close();
        assert!(!waiter.join().unwrap());
        assert!(!q.push_reserved(unroll(3), 0, 0));
    }

    #[test]
    fn a_slot_given_back_wakes_a_waiting_producer() {
        let q = std::sync::Arc::new(UnrollQueue::new(1));
        assert!(q.reserve());
        let q2 = q.clone();
        let waiter = std::thread::spawn(move || q2.reserve());
        std::thread::sleep(Duration::from_millis(50));
        assert!(!waiter.is_finished());
        q.unreserve();
        assert!(waiter.join().unwrap());
        // Giving back more than is held does not free room that was never taken.
        q.unreserve();
        q.unreserve();
        assert!(q.push_reserved(unroll(0), 0, 0));
        let q3 = q.clone();
        let waiter = std::thread::spawn(move || q3.reserve());
        std::thread::sleep(Duration::from_millis(50));
        assert!(!waiter.is_finished(), "a full queue gave room");
        q.close();
        assert!(!waiter.join().unwrap());
    }

    /// A remote producer's push counts the slots in-process actors hold: queued and held
    /// together stay within the capacity once those slots are filled.
    #[test]
    fn pushes_leave_room_for_held_slots() {
        let q = UnrollQueue::new(2);
        assert!(q.reserve());
        assert!(q.push(unroll(0), 0, WhenFull::DropOldest));
        assert!(q.push(unroll(1), 0, WhenFull::DropOldest));
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 1);
        assert!(q.push_reserved(unroll(2), 0, 0));
        assert_eq!(q.len(), 2);
        // Only held slots fill it: nothing to drop, the push goes in (it is not lost).
        let q = UnrollQueue::new(1);
        assert!(q.reserve());
        assert!(q.push(unroll(3), 0, WhenFull::DropOldest));
        assert_eq!(q.len(), 1);
    }

    #[test]
    fn an_async_push_waits_for_a_held_slot_given_back() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        let q = std::sync::Arc::new(UnrollQueue::new(1));
        assert!(q.reserve());
        let given = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let giver = {
            let (q, given) = (q.clone(), given.clone());
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(30));
                given.store(true, Ordering::SeqCst);
                q.unreserve();
            })
        };
        assert!(rt.block_on(q.push_async(unroll(7), 0, 0, Duration::from_secs(10))));
        assert!(given.load(Ordering::SeqCst), "pushed into a held slot");
        giver.join().unwrap();
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 0);
        assert_eq!(q.pop(0, 7, 0, NOW).unwrap().policy_version, 7);
    }

    #[test]
    fn drop_oldest_keeps_the_newest_and_counts() {
        let q = UnrollQueue::new(2);
        for v in 0..5 {
            assert!(q.push(unroll(v), 0, WhenFull::DropOldest));
        }
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 3);
        assert_eq!(q.pop(0, 4, 10, NOW).unwrap().policy_version, 3);
        assert_eq!(q.pop(0, 4, 10, NOW).unwrap().policy_version, 4);
        assert_eq!(q.pop(0, 4, 10, NOW), Err(PopError::Timeout));
    }

    #[test]
    fn stale_and_other_position_unrolls_are_skipped() {
        let q = UnrollQueue::new(8);
        q.push(unroll(1), 0, WhenFull::Block);
        q.push(unroll(9), 1, WhenFull::Block);
        q.push(unroll(8), 0, WhenFull::Block);
        let got = q.pop(0, 10, 3, NOW).unwrap();
        assert_eq!(got.policy_version, 8);
        assert_eq!(q.counters.dropped_stale.load(Ordering::Relaxed), 2);
        assert!((q.counters.mean_policy_lag() - 2.0).abs() < 1e-12);
    }

    #[test]
    fn block_waits_for_room_and_close_releases() {
        let q = std::sync::Arc::new(UnrollQueue::new(1));
        q.push(unroll(0), 0, WhenFull::Block);
        let producer = {
            let q = q.clone();
            std::thread::spawn(move || q.push(unroll(1), 0, WhenFull::Block))
        };
        std::thread::sleep(Duration::from_millis(20));
        assert_eq!(q.len(), 1, "the producer waits while the queue is full");
        assert_eq!(q.pop(0, 1, 5, NOW).unwrap().policy_version, 0);
        assert!(producer.join().unwrap());
        q.close();
        assert_eq!(q.pop(0, 1, 5, NOW).unwrap().policy_version, 1);
        assert_eq!(q.pop(0, 1, 5, NOW), Err(PopError::Closed));
        assert!(!q.push(unroll(2), 0, WhenFull::Block));
    }

    #[test]
    fn push_async_waits_for_room_then_drops_the_oldest() {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_time()
            .build()
            .unwrap();
        let q = std::sync::Arc::new(UnrollQueue::new(1));
        q.push(unroll(0), 0, WhenFull::Block);
        let consumer = {
            let q = q.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(30));
                q.pop(0, 1, 5, NOW).unwrap().policy_version
            })
        };
        // Room appears within the patience: nothing is dropped.
        assert!(rt.block_on(q.push_async(unroll(1), 0, 0, Duration::from_secs(10))));
        assert_eq!(consumer.join().unwrap(), 0);
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 0);
        // None appears: after the patience the oldest goes, counted.
        assert!(rt.block_on(q.push_async(unroll(2), 0, 0, Duration::from_millis(10))));
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 1);
        assert_eq!(q.pop(0, 2, 5, NOW).unwrap().policy_version, 2);
        q.close();
        assert!(!rt.block_on(q.push_async(unroll(3), 0, 0, Duration::from_secs(10))));
    }

    #[test]
    fn wait_waits_for_room_then_drops_the_oldest() {
        let q = std::sync::Arc::new(UnrollQueue::new(1));
        q.push(unroll(0), 0, WhenFull::Block);
        let consumer = {
            let q = q.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(30));
                q.pop(0, 1, 5, NOW).unwrap().policy_version
            })
        };
        let patient = WhenFull::Wait(Duration::from_secs(10));
        assert!(
            q.push(unroll(1), 0, patient),
            "room appears within the patience"
        );
        assert_eq!(consumer.join().unwrap(), 0);
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 0);
        let t0 = Instant::now();
        assert!(q.push(unroll(2), 0, WhenFull::Wait(Duration::from_millis(20))));
        assert!(t0.elapsed() >= Duration::from_millis(20), "it waited first");
        assert_eq!(q.counters.dropped_oldest.load(Ordering::Relaxed), 1);
        assert_eq!(q.pop(0, 2, 5, NOW).unwrap().policy_version, 2);
        q.close();
        assert!(!q.push(unroll(3), 0, patient), "closed: refused at once");
    }
}
