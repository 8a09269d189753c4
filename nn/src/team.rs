//! [`Team`]: threads kept for the short parallel passes of a learner step.
//!
//! A CT-graph PPO update is 512 steps of a few tens of µs each, and each step has two passes
//! over the mask bank that two cores finish faster than one (the passes stream several MB
//! from L3, which one core's L2 interface caps). Handing a pass to a thread pool costs a
//! wake-up of several µs; a team member instead spins for a while after each pass, so the next
//! one starts within a cache-line transfer, and parks when the learner goes quiet (rollouts,
//! evaluation) so it does not hold a core it is not using.
//!
//! ```text
//! team.run(&|worker| …)        job(w) once for each w in 0..n, each claimed by whichever of
//!                              the caller and the team's threads comes first; returns when
//!                              all are done (a panic in any is re-raised)
//! ```
//! A member that has lost its core (more runnable threads than cores: a learner beside its
//! actors, or another run) claims nothing: the caller does its share, and waits only for
//! work a member started, never for a member that did not start.
//! One learner shares one team (`Arc<Team>`) between its network's products and its mask
//! bank's passes, which never run at once; a caller that finds the team busy with another
//! pass (a clone of the policy on another thread, say) runs its own pass alone.

use std::ops::Range;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::fpenv;

/// How long a member spins for the next pass before it parks.
const SPIN: Duration = Duration::from_micros(200);
/// How long the caller spins for its members to finish a pass before it yields its core
/// between checks.
const YIELD_AFTER: Duration = Duration::from_micros(50);

/// A pass: called once per worker index.
type Job<'a> = dyn Fn(usize) + Sync + 'a;

struct Shared {
    /// Bumped once per pass (and at shutdown).
    epoch: AtomicU64,
    /// The current pass: a `*const &Job` valid until every member has reported done.
    job: AtomicPtr<()>,
    /// The next unclaimed worker index of the current pass, and how many are finished.
    next: AtomicUsize,
    done: AtomicUsize,
    /// Members between loading `job` and letting go of it: `run` returns only once none is.
    inside: AtomicUsize,
    /// The first panic of the pass, re-raised by `run`.
    panicked: Mutex<Option<Box<dyn std::any::Any + Send>>>,
    shutdown: AtomicBool,
    /// Members that are parked or about to park, so `run` must unpark them.
    sleeping: AtomicUsize,
    /// A pass is running: a `run` from elsewhere meanwhile runs its pass on its own thread.
    busy: AtomicBool,
    /// The caller's subnormal handling ([`crate::fpenv`]), which members take for the pass.
    flush_denormals: AtomicBool,
    /// Workers, the caller included: the worker indices of every pass.
    size: usize,
}

/// The caller plus `size − 1` spinning threads. See the module documentation.
pub struct Team {
    shared: Arc<Shared>,
    members: Vec<JoinHandle<()>>,
}

impl Team {
    /// A team of `size` workers (the caller counts as one); `size ≤ 1` runs passes inline.
    pub fn new(size: usize) -> Self {
        let shared = Arc::new(Shared {
            epoch: AtomicU64::new(0),
            job: AtomicPtr::new(std::ptr::null_mut()),
            next: AtomicUsize::new(0),
            done: AtomicUsize::new(0),
            inside: AtomicUsize::new(0),
            panicked: Mutex::new(None),
            shutdown: AtomicBool::new(false),
            sleeping: AtomicUsize::new(0),
            busy: AtomicBool::new(false),
            flush_denormals: AtomicBool::new(false),
            size: size.max(1),
        });
        let members = (1..size.max(1))
            .map(|worker| {
                let shared = Arc::clone(&shared);
                thread::Builder::new()
                    .name(format!("nn-team-{worker}"))
                    .spawn(move || member(&shared))
                    .expect("spawning a team thread")
            })
            .collect();
        Self { shared, members }
    }

    /// Number of workers, the caller included.
    pub fn size(&self) -> usize {
        self.members.len() + 1
    }

    /// Runs `job(w)` once for every worker index `w` in `0..size()`, on the calling thread and
    /// the team's, whichever claims `w` first, and returns when all have finished. A panic in
    /// any is re-raised here, after the others have finished. Members compute with the
    /// caller's subnormal handling.
    pub fn run(&self, job: &Job<'_>) {
        let shared = &*self.shared;
        if self.members.is_empty() || shared.busy.swap(true, Ordering::Acquire) {
            (0..self.size()).for_each(job);
            return;
        }
        struct Idle<'a>(&'a AtomicBool);
        impl Drop for Idle<'_> {
            fn drop(&mut self) {
                self.0.store(false, Ordering::Release);
            }
        }
        let _idle = Idle(&shared.busy);
        let n = self.size();
        shared.next.store(0, Ordering::SeqCst);
        shared.done.store(0, Ordering::SeqCst);
        shared
            .flush_denormals
            .store(fpenv::flush_denormals(), Ordering::SeqCst);
        // The pointer is only dereferenced by members counted in `inside`, and this function
        // does not return while one is.
        let job_ref: &Job<'_> = job;
        shared
            .job
            .store(&job_ref as *const &Job<'_> as *mut (), Ordering::SeqCst);
        shared.epoch.fetch_add(1, Ordering::SeqCst);
        if shared.sleeping.load(Ordering::SeqCst) > 0 {
            for m in &self.members {
                m.thread().unpark();
            }
        }
        claim_all(shared, job, n);
        // Work a member claimed is under way on a running thread (or one preempted mid-part).
        wait_until(|| shared.done.load(Ordering::Acquire) >= n);
        shared.job.store(std::ptr::null_mut(), Ordering::SeqCst);
        // A member that loaded the pointer finds nothing left to claim and lets go of it.
        wait_until(|| shared.inside.load(Ordering::SeqCst) == 0);
        let panicked = shared
            .panicked
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .take();
        if let Some(payload) = panicked {
            resume_unwind(payload);
        }
    }
}

/// Claims worker indices of the current pass and runs them until none is left. A panicking
/// part is recorded (and counted done) so that the pass still ends.
fn claim_all(shared: &Shared, job: &Job<'_>, n: usize) {
    loop {
        let w = shared.next.fetch_add(1, Ordering::AcqRel);
        if w >= n {
            return;
        }
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| job(w))) {
            let mut first = shared.panicked.lock().unwrap_or_else(|e| e.into_inner());
            first.get_or_insert(payload);
        }
        shared.done.fetch_add(1, Ordering::Release);
    }
}

/// Spins briefly for `ready`, then yields the core between checks: a thread this late has
/// most likely lost its core, and spinning out the scheduler's quantum would keep it off.
fn wait_until(ready: impl Fn() -> bool) {
    let waited = Instant::now();
    let mut spins = 0u32;
    while !ready() {
        spins = spins.wrapping_add(1);
        if spins.is_multiple_of(64) && waited.elapsed() > YIELD_AFTER {
            thread::yield_now();
        } else {
            std::hint::spin_loop();
        }
    }
}

fn member(shared: &Shared) {
    let mut seen = 0u64;
    loop {
        let started = Instant::now();
        let mut spins = 0u32;
        let epoch = loop {
            let epoch = shared.epoch.load(Ordering::SeqCst);
            if epoch != seen {
                break epoch;
            }
            spins = spins.wrapping_add(1);
            if spins.is_multiple_of(64) && started.elapsed() > SPIN {
                shared.sleeping.fetch_add(1, Ordering::SeqCst);
                if shared.epoch.load(Ordering::SeqCst) == seen {
                    thread::park();
                }
                shared.sleeping.fetch_sub(1, Ordering::SeqCst);
            } else {
                std::hint::spin_loop();
            }
        };
        seen = epoch;
        if shared.shutdown.load(Ordering::SeqCst) {
            return;
        }
        let flush = shared.flush_denormals.load(Ordering::SeqCst);
        if fpenv::flush_denormals() != flush {
            fpenv::set_flush_denormals(flush);
        }
        shared.inside.fetch_add(1, Ordering::SeqCst);
        let job = shared.job.load(Ordering::SeqCst) as *const &Job<'_>;
        if !job.is_null() {
            // SAFETY: `run` stored a pointer to a live `&Job` before bumping the epoch, and
            // does not return while this member is `inside`.
            let job = unsafe { *job };
            claim_all(shared, job, shared.size);
        }
        shared.inside.fetch_sub(1, Ordering::SeqCst);
    }
}

impl Drop for Team {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::SeqCst);
        self.shared.epoch.fetch_add(1, Ordering::SeqCst);
        for m in &self.members {
            m.thread().unpark();
        }
        for m in self.members.drain(..) {
            let _ = m.join();
        }
    }
}

impl std::fmt::Debug for Team {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Team").field("size", &self.size()).finish()
    }
}

/// `n` entries in up to `workers` contiguous parts of whole `block`-long blocks (a block is
/// never split, so per-block sums do not depend on the split), in order.
pub(crate) fn block_parts(n: usize, block: usize, workers: usize) -> Vec<Range<usize>> {
    let n_blocks = n.div_ceil(block);
    let parts = workers.clamp(1, n_blocks.max(1));
    (0..parts)
        .map(|w| {
            let blocks = share(n_blocks, w, parts);
            (blocks.start * block).min(n)..(blocks.end * block).min(n)
        })
        .collect()
}

/// `s` cut into the consecutive `parts` (each range times `scale` entries of `s`).
pub(crate) fn split_parts<'a, T>(
    mut s: &'a mut [T],
    parts: &[Range<usize>],
    scale: usize,
) -> Vec<Mutex<Option<&'a mut [T]>>> {
    parts
        .iter()
        .map(|r| {
            let (part, rest) = std::mem::take(&mut s).split_at_mut(r.len() * scale);
            s = rest;
            Mutex::new(Some(part))
        })
        .collect()
}

/// Takes part `w` of those handed out (by [`split_parts`], say); each is taken once, by its
/// worker.
pub(crate) fn take_part<P>(parts: &[Mutex<Option<P>>], w: usize) -> P {
    parts[w]
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .take()
        .expect("each part is taken once")
}

/// `f(part)` for each of `n_parts` parts: on `team` when there is one and more than one part,
/// else in order on this thread. Workers take the next part as they finish one, so a worker
/// that starts late (woken from a park, or sharing its core) takes fewer.
pub(crate) fn run_parts(team: Option<&Team>, n_parts: usize, f: &(dyn Fn(usize) + Sync)) {
    match team {
        Some(team) if n_parts > 1 => {
            let next = AtomicUsize::new(0);
            team.run(&|_| {
                loop {
                    let part = next.fetch_add(1, Ordering::Relaxed);
                    if part >= n_parts {
                        break;
                    }
                    f(part);
                }
            });
        }
        _ => (0..n_parts).for_each(f),
    }
}

/// How many parts to cut a pass into for `team`: two per worker, so that a faster one can
/// take more (more, smaller parts measured no better).
pub(crate) fn parts_for(team: Option<&Team>) -> usize {
    team.map_or(1, |t| 2 * t.size())
}

/// The part `worker` of `workers` takes of `n` items: contiguous, in order, sizes differing
/// by at most one.
pub(crate) fn share(n: usize, worker: usize, workers: usize) -> Range<usize> {
    let (q, r) = (n / workers, n % workers);
    let start = worker * q + worker.min(r);
    start..start + q + usize::from(worker < r)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_worker_runs_once_per_pass_and_passes_follow_each_other() {
        for size in [1, 2, 3] {
            let team = Team::new(size);
            assert_eq!(team.size(), size);
            for pass in 0..200 {
                let hits = Mutex::new(vec![0usize; size]);
                team.run(&|w| hits.lock().unwrap()[w] += pass + 1);
                assert_eq!(*hits.lock().unwrap(), vec![pass + 1; size]);
                if pass == 100 {
                    // Let the members park, then wake them.
                    thread::sleep(SPIN * 5);
                }
            }
        }
    }

    #[test]
    fn members_take_the_callers_subnormal_handling() {
        let team = Team::new(2);
        for on in [true, false, true] {
            let was = fpenv::set_flush_denormals(on);
            let seen = Mutex::new(Vec::new());
            team.run(&|_| seen.lock().unwrap().push(fpenv::flush_denormals()));
            fpenv::set_flush_denormals(was);
            let on = on && cfg!(target_arch = "x86_64");
            assert_eq!(*seen.lock().unwrap(), vec![on, on]);
        }
    }

    #[test]
    fn a_pass_started_inside_a_pass_runs_inline() {
        let team = Team::new(2);
        let hits = AtomicUsize::new(0);
        team.run(&|_| {
            team.run(&|_| {
                hits.fetch_add(1, Ordering::SeqCst);
            });
        });
        assert_eq!(hits.load(Ordering::SeqCst), 4);
    }

    #[test]
    fn a_panicking_worker_is_reported_and_the_team_goes_on() {
        let team = Team::new(2);
        let caught = catch_unwind(AssertUnwindSafe(|| {
            team.run(&|w| assert!(w != 1, "worker 1 fails"));
        }));
        // The part's own panic, whichever thread ran it.
        let payload = caught.unwrap_err();
        let message = payload
            .downcast_ref::<&str>()
            .copied()
            .or_else(|| payload.downcast_ref::<String>().map(String::as_str));
        assert_eq!(message, Some("worker 1 fails"));
        let sum = AtomicUsize::new(0);
        team.run(&|w| {
            sum.fetch_add(w + 1, Ordering::SeqCst);
        });
        assert_eq!(sum.load(Ordering::SeqCst), 3);
    }

    #[test]
    fn block_parts_are_whole_blocks_in_order() {
        assert_eq!(block_parts(0, 4, 2), vec![0..0]);
        assert_eq!(block_parts(3, 4, 2), vec![0..3]);
        assert_eq!(block_parts(9, 4, 2), vec![0..8, 8..9]);
        assert_eq!(block_parts(17, 4, 2), vec![0..12, 12..17]);
        let mut v: Vec<u32> = (0..10).collect();
        let parts = split_parts(&mut v, &[0..2, 2..5], 2);
        assert_eq!(take_part(&parts, 1), &[4, 5, 6, 7, 8, 9]);
        assert_eq!(take_part(&parts, 0), &[0, 1, 2, 3]);
    }

    #[test]
    fn shares_cover_the_items_in_order() {
        for n in [0, 1, 5, 109] {
            for workers in 1..5 {
                let parts: Vec<_> = (0..workers).map(|w| share(n, w, workers)).collect();
                assert_eq!(parts[0].start, 0);
                assert_eq!(parts[workers - 1].end, n);
                assert!(parts.windows(2).all(|p| p[0].end == p[1].start));
                assert!(parts.iter().all(|p| p.len() + 1 >= n / workers));
            }
        }
    }
}
