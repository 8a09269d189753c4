//! Where the learner's wall time goes, by [`Phase`]: each interval between two flushes is
//! split into rollout, update and eval wait as measured, and bookkeeping for the rest, so the
//! phases of a run add up to the learner's wall time.

use std::time::{Duration, Instant};

use transport::record::Phase;

pub(super) struct PhaseClock {
    since: Instant,
    rollout: Duration,
    update: Duration,
    eval_wait: Duration,
}

impl PhaseClock {
    pub(super) fn start() -> Self {
        PhaseClock::since(Instant::now())
    }

    fn since(since: Instant) -> Self {
        PhaseClock {
            since,
            rollout: Duration::ZERO,
            update: Duration::ZERO,
            eval_wait: Duration::ZERO,
        }
    }

    /// Runs `work`, counting its wall time to `phase` (one of the measured three).
    pub(super) fn time<T>(&mut self, phase: Phase, work: impl FnOnce() -> T) -> T {
        let t0 = Instant::now();
        let out = work();
        let spent = t0.elapsed();
        match phase {
            Phase::Rollout => self.rollout += spent,
            Phase::Update => self.update += spent,
            Phase::EvalWait => self.eval_wait += spent,
            Phase::Bookkeeping | Phase::Eval => {}
        }
        out
    }

    /// The seconds per phase since the last take, bookkeeping being the rest; restarts.
    pub(super) fn take(&mut self) -> [(Phase, f64); 4] {
        let now = Instant::now();
        let total = now - self.since;
        let measured = self.rollout + self.update + self.eval_wait;
        let out = [
            (Phase::Rollout, self.rollout.as_secs_f64()),
            (Phase::Update, self.update.as_secs_f64()),
            (Phase::EvalWait, self.eval_wait.as_secs_f64()),
            (
                Phase::Bookkeeping,
                total.saturating_sub(measured).as_secs_f64(),
            ),
        ];
        *self = PhaseClock::since(now);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_phases_add_up_to_the_interval_and_restart_at_a_take() {
        let mut clock = PhaseClock::start();
        clock.time(Phase::Update, || {
            std::thread::sleep(Duration::from_millis(20))
        });
        clock.time(Phase::Rollout, || {
            std::thread::sleep(Duration::from_millis(10))
        });
        std::thread::sleep(Duration::from_millis(5));
        let t0 = clock.since;
        let split = clock.take();
        let total: f64 = split.iter().map(|(_, s)| s).sum();
        assert!((total - (clock.since - t0).as_secs_f64()).abs() < 1e-6);
        let of = |p| split.iter().find(|(q, _)| *q == p).unwrap().1;
        assert!(of(Phase::Update) >= 0.020 && of(Phase::Rollout) >= 0.010);
        assert!(of(Phase::Bookkeeping) >= 0.005);
        let again = clock.take();
        assert!(again[..3].iter().all(|(_, s)| *s == 0.0), "{again:?}");
    }
}
