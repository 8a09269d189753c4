//! The IMPALA lifelong loop (SPEC §4.1): actors step their environments with the latest
//! published snapshot and push unrolls into the learner's bounded queue; the learner takes B
//! env columns per step, runs one V-trace step, and publishes a new snapshot after every step.
//!
//! Unlike the PPO loop this one is not bit-reproducible: which snapshot an actor acts with
//! depends on timing, as in torchbeast. A resume continues from the last checkpoint with the
//! same structure, not the same numbers.

use std::collections::BTreeMap;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use transport::Unroll;
use transport::queue::PopError;
use transport::record::Phase;

use super::clock::PhaseClock;
use super::{Engine, Position, RunError, TrainCurve};
use crate::config::ImpalaRunConfig;
use crate::impala::{ImpalaConfig, ImpalaStepStats, impala_step_with, linear_decay_lr};
use crate::vtrace::VtraceClip;

pub(super) fn learn(
    e: &mut Engine<'_>,
    start: Position,
    clock: &mut PhaseClock,
) -> Result<(), RunError> {
    let plan = e.plan;
    let cfg = &plan.cfg;
    let frames_per_task = ((cfg.scale * cfg.steps_per_task as f64).ceil() as u64).max(1);
    let done_before = frames_per_task * start.next_task as u64 + start.task_frames;
    e.progress
        .begin(frames_per_task * plan.tasks.len() as u64, done_before);
    let started = Instant::now();
    let mut at = start;
    for pos in start.next_task..plan.tasks.len() {
        let task = plan.tasks[pos];
        // A checkpoint within this task: its visit is open in the restored bank already.
        let resumed = pos == start.next_task && start.task_frames > 0;
        if !resumed {
            e.start_task(pos, at.global_step)?;
        }
        // The learner's parameters are published before the first action (SPEC §4.1
        // `sync_before_first_step`).
        e.links.publish(
            e.trainer,
            plan.n_tasks,
            at.global_iteration,
            (task, pos),
            false,
        )?;
        let (task_frames, last_eval_step) = if resumed {
            (start.task_frames, start.last_eval_step)
        } else {
            (0, at.global_step)
        };
        let visit = Visit {
            pos,
            task_frames,
            last_eval_step,
            frames_per_task,
        };
        learn_task(e, visit, &mut at, (start.global_step, started), clock)?;
        e.finish_task(pos, &mut at, clock)?;
    }
    e.progress.finish();
    Ok(())
}

/// Where one task visit stands.
struct Visit {
    pos: usize,
    task_frames: u64,
    last_eval_step: u64,
    frames_per_task: u64,
}

/// The learner steps of one task visit, from `visit.task_frames` to the task's frames.
fn learn_task(
    e: &mut Engine<'_>,
    mut visit: Visit,
    at: &mut Position,
    (first_step, started): (u64, Instant),
    clock: &mut PhaseClock,
) -> Result<(), RunError> {
    let (plan, task) = (e.plan, e.plan.tasks[visit.pos]);
    let im = &plan.cfg.impala;
    let step_cfg = step_config(im);
    let eval_every = ((plan.cfg.scale * im.eval_interval_steps as f64).ceil() as u64).max(1);
    let checkpoint_every = (plan.cfg.scale * im.checkpoint_interval_steps as f64).ceil() as u64;
    let frames_per_step = (im.unroll_len * im.batch_size) as u64;
    let mut last_checkpoint = visit.task_frames;
    while visit.task_frames < visit.frames_per_task {
        let t0 = Instant::now();
        let unroll = clock.time(Phase::Rollout, || {
            next_batch(e, visit.pos, at.global_iteration)
        })?;
        let curve = TrainCurve::of_episodes(&unroll);
        let stats = clock.time(Phase::Update, || {
            let batch = e.method.batch(unroll)?;
            let lr = linear_decay_lr(im.lr, visit.task_frames, visit.frames_per_task);
            e.trainer.set_lr(lr)?;
            Ok::<_, RunError>(impala_step_with(e.trainer, e.method, &batch, &step_cfg)?)
        })?;
        visit.task_frames += frames_per_step;
        at.global_step += frames_per_step;
        at.global_iteration += 1;
        // ProcGen's rule (SPEC §8.1): the first check of a visit, then whenever more than
        // the interval has passed since the last eval; and the visit's last step, so that
        // every task (and the run) ends on an eval point.
        let first = visit.task_frames == frames_per_step;
        let last = visit.task_frames >= visit.frames_per_task;
        let eval_due = first || last || at.global_step > visit.last_eval_step + eval_every;
        let snapshot = e.links.publish(
            e.trainer,
            plan.n_tasks,
            at.global_iteration,
            (task, visit.pos),
            eval_due,
        )?;
        let fps = frames_per_step as f64 / t0.elapsed().as_secs_f64();
        let lag = at.global_iteration - 1 - curve.policy_version;
        e.record_train_point(task, at.global_step, curve, impala_losses(&stats, lag), fps)?;
        if eval_due {
            visit.last_eval_step = at.global_step;
            e.submit_eval(at, visit.pos, snapshot)?;
            let rate = (at.global_step - first_step) as f64 / started.elapsed().as_secs_f64();
            // A visit's last step may pass its frames (640 frames a step).
            let left = (visit.frames_per_task * (plan.tasks.len() - visit.pos) as u64)
                .saturating_sub(visit.task_frames);
            tracing::info!(
                task,
                learner_step = at.global_iteration,
                global_step = at.global_step,
                frames_per_s = format!("{rate:.0}"),
                eta = super::eta(left, rate),
                train_return = curve
                    .episode_return_mean
                    .map_or("-".to_owned(), |r| format!("{r:.3}")),
                policy_lag = lag,
                queue_dropped_stale = e.links.queue.counters.dropped_stale.load(Ordering::Relaxed),
                "eval point queued"
            );
        }
        e.progress.advance(
            frames_per_step,
            &format!("task {task}, loss {:.3}", stats.loss.total),
        );
        if checkpoint_every > 0
            && visit.task_frames < visit.frames_per_task
            && visit.task_frames >= last_checkpoint + checkpoint_every
            && e.evals_stored()?
        {
            checkpoint_within(e, &visit, at, clock)?;
            last_checkpoint = visit.task_frames;
        }
    }
    Ok(())
}

/// A checkpoint within the task visit (every eval point so far is stored).
fn checkpoint_within(
    e: &mut Engine<'_>,
    visit: &Visit,
    at: &mut Position,
    clock: &mut PhaseClock,
) -> Result<(), RunError> {
    at.task_frames = visit.task_frames;
    at.last_eval_step = visit.last_eval_step;
    e.checkpoint(at, None, clock)?;
    tracing::info!(
        task = e.plan.tasks[visit.pos],
        task_frames = visit.task_frames,
        global_step = at.global_step,
        "checkpoint written"
    );
    Ok(())
}

/// B env columns from the queue (unrolls of this visit, within the lag the links allow).
fn next_batch(e: &Engine<'_>, pos: usize, version: u64) -> Result<Unroll, RunError> {
    let im = &e.plan.cfg.impala;
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let mut batch = Vec::with_capacity(unrolls_per_step);
    let mut waiting_since = Instant::now();
    while batch.len() < unrolls_per_step {
        match e.links.queue.pop(
            pos as u32,
            version,
            e.links.max_policy_lag,
            Duration::from_secs(1),
        ) {
            Ok(u) => batch.push(u),
            Err(PopError::Timeout) => {
                if waiting_since.elapsed() > Duration::from_secs(10) {
                    tracing::info!(
                        task = e.plan.tasks[pos],
                        have = batch.len(),
                        need = unrolls_per_step,
                        "waiting for actors"
                    );
                    waiting_since = Instant::now();
                }
            }
            Err(PopError::Closed) => {
                return Err(RunError::Invalid("the unroll queue closed".into()));
            }
        }
    }
    Unroll::concat_envs(&batch).map_err(RunError::Invalid)
}

/// One learner step's settings from the run config (SPEC §4).
pub fn step_config(im: &ImpalaRunConfig) -> ImpalaConfig {
    ImpalaConfig {
        discount: im.discount,
        reward_clip: (im.reward_clip > 0.0).then_some(im.reward_clip),
        baseline_cost: im.baseline_cost,
        entropy_cost: im.entropy_cost,
        grad_clip: im.grad_clip,
        vtrace: VtraceClip::torchbeast(),
    }
}

fn impala_losses(stats: &ImpalaStepStats, lag: u64) -> BTreeMap<String, f64> {
    let l = &stats.loss;
    BTreeMap::from([
        ("policy".to_owned(), f64::from(l.pg)),
        ("baseline".to_owned(), f64::from(l.baseline)),
        ("entropy".to_owned(), f64::from(l.entropy)),
        ("total".to_owned(), f64::from(l.total)),
        ("grad_norm".to_owned(), f64::from(stats.grad_norm)),
        ("mean_rho".to_owned(), f64::from(stats.mean_rho)),
        ("policy_lag".to_owned(), lag as f64),
        // The lifelong method's own terms (online EWC's penalty); 0 for the others.
        ("method".to_owned(), f64::from(stats.method_loss)),
    ])
}
