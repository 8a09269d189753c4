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
use evaluator::store::Store;
use learner::config::ImpalaRunConfig;
use learner::impala::{ImpalaConfig, ImpalaStepStats, impala_step, linear_decay_lr};
use learner::trainer::TrainablePolicy;
use learner::vtrace::VtraceClip;
use transport::admission::Admission;
use transport::board::{EvalBoard, Head, PolicyBoard, RunState};
use transport::codec::UnrollShape;
use transport::grpc::security::ServerTls;
use transport::grpc::server::{DEFAULT_ROOM_PATIENCE, JoinInfo, LearnerEndpoint, LearnerGauges};
use transport::queue::{PopError, UnrollQueue};
use transport::report::Reporter;
use transport::shm::{self, IngressTarget};

use crate::run::{
    CHECKPOINT_DIR, Continual, EVAL_QUEUE, Position, RunContext, checkpoint, cycle_of, finish_task,
    start_task, train_point,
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
    /// PPO: the actor shards each iteration waits for (they split `ppo.n_workers`).
    pub(crate) ppo_shards: usize,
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
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let (links, evals, remote, local_actors) = match service {
        None => (
            Links::new(2 * im.n_actors, false, u64::MAX),
            Continual::spawn(cfg)?,
            None,
            im.n_actors,
        ),
        Some(opts) => {
            let links = Links::new(
                4 * unrolls_per_step.max(1),
                true,
                opts.max_policy_lag.unwrap_or(u64::MAX),
            );
            let (remote, evals) =
                serve_remote(ctx, opts, &links, im.envs_per_actor, im.unroll_len, 0)?;
            (links, evals, Some(remote), opts.local_actors)
        }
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
                    sync: None,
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
    links.finish(remote);
    outcome
}

/// The learner's side of the links.
pub(crate) struct Links {
    pub(crate) queue: Arc<UnrollQueue>,
    pub(crate) board: Arc<PolicyBoard>,
    pub(crate) gauges: Arc<LearnerGauges>,
    /// Remote actors need every publication encoded.
    encode: bool,
    max_policy_lag: u64,
}

/// The learner's endpoint for other processes: the gRPC server and the shared-memory
/// ingress. Dropping it stops both.
pub(crate) struct Remote {
    _report: Reporter,
    _server: transport::grpc::Server,
    _ingress: Option<shm::Ingress>,
}

/// How often the learner service logs its rates.
const REPORT_EVERY: Duration = Duration::from_secs(10);

/// Serves `links` to actor and evaluator processes as `opts` says, writes the bound
/// address to RUN_DIR/learner.addr, and returns who evaluates: the evaluator process
/// (`--external-evaluator`) or a thread of this one.
pub(crate) fn serve_remote(
    ctx: &RunContext<'_>,
    opts: &ServiceOpts,
    links: &Links,
    envs_per_actor: usize,
    unroll_len: usize,
    ppo_shards: u32,
) -> anyhow::Result<(Remote, Continual)> {
    let cfg = ctx.cfg;
    let eval_board = Arc::new(EvalBoard::new(EVAL_QUEUE));
    let admission = Arc::new(Admission::new());
    let shape = UnrollShape {
        unroll_len,
        n_envs: envs_per_actor,
        obs_len: ctx.obs_len,
        n_tasks: ctx.n_tasks,
        n_actions: ctx.n_actions,
    };
    // Before the server: a joining shm actor must find the subscriber there.
    let ingress = opts
        .shm
        .then(|| {
            let target = IngressTarget {
                queue: links.queue.clone(),
                policy: links.board.clone(),
                admission: admission.clone(),
                shape,
                room_patience: DEFAULT_ROOM_PATIENCE,
            };
            shm::Ingress::start(ctx.run_id, target)
        })
        .transpose()?;
    let report = Reporter::start(
        links.queue.clone(),
        links.gauges.clone(),
        admission.clone(),
        REPORT_EVERY,
    )?;
    let endpoint = LearnerEndpoint {
        queue: links.queue.clone(),
        policy: links.board.clone(),
        evals: eval_board.clone(),
        gauges: links.gauges.clone(),
        admission,
        shape,
        join: JoinInfo {
            config_toml: toml::to_string(cfg).context("serialising the run config")?,
            envs_per_actor,
            unroll_len,
            run_id: ctx.run_id.to_owned(),
            shm_service: ingress.as_ref().map(|i| i.service().to_owned()),
            ppo_shards,
        },
        token: opts.token.clone(),
        tls: opts.tls.clone(),
        checkpoint: Arc::new(Mutex::new(Some(
            ctx.dir.join(CHECKPOINT_DIR).display().to_string(),
        ))),
        room_patience: DEFAULT_ROOM_PATIENCE,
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
    Ok((
        Remote {
            _report: report,
            _server: server,
            _ingress: ingress,
        },
        evals,
    ))
}

impl Links {
    pub(crate) fn new(queue_capacity: usize, encode: bool, max_policy_lag: u64) -> Self {
        Self {
            queue: Arc::new(UnrollQueue::new(queue_capacity)),
            board: Arc::new(PolicyBoard::default()),
            gauges: Arc::new(LearnerGauges::default()),
            encode,
            max_policy_lag,
        }
    }

    /// Tells remote actors and evaluators the run is over, then stops serving them.
    pub(crate) fn finish(&self, remote: Option<Remote>) {
        self.board.set_state(RunState::Finished);
        self.queue.close();
        // Remote actors and evaluators see `Finished` before the server goes away.
        if let Some(remote) = remote {
            std::thread::sleep(Duration::from_millis(500));
            drop(remote);
        }
    }

    /// Publishes the trainer's current policy for `task` at curriculum `position`. The
    /// snapshot acts for `task` alone, or for every task where `for_eval` (an eval point pins
    /// it): computing all twelve ProcGen masks after every learner step took about a quarter
    /// of the ProcGen learner's time.
    pub(crate) fn publish(
        &self,
        trainer: &dyn TrainablePolicy,
        n_tasks: usize,
        version: u64,
        (task, position): (usize, usize),
        for_eval: bool,
    ) -> anyhow::Result<Arc<dyn nn::Policy>> {
        let tasks: Vec<usize> = if for_eval {
            (0..n_tasks).collect()
        } else {
            vec![task]
        };
        let snapshot = trainer.snapshot(n_tasks, &tasks)?;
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
    let checkpoint_every = (cfg.scale * im.checkpoint_interval_steps as f64).ceil() as u64;
    let unrolls_per_step = im.batch_size / im.envs_per_actor;
    let frames_per_step = (im.unroll_len * im.batch_size) as u64;
    let started = Instant::now();
    let mut at = start;
    for (pos, &task) in tasks.iter().enumerate().skip(start.next_task) {
        let cycle = cycle_of(ctx, pos);
        // A checkpoint within this task: its visit is open in the restored bank already.
        let resumed = pos == start.next_task && start.task_frames > 0;
        if !resumed {
            start_task(ctx, trainer, store, pos, at.global_step)?;
        }
        // The learner's parameters are published before the first action (SPEC §4.1
        // `sync_before_first_step`).
        links.publish(trainer, n_tasks, at.global_iteration, (task, pos), false)?;
        let (mut task_frames, mut last_eval_step) = if resumed {
            (start.task_frames, start.last_eval_step)
        } else {
            (0, at.global_step)
        };
        let mut last_checkpoint = task_frames;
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
            // ProcGen's rule (SPEC §8.1): the first check of a visit, then whenever
            // more than the interval has passed since the last eval.
            let first = task_frames == frames_per_step;
            let eval_due = first || at.global_step > last_eval_step + eval_every;
            let snapshot =
                links.publish(trainer, n_tasks, at.global_iteration, (task, pos), eval_due)?;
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
            if eval_due {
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
            if checkpoint_every > 0
                && task_frames < frames_per_task
                && task_frames >= last_checkpoint + checkpoint_every
                && evals.all_stored(store, run_id)?
            {
                at.task_frames = task_frames;
                at.last_eval_step = last_eval_step;
                checkpoint(ctx.dir, trainer, &at, Vec::new())?;
                last_checkpoint = task_frames;
                tracing::info!(
                    task,
                    task_frames,
                    global_step = at.global_step,
                    "checkpoint written"
                );
            }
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
