//! The lifelong engine: the curriculum's task visits in order, the base algorithm's loop
//! within each — PPO lock-step ([`ppo`]) or IMPALA asynchronous ([`impala`]) — the eval
//! points on pinned snapshots, checkpoints at task ends and within tasks ([`checkpoint`]).
//!
//! The engine talks to actors and the evaluator only through [`Links`] — the unroll queue,
//! the policy board and the eval board — and records the training curve and task boundaries
//! through a [`RunRecorder`]. Who is on the other side of the links is the caller's choice:
//! threads of this process (`maskrl run`), processes over gRPC or shared memory (`maskrl
//! learner`), or both. What the run does beyond its base algorithm is its [`Method`].
//!
//! ```text
//! actors ──Unroll──▶ queue ──▶ engine (Method, trainer) ──Head+policy──▶ policy board ──▶ actors
//!                                 └─ every eval interval: pinned snapshot ──▶ eval board ──▶ evaluator
//! ```

pub mod checkpoint;
mod clock;
mod impala;
mod ppo;

pub use impala::step_config;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use envs::registry;
use transport::TransportError;
use transport::board::{EvalBoard, EvalJob, Head, PolicyBoard, RunState};
use transport::grpc::server::LearnerGauges;
use transport::queue::UnrollQueue;
use transport::record::{BoundaryKind, Phase, RecordError, RunRecorder, TaskBoundary, TrainPoint};
use transport::tape::TaskTape;

use clock::PhaseClock;

use crate::checkpoint::CheckpointError;
use crate::config::{Algorithm, RunConfig};
use crate::method::Method;
use crate::trainer::{Normalised, OptimiserSpec, TrainablePolicy, for_cw, for_method, for_procgen};

pub use envs::derive_seed;

/// Eval points that may wait for the evaluator before training waits for it.
pub const EVAL_QUEUE: usize = 4;

/// Why a run stopped.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Learner(#[from] crate::Error),
    #[error(transparent)]
    Checkpoint(#[from] CheckpointError),
    #[error("recording the run: {0}")]
    Record(RecordError),
    #[error(transparent)]
    Transport(#[from] TransportError),
    #[error(transparent)]
    Env(#[from] envs::EnvError),
    #[error("{0}")]
    Evaluator(String),
    /// A config, curriculum or checkpoint that does not fit the run, naming the field.
    #[error("{0}")]
    Invalid(String),
}

/// What a run is: its resolved config, where it lives, and the curriculum's shape.
#[derive(Clone, Debug)]
pub struct RunPlan {
    pub cfg: RunConfig,
    pub run_id: String,
    /// The run folder (checkpoints go to `dir/checkpoint`).
    pub dir: PathBuf,
    /// The curriculum tasks trained, in order (cycles included).
    pub tasks: Vec<usize>,
    pub n_tasks: usize,
    /// Discrete actions, or the values of a continuous action.
    pub n_actions: usize,
    /// 0: discrete actions; D: continuous actions of D values (CW10).
    pub action_dim: usize,
    pub obs_len: usize,
    /// Leading observation features normalised with running statistics (CW10's 39).
    pub normalised_features: Option<usize>,
}

impl RunPlan {
    /// The plan of `cfg` (validated) for the run `run_id` in `dir`.
    pub fn new(cfg: RunConfig, run_id: String, dir: PathBuf) -> Result<Self, RunError> {
        let shape = curriculum_shape(&cfg)?;
        let tasks = task_schedule(&cfg, shape.n_tasks)?;
        if cfg.algorithm == Algorithm::Impala && shape.action_dim > 0 {
            return Err(RunError::Invalid(format!(
                "config field `algorithm` = \"impala\": curriculum `{}` has continuous actions; \
                 the IMPALA learner trains categorical policies (use \"ppo\")",
                cfg.curriculum
            )));
        }
        Ok(Self {
            cfg,
            run_id,
            dir,
            tasks,
            n_tasks: shape.n_tasks,
            n_actions: shape.n_actions,
            action_dim: shape.action_dim,
            obs_len: shape.obs_len,
            normalised_features: shape.normalised_features,
        })
    }

    /// The distinct tasks whose training has finished at `position` (a checkpoint's), sorted.
    pub fn trained_tasks(&self, position: &Position) -> Vec<usize> {
        let done = &self.tasks[..position.next_task.min(self.tasks.len())];
        let mut tasks = done.to_vec();
        tasks.sort_unstable();
        tasks.dedup();
        tasks
    }

    /// The cycle (0-based) of position `pos` in the task schedule.
    pub fn cycle_of(&self, pos: usize) -> u32 {
        let per_cycle = (self.tasks.len() / self.cfg.cycles.max(1) as usize).max(1);
        (pos / per_cycle) as u32
    }

    /// The curriculum's shape.
    pub fn shape(&self) -> CurriculumShape {
        CurriculumShape {
            n_tasks: self.n_tasks,
            n_actions: self.n_actions,
            action_dim: self.action_dim,
            obs_len: self.obs_len,
            normalised_features: self.normalised_features,
        }
    }

    /// The network and optimiser of the plan: the learner's, and the template every remote
    /// actor and evaluator rebuilds published weights on (same config and seed, same network).
    pub fn build_trainer(&self) -> Result<Box<dyn TrainablePolicy + Send>, RunError> {
        build_trainer(&self.cfg, &self.shape())
    }
}

/// What a curriculum's environments look like to a network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CurriculumShape {
    pub n_tasks: usize,
    /// Discrete actions, or the values of a continuous action.
    pub n_actions: usize,
    /// 0: discrete actions; D: continuous actions of D values.
    pub action_dim: usize,
    pub obs_len: usize,
    /// Leading observation features the original normalises with running statistics.
    pub normalised_features: Option<usize>,
}

impl CurriculumShape {
    /// A discrete-action curriculum without normalisers.
    pub fn discrete(n_tasks: usize, n_actions: usize, obs_len: usize) -> Self {
        Self {
            n_tasks,
            n_actions,
            action_dim: 0,
            obs_len,
            normalised_features: None,
        }
    }
}

/// The shape of `cfg`'s curriculum (`envs::registry::shape`).
pub fn curriculum_shape(cfg: &RunConfig) -> Result<CurriculumShape, RunError> {
    let probe = registry::shape(&cfg.curriculum).map_err(|e| {
        RunError::Invalid(format!(
            "config field `curriculum` = {:?}: {e}",
            cfg.curriculum
        ))
    })?;
    let (n_actions, action_dim) = match probe.action {
        envs::ActionSpec::Discrete(n) => (n, 0),
        envs::ActionSpec::Continuous { dim, .. } => (dim, dim),
    };
    Ok(CurriculumShape {
        n_tasks: probe.num_tasks,
        n_actions,
        action_dim,
        obs_len: probe.obs_len,
        normalised_features: probe.running_stats_features,
    })
}

/// See [`RunPlan::build_trainer`].
pub fn build_trainer(
    cfg: &RunConfig,
    shape: &CurriculumShape,
) -> Result<Box<dyn TrainablePolicy + Send>, RunError> {
    let mask = crate::trainer::MaskOptions {
        kind: cfg.mask_kind,
        combine: cfg.combine(),
    };
    let mut optimiser: OptimiserSpec = match cfg.algorithm {
        Algorithm::Ppo => (&cfg.ppo).into(),
        Algorithm::Impala => (&cfg.impala).into(),
    };
    optimiser.revisits = cfg.cycles > 1 && cfg.single_task.is_none();
    let (n_tasks, n_actions, obs_len) = (shape.n_tasks, shape.n_actions, shape.obs_len);
    if cfg.mask_slots.is_some() && cfg.curriculum != "procgen" {
        return Err(RunError::Invalid(format!(
            "config field `mask_slots` = {:?}: only the procgen curriculum shares masks",
            cfg.mask_slots
        )));
    }
    let trainer = if cfg.curriculum == "procgen" {
        let slots = match &cfg.mask_slots {
            Some(s) => s.clone(),
            None => (0..n_tasks)
                .map(envs::procgen::curriculum::mask_slot)
                .collect(),
        };
        if cfg.method == crate::config::Method::Pnc {
            Box::new(crate::pnc::PncTrainer::new(
                &cfg.impala,
                &cfg.pnc,
                cfg.seed,
            )?)
        } else {
            for_procgen(cfg.method, mask, cfg.seed, optimiser, slots)?
        }
    } else if shape.action_dim > 0 {
        for_cw(
            cfg.method,
            mask,
            (obs_len, shape.action_dim, n_tasks),
            cfg.seed,
            optimiser,
        )?
    } else {
        for_method(
            cfg.method,
            mask,
            (obs_len, n_actions, n_tasks),
            cfg.seed,
            optimiser,
        )?
    };
    Ok(match shape.normalised_features {
        Some(features) => Box::new(Normalised::new(trainer, features)),
        None => trainer,
    })
}

/// The lifelong method of `cfg`: EWC for the EWC methods, online EWC and CLEAR for IMPALA's, else the
/// trainer's own task events (the mask bank's, or none for plain PPO/IMPALA).
pub fn method_for(cfg: &RunConfig) -> Box<dyn Method> {
    match cfg.method {
        crate::config::Method::EwcSh | crate::config::Method::EwcMh => {
            Box::new(crate::ewc::Ewc::new(cfg))
        }
        crate::config::Method::OnlineEwc => Box::new(crate::online_ewc::OnlineEwc::new(cfg)),
        crate::config::Method::Clear => Box::new(crate::clear::Clear::new(cfg)),
        crate::config::Method::Pnc => Box::new(crate::pnc::ProgressCompress::new(cfg)),
        _ => Box::new(crate::method::TrainerEvents),
    }
}

/// The tasks trained, in order: `single_task` alone, else `train_tasks` (default all)
/// repeated for `cycles`.
fn task_schedule(cfg: &RunConfig, n_tasks: usize) -> Result<Vec<usize>, RunError> {
    if let Some(k) = cfg.single_task {
        if k >= n_tasks {
            return Err(RunError::Invalid(format!(
                "--single-task {k}: curriculum `{}` has tasks 0..{n_tasks}",
                cfg.curriculum
            )));
        }
        return Ok(vec![k]);
    }
    let train: Vec<usize> = match &cfg.train_tasks {
        Some(t) => t.clone(),
        None => (0..n_tasks).collect(),
    };
    if let Some(&bad) = train.iter().find(|&&k| k >= n_tasks) {
        return Err(RunError::Invalid(format!(
            "config field `train_tasks` = {train:?}: task {bad} is outside the curriculum's 0..{n_tasks}"
        )));
    }
    if let Some(slots) = &cfg.mask_slots
        && slots.len() != n_tasks
    {
        return Err(RunError::Invalid(format!(
            "config field `mask_slots` = {slots:?}: needs one slot per curriculum task ({n_tasks})"
        )));
    }
    Ok((0..cfg.cycles)
        .flat_map(|_| train.iter().copied())
        .collect())
}

/// Where the lifelong loop stands; saved with every checkpoint.
#[derive(Debug, Clone, Copy, Default, Serialize, Deserialize, PartialEq)]
pub struct Position {
    /// Index into the run's task list of the next task to train.
    pub next_task: usize,
    /// PPO iterations or IMPALA learner steps so far.
    pub global_iteration: u64,
    pub global_step: u64,
    /// The next eval point's index.
    pub eval_index: u64,
    /// Checkpointed within a task: the frames of task `next_task` trained so far (0: the
    /// task starts afresh), and (IMPALA) the global step of its last eval point.
    #[serde(default)]
    pub task_frames: u64,
    #[serde(default)]
    pub last_eval_step: u64,
}

/// Where a run starts: afresh, or from a checkpoint (see [`checkpoint::restore`]).
#[derive(Clone, Debug, Default)]
pub struct Start {
    pub position: Position,
    /// A PPO checkpoint within a task: its shuffling stream and every shard's tape.
    pub within_task: Option<checkpoint::WithinTask>,
}

/// The learner's side of the links, and how the far sides want what it publishes.
pub struct Links {
    pub queue: Arc<UnrollQueue>,
    pub board: Arc<PolicyBoard>,
    pub evals: Arc<EvalBoard>,
    pub gauges: Arc<LearnerGauges>,
    /// Some actor is another process: every publication is encoded.
    pub remote_actors: bool,
    /// The evaluator is another process: eval points carry encoded weights, not snapshots.
    pub remote_evaluator: bool,
    /// Unrolls acted with a policy more than this many versions old are dropped (counted).
    pub max_policy_lag: u64,
    /// PPO: the actor shards each iteration waits for (they split `ppo.n_workers`).
    pub ppo_shards: usize,
}

impl Links {
    /// Links with a queue of `queue_capacity` unrolls, for actors and an evaluator in this
    /// process (the caller sets the `remote_*` flags where processes join).
    pub fn new(queue_capacity: usize) -> Self {
        Self {
            queue: Arc::new(UnrollQueue::new(queue_capacity)),
            board: Arc::new(PolicyBoard::default()),
            evals: Arc::new(EvalBoard::new(EVAL_QUEUE)),
            gauges: Arc::new(LearnerGauges::default()),
            remote_actors: false,
            remote_evaluator: false,
            max_policy_lag: u64::MAX,
            ppo_shards: 1,
        }
    }

    /// Tells actors and the evaluator the run is over.
    pub fn finish(&self) {
        self.board.set_state(RunState::Finished);
        self.evals.finish();
        self.queue.close();
    }

    /// Publishes the trainer's current policy for `task` at curriculum `position`. The
    /// snapshot acts for `task` alone, or for every task where `for_eval` (an eval point pins
    /// it): computing all twelve ProcGen masks after every learner step took about a quarter
    /// of the ProcGen learner's time. Returns the snapshot an eval point evaluates
    /// ([`TrainablePolicy::eval_snapshot`], else the acting one).
    fn publish(
        &self,
        trainer: &dyn TrainablePolicy,
        n_tasks: usize,
        version: u64,
        (task, position): (usize, usize),
        for_eval: bool,
    ) -> Result<Arc<dyn nn::Policy>, RunError> {
        let tasks: Vec<usize> = if for_eval {
            (0..n_tasks).collect()
        } else {
            vec![task]
        };
        let snapshot = trainer.snapshot(n_tasks, &tasks)?;
        let weights = if self.remote_actors {
            trainer
                .publish(&[task])?
                .to_bytes()
                .map_err(crate::Error::from)?
                .into()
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
        match for_eval {
            true => Ok(trainer.eval_snapshot(n_tasks, &tasks)?.unwrap_or(snapshot)),
            false => Ok(snapshot),
        }
    }
}

/// Shows a run's progress (a terminal bar, a log line): the engine calls it, never prints.
pub trait Progress {
    /// `total` units (PPO iterations, IMPALA frames), `done` of them already.
    fn begin(&mut self, total: u64, done: u64);
    fn advance(&mut self, by: u64, message: &str);
    fn finish(&mut self);
}

/// No progress display (logs still carry it).
pub struct Quiet;

impl Progress for Quiet {
    fn begin(&mut self, _total: u64, _done: u64) {}
    fn advance(&mut self, _by: u64, _message: &str) {}
    fn finish(&mut self) {}
}

/// One run's engine: the plan, the learning state, and the links to the others.
pub struct Engine<'a> {
    pub plan: &'a RunPlan,
    pub trainer: &'a mut dyn TrainablePolicy,
    pub method: &'a mut dyn Method,
    pub links: &'a Links,
    pub recorder: &'a mut dyn RunRecorder,
    pub progress: &'a mut dyn Progress,
}

impl Engine<'_> {
    /// Runs the curriculum from `start` to its end: every eval point acknowledged, a
    /// checkpoint after the last task. The links are told the run is over whatever happens.
    pub fn run(mut self, start: Start) -> Result<(), RunError> {
        // The learner thread's (and so its team's) subnormal handling, for this run only.
        let was = nn::fpenv::set_flush_denormals(self.plan.cfg.flush_denormals);
        let mut clock = PhaseClock::start();
        let outcome = match self.plan.cfg.algorithm {
            Algorithm::Ppo => ppo::train(&mut self, start, &mut clock),
            Algorithm::Impala => impala::learn(&mut self, start.position, &mut clock),
        };
        nn::fpenv::set_flush_denormals(was);
        self.links.finish();
        outcome
    }

    /// Opens the task visit at `pos`: the method's task-start event and the start boundary.
    fn start_task(&mut self, pos: usize, global_step: u64) -> Result<(), RunError> {
        let task = self.plan.tasks[pos];
        self.method.start_task(self.trainer, task)?;
        self.boundary(pos, BoundaryKind::Start, global_step)
    }

    /// Closes the task visit at `pos`: actors told to wait and their queued unrolls dropped,
    /// consolidation, the end boundary, every eval point of the task stored, then the
    /// checkpoint (which resumes at position `pos + 1`).
    fn finish_task(
        &mut self,
        pos: usize,
        at: &mut Position,
        clock: &mut PhaseClock,
    ) -> Result<(), RunError> {
        self.links.board.set_state(RunState::Switching);
        self.links.queue.clear();
        let task = self.plan.tasks[pos];
        clock.time(Phase::Update, || self.method.end_task(self.trainer))?;
        self.boundary(pos, BoundaryKind::End, at.global_step)?;
        clock.time(Phase::EvalWait, || self.drain_evals())?;
        at.next_task = pos + 1;
        at.task_frames = 0;
        at.last_eval_step = 0;
        self.checkpoint(at, None, clock)?;
        tracing::info!(
            task,
            global_step = at.global_step,
            "task finished, checkpoint written"
        );
        Ok(())
    }

    fn boundary(
        &mut self,
        pos: usize,
        kind: BoundaryKind,
        global_step: u64,
    ) -> Result<(), RunError> {
        self.recorder
            .task_boundary(&TaskBoundary {
                run_id: self.plan.run_id.clone(),
                task_k: self.plan.tasks[pos] as u32,
                cycle: self.plan.cycle_of(pos),
                kind,
                global_step,
            })
            .map_err(RunError::Record)
    }

    /// Writes a checkpoint, then records where the time since the previous one went.
    fn checkpoint(
        &mut self,
        at: &Position,
        within: Option<&checkpoint::WithinTask>,
        clock: &mut PhaseClock,
    ) -> Result<(), RunError> {
        checkpoint::save(&self.plan.dir, self.trainer, self.method, at, within)?;
        self.recorder
            .phase_seconds(&self.plan.run_id, &clock.take())
            .map_err(RunError::Record)
    }

    /// Hands the eval point at `at` (pinned `snapshot`, taken while training the task at
    /// `pos`) to the evaluator and moves `at` to the next point's index. Blocks while the
    /// evaluator is [`EVAL_QUEUE`] points behind.
    fn submit_eval(
        &self,
        at: &mut Position,
        pos: usize,
        snapshot: Arc<dyn nn::Policy>,
    ) -> Result<(), RunError> {
        let remote = self.links.remote_evaluator;
        let weights = if remote {
            let tasks: Vec<usize> = (0..self.plan.n_tasks).collect();
            let weights = match self.trainer.publish_eval(&tasks)? {
                Some(w) => w,
                None => self.trainer.publish(&tasks)?,
            };
            let bytes = weights.to_bytes();
            bytes.map_err(crate::Error::from)?.into()
        } else {
            Default::default()
        };
        let job = EvalJob {
            eval_index: at.eval_index,
            global_step: at.global_step,
            iteration: at.global_iteration,
            train_task: self.plan.tasks[pos],
            cycle: self.plan.cycle_of(pos),
            policy_version: at.global_iteration,
            weights,
            epoch: 0,
        };
        let policy = (!remote).then_some(snapshot);
        self.links
            .evals
            .submit(job, policy)
            .map_err(RunError::Evaluator)?;
        at.eval_index += 1;
        Ok(())
    }

    /// Whether every submitted eval point is stored, so that a checkpoint now would not run
    /// ahead of the store.
    fn evals_stored(&self) -> Result<bool, RunError> {
        match self.links.evals.failure() {
            Some(why) => Err(RunError::Evaluator(why)),
            None => Ok(self.links.evals.pending() == 0),
        }
    }

    /// Waits until every submitted eval point is stored.
    fn drain_evals(&self) -> Result<(), RunError> {
        let mut waited = Duration::ZERO;
        let step = Duration::from_millis(500);
        while !self.links.evals.wait_all_acked(step) {
            if let Some(why) = self.links.evals.failure() {
                return Err(RunError::Evaluator(why));
            }
            waited += step;
            if waited.as_millis().is_multiple_of(10_000) {
                tracing::info!(
                    pending = self.links.evals.pending(),
                    "waiting for the evaluator to store its eval points"
                );
            }
        }
        Ok(())
    }

    /// Records one update's train point and moves the service gauges.
    fn record_train_point(
        &mut self,
        task: usize,
        global_step: u64,
        curve: TrainCurve,
        losses: BTreeMap<String, f64>,
        fps: f64,
    ) -> Result<(), RunError> {
        self.links
            .gauges
            .global_step
            .store(global_step, Ordering::Relaxed);
        self.links.gauges.set_frames_per_s(fps);
        let point = TrainPoint {
            run_id: self.plan.run_id.clone(),
            global_step,
            task_k: task as u32,
            episode_return_mean: curve.episode_return_mean,
            episodes: curve.episodes,
            fps,
            losses,
        };
        self.recorder
            .train_points(&[point])
            .map_err(RunError::Record)
    }
}

/// The time `left` more steps take at `rate` steps a second, as `1h02m` or `3m05s`.
fn eta(left: u64, rate: f64) -> String {
    if !(rate.is_finite() && rate > 0.0) {
        return "?".into();
    }
    let s = (left as f64 / rate).round() as u64;
    match (s / 3600, s % 3600 / 60, s % 60) {
        (0, m, s) => format!("{m}m{s:02}s"),
        (h, m, _) => format!("{h}h{m:02}m"),
    }
}

/// What the training curve takes from a batch of new experience, before a method adds to it
/// (CLEAR's replayed unrolls are not part of it).
#[derive(Clone, Copy, Debug)]
struct TrainCurve {
    /// The training curve's value; `None` where it has none (no episode ended).
    episode_return_mean: Option<f64>,
    episodes: u64,
    policy_version: u64,
}

impl TrainCurve {
    /// PPO's (SPEC §8.5, mask-lrl `iteration_reward/avg`): per worker the mean return of
    /// its episodes that ended in the rollout, 0 for a worker whose did not, then the mean
    /// over workers.
    fn of(u: &transport::Unroll) -> Self {
        Self {
            episode_return_mean: Some(u.iteration_return()),
            episodes: u.episode_returns.len() as u64,
            policy_version: u.policy_version,
        }
    }

    /// IMPALA's (torchbeast and CORA log the returns of the episodes that ended): the mean
    /// over the episodes that ended in the batch. In a 20-step unroll most env columns end
    /// none, and [`Self::of`]'s zeros for them would scale the curve down by the share that
    /// do (about 1/6 on bigfish).
    fn of_episodes(u: &transport::Unroll) -> Self {
        let n = u.episode_returns.len();
        let sum: f64 = u.episode_returns.iter().map(|&r| f64::from(r)).sum();
        Self {
            episode_return_mean: (n > 0).then(|| sum / n as f64),
            episodes: n as u64,
            policy_version: u.policy_version,
        }
    }
}

/// A shard's tapes for the checkpoint, checked against the plan at a resume.
fn check_tapes(
    tapes: &[TaskTape],
    shards: usize,
    n_envs: usize,
    steps: u64,
) -> Result<(), RunError> {
    let fits = tapes.len() == shards
        && tapes.iter().enumerate().all(|(s, t)| {
            t.shard as usize == s && t.n_envs as usize == n_envs && t.steps() == steps
        });
    if fits {
        return Ok(());
    }
    let found: Vec<String> = tapes
        .iter()
        .map(|t| format!("shard {} ({} envs, {} steps)", t.shard, t.n_envs, t.steps()))
        .collect();
    Err(RunError::Invalid(format!(
        "checkpoint within a task: tapes [{}], but this learner runs {shards} shard(s) of {n_envs} \
         envs at {steps} steps (resume with the `--ppo-shards` the run had)",
        found.join(", ")
    )))
}

#[cfg(test)]
mod tests {
    use super::TrainCurve;

    /// Four env columns, one of which ended an episode of return 3: IMPALA's curve is 3
    /// (the episode's), PPO's 0.75 (mask-lrl's mean over workers with zeros).
    #[test]
    fn the_impala_curve_is_the_ended_episodes_mean() {
        let mut u = transport::Unroll::with_capacity(0, 0, 1, 4, 1);
        u.episode_returns = vec![3.0];
        u.episode_envs = vec![2];
        assert_eq!(TrainCurve::of_episodes(&u).episode_return_mean, Some(3.0));
        assert_eq!(TrainCurve::of(&u).episode_return_mean, Some(0.75));
        u.episode_returns = vec![3.0, 1.0, 2.0];
        u.episode_envs = vec![2, 2, 0];
        let c = TrainCurve::of_episodes(&u);
        assert_eq!((c.episode_return_mean, c.episodes), (Some(2.0), 3));
        u.episode_returns.clear();
        u.episode_envs.clear();
        assert_eq!(TrainCurve::of_episodes(&u).episode_return_mean, None);
    }

    #[test]
    fn an_eta_reads_in_hours_or_minutes() {
        assert_eq!(super::eta(3_725, 1.0), "1h02m");
        assert_eq!(super::eta(185, 1.0), "3m05s");
        assert_eq!(super::eta(10, 0.0), "?");
    }
}
