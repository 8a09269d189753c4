//! The IMPALA lifelong loop in one process (SPEC §4.1): actor threads step their environments
//! with the latest published snapshot and push unrolls into a bounded FIFO queue (full queue
//! = actors block, torchbeast's backpressure); the learner takes B env columns per step,
//! runs one V-trace step, and publishes a new snapshot after every step.
//!
//! Unlike the PPO loop this one is not bit-reproducible: which snapshot an actor acts with
//! depends on thread timing, as in torchbeast. A resume continues from the last task-end
//! checkpoint with the same structure, not the same numbers.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{RecvTimeoutError, sync_channel};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use anyhow::Context;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use envs::{Unroll, VecEnv, registry};
use evaluator::continual::EvalRequest;
use evaluator::store::{BoundaryKind, Store};
use learner::impala::{ImpalaConfig, ImpalaStepStats, impala_step, linear_decay_lr};
use learner::trainer::TrainablePolicy;
use learner::vtrace::VtraceClip;
use nn::Policy;

use crate::run::{
    Continual, Position, RunContext, boundary, cycle_of, derive_seed, finish_task, train_point,
};

/// The snapshot actors act with, and its version (learner steps so far).
type Published = Arc<RwLock<(u64, Arc<dyn Policy>)>>;

pub(crate) fn train_impala(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    start: Position,
    store: &mut Store,
) -> anyhow::Result<()> {
    let RunContext {
        cfg,
        run_id,
        tasks,
        n_tasks,
        ..
    } = *ctx;
    let im = &cfg.impala;
    let step_cfg = ImpalaConfig {
        discount: im.discount,
        reward_clip: (im.reward_clip > 0.0).then_some(im.reward_clip),
        baseline_cost: im.baseline_cost,
        entropy_cost: im.entropy_cost,
        grad_clip: im.grad_clip,
        vtrace: VtraceClip::torchbeast(),
    };
    let frames_per_task = ((cfg.scale * cfg.steps_per_task as f64).ceil() as u64).max(1);
    let eval_every = ((cfg.scale * im.eval_interval_steps as f64).ceil() as u64).max(1);
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let frames_per_step = (im.unroll_len * im.batch_size) as u64;

    let mut evals = Continual::spawn(cfg)?;
    let started = Instant::now();
    let mut at = start;
    for (pos, &task) in tasks.iter().enumerate().skip(start.next_task) {
        let task_seed = derive_seed(cfg.seed, pos as u64);
        let cycle = cycle_of(ctx, pos);
        trainer.start_task(task)?;
        boundary(
            store,
            run_id,
            task,
            cycle,
            BoundaryKind::Start,
            at.global_step,
        )?;
        // The learner's parameters are published before the first action (SPEC §4.1
        // `sync_before_first_step`).
        let published: Published = Arc::new(RwLock::new((
            at.global_iteration,
            trainer.snapshot(n_tasks)?,
        )));
        let stop = Arc::new(AtomicBool::new(false));
        let (unroll_tx, unrolls) = sync_channel::<Unroll>(2 * im.n_actors);
        let mut last_eval_step = at.global_step;
        let mut task_frames = 0u64;
        let result = std::thread::scope(|scope| -> anyhow::Result<()> {
            let mut actors = Vec::new();
            for actor in 0..im.n_actors {
                let (tx, published, stop) = (unroll_tx.clone(), published.clone(), stop.clone());
                let seed = derive_seed(task_seed, 100 + actor as u64);
                actors.push(scope.spawn(move || -> anyhow::Result<()> {
                    let envs: Vec<Box<dyn envs::Env>> = (0..im.envs_per_actor)
                        .map(|_| registry::make(&cfg.curriculum))
                        .collect::<Result<_, _>>()?;
                    let mut venv = VecEnv::new(envs, seed);
                    venv.set_task(task)?;
                    let mut rng = Pcg64::seed_from_u64(derive_seed(seed, 1));
                    while !stop.load(Ordering::Relaxed) {
                        let (version, policy) = {
                            let guard = published.read().unwrap_or_else(|e| e.into_inner());
                            (guard.0, guard.1.clone())
                        };
                        let unroll = actor::collect_unroll(
                            policy.as_ref(),
                            &mut venv,
                            task,
                            version,
                            im.unroll_len,
                            &mut rng,
                        )?;
                        if tx.send(unroll).is_err() {
                            break;
                        }
                    }
                    Ok(())
                }));
            }
            drop(unroll_tx);
            let learn = (|| -> anyhow::Result<()> {
                while task_frames < frames_per_task {
                    let t0 = Instant::now();
                    let mut batch = Vec::with_capacity(unrolls_per_step);
                    while batch.len() < unrolls_per_step {
                        match unrolls.recv_timeout(Duration::from_secs(1)) {
                            Ok(u) => batch.push(u),
                            Err(RecvTimeoutError::Timeout) => continue,
                            Err(RecvTimeoutError::Disconnected) => {
                                anyhow::bail!("every actor stopped; see the actor errors")
                            }
                        }
                    }
                    let unroll = Unroll::concat_envs(&batch).map_err(anyhow::Error::msg)?;
                    trainer.set_lr(linear_decay_lr(im.lr, task_frames, frames_per_task))?;
                    let stats = impala_step(trainer, &unroll, &step_cfg)?;
                    task_frames += frames_per_step;
                    at.global_step += frames_per_step;
                    at.global_iteration += 1;
                    let snapshot = trainer.snapshot(n_tasks)?;
                    *published.write().unwrap_or_else(|e| e.into_inner()) =
                        (at.global_iteration, snapshot.clone());
                    let fps = frames_per_step as f64 / t0.elapsed().as_secs_f64();
                    let lag = at.global_iteration - 1 - unroll.policy_version;
                    store.insert_train_points(&[train_point(
                        run_id,
                        task,
                        at.global_step,
                        &unroll,
                        impala_losses(&stats, lag),
                        fps,
                    )])?;
                    // ProcGen's rule (SPEC §8.1): the first check of a visit, then whenever
                    // more than the interval has passed since the last eval.
                    let first = task_frames == frames_per_step;
                    if first || at.global_step > last_eval_step + eval_every {
                        last_eval_step = at.global_step;
                        evals.submit(EvalRequest {
                            eval_index: at.eval_index,
                            global_step: at.global_step,
                            iteration: at.global_iteration,
                            train_task: task,
                            cycle,
                            policy_version: at.global_iteration,
                            snapshot,
                        });
                        at.eval_index += 1;
                        tracing::info!(
                            task,
                            learner_step = at.global_iteration,
                            global_step = at.global_step,
                            frames_per_s = format!(
                                "{:.0}",
                                (at.global_step - start.global_step) as f64
                                    / started.elapsed().as_secs_f64()
                            ),
                            train_return = format!("{:.3}", unroll.iteration_return()),
                            policy_lag = lag,
                            "eval point queued"
                        );
                    }
                    evals.poll(store, run_id)?;
                }
                Ok(())
            })();
            // Stop the actors whatever happened; unrolls still queued are dropped.
            stop.store(true, Ordering::Relaxed);
            drop(unrolls);
            for a in actors {
                a.join()
                    .map_err(|_| anyhow::anyhow!("an actor thread panicked"))?
                    .context("actor")?;
            }
            learn
        });
        result?;
        finish_task(ctx, trainer, store, &mut evals, pos, &mut at)?;
    }
    evals.shutdown()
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
    ])
}
