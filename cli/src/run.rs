//! `maskrl run`: one lifelong-learning run in one process (the embedded default).
//!
//! Data flow, per iteration of the PPO curricula (SPEC §3, §8.1):
//!
//! ```text
//! learner ──snapshot──▶ actor (collect_unroll on N envs) ──Unroll──▶ learner (ppo_update)
//!    │ every eval_interval iterations: pinned snapshot
//!    ▼
//! evaluator thread (all tasks, argmax) ──EvalOutcome──▶ results store (SQLite)
//! ```
//!
//! The evaluator runs beside training on its own thread; training never waits for it unless
//! it falls [`EVAL_QUEUE`] points behind.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, sync_channel};
use std::time::{Duration, Instant};

use anyhow::{Context, bail, ensure};
use indicatif::{ProgressBar, ProgressStyle};
use ndarray::Array2;
use rand::SeedableRng;
use rand_pcg::Pcg64;
use serde::de::IntoDeserializer;
use serde::{Deserialize, Serialize};

use envs::{VecEnv, registry};
use evaluator::continual::{EvalOutcome, EvalRequest, EvaluatorThread};
use evaluator::store::{
    BoundaryKind, EvalPoint, EvalRecord, RunInfo, RunStatus, Store, TaskBoundary, TrainPoint,
};
use learner::config::{Algorithm, Method, RunConfig};
use learner::ppo::ppo_update;
use learner::trainer::{OptimiserSpec, TrainablePolicy, for_method, for_procgen};
use transport::board::{EvalBoard, EvalJob};

use crate::run_impala::{Links, ServiceOpts, serve_remote};
use crate::task_tape::{SavedTape, TaskTape};
use envs::Unroll;
use transport::board::RunState;
use transport::queue::PopError;

/// Eval points that may queue before training waits for the evaluator.
pub(crate) const EVAL_QUEUE: usize = 4;

/// The configs shipped in `configs/`, runnable by name.
const BUILTIN: &[(&str, &str)] = &[
    ("ct8", include_str!("../../configs/ct8.toml")),
    ("ct12", include_str!("../../configs/ct12.toml")),
    ("ct8md", include_str!("../../configs/ct8md.toml")),
    ("mg10", include_str!("../../configs/mg10.toml")),
    ("procgen", include_str!("../../configs/procgen.toml")),
];

#[derive(clap::Args)]
pub struct RunArgs {
    /// Run config: a TOML file, or a shipped one by name (ct8, ct12, ct8md, mg10, procgen). With
    /// `--resume` it may be left out; given, it must be the run's own.
    #[arg(required_unless_present = "resume")]
    config: Option<String>,
    /// Method, overriding the config's: ppo, mask-ri, mask-lc, mask-blc.
    #[arg(long)]
    method: Option<String>,
    /// Run seed, overriding the config's.
    #[arg(long)]
    seed: Option<u64>,
    /// Multiplies the steps per task (e.g. 0.05 for a smoke run).
    #[arg(long)]
    scale: Option<f64>,
    /// Directory the run folder is created in, overriding the config's `out_dir`.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Passes over the trained tasks, overriding the config's `cycles` (e.g. 1 for a ProcGen
    /// smoke run).
    #[arg(long)]
    cycles: Option<u32>,
    /// Train only task K, from scratch: the single-task reference run that forward transfer
    /// is measured against (SPEC §8.4). All tasks are still evaluated.
    #[arg(long, value_name = "K")]
    single_task: Option<usize>,
    /// Replace an existing run folder of the same name.
    #[arg(long)]
    force: bool,
    /// Continue the run in this folder from its last checkpoint (written at every task end,
    /// and within a task every `ppo.checkpoint_interval_iterations` PPO iterations or
    /// `impala.checkpoint_interval_steps` IMPALA frames).
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "force")]
    resume: Option<PathBuf>,
    /// Write TensorBoard event files to RUN_DIR/tensorboard while the run goes on (eval per
    /// task, training return, frames/s, losses).
    #[arg(long)]
    tensorboard: bool,
}

/// Where the lifelong loop stands; saved with every checkpoint as `run_state.json`.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub(crate) struct Position {
    /// Index into the run's task list of the next task to train.
    pub(crate) next_task: usize,
    /// PPO iterations or IMPALA learner steps so far.
    pub(crate) global_iteration: u64,
    pub(crate) global_step: u64,
    /// The next eval point's index.
    pub(crate) eval_index: u64,
    /// Checkpointed within a task: the frames of task `next_task` trained so far (0: the
    /// task starts afresh), and (IMPALA) the global step of its last eval point. A PPO
    /// checkpoint within a task holds the task's tape as well (`task_tape`).
    #[serde(default)]
    pub(crate) task_frames: u64,
    #[serde(default)]
    pub(crate) last_eval_step: u64,
}

const RUN_STATE_FILE: &str = "run_state.json";
pub(crate) const CHECKPOINT_DIR: &str = "checkpoint";

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    execute(args, None)
}

/// A run: embedded (`service` = None) or as the learner service (`maskrl learner`).
pub(crate) fn execute(args: RunArgs, service: Option<&ServiceOpts>) -> anyhow::Result<()> {
    let (cfg, dir, run_id, resume) = match &args.resume {
        Some(dir) => {
            let (cfg, run_id) = resumed_config(&args, dir)?;
            (cfg, dir.clone(), run_id, true)
        }
        None => {
            let cfg = resolve_config(&args)?;
            let run_id = run_name(&cfg);
            let dir = Path::new(&cfg.out_dir).join(&run_id);
            (cfg, dir, run_id, false)
        }
    };
    let (n_tasks, n_actions) = curriculum_sizes(&cfg)?;
    let tasks = task_schedule(&cfg, n_tasks)?;
    if let Some(opts) = service
        && cfg.algorithm == Algorithm::Ppo
        && (opts.ppo_shards == 0 || !cfg.ppo.n_workers.is_multiple_of(opts.ppo_shards))
    {
        bail!(
            "--ppo-shards {}: must divide the config's `ppo.n_workers` = {}",
            opts.ppo_shards,
            cfg.ppo.n_workers
        );
    }
    let mut trainer = build_trainer(&cfg, n_tasks, n_actions)?;
    let (mut store, start, tape) = if resume {
        let mut store = Store::open(dir.join("results.sqlite"))?;
        let (start, tape) = restore_checkpoint(&dir, &cfg, trainer.as_mut())?;
        let cut = store.truncate_after(&run_id, start.global_step)?;
        store.finish_run(&run_id, RunStatus::Running)?;
        tracing::info!(
            run = %run_id,
            next_task = start.next_task,
            task_frames = start.task_frames,
            global_step = start.global_step,
            dropped_eval_points = cut.eval_points,
            dropped_train_points = cut.train_points,
            "resuming"
        );
        (store, start, tape)
    } else {
        prepare_dir(&dir, args.force)?;
        let config_toml = toml::to_string(&cfg).context("serialising the resolved config")?;
        std::fs::write(dir.join("config.toml"), &config_toml)
            .with_context(|| format!("writing {}", dir.join("config.toml").display()))?;
        let mut store = Store::open(dir.join("results.sqlite"))?;
        store.create_run(&RunInfo {
            run_id: run_id.clone(),
            benchmark: cfg.curriculum.to_uppercase(),
            method: method_name(cfg.method).into(),
            seed: cfg.seed,
            config_toml,
            started_at: rfc3339_now(),
            maskrl_version: env!("CARGO_PKG_VERSION").into(),
        })?;
        tracing::info!(run = %run_id, dir = %dir.display(), tasks = tasks.len(), "run started");
        (store, Position::default(), None)
    };

    let ctx = RunContext {
        cfg: &cfg,
        run_id: &run_id,
        dir: &dir,
        tasks: &tasks,
        n_tasks,
        n_actions,
        obs_len: envs_obs_len(&cfg)?,
    };
    let stop_events = AtomicBool::new(false);
    let outcome = std::thread::scope(|scope| {
        let events = args.tensorboard.then(|| {
            let (store_path, tb_dir) = (dir.join("results.sqlite"), dir.join("tensorboard"));
            let (run_id, curriculum, stop) = (&run_id, &cfg.curriculum, &stop_events);
            scope.spawn(move || {
                crate::report::tensorboard::follow(
                    &store_path,
                    run_id,
                    curriculum,
                    n_tasks,
                    &tb_dir,
                    stop,
                )
            })
        });
        // The learner thread's (and so its team's) subnormal handling, for this run only.
        let was = nn::fpenv::set_flush_denormals(cfg.flush_denormals);
        let outcome = match cfg.algorithm {
            Algorithm::Ppo => train(&ctx, trainer.as_mut(), (start, tape), &mut store, service),
            Algorithm::Impala => {
                crate::run_impala::train_impala(&ctx, trainer.as_mut(), start, &mut store, service)
            }
        };
        nn::fpenv::set_flush_denormals(was);
        stop_events.store(true, Ordering::Relaxed);
        if let Some(events) = events {
            match events.join() {
                Ok(Err(e)) => tracing::warn!(error = %e, "TensorBoard event files"),
                Err(_) => tracing::warn!("the TensorBoard writer panicked"),
                Ok(Ok(())) => {}
            }
        }
        outcome
    });
    let status = if outcome.is_ok() {
        RunStatus::Completed
    } else {
        RunStatus::Failed
    };
    store.finish_run(&run_id, status)?;
    outcome?;
    summarise(&store, &run_id, &dir)
}

/// The curriculum's number of tasks and of (discrete) actions.
pub(crate) fn curriculum_sizes(cfg: &RunConfig) -> anyhow::Result<(usize, usize)> {
    let probe = registry::make(&cfg.curriculum)
        .with_context(|| format!("config field `curriculum` = {:?}", cfg.curriculum))?;
    let envs::ActionSpec::Discrete(n_actions) = *probe.action_spec() else {
        bail!(
            "curriculum `{}` has continuous actions; `maskrl run` trains discrete-action PPO curricula",
            cfg.curriculum
        );
    };
    Ok((probe.num_tasks(), n_actions))
}

/// The network and optimiser of `cfg`: the learner's, and the template every remote actor
/// and evaluator rebuilds published weights on (same config and seed, same network).
pub(crate) fn build_trainer(
    cfg: &RunConfig,
    n_tasks: usize,
    n_actions: usize,
) -> anyhow::Result<Box<dyn TrainablePolicy + Send>> {
    let mut optimiser: OptimiserSpec = match cfg.algorithm {
        Algorithm::Ppo => (&cfg.ppo).into(),
        Algorithm::Impala => (&cfg.impala).into(),
    };
    optimiser.revisits = cfg.cycles > 1 && cfg.single_task.is_none();
    Ok(if cfg.curriculum == "procgen" {
        let slots = match &cfg.mask_slots {
            Some(s) => s.clone(),
            None => (0..n_tasks)
                .map(envs::procgen::curriculum::mask_slot)
                .collect(),
        };
        for_procgen(cfg.method, cfg.mask_kind, cfg.seed, optimiser, slots)?
    } else {
        if let Some(slots) = &cfg.mask_slots {
            bail!(
                "config field `mask_slots` = {slots:?}: only the procgen curriculum shares masks"
            );
        }
        for_method(
            cfg.method,
            cfg.mask_kind,
            envs_obs_len(cfg)?,
            n_actions,
            cfg.seed,
            optimiser,
        )?
    })
}

/// The tasks trained, in order: `single_task` alone, else `train_tasks` (default all) repeated
/// for `cycles`.
fn task_schedule(cfg: &RunConfig, n_tasks: usize) -> anyhow::Result<Vec<usize>> {
    if let Some(k) = cfg.single_task {
        if k >= n_tasks {
            bail!(
                "--single-task {k}: curriculum `{}` has tasks 0..{n_tasks}",
                cfg.curriculum
            );
        }
        return Ok(vec![k]);
    }
    let train: Vec<usize> = match &cfg.train_tasks {
        Some(t) => t.clone(),
        None => (0..n_tasks).collect(),
    };
    if let Some(&bad) = train.iter().find(|&&k| k >= n_tasks) {
        bail!(
            "config field `train_tasks` = {train:?}: task {bad} is outside the curriculum's 0..{n_tasks}"
        );
    }
    if let Some(slots) = &cfg.mask_slots
        && slots.len() != n_tasks
    {
        bail!(
            "config field `mask_slots` = {slots:?}: needs one slot per curriculum task ({n_tasks})"
        );
    }
    Ok((0..cfg.cycles)
        .flat_map(|_| train.iter().copied())
        .collect())
}

impl RunArgs {
    /// The folder the run writes to (a `--resume` folder, or `out_dir`/run name).
    pub(crate) fn run_dir(&self) -> anyhow::Result<PathBuf> {
        if let Some(dir) = &self.resume {
            return Ok(dir.clone());
        }
        let cfg = resolve_config(self)?;
        Ok(Path::new(&cfg.out_dir).join(run_name(&cfg)))
    }

    /// The same arguments on a command line (for a child `maskrl learner`).
    pub(crate) fn to_cli(&self) -> Vec<String> {
        let mut out: Vec<String> = self.config.iter().cloned().collect();
        let mut flag = |name: &str, value: Option<String>| {
            if let Some(v) = value {
                out.push(format!("--{name}"));
                out.push(v);
            }
        };
        flag("method", self.method.clone());
        flag("seed", self.seed.map(|s| s.to_string()));
        flag("scale", self.scale.map(|s| s.to_string()));
        flag("out", self.out.as_ref().map(|p| p.display().to_string()));
        flag("cycles", self.cycles.map(|c| c.to_string()));
        flag("single-task", self.single_task.map(|k| k.to_string()));
        flag(
            "resume",
            self.resume.as_ref().map(|p| p.display().to_string()),
        );
        if self.force {
            out.push("--force".into());
        }
        if self.tensorboard {
            out.push("--tensorboard".into());
        }
        out
    }

    /// Arguments that resume the run in `dir` (a restarted learner).
    pub(crate) fn resume_of(dir: &Path) -> RunArgs {
        RunArgs {
            config: None,
            method: None,
            seed: None,
            scale: None,
            out: None,
            cycles: None,
            single_task: None,
            force: false,
            resume: Some(dir.to_path_buf()),
            // A restarted learner keeps the folder's event files going if it has them.
            tensorboard: dir.join("tensorboard").is_dir(),
        }
    }
}

/// The stored config of the run in `dir` (and its id); a config or override given beside
/// `--resume` must agree with it.
fn resumed_config(args: &RunArgs, dir: &Path) -> anyhow::Result<(RunConfig, String)> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("--resume {}: reading {}", dir.display(), path.display()))?;
    let mut stored = RunConfig::from_toml(&text)
        .map_err(|e| anyhow::anyhow!("--resume {}: {}: {e}", dir.display(), path.display()))?;
    if args.config.is_some() {
        let mut given = resolve_config(args)?;
        given.out_dir.clone_from(&stored.out_dir);
        if given != stored {
            bail!(
                "--resume {}: the run was made with another config than `{}` (with its overrides); \
                 resume without CONFIG to use the run's own",
                dir.display(),
                args.config.as_deref().unwrap_or_default()
            );
        }
    } else if args.method.is_some()
        || args.seed.is_some()
        || args.scale.is_some()
        || args.single_task.is_some()
        || args.cycles.is_some()
    {
        bail!(
            "--resume takes the run's own config; --method/--seed/--scale/--single-task/--cycles cannot change it"
        );
    }
    let parent = dir.parent().map(Path::to_path_buf).unwrap_or_default();
    stored.out_dir = parent.display().to_string();
    let run_id = dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow::anyhow!("--resume {}: not a run folder name", dir.display()))?
        .to_owned();
    Ok((stored, run_id))
}

/// Loads the checkpoint of `dir` into `trainer`, with the task's tape where a PPO run was
/// checkpointed within a task; without a checkpoint (killed during the first task), the run
/// starts over. Everything is read and checked before the trainer changes.
fn restore_checkpoint(
    dir: &Path,
    cfg: &RunConfig,
    trainer: &mut dyn TrainablePolicy,
) -> anyhow::Result<(Position, Option<SavedTape>)> {
    let Some(ckpt) = learner::checkpoint::latest(&dir.join(CHECKPOINT_DIR)) else {
        tracing::warn!(dir = %dir.display(), "no checkpoint yet; the run starts over");
        return Ok((Position::default(), None));
    };
    let (state, files) = learner::checkpoint::load(&ckpt, &[RUN_STATE_FILE])?;
    let position: Position = serde_json::from_slice(&files[RUN_STATE_FILE])
        .with_context(|| format!("checkpoint {}: {RUN_STATE_FILE} is corrupt", ckpt.display()))?;
    let tape = (cfg.algorithm == Algorithm::Ppo && position.task_frames > 0)
        .then(|| SavedTape::load(&ckpt, position.next_task))
        .transpose()?;
    trainer.restore(state)?;
    Ok((position, tape))
}

/// The observation width of the curriculum's environments.
fn envs_obs_len(cfg: &RunConfig) -> anyhow::Result<usize> {
    Ok(registry::make(&cfg.curriculum)?.obs_spec().len())
}

/// What the training loop needs to know about the run.
pub(crate) struct RunContext<'a> {
    pub(crate) cfg: &'a RunConfig,
    pub(crate) run_id: &'a str,
    pub(crate) dir: &'a Path,
    pub(crate) tasks: &'a [usize],
    pub(crate) n_tasks: usize,
    pub(crate) n_actions: usize,
    pub(crate) obs_len: usize,
}

/// The config file (or shipped config) with the command-line overrides applied and validated.
pub(crate) fn resolve_config(args: &RunArgs) -> anyhow::Result<RunConfig> {
    let config = args.config.as_deref().unwrap_or_default();
    let text = match BUILTIN.iter().find(|(name, _)| *name == config) {
        Some((_, text)) => (*text).to_owned(),
        None => std::fs::read_to_string(config).with_context(|| {
            let names: Vec<_> = BUILTIN.iter().map(|(n, _)| *n).collect();
            format!(
                "reading run config `{}` (not a file, nor one of {})",
                config,
                names.join(", ")
            )
        })?,
    };
    let mut cfg =
        RunConfig::from_toml(&text).map_err(|e| anyhow::anyhow!("run config `{config}`: {e}"))?;
    if let Some(m) = &args.method {
        let de: serde::de::value::StrDeserializer<'_, serde::de::value::Error> =
            m.as_str().into_deserializer();
        cfg.method = Method::deserialize(de).map_err(|_| {
            anyhow::anyhow!("--method {m}: expected one of ppo, mask-ri, mask-lc, mask-blc")
        })?;
    }
    if let Some(seed) = args.seed {
        cfg.seed = seed;
    }
    if let Some(scale) = args.scale {
        cfg.scale = scale;
    }
    if let Some(out) = &args.out {
        cfg.out_dir = out.display().to_string();
    }
    if args.single_task.is_some() {
        cfg.single_task = args.single_task;
    }
    if let Some(cycles) = args.cycles {
        cfg.cycles = cycles;
    }
    cfg.validate()?;
    Ok(cfg)
}

/// The curriculum's lifelong loop from `start`: each task in order, PPO iterations, eval
/// points on pinned snapshots, everything written to `store`, a checkpoint at every task end
/// and every `ppo.checkpoint_interval_iterations` within a task.
///
/// Each task starts from fresh environments and RNG streams derived from (seed, task
/// position), so a run resumed from a task-end checkpoint continues exactly as the
/// uninterrupted run does; within a task, the checkpoint's tape brings them back.
/// The PPO lifelong loop (SPEC §3): collect one rollout of every worker with the current
/// policy, update, repeat. The rollouts come from this thread's environments, or, as the
/// learner service, synchronously from actor processes: each iteration publishes the policy
/// and waits for one rollout of that version from each of `--ppo-shards` shards. One shard
/// seeds its environments and sampling as this thread does, so its numbers are `maskrl
/// run`'s.
fn train(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    start: (Position, Option<SavedTape>),
    store: &mut Store,
    service: Option<&ServiceOpts>,
) -> anyhow::Result<()> {
    let ppo = &ctx.cfg.ppo;
    let Some(opts) = service else {
        let evals = Continual::spawn(ctx.cfg)?;
        return train_ppo(ctx, trainer, start, store, evals, None);
    };
    if start.1.is_some() {
        bail!(
            "the checkpoint is within a task of an embedded run (`maskrl run`), whose \
             environments a PPO learner service does not hold: resume it with `maskrl run --resume`"
        );
    }
    let shards = opts.ppo_shards;
    // Stale rollouts are useless to a synchronous learner: no lag allowed.
    let links = Links::new(4 * shards, true, 0);
    let (remote, evals) = serve_remote(
        ctx,
        opts,
        &links,
        ppo.n_workers / shards,
        ppo.rollout_len,
        shards as u32,
    )?;
    let outcome = train_ppo(ctx, trainer, start, store, evals, Some((&links, shards)));
    links.finish(Some(remote));
    outcome
}

fn train_ppo(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    (start, mut tape): (Position, Option<SavedTape>),
    store: &mut Store,
    mut evals: Continual,
    remote: Option<(&Links, usize)>,
) -> anyhow::Result<()> {
    let RunContext {
        cfg,
        run_id,
        tasks,
        n_tasks,
        ..
    } = *ctx;
    let ppo = &cfg.ppo;
    let iterations = cfg.iterations_per_task();
    let steps_per_iteration = (ppo.rollout_len * ppo.n_workers) as u64;
    // Within-task checkpoints need the environments here (see `task_tape`).
    let checkpoint_every = match remote {
        None => (cfg.scale * ppo.checkpoint_interval_iterations as f64).ceil() as u64,
        Some(_) => 0,
    };
    let bar = ProgressBar::new(iterations * tasks.len() as u64);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} iterations ({per_sec}, eta {eta}) {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    bar.set_position(iterations * start.next_task as u64 + start.task_frames / steps_per_iteration);
    let started = Instant::now();
    let mut at = start;
    for (pos, &task) in tasks.iter().enumerate().skip(start.next_task) {
        let task_seed = derive_seed(cfg.seed, pos as u64);
        let cycle = cycle_of(ctx, pos);
        // Separate streams for acting and minibatch shuffling.
        let mut local = match remote {
            Some(_) => None,
            None => {
                let envs: Vec<Box<dyn envs::Env>> = (0..ppo.n_workers)
                    .map(|_| registry::make(&cfg.curriculum))
                    .collect::<Result<_, _>>()?;
                let mut venv = VecEnv::new(envs, task_seed);
                venv.set_task(task)?;
                Some((venv, Pcg64::seed_from_u64(derive_seed(task_seed, 1))))
            }
        };
        let mut shuffle_rng = Pcg64::seed_from_u64(derive_seed(task_seed, 2));
        let mut task_tape = TaskTape::default();
        let mut done = 0;
        match (tape.take(), &mut local) {
            // A checkpoint within this task: its visit is open in the restored bank already.
            (Some(saved), Some((venv, act_rng))) if pos == start.next_task => {
                ensure!(
                    saved.iterations() * steps_per_iteration == start.task_frames
                        && saved.steps() == start.task_frames,
                    "checkpoint: the tape holds {} iterations and {} steps, the run state {} \
                     frames of {steps_per_iteration} per iteration",
                    saved.iterations(),
                    saved.steps(),
                    start.task_frames
                );
                done = saved.iterations();
                let replayed = saved.replay(venv)?;
                task_tape = replayed.tape;
                (*act_rng, shuffle_rng) = (replayed.act_rng, replayed.shuffle_rng);
                tracing::info!(task, iterations = done, "resumed within the task");
            }
            (Some(_), _) => bail!("checkpoint: a task tape outside its task"),
            (None, _) => start_task(ctx, trainer, store, pos, at.global_step)?,
        }
        let mut last_checkpoint = done;
        while done < iterations {
            let t0 = Instant::now();
            let unroll = match (&mut local, remote) {
                (Some((venv, act_rng)), _) => {
                    let acting = trainer.snapshot(n_tasks, &[task])?;
                    actor::collect_unroll(
                        acting.as_ref(),
                        venv,
                        task,
                        at.global_iteration,
                        ppo.rollout_len,
                        act_rng,
                    )?
                }
                (None, Some((links, shards))) => gather_rollouts(
                    links,
                    trainer,
                    n_tasks,
                    at.global_iteration,
                    task,
                    pos,
                    shards,
                )?,
                (None, None) => unreachable!("local envs exist without a service"),
            };
            if local.is_some() {
                task_tape.record(&unroll.actions)?;
            }
            let stats = ppo_update(trainer, &unroll, ppo, &mut shuffle_rng)?;
            done += 1;
            at.global_iteration += 1;
            at.global_step += steps_per_iteration;
            let fps = steps_per_iteration as f64 / t0.elapsed().as_secs_f64();
            if let Some((links, _)) = remote {
                links
                    .gauges
                    .global_step
                    .store(at.global_step, Ordering::Relaxed);
                links.gauges.set_frames_per_s(fps);
            }
            store.insert_train_points(&[train_point(
                run_id,
                task,
                at.global_step,
                &unroll,
                ppo_losses(&stats),
                fps,
            )])?;
            if at
                .global_iteration
                .is_multiple_of(cfg.eval.interval_iterations)
            {
                let all: Vec<usize> = (0..n_tasks).collect();
                evals.submit_at(
                    &mut at,
                    task,
                    cycle,
                    trainer.snapshot(n_tasks, &all)?,
                    trainer,
                )?;
                // The bar is hidden when stderr is not a terminal; logs carry the progress then.
                tracing::info!(
                    task,
                    iteration = at.global_iteration,
                    global_step = at.global_step,
                    steps_per_s = format!(
                        "{:.0}",
                        (at.global_step - start.global_step) as f64
                            / started.elapsed().as_secs_f64()
                    ),
                    train_return = format!("{:.3}", unroll.iteration_return()),
                    "eval point queued"
                );
            }
            evals.poll(store, run_id)?;
            bar.inc(1);
            bar.set_message(format!("task {task}, loss {:.3}", stats.loss.total));
            if let Some((venv, act_rng)) = &local
                && checkpoint_every > 0
                && done < iterations
                && done >= last_checkpoint + checkpoint_every
                && evals.all_stored(store, run_id)?
            {
                at.task_frames = done * steps_per_iteration;
                let files = task_tape.files(pos, done, venv, act_rng, &shuffle_rng);
                checkpoint(ctx.dir, trainer, &at, files)?;
                last_checkpoint = done;
                tracing::info!(task, iterations = done, "checkpoint written");
            }
        }
        if let Some((links, _)) = remote {
            links.board.set_state(RunState::Switching);
            links.queue.clear();
        }
        finish_task(ctx, trainer, store, &mut evals, pos, &mut at)?;
    }
    bar.finish();
    evals.shutdown()
}

/// One synchronous PPO iteration's rollouts: publishes the policy as `version` and waits
/// for that version's rollout from each shard, then joins them in shard order.
fn gather_rollouts(
    links: &Links,
    trainer: &dyn TrainablePolicy,
    n_tasks: usize,
    version: u64,
    task: usize,
    pos: usize,
    shards: usize,
) -> anyhow::Result<Unroll> {
    links.publish(trainer, n_tasks, version, (task, pos), false)?;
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
            Err(PopError::Closed) => bail!("the unroll queue closed"),
        }
    }
    let rollouts: Vec<Unroll> = got.into_iter().flatten().collect();
    if rollouts.len() == 1 {
        return Ok(rollouts.into_iter().next().expect("one rollout"));
    }
    Unroll::concat_envs(&rollouts).map_err(anyhow::Error::msg)
}

pub(crate) use envs::derive_seed;

/// Writes the checkpoint of `dir`: the learner's state, the run's position and `extra`
/// files (name, bytes).
pub(crate) fn checkpoint(
    dir: &Path,
    trainer: &dyn TrainablePolicy,
    at: &Position,
    extra: Vec<(String, Vec<u8>)>,
) -> anyhow::Result<()> {
    let mut files = BTreeMap::from_iter(extra);
    files.insert(
        RUN_STATE_FILE.to_owned(),
        serde_json::to_vec_pretty(at).expect("plain data serialises"),
    );
    learner::checkpoint::save(&dir.join(CHECKPOINT_DIR), &trainer.state(), &files)?;
    Ok(())
}

/// The PPO update's diagnostics as train-point losses.
fn ppo_losses(stats: &learner::ppo::PpoUpdateStats) -> BTreeMap<String, f64> {
    let l = &stats.loss;
    BTreeMap::from([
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
    ])
}

pub(crate) fn boundary(
    store: &mut Store,
    run_id: &str,
    task: usize,
    cycle: u32,
    kind: BoundaryKind,
    global_step: u64,
) -> anyhow::Result<()> {
    store.insert_task_boundary(&TaskBoundary {
        run_id: run_id.into(),
        task_k: task as u32,
        cycle,
        kind,
        global_step,
    })?;
    Ok(())
}

pub(crate) fn train_point(
    run_id: &str,
    task: usize,
    global_step: u64,
    unroll: &envs::Unroll,
    losses: BTreeMap<String, f64>,
    fps: f64,
) -> TrainPoint {
    let episodes = unroll.episode_returns.len();
    // The §8.5 training curve: 0 for workers whose episodes did not end in this iteration.
    let episode_return_mean = Some(unroll.iteration_return());
    TrainPoint {
        run_id: run_id.into(),
        global_step,
        task_k: task as u32,
        episode_return_mean,
        episodes: episodes as u64,
        fps,
        losses,
    }
}

/// The continual evaluator beside a training loop: its thread (and the outcomes it sends
/// back), or the board an evaluator process pulls pinned snapshots from; and how many
/// submitted eval points are not stored yet.
pub(crate) struct Continual {
    kind: EvalKind,
    pending: u64,
    started: Instant,
}

enum EvalKind {
    Thread {
        evaluator: EvaluatorThread,
        outcomes: Receiver<EvalOutcome>,
    },
    /// `maskrl evaluator` stores the points itself and acknowledges them.
    Remote {
        board: Arc<EvalBoard>,
        n_tasks: usize,
    },
}

impl Continual {
    pub(crate) fn spawn(cfg: &RunConfig) -> anyhow::Result<Self> {
        let (outcomes_tx, outcomes) = sync_channel(EVAL_QUEUE * 2);
        let evaluator = EvaluatorThread::spawn(
            registry::make(&cfg.curriculum)?,
            cfg.eval.episodes,
            cfg.eval.max_episode_steps,
            EVAL_QUEUE,
            outcomes_tx,
        );
        Ok(Self {
            kind: EvalKind::Thread {
                evaluator,
                outcomes,
            },
            pending: 0,
            started: Instant::now(),
        })
    }

    /// Eval points go to `board` for an evaluator process.
    pub(crate) fn remote(board: Arc<EvalBoard>, n_tasks: usize) -> Self {
        Self {
            kind: EvalKind::Remote { board, n_tasks },
            pending: 0,
            started: Instant::now(),
        }
    }

    /// Queues the eval point at `at` on `snapshot`, taken while training `task` in `cycle`,
    /// and moves `at` to the next point's index.
    pub(crate) fn submit_at(
        &mut self,
        at: &mut Position,
        task: usize,
        cycle: u32,
        snapshot: Arc<dyn nn::Policy>,
        trainer: &dyn TrainablePolicy,
    ) -> anyhow::Result<()> {
        let req = EvalRequest {
            eval_index: at.eval_index,
            global_step: at.global_step,
            iteration: at.global_iteration,
            train_task: task,
            cycle,
            policy_version: at.global_iteration,
            snapshot,
        };
        self.submit(req, trainer)?;
        at.eval_index += 1;
        Ok(())
    }

    /// Queues an eval point (blocks while the evaluator is `EVAL_QUEUE` points behind).
    /// A remote evaluator gets every task's weights from `trainer`.
    fn submit(&mut self, req: EvalRequest, trainer: &dyn TrainablePolicy) -> anyhow::Result<()> {
        match &self.kind {
            EvalKind::Thread { evaluator, .. } => evaluator.submit(req),
            EvalKind::Remote { board, n_tasks } => {
                let tasks: Vec<usize> = (0..*n_tasks).collect();
                let weights = trainer.publish(&tasks)?.to_bytes()?;
                board.submit(EvalJob {
                    eval_index: req.eval_index,
                    global_step: req.global_step,
                    iteration: req.iteration,
                    train_task: req.train_task,
                    cycle: req.cycle,
                    policy_version: req.policy_version,
                    weights: weights.into(),
                    epoch: 0,
                });
            }
        }
        self.pending += 1;
        Ok(())
    }

    /// Stores the outcomes that are ready.
    pub(crate) fn poll(&mut self, store: &mut Store, run_id: &str) -> anyhow::Result<()> {
        while let EvalKind::Thread { outcomes, .. } = &self.kind
            && let Ok(o) = outcomes.try_recv()
        {
            self.store(store, run_id, o)?;
        }
        Ok(())
    }

    /// Whether every submitted eval point is stored (storing those that are ready), so that
    /// a checkpoint now would not run ahead of the store.
    pub(crate) fn all_stored(&mut self, store: &mut Store, run_id: &str) -> anyhow::Result<bool> {
        self.poll(store, run_id)?;
        if let EvalKind::Remote { board, .. } = &self.kind
            && board.pending() == 0
        {
            self.pending = 0;
        }
        Ok(self.pending == 0)
    }

    /// Waits until every submitted eval point is stored, so that a checkpoint never runs
    /// ahead of the store.
    pub(crate) fn drain(&mut self, store: &mut Store, run_id: &str) -> anyhow::Result<()> {
        match &self.kind {
            EvalKind::Thread { .. } => {
                while self.pending > 0 {
                    let EvalKind::Thread { outcomes, .. } = &self.kind else {
                        unreachable!()
                    };
                    let o = outcomes
                        .recv()
                        .context("the evaluator thread stopped before finishing its eval points")?;
                    self.store(store, run_id, o)?;
                }
            }
            EvalKind::Remote { board, .. } => {
                while !board.wait_all_acked(Duration::from_secs(10)) {
                    tracing::info!(
                        pending = board.pending(),
                        "waiting for the evaluator to store its eval points"
                    );
                }
                self.pending = 0;
            }
        }
        Ok(())
    }

    pub(crate) fn shutdown(self) -> anyhow::Result<()> {
        match self.kind {
            EvalKind::Thread { evaluator, .. } => evaluator.shutdown()?,
            EvalKind::Remote { board, .. } => board.finish(),
        }
        Ok(())
    }

    fn store(&mut self, store: &mut Store, run_id: &str, o: EvalOutcome) -> anyhow::Result<()> {
        store_outcome(store, run_id, o, self.started.elapsed().as_secs_f64())?;
        self.pending -= 1;
        Ok(())
    }
}

/// Writes one eval point and its per-task episode returns.
pub(crate) fn store_outcome(
    store: &mut Store,
    run_id: &str,
    o: EvalOutcome,
    wall_time_s: f64,
) -> anyhow::Result<()> {
    let point = EvalPoint {
        run_id: run_id.into(),
        eval_index: o.eval_index,
        global_step: o.global_step,
        learner_step: o.iteration,
        train_task_k: o.train_task as u32,
        cycle: o.cycle,
        policy_version: o.policy_version,
        wall_time_s,
    };
    let records: Vec<EvalRecord> = o
        .returns
        .into_iter()
        .enumerate()
        .map(|(k, returns)| EvalRecord::new(o.eval_index, k as u32, returns))
        .collect();
    store.insert_eval_point(&point, &records)?;
    Ok(())
}

/// The cycle (0-based) of position `pos` in the task schedule.
pub(crate) fn cycle_of(ctx: &RunContext<'_>, pos: usize) -> u32 {
    let per_cycle = (ctx.tasks.len() / ctx.cfg.cycles.max(1) as usize).max(1);
    (pos / per_cycle) as u32
}

/// Task-end event: mask consolidation, the End boundary, every eval point of the task
/// stored, then the checkpoint (which resumes at position `pos + 1`).
/// Opens the task visit at `pos`: the trainer's task-start event and the start boundary.
pub(crate) fn start_task(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    store: &mut Store,
    pos: usize,
    global_step: u64,
) -> anyhow::Result<()> {
    let task = ctx.tasks[pos];
    trainer.start_task(task)?;
    boundary(
        store,
        ctx.run_id,
        task,
        cycle_of(ctx, pos),
        BoundaryKind::Start,
        global_step,
    )
}

pub(crate) fn finish_task(
    ctx: &RunContext<'_>,
    trainer: &mut dyn TrainablePolicy,
    store: &mut Store,
    evals: &mut Continual,
    pos: usize,
    at: &mut Position,
) -> anyhow::Result<()> {
    let task = ctx.tasks[pos];
    trainer.end_task()?;
    boundary(
        store,
        ctx.run_id,
        task,
        cycle_of(ctx, pos),
        BoundaryKind::End,
        at.global_step,
    )?;
    evals.drain(store, ctx.run_id)?;
    at.next_task = pos + 1;
    at.task_frames = 0;
    at.last_eval_step = 0;
    checkpoint(ctx.dir, trainer, at, Vec::new())?;
    tracing::info!(
        task,
        global_step = at.global_step,
        "task finished, checkpoint written"
    );
    Ok(())
}

/// Prints the run's TPOT and final per-task performance.
fn summarise(store: &Store, run_id: &str, dir: &Path) -> anyhow::Result<()> {
    let matrix = store.eval_matrix(run_id)?;
    if matrix.means.is_empty() {
        println!("{run_id}: no eval points (the run is shorter than one eval interval)");
        return Ok(());
    }
    let n_tasks = matrix.means[0].len();
    let eval = Array2::from_shape_fn((matrix.means.len(), n_tasks), |(e, k)| matrix.means[e][k]);
    let tpot = stats::total_eval_performance(eval.view(), stats::TepRule::Sum)?;
    let last = eval.row(eval.nrows() - 1);
    println!("run        {run_id}");
    println!("results    {}", dir.join("results.sqlite").display());
    println!("eval points {}", eval.nrows());
    println!("TPOT (sum over eval points of the per-task means) {tpot:.2}");
    let finals: Vec<String> = last.iter().map(|v| format!("{v:.3}")).collect();
    println!("final per-task means [{}]", finals.join(", "));
    Ok(())
}

fn run_name(cfg: &RunConfig) -> String {
    let mut name = format!(
        "{}-{}-s{}",
        cfg.curriculum
            .trim_end_matches(".toml")
            .rsplit('/')
            .next()
            .unwrap_or("run"),
        method_name(cfg.method).replace('_', "-"),
        cfg.seed
    );
    if let Some(k) = cfg.single_task {
        name.push_str(&format!("-single{k}"));
    }
    name
}

pub(crate) fn method_name(method: Method) -> &'static str {
    match method {
        Method::Ppo => "ppo",
        Method::MaskRi => "mask_ri",
        Method::MaskLc => "mask_lc",
        Method::MaskBlc => "mask_blc",
    }
}

fn prepare_dir(dir: &Path, force: bool) -> anyhow::Result<()> {
    if dir.exists() {
        if !force {
            bail!(
                "run folder {} exists; pass --force to replace it, or choose --out / --seed",
                dir.display()
            );
        }
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))
}

/// Now as RFC 3339 UTC (seconds), without a date-time dependency.
pub(crate) fn rfc3339_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs());
    let (days, rem) = (secs / 86_400, secs % 86_400);
    // Howard Hinnant's civil-from-days.
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}
