//! The PPO lifelong loop (SPEC §3), lock-step: each iteration publishes the policy as
//! version v, waits for one rollout of v from each actor shard (they split `ppo.n_workers`),
//! records each on its shard's tape, updates, repeats. One shard seeds its environments and
//! sampling exactly as the original's single process does, so its numbers do not depend on
//! whether the actor is a thread or a process.
//!
//! Each task starts from fresh environments and streams derived from (seed, task
//! position); within a task, a checkpoint's tapes bring the actors' environments back.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_pcg::Pcg64;

use transport::Unroll;
use transport::queue::PopError;
use transport::record::Phase;

use super::checkpoint::WithinTask;
use super::clock::PhaseClock;
use super::{Engine, Position, RunError, Start, check_tapes, derive_seed};
use crate::ppo::{PpoUpdateStats, ppo_update_with};

pub(super) fn train(
    e: &mut Engine<'_>,
    start: Start,
    clock: &mut PhaseClock,
) -> Result<(), RunError> {
    let plan = e.plan;
    let ppo = &plan.cfg.ppo;
    let shards = e.links.ppo_shards;
    if shards == 0 || !ppo.n_workers.is_multiple_of(shards) {
        return Err(RunError::Invalid(format!(
            "--ppo-shards {shards}: must divide the config's `ppo.n_workers` = {}",
            ppo.n_workers
        )));
    }
    let iterations = plan.cfg.iterations_per_task();
    let steps_per_iteration = (ppo.rollout_len * ppo.n_workers) as u64;
    let done_before = iterations * start.position.next_task as u64
        + start.position.task_frames / steps_per_iteration;
    e.progress
        .begin(iterations * plan.tasks.len() as u64, done_before);
    let since = (start.position.global_step, Instant::now());
    let mut at = start.position;
    let mut within = start.within_task;
    for pos in at.next_task..plan.tasks.len() {
        let resumed = within.take().filter(|_| pos == start.position.next_task);
        let visit = open_task(e, pos, &at, resumed)?;
        train_task(e, visit, &mut at, since, clock)?;
        e.finish_task(pos, &mut at, clock)?;
    }
    e.progress.finish();
    Ok(())
}

/// Where one task visit stands: its position, the iterations done, its shuffling stream.
struct Visit {
    pos: usize,
    done: u64,
    shuffle_rng: Pcg64,
}

/// Opens the visit at `pos` afresh (the method's task start, fresh streams, empty tapes),
/// or where a checkpoint within it left it (its visit is open in the restored bank already).
fn open_task(
    e: &mut Engine<'_>,
    pos: usize,
    at: &Position,
    resumed: Option<WithinTask>,
) -> Result<Visit, RunError> {
    let ppo = &e.plan.cfg.ppo;
    let task_seed = derive_seed(e.plan.cfg.seed, pos as u64);
    let Some(w) = resumed else {
        e.links.board.set_tapes(Vec::new());
        e.start_task(pos, at.global_step)?;
        return Ok(Visit {
            pos,
            done: 0,
            shuffle_rng: Pcg64::seed_from_u64(derive_seed(task_seed, 2)),
        });
    };
    let done = at.task_frames / (ppo.rollout_len * ppo.n_workers) as u64;
    let shards = e.links.ppo_shards;
    check_tapes(
        &w.tapes,
        shards,
        ppo.n_workers / shards,
        done * ppo.rollout_len as u64,
    )?;
    e.links.board.set_tapes(w.tapes);
    tracing::info!(
        task = e.plan.tasks[pos],
        iterations = done,
        "resumed within the task"
    );
    Ok(Visit {
        pos,
        done,
        shuffle_rng: w.shuffle_rng,
    })
}

/// The iterations of one task visit, from `visit.done` to the task's end.
fn train_task(
    e: &mut Engine<'_>,
    mut visit: Visit,
    at: &mut Position,
    (first_step, started): (u64, Instant),
    clock: &mut PhaseClock,
) -> Result<(), RunError> {
    let (plan, task) = (e.plan, e.plan.tasks[visit.pos]);
    let ppo = &plan.cfg.ppo;
    let iterations = plan.cfg.iterations_per_task();
    let steps_per_iteration = (ppo.rollout_len * ppo.n_workers) as u64;
    let checkpoint_every =
        (plan.cfg.scale * ppo.checkpoint_interval_iterations as f64).ceil() as u64;
    let mut last_checkpoint = visit.done;
    while visit.done < iterations {
        let t0 = Instant::now();
        let unroll = clock.time(Phase::Rollout, || {
            gather_rollouts(e, at.global_iteration, visit.pos)
        })?;
        adopt_normaliser(e, &unroll)?;
        let (unroll, stats) = clock.time(Phase::Update, || {
            let unroll = e.method.batch(unroll)?;
            let stats = ppo_update_with(e.trainer, e.method, &unroll, ppo, &mut visit.shuffle_rng)?;
            Ok::<_, RunError>((unroll, stats))
        })?;
        visit.done += 1;
        at.global_iteration += 1;
        at.global_step += steps_per_iteration;
        let fps = steps_per_iteration as f64 / t0.elapsed().as_secs_f64();
        e.record_train_point(
            task,
            at.global_step,
            super::TrainCurve::of(&unroll),
            ppo_losses(&stats),
            fps,
        )?;
        if at
            .global_iteration
            .is_multiple_of(plan.cfg.eval.interval_iterations)
        {
            let all: Vec<usize> = (0..plan.n_tasks).collect();
            let snapshot = e.trainer.snapshot(plan.n_tasks, &all)?;
            e.submit_eval(at, visit.pos, snapshot)?;
            // A progress bar is hidden when stderr is not a terminal; logs carry it then.
            let rate = (at.global_step - first_step) as f64 / started.elapsed().as_secs_f64();
            let left = (iterations * (plan.tasks.len() - visit.pos) as u64 - visit.done)
                * steps_per_iteration;
            tracing::info!(
                task,
                iteration = at.global_iteration,
                global_step = at.global_step,
                steps_per_s = format!("{rate:.0}"),
                eta = super::eta(left, rate),
                train_return = format!("{:.3}", unroll.iteration_return()),
                "eval point queued"
            );
        }
        e.progress
            .advance(1, &format!("task {task}, loss {:.3}", stats.loss.total));
        if checkpoint_every > 0
            && visit.done < iterations
            && visit.done >= last_checkpoint + checkpoint_every
            && e.evals_stored()?
        {
            at.task_frames = visit.done * steps_per_iteration;
            let within = WithinTask {
                shuffle_rng: visit.shuffle_rng.clone(),
                tapes: e.links.board.tapes(),
            };
            e.checkpoint(at, Some(&within), clock)?;
            last_checkpoint = visit.done;
            tracing::info!(task, iterations = visit.done, "checkpoint written");
        }
    }
    Ok(())
}

/// One synchronous iteration's rollouts: publishes the policy as `version` and waits for
/// that version's rollout from each shard, records each on its shard's tape, then joins
/// them in shard order.
fn gather_rollouts(e: &Engine<'_>, version: u64, pos: usize) -> Result<Unroll, RunError> {
    let (links, task) = (e.links, e.plan.tasks[pos]);
    let shards = links.ppo_shards;
    links.publish(e.trainer, e.plan.n_tasks, version, (task, pos), false)?;
    let mut got: Vec<Option<Unroll>> = vec![None; shards];
    let mut waiting_since = Instant::now();
    while got.iter().any(Option::is_none) {
        match links
            .queue
            .pop_from(pos as u32, version, 0, Duration::from_secs(1))
        {
            Ok((unroll, shard)) => match got.get_mut(shard as usize) {
                Some(slot @ None) => *slot = Some(unroll),
                // Two actors on one shard: the first rollout counts.
                Some(Some(_)) => links.queue.count_dropped_oldest(1),
                None => {
                    links.queue.reject();
                    tracing::warn!(shard, shards, "a rollout from a shard outside 0..shards");
                }
            },
            Err(PopError::Timeout) => {
                if waiting_since.elapsed() > Duration::from_secs(10) {
                    let missing: Vec<usize> = (0..shards).filter(|&s| got[s].is_none()).collect();
                    tracing::info!(task, version, ?missing, "waiting for PPO shards");
                    waiting_since = Instant::now();
                }
            }
            Err(PopError::Closed) => {
                return Err(RunError::Invalid("the unroll queue closed".into()));
            }
        }
    }
    let rollouts: Vec<Unroll> = got.into_iter().flatten().collect();
    for (shard, unroll) in rollouts.iter().enumerate() {
        links.board.record_tape(pos as u32, shard as u32, unroll)?;
    }
    if rollouts.len() == 1 {
        return Ok(rollouts.into_iter().next().expect("one rollout"));
    }
    Unroll::concat_envs(&rollouts).map_err(RunError::Invalid)
}

/// A normalised run (CW10) takes the statistics its actor counted over the rollout: the
/// next policy and checkpoint carry them (SPEC §3.6).
fn adopt_normaliser(e: &mut Engine<'_>, unroll: &Unroll) -> Result<(), RunError> {
    match (&unroll.normaliser, e.plan.normalised_features) {
        (Some(n), Some(_)) => Ok(e.trainer.set_normaliser(n.clone())?),
        (None, None) => Ok(()),
        (None, Some(k)) => Err(RunError::Invalid(format!(
            "a rollout came without normaliser statistics; the run normalises {k} features"
        ))),
        (Some(_), None) => Err(RunError::Invalid(
            "a rollout carries normaliser statistics; the run does not normalise".into(),
        )),
    }
}

/// The PPO update's diagnostics as train-point losses.
fn ppo_losses(stats: &PpoUpdateStats) -> BTreeMap<String, f64> {
    let l = &stats.loss;
    let mut losses = BTreeMap::from([
        ("policy".to_owned(), f64::from(l.pg)),
        ("value".to_owned(), f64::from(l.value)),
        ("entropy".to_owned(), f64::from(l.entropy)),
        ("total".to_owned(), f64::from(l.total)),
        ("approx_kl".to_owned(), f64::from(l.approx_kl)),
        ("clipfrac".to_owned(), f64::from(l.clipfrac)),
        ("grad_norm".to_owned(), f64::from(stats.grad_norm)),
        (
            "explained_variance".to_owned(),
            f64::from(stats.explained_variance),
        ),
    ]);
    // The method's own terms (EWC's penalty), where it has any.
    if stats.method_loss != 0.0 {
        losses.insert("method".to_owned(), f64::from(stats.method_loss));
    }
    losses
}
