//! The evaluator's loop: pull the next eval point's pinned snapshot from the learner,
//! evaluate every curriculum task, store the point, acknowledge it — until the run is done.
//! The same loop runs as a thread beside an in-process learner (`maskrl run`, over the
//! learner's `EvalBoard` itself) and as a process (`maskrl evaluator`, over gRPC).
//!
//! Exactly once: the next point asked for is always the one after the last index in the
//! store, and the learner keeps a snapshot until it is acknowledged, so an evaluator killed
//! at any moment and restarted neither skips nor repeats a point.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use envs::Env;
use transport::TransportError;
use transport::board::{EvalBoard, EvalJob};
use transport::link::{EvalSource, EvalWork};

use crate::continual::{EpisodeRule, EvalError, evaluate_all};
use crate::inference::InferenceEval;
use crate::store::{EvalPoint, EvalRecord, InferenceRecord, Phase, Store, StoreError};

/// How long one ask for the next eval point waits on the learner.
const ASK_WAIT: Duration = Duration::from_secs(5);

/// How the tasks are evaluated (SPEC §8.2): every task's episodes at every point.
pub type EvalSettings = EpisodeRule;

/// Why the loop stopped early.
#[derive(Debug, thiserror::Error)]
pub enum FollowError {
    #[error("eval point {eval_index}: {source}")]
    Eval { eval_index: u64, source: EvalError },
    #[error("results store: {0}")]
    Store(#[from] StoreError),
    #[error("link to the learner: {0}")]
    Link(#[from] TransportError),
}

/// Evaluates the eval points `source` hands out into run `run_id` of `store` until the run is
/// finished (Ok, with the points stored) or `stop` is set. With `inference`, every point
/// also evaluates the tasks seen so far with their identity hidden, stored with the point.
pub fn follow(
    source: &mut dyn EvalSource,
    env: &mut dyn Env,
    settings: EvalSettings,
    mut inference: Option<&mut InferenceEval>,
    store: &mut Store,
    run_id: &str,
    stop: &AtomicBool,
) -> Result<u64, FollowError> {
    let started = Instant::now();
    let mut stored = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let after = store.last_eval_index(run_id)?;
        let (job, policy) = match source.next(after, ASK_WAIT)? {
            EvalWork::Job(job, policy) => (job, policy),
            EvalWork::NotYet => continue,
            EvalWork::Finished => break,
        };
        let t0 = Instant::now();
        let failed = |source| FollowError::Eval {
            eval_index: job.eval_index,
            source,
        };
        let returns =
            evaluate_all(policy.as_ref(), env, &settings, job.eval_index).map_err(failed)?;
        let inferred = match inference.as_deref_mut() {
            Some(inference) => inference
                .point(
                    policy.as_ref(),
                    &settings,
                    job.eval_index,
                    (job.train_task, job.cycle),
                )
                .map_err(failed)?,
            None => Vec::new(),
        };
        if !source.still_current(&job)? {
            tracing::warn!(
                eval_index = job.eval_index,
                "the learner restarted; dropping its old eval point"
            );
            continue;
        }
        store_point(
            store,
            run_id,
            &job,
            (returns, &inferred),
            started.elapsed().as_secs_f64(),
        )?;
        store.add_phase_seconds(run_id, &[(Phase::Eval, t0.elapsed().as_secs_f64())])?;
        source.ack(job.eval_index)?;
        stored += 1;
        tracing::debug!(
            eval_index = job.eval_index,
            global_step = job.global_step,
            "eval point stored"
        );
    }
    Ok(stored)
}

/// [`follow`] on a thread beside an in-process learner, over its eval board. A failure
/// marks the board failed, so the learner stops waiting for the points and fails the run.
pub fn spawn_thread(
    board: Arc<EvalBoard>,
    mut env: Box<dyn Env>,
    settings: EvalSettings,
    mut inference: Option<InferenceEval>,
    mut store: Store,
    run_id: String,
) -> std::thread::JoinHandle<Result<u64, FollowError>> {
    std::thread::Builder::new()
        .name("evaluator".into())
        .spawn(move || {
            let never = AtomicBool::new(false);
            let mut source = board.clone();
            let out = follow(
                &mut source,
                env.as_mut(),
                settings,
                inference.as_mut(),
                &mut store,
                &run_id,
                &never,
            );
            if let Err(e) = &out {
                board.fail(format!("the evaluator thread stopped: {e}"));
            }
            out
        })
        .expect("spawn the evaluator thread")
}

/// Writes one eval point, its per-task episode returns (`[task][episode]`) and its
/// task-inference records (none without task inference), in one transaction.
pub fn store_point(
    store: &mut Store,
    run_id: &str,
    job: &EvalJob,
    (returns, inferred): (Vec<Vec<f64>>, &[InferenceRecord]),
    wall_time_s: f64,
) -> Result<(), StoreError> {
    let point = EvalPoint {
        run_id: run_id.into(),
        eval_index: job.eval_index,
        global_step: job.global_step,
        learner_step: job.iteration,
        train_task_k: job.train_task as u32,
        cycle: job.cycle,
        policy_version: job.policy_version,
        wall_time_s,
    };
    let records: Vec<EvalRecord> = returns
        .into_iter()
        .enumerate()
        .map(|(k, returns)| EvalRecord::new(job.eval_index, k as u32, returns))
        .collect();
    store.insert_eval_point_inferred(&point, &records, inferred)?;
    Ok(())
}
