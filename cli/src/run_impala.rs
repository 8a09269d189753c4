//! The IMPALA lifelong loop (SPEC §4.1): actors step their environments with the latest
//! published snapshot and push unrolls into the learner's bounded queue; the learner takes B
//! env columns per step, runs one V-trace step, and publishes a new snapshot after every step.
//!
//! The actors are `actor::act::run` loops: threads of this process (`maskrl run`, queue full
//! = actors block, torchbeast's backpressure) and/or remote processes over gRPC (`maskrl
//! learner` + `maskrl actor`, queue full = oldest dropped). Unlike the PPO loop this one is
//! not bit-reproducible: which snapshot an actor acts with depends on timing, as in
//! torchbeast. A resume continues from the last task-end checkpoint with the same structure,
//! not the same numbers.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::Context;

use envs::Unroll;
use evaluator::store::{BoundaryKind, Store};
use learner::config::ImpalaRunConfig;
use learner::impala::{ImpalaConfig, ImpalaStepStats, impala_step, linear_decay_lr};
use learner::trainer::TrainablePolicy;
use learner::vtrace::VtraceClip;
use transport::admission::Admission;
use transport::board::{EvalBoard, Head, PolicyBoard, RunState};
use transport::codec::UnrollShape;
use transport::grpc::security::ServerTls;
use transport::grpc::server::{JoinInfo, LearnerEndpoint, LearnerGauges};
use transport::queue::{PopError, UnrollQueue};
use transport::shm::{self, IngressTarget};

use crate::run::{
    CHECKPOINT_DIR, Continual, EVAL_QUEUE, Position, RunContext, boundary, cycle_of, finish_task,
    train_point,
};

/// The learner as a service: where it listens and who evaluates.
#[derive(Clone, Debug)]
pub(crate) struct ServiceOpts {
    pub(crate) listen: SocketAddr,
    pub(crate) token: Option<String>,
    /// An evaluator process (`maskrl evaluator`) pulls the eval points; otherwise a thread
    /// of the learner evaluates them.
    pub(crate) external_evaluator: bool,
    /// Actor threads inside the learner process, beside the remote ones.
    pub(crate) local_actors: usize,
    /// Unrolls whose policy is more than this many versions old are dropped (counted).
    pub(crate) max_policy_lag: Option<u64>,
    /// Also take unrolls from same-host actors over iceoryx2 shared memory.
    pub(crate) shm: bool,
    /// Serve TLS.
    pub(crate) tls: Option<ServerTls>,
}

/// The file in the run folder that holds the learner's bound address.
pub(crate) const LEARNER_ADDR_FILE: &str = "learner.addr";

pub(crate) fn train_impala(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    start: Position,
    store: &mut Store,
    service: Option<&ServiceOpts>,
) -> anyhow::Result<()> {
    let cfg = ctx.cfg;
    let im = &cfg.impala;
    let board = Arc::new(PolicyBoard::default());
    let gauges = Arc::new(LearnerGauges::default());
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let (queue, evals, remote, local_actors) = match service {
        None => (
            Arc::new(UnrollQueue::new(2 * im.n_actors)),
            Continual::spawn(cfg)?,
            None,
            im.n_actors,
        ),
        Some(opts) => {
            let queue = Arc::new(UnrollQueue::new(4 * unrolls_per_step.max(1)));
            let eval_board = Arc::new(EvalBoard::new(EVAL_QUEUE));
            let admission = Arc::new(Admission::new());
            let shape = UnrollShape {
                unroll_len: im.unroll_len,
                n_envs: im.envs_per_actor,
                obs_len: ctx.obs_len,
                n_tasks: ctx.n_tasks,
                n_actions: ctx.n_actions,
            };
            // Before the server: a joining shm actor must find the subscriber there.
            let shm = opts
                .shm
                .then(|| {
                    let target = IngressTarget {
                        queue: queue.clone(),
                        policy: board.clone(),
                        admission: admission.clone(),
                        shape,
                    };
                    shm::Ingress::start(ctx.run_id, target)
                })
                .transpose()?;
            let endpoint = LearnerEndpoint {
                queue: queue.clone(),
                policy: board.clone(),
                evals: eval_board.clone(),
                gauges: gauges.clone(),
                admission,
                shape,
                join: JoinInfo {
                    config_toml: toml::to_string(cfg).context("serialising the run config")?,
                    envs_per_actor: im.envs_per_actor,
                    unroll_len: im.unroll_len,
                    run_id: ctx.run_id.to_owned(),
                    shm_service: shm.as_ref().map(|i| i.service().to_owned()),
                },
                token: opts.token.clone(),
                tls: opts.tls.clone(),
                checkpoint: Arc::new(Mutex::new(Some(
                    ctx.dir.join(CHECKPOINT_DIR).display().to_string(),
                ))),
            };
            let server = transport::grpc::server::serve(endpoint, opts.listen)?;
            let addr_file = ctx.dir.join(LEARNER_ADDR_FILE);
            std::fs::write(&addr_file, server.addr().to_string())
                .with_context(|| format!("writing {}", addr_file.display()))?;
            let evals = if opts.external_evaluator {
                Continual::remote(eval_board, ctx.n_tasks)
            } else {
                Continual::spawn(cfg)?
            };
            (queue, evals, Some((server, shm)), opts.local_actors)
        }
    };
    let links = Links {
        queue,
        board,
        gauges,
        encode: remote.is_some(),
        max_policy_lag: service.and_then(|s| s.max_policy_lag).unwrap_or(u64::MAX),
    };
    let stop = AtomicBool::new(false);
    let outcome = std::thread::scope(|scope| -> anyhow::Result<()> {
        let actors: Vec<_> = (0..local_actors)
            .map(|index| {
                let spec = actor::act::ActorSpec {
                    curriculum: cfg.curriculum.clone(),
                    envs_per_actor: im.envs_per_actor,
                    unroll_len: im.unroll_len,
                    seed: cfg.seed,
                    index: index as u64,
                };
                let (mut source, mut sink) = (links.board.clone(), links.queue.clone());
                let stop = &stop;
                scope.spawn(move || actor::act::run(&spec, &mut source, &mut sink, stop))
            })
            .collect();
        let learned = learn(ctx, trainer, start, store, evals, &links);
        // Stop the actors whatever happened; unrolls still queued are dropped.
        links.board.set_state(RunState::Finished);
        stop.store(true, Ordering::Relaxed);
        links.queue.close();
        for a in actors {
            a.join()
                .map_err(|_| anyhow::anyhow!("an actor thread panicked"))?
                .context("actor")?;
        }
        learned
    });
    // Remote actors and evaluators see `Finished` before the server goes away.
    if let Some(remote) = remote {
        std::thread::sleep(Duration::from_millis(500));
        drop(remote);
    }
    outcome
}

/// The learner's side of the links.
struct Links {
    queue: Arc<UnrollQueue>,
    board: Arc<PolicyBoard>,
    gauges: Arc<LearnerGauges>,
    /// Remote actors need every publication encoded.
    encode: bool,
    max_policy_lag: u64,
}

impl Links {
    /// Publishes the trainer's current policy for `task` at curriculum `position`.
    fn publish(
        &self,
        trainer: &dyn TrainablePolicy,
        n_tasks: usize,
        version: u64,
        task: usize,
        position: usize,
    ) -> anyhow::Result<Arc<dyn nn::Policy>> {
        let snapshot = trainer.snapshot(n_tasks)?;
        let weights = if self.encode {
            trainer.publish(&[task])?.to_bytes()?.into()
        } else {
            Default::default()
        };
        self.board.publish(
            Head {
                version,
                state: RunState::Training,
                task,
                position: position as u32,
                ..Head::default()
            },
            Some(snapshot.clone()),
            weights,
        );
        Ok(snapshot)
    }
}

fn learn(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    start: Position,
    store: &mut Store,
    mut evals: Continual,
    links: &Links,
) -> anyhow::Result<()> {
    let RunContext {
        cfg,
        run_id,
        tasks,
        n_tasks,
        ..
    } = *ctx;
    let im = &cfg.impala;
    let step_cfg = step_config(im);
    let frames_per_task = ((cfg.scale * cfg.steps_per_task as f64).ceil() as u64).max(1);
    let eval_every = ((cfg.scale * im.eval_interval_steps as f64).ceil() as u64).max(1);
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let frames_per_step = (im.unroll_len * im.batch_size) as u64;
    let started = Instant::now();
    let mut at = start;
    for (pos, &task) in tasks.iter().enumerate().skip(start.next_task) {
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
        links.publish(trainer, n_tasks, at.global_iteration, task, pos)?;
        let mut last_eval_step = at.global_step;
        let mut task_frames = 0u64;
        let mut waiting_since = Instant::now();
        while task_frames < frames_per_task {
            let t0 = Instant::now();
            let mut batch = Vec::with_capacity(unrolls_per_step);
            while batch.len() < unrolls_per_step {
                match links.queue.pop(
                    pos as u32,
                    at.global_iteration,
                    links.max_policy_lag,
                    Duration::from_secs(1),
                ) {
                    Ok(u) => batch.push(u),
                    Err(PopError::Timeout) => {
                        if waiting_since.elapsed() > Duration::from_secs(10) {
                            tracing::info!(
                                task,
                                have = batch.len(),
                                need = unrolls_per_step,
                                "waiting for actors"
                            );
                            waiting_since = Instant::now();
                        }
                    }
                    Err(PopError::Closed) => anyhow::bail!("the unroll queue closed"),
                }
            }
            waiting_since = Instant::now();
            let unroll = Unroll::concat_envs(&batch).map_err(anyhow::Error::msg)?;
            trainer.set_lr(linear_decay_lr(im.lr, task_frames, frames_per_task))?;
            let stats = impala_step(trainer, &unroll, &step_cfg)?;
            task_frames += frames_per_step;
            at.global_step += frames_per_step;
            at.global_iteration += 1;
            let snapshot = links.publish(trainer, n_tasks, at.global_iteration, task, pos)?;
            let fps = frames_per_step as f64 / t0.elapsed().as_secs_f64();
            links
                .gauges
                .global_step
                .store(at.global_step, Ordering::Relaxed);
            links.gauges.set_frames_per_s(fps);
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
                evals.submit_at(&mut at, task, cycle, snapshot, trainer)?;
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
                    queue_dropped_stale =
                        links.queue.counters.dropped_stale.load(Ordering::Relaxed),
                    "eval point queued"
                );
            }
            evals.poll(store, run_id)?;
        }
        links.board.set_state(RunState::Switching);
        links.queue.clear();
        finish_task(ctx, trainer, store, &mut evals, pos, &mut at)?;
    }
    evals.shutdown()
}

/// One learner step's settings from the run config (SPEC §4).
pub(crate) fn step_config(im: &ImpalaRunConfig) -> ImpalaConfig {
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
    ])
}
