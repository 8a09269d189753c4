//! `maskrl run`: one lifelong-learning run in one process (the embedded default), and the
//! composition every run shares with `maskrl learner`: the engine (`learner::lifelong`)
//! over its links, actor threads (`actor::act`) and an evaluator thread
//! (`evaluator::follow`) on the far sides, the results store, the progress display.
//!
//! ```text
//! actor thread(s) ──Unroll──▶ queue ──▶ engine ──policy──▶ board ──▶ actor thread(s)
//!                                         └──pinned snapshot──▶ eval board ──▶ evaluator thread ──▶ SQLite
//! ```
//!
//! As the learner service, processes join the same links over gRPC or shared memory.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use anyhow::{Context, bail};
use indicatif::{ProgressBar, ProgressStyle};
use ndarray::Array2;
use serde::Deserialize;
use serde::de::IntoDeserializer;

use actor::act::{ActorSpec, Shard};
use evaluator::continual::EpisodeValue;
use evaluator::follow::EvalSettings;
use evaluator::store::{RunInfo, RunStatus, Store};
use learner::config::{Algorithm, EvalMetric, Method, RunConfig};
use learner::lifelong::{Engine, Links, Progress, RunPlan, Start, checkpoint};
use learner::method::Method as LifelongMethod;
use transport::link::ShardSink;

use crate::service::learner::{ServiceOpts, serve_remote};

/// The configs shipped in `configs/`, runnable by name.
const BUILTIN: &[(&str, &str)] = &[
    ("ct8", include_str!("../../configs/ct8.toml")),
    ("ct12", include_str!("../../configs/ct12.toml")),
    ("ct8md", include_str!("../../configs/ct8md.toml")),
    ("mg10", include_str!("../../configs/mg10.toml")),
    ("procgen", include_str!("../../configs/procgen.toml")),
    ("cw10", include_str!("../../configs/cw10.toml")),
];

#[derive(clap::Args)]
pub struct RunArgs {
    /// Run config: a TOML file, or a shipped one by name (ct8, ct12, ct8md, mg10, procgen). With
    /// `--resume` it may be left out; given, it must be the run's own.
    #[arg(required_unless_present = "resume")]
    config: Option<String>,
    /// Method, overriding the config's: ppo, ewc-sh, ewc-mh, online-ewc, clear (IMPALA),
    /// mask-ri, mask-lc, mask-blc.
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
    /// Override one config field before the config is checked, e.g. `--set ppo.lr=3e-4
    /// --set eval.episodes=20` (repeatable; a value that is not TOML is a string). The run
    /// folder's config.toml records the result.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

pub fn run(args: RunArgs) -> anyhow::Result<()> {
    execute(args, None)
}

/// A run: embedded (`service` = None) or as the learner service (`maskrl learner`).
pub(crate) fn execute(args: RunArgs, service: Option<&ServiceOpts>) -> anyhow::Result<()> {
    let (plan, resume) = plan_of(&args)?;
    let mut trainer = plan.build_trainer()?;
    let mut method = learner::lifelong::method_for(&plan.cfg);
    let (mut store, start) = if resume {
        resume_run(&plan, trainer.as_mut(), method.as_mut())?
    } else {
        (create_run(&plan, args.force)?, Start::default())
    };
    let stop_events = AtomicBool::new(false);
    let outcome = std::thread::scope(|scope| {
        let events = args.tensorboard.then(|| {
            let (store_path, tb_dir) = (
                plan.dir.join("results.sqlite"),
                plan.dir.join("tensorboard"),
            );
            let (plan, stop) = (&plan, &stop_events);
            scope.spawn(move || {
                crate::report::tensorboard::follow(
                    &store_path,
                    &plan.run_id,
                    &plan.cfg.curriculum,
                    plan.n_tasks,
                    &tb_dir,
                    stop,
                )
            })
        });
        let run = Composed {
            plan: &plan,
            service,
        };
        let outcome = run.train(trainer.as_mut(), method.as_mut(), &mut store, start);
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
    store.finish_run(&plan.run_id, status)?;
    outcome?;
    summarise(&store, &plan.run_id, &plan.dir)
}

/// The run's plan from the command line, and whether it resumes a run folder.
fn plan_of(args: &RunArgs) -> anyhow::Result<(RunPlan, bool)> {
    let (cfg, dir, run_id, resume) = match &args.resume {
        Some(dir) => {
            let (cfg, run_id) = resumed_config(args, dir)?;
            (cfg, dir.clone(), run_id, true)
        }
        None => {
            let cfg = resolve_config(args)?;
            let run_id = run_name(&cfg);
            let dir = Path::new(&cfg.out_dir).join(&run_id);
            (cfg, dir, run_id, false)
        }
    };
    Ok((RunPlan::new(cfg, run_id, dir)?, resume))
}

/// A new run folder: the resolved config and the results store with the run's row.
fn create_run(plan: &RunPlan, force: bool) -> anyhow::Result<Store> {
    let dir = &plan.dir;
    prepare_dir(dir, force)?;
    let config_toml = toml::to_string(&plan.cfg).context("serialising the resolved config")?;
    std::fs::write(dir.join("config.toml"), &config_toml)
        .with_context(|| format!("writing {}", dir.join("config.toml").display()))?;
    let mut store = Store::open(dir.join("results.sqlite"))?;
    store.create_run(&RunInfo {
        run_id: plan.run_id.clone(),
        benchmark: plan.cfg.curriculum.to_uppercase(),
        method: method_name(plan.cfg.method).into(),
        seed: plan.cfg.seed,
        config_toml,
        started_at: rfc3339_now(),
        maskrl_version: env!("CARGO_PKG_VERSION").into(),
    })?;
    tracing::info!(run = %plan.run_id, dir = %dir.display(), tasks = plan.tasks.len(), "run started");
    Ok(store)
}

/// The run folder's checkpoint loaded into `trainer` and `method`, and the store cut back
/// to it.
fn resume_run(
    plan: &RunPlan,
    trainer: &mut dyn learner::trainer::TrainablePolicy,
    method: &mut dyn LifelongMethod,
) -> anyhow::Result<(Store, Start)> {
    let mut store = Store::open(plan.dir.join("results.sqlite"))?;
    let start = checkpoint::restore(&plan.dir, &plan.cfg, trainer, method)?;
    let at = start.position;
    let cut = store.truncate_after(&plan.run_id, at.global_step)?;
    store.finish_run(&plan.run_id, RunStatus::Running)?;
    tracing::info!(
        run = %plan.run_id,
        next_task = at.next_task,
        task_frames = at.task_frames,
        global_step = at.global_step,
        dropped_eval_points = cut.eval_points,
        dropped_train_points = cut.train_points,
        "resuming"
    );
    Ok((store, start))
}

/// A run's parts around its engine: who acts and who evaluates, in this process or not.
struct Composed<'a> {
    plan: &'a RunPlan,
    service: Option<&'a ServiceOpts>,
}

impl Composed<'_> {
    /// Runs the engine with its actor threads, its evaluator thread (unless an evaluator
    /// process stores the points) and, as a service, its endpoint for other processes.
    fn train(
        &self,
        trainer: &mut dyn learner::trainer::TrainablePolicy,
        method: &mut dyn LifelongMethod,
        store: &mut Store,
        start: Start,
    ) -> anyhow::Result<()> {
        let plan = self.plan;
        let links = self.links();
        let remote = self
            .service
            .map(|opts| serve_remote(plan, opts, &links))
            .transpose()?;
        let evaluator = if links.remote_evaluator {
            None
        } else {
            let env = envs::registry::make(&plan.cfg.curriculum)?;
            let settings = eval_settings(&plan.cfg);
            let inference = crate::infer::inference_eval(&plan.cfg, false)?;
            let eval_store = Store::open(plan.dir.join("results.sqlite"))?;
            Some(evaluator::follow::spawn_thread(
                links.evals.clone(),
                env,
                settings,
                inference,
                eval_store,
                plan.run_id.clone(),
            ))
        };
        let stop = AtomicBool::new(false);
        let trained = std::thread::scope(|scope| -> anyhow::Result<()> {
            let actors: Vec<_> = self
                .actor_specs()
                .into_iter()
                .map(|spec| {
                    let mut source = links.board.clone();
                    let shard = spec.sync.map_or(0, |s| s.index);
                    let queue = links.queue.clone();
                    let mut sink = ShardSink {
                        queue: queue.clone(),
                        shard,
                    };
                    let stop = &stop;
                    scope.spawn(move || {
                        let out = actor::act::run(&spec, &mut source, &mut sink, stop);
                        if let Err(e) = &out {
                            // The learner would wait for this actor's rollouts for ever.
                            tracing::error!(actor = spec.index, "the actor stopped: {e}");
                            queue.close();
                        }
                        out
                    })
                })
                .collect();
            let mut progress = Bar::new();
            let engine = Engine {
                plan,
                trainer,
                method,
                links: &links,
                recorder: store,
                progress: &mut progress,
            };
            // The engine tells the links the run is over whatever happens.
            let outcome = engine.run(start);
            stop.store(true, Ordering::Relaxed);
            for a in actors {
                a.join()
                    .map_err(|_| anyhow::anyhow!("an actor thread panicked"))?
                    .context("actor")?;
            }
            Ok(outcome?)
        });
        let evaluated = evaluator.map(|e| {
            e.join()
                .map_err(|_| anyhow::anyhow!("the evaluator thread panicked"))?
                .context("evaluator")
        });
        if let Some(remote) = remote {
            // Remote actors and evaluators see `Finished` before the server goes away.
            std::thread::sleep(std::time::Duration::from_millis(500));
            drop(remote);
        }
        trained?;
        evaluated.transpose()?;
        Ok(())
    }

    /// The links' sizes and policies: in-process consumers block a full queue; remote ones
    /// want encoded policies and may lag.
    fn links(&self) -> Links {
        let cfg = &self.plan.cfg;
        let im = &cfg.impala;
        let shards = self.service.map_or(1, |o| o.ppo_shards);
        let capacity = match (cfg.algorithm, self.service) {
            (Algorithm::Ppo, _) => 4 * shards,
            // torchbeast's num_buffers: twice the actors' columns in flight, the unrolls
            // being collected (each actor's held slot) counted with the queued ones.
            (Algorithm::Impala, None) => 2 * im.n_actors,
            (Algorithm::Impala, Some(_)) => 4 * (im.batch_size / im.envs_per_actor).max(1),
        };
        let mut links = Links::new(capacity);
        links.ppo_shards = shards;
        match (cfg.algorithm, self.service) {
            // Stale rollouts are useless to a synchronous learner: no lag allowed.
            (Algorithm::Ppo, Some(_)) => links.max_policy_lag = 0,
            (Algorithm::Ppo, None) => {}
            // The service's flag, else the config's cap, else none.
            (Algorithm::Impala, service) => {
                let flag = service.and_then(|o| o.max_policy_lag);
                if let Some(lag) = flag.or(im.max_policy_lag) {
                    links.max_policy_lag = lag;
                }
            }
        }
        if let Some(opts) = self.service {
            links.remote_actors = true;
            links.remote_evaluator = opts.external_evaluator;
        }
        links
    }

    /// The actor threads of this process: `maskrl run`'s one PPO shard or its IMPALA
    /// actors; as a service, `--local-actors` IMPALA actors beside the remote ones.
    fn actor_specs(&self) -> Vec<ActorSpec> {
        let cfg = &self.plan.cfg;
        let spec = |index: usize, envs_per_actor, unroll_len, sync| ActorSpec {
            curriculum: cfg.curriculum.clone(),
            envs_per_actor,
            unroll_len,
            seed: cfg.seed,
            index: index as u64,
            sync,
        };
        match (cfg.algorithm, self.service) {
            (Algorithm::Ppo, None) => {
                let whole = Shard { index: 0, count: 1 };
                vec![spec(0, cfg.ppo.n_workers, cfg.ppo.rollout_len, Some(whole))]
            }
            (Algorithm::Ppo, Some(_)) => Vec::new(),
            (Algorithm::Impala, service) => {
                let n = service.map_or(cfg.impala.n_actors, |o| o.local_actors);
                (0..n)
                    .map(|i| spec(i, cfg.impala.envs_per_actor, cfg.impala.unroll_len, None))
                    .collect()
            }
        }
    }
}

/// The terminal progress bar (hidden when stderr is not a terminal; logs carry it then).
struct Bar(Option<ProgressBar>);

impl Bar {
    fn new() -> Self {
        Self(None)
    }
}

impl Progress for Bar {
    fn begin(&mut self, total: u64, done: u64) {
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template(
                "{elapsed_precise} [{bar:30}] {human_pos}/{human_len} ({per_sec}, eta {eta}) {msg}",
            )
            .expect("valid template")
            .progress_chars("=> "),
        );
        bar.set_position(done);
        self.0 = Some(bar);
    }

    fn advance(&mut self, by: u64, message: &str) {
        if let Some(bar) = &self.0 {
            bar.inc(by);
            bar.set_message(message.to_owned());
        }
    }

    fn finish(&mut self) {
        if let Some(bar) = self.0.take() {
            bar.finish();
        }
    }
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
        for set in &self.set {
            out.extend(["--set".into(), set.clone()]);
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
            set: Vec::new(),
        }
    }
}

/// The stored config of the run in `dir` (and its id); a config or override given beside
/// `--resume` must agree with it.
fn resumed_config(args: &RunArgs, dir: &Path) -> anyhow::Result<(RunConfig, String)> {
    let (stored, run_id) = stored_config(dir).map_err(|e| anyhow::anyhow!("--resume {e:#}"))?;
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
        || !args.set.is_empty()
    {
        bail!(
            "--resume takes the run's own config; --method/--seed/--scale/--single-task/--cycles/--set cannot change it"
        );
    }
    Ok((stored, run_id))
}

/// The config a run folder was made with (its `out_dir` set to the folder's parent) and
/// the run's id (the folder's name).
pub(crate) fn stored_config(dir: &Path) -> anyhow::Result<(RunConfig, String)> {
    let path = dir.join("config.toml");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: reading {}", dir.display(), path.display()))?;
    let mut stored = RunConfig::from_toml(&text)
        .map_err(|e| anyhow::anyhow!("{}: {}: {e}", dir.display(), path.display()))?;
    let parent = dir.parent().map(Path::to_path_buf).unwrap_or_default();
    stored.out_dir = parent.display().to_string();
    let run_id = dir
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow::anyhow!("{}: not a run folder name", dir.display()))?
        .to_owned();
    Ok((stored, run_id))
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
    let mut cfg = RunConfig::from_toml_with(&text, &args.set)
        .map_err(|e| anyhow::anyhow!("run config `{config}`: {e}"))?;
    if let Some(m) = &args.method {
        let de: serde::de::value::StrDeserializer<'_, serde::de::value::Error> =
            m.as_str().into_deserializer();
        cfg.method = Method::deserialize(de).map_err(|_| {
            anyhow::anyhow!(
                "--method {m}: expected one of ppo, ewc-sh, ewc-mh, online-ewc, clear, pnc, mask-ri, \
                 mask-lc, mask-blc"
            )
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
        crate::report::runs::method_label(cfg),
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
        Method::EwcSh => "ewc_sh",
        Method::EwcMh => "ewc_mh",
        Method::OnlineEwc => "online_ewc",
        Method::Clear => "clear",
        Method::Pnc => "pnc",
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

/// How the evaluator runs `cfg`'s episodes: the config's counts and metric, its seed for
/// the samples of a stochastic policy.
pub fn eval_settings(cfg: &RunConfig) -> EvalSettings {
    EvalSettings {
        episodes: cfg.eval.episodes,
        max_steps: cfg.eval.max_episode_steps,
        value: match cfg.eval.metric {
            EvalMetric::Return => EpisodeValue::Return,
            EvalMetric::Success => EpisodeValue::Success,
        },
        seed: cfg.seed,
    }
}
