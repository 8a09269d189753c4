//! The learner service's periodic log line: frames/s, unrolls/s in and dropped, queue depth,
//! policy lag and connected actors, the figures `Status` serves, in `tracing` every few
//! seconds as rates per second over the period.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::admission::Admission;
use crate::grpc::server::LearnerGauges;
use crate::queue::UnrollQueue;

/// Logs until dropped.
pub struct Reporter {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Reporter {
    pub fn start(
        queue: Arc<UnrollQueue>,
        gauges: Arc<LearnerGauges>,
        admission: Arc<Admission>,
        every: Duration,
    ) -> std::io::Result<Self> {
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let stop = stop.clone();
            std::thread::Builder::new()
                .name("learner-report".into())
                .spawn(move || report(&queue, &gauges, &admission, every, &stop))?
        };
        Ok(Self {
            stop,
            thread: Some(thread),
        })
    }
}

impl Drop for Reporter {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            t.thread().unpark();
            let _ = t.join();
        }
    }
}

fn report(
    queue: &UnrollQueue,
    gauges: &LearnerGauges,
    admission: &Admission,
    every: Duration,
    stop: &AtomicBool,
) {
    let c = &queue.counters;
    let read = || {
        [
            &c.accepted,
            &c.rejected,
            &c.dropped_oldest,
            &c.dropped_stale,
        ]
        .map(|n| n.load(Ordering::Relaxed))
    };
    let (mut last, mut last_step, mut at) = (
        read(),
        gauges.global_step.load(Ordering::Relaxed),
        Instant::now(),
    );
    while !stop.load(Ordering::Relaxed) {
        std::thread::park_timeout(every);
        if stop.load(Ordering::Relaxed) {
            break;
        }
        let (now, step) = (read(), gauges.global_step.load(Ordering::Relaxed));
        let secs = at.elapsed().as_secs_f64().max(1e-9);
        let rate = |i: usize| format!("{:.1}", (now[i] - last[i]) as f64 / secs);
        tracing::info!(
            frames_per_s = format!("{:.0}", step.saturating_sub(last_step) as f64 / secs),
            unrolls_per_s = rate(0),
            rejected_per_s = rate(1),
            dropped_oldest_per_s = rate(2),
            dropped_stale_per_s = rate(3),
            queue = format!("{}/{}", queue.len(), queue.capacity()),
            mean_policy_lag = format!("{:.2}", c.mean_policy_lag()),
            actors = admission.connected(),
            "learner"
        );
        (last, last_step, at) = (now, step, Instant::now());
    }
}
