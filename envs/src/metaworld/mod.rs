//! Continual World (CW10): Meta-World's ten robot tasks, each stepped by a Python worker
//! process (SPEC §6.4, [`worker`]), behind the same [`Env`] interface as the native ports.
//!
//! - Observations: Meta-World's 39 values (as `f32`) with the one-hot task label appended, 49 in
//!   all; the original's running observation normaliser belongs to the agent, not here.
//! - Actions: 4 values, clipped to [−1, 1] before they are sent, as `ContinualWorld.step` does.
//! - Episodes: 500 steps (success never ends one); [`MetaWorld::episode_success`] is the
//!   paper's success (any step's `info['success']`).
//! - Resets are deterministic (each task's goal is fixed), so the env keeps the current
//!   episode's actions: when a worker dies, stalls or garbles an answer, the env logs the error
//!   (naming the task and the request), counts it, starts a new worker, replays the episode to
//!   where it was and answers the request — nothing is lost. A worker that fails
//!   [`MAX_CONSECUTIVE_FAILURES`] times in a row is a panic with the last error.
//!
//! Set-up: `scripts/setup-metaworld.sh` makes the Python environment; [`WorkerCommand`] is
//! found from `MASKRL_CW_PYTHON`, else that script's cache directory.

pub mod vectors;
pub mod worker;

use std::path::PathBuf;
use std::time::Duration;

use crate::render::Image;
use crate::{Action, ActionSpec, Env, EnvError, ObsSpec, Step};
pub use worker::{ACT_DIM, OBS_DIM, StepReply, Worker, WorkerCommand, WorkerError};

/// The ten CW10 tasks, in curriculum order (SPEC §2.2).
pub const TASKS: [&str; 10] = [
    "hammer-v3",
    "push-wall-v3",
    "faucet-close-v3",
    "push-back-v3",
    "stick-pull-v3",
    "handle-press-side-v3",
    "push-v3",
    "shelf-place-v3",
    "window-close-v3",
    "peg-unplug-side-v3",
];
/// The same ten tasks in the paper's Meta-World v2 (18118a28, mujoco-py 2.1; [`Suite::V2`]).
pub const TASKS_V2: [&str; 10] = [
    "hammer-v2",
    "push-wall-v2",
    "faucet-close-v2",
    "push-back-v2",
    "stick-pull-v2",
    "handle-press-side-v2",
    "push-v2",
    "shelf-place-v2",
    "window-close-v2",
    "peg-unplug-side-v2",
];
pub const METAWORLD_VERSION: &str = "3.1.1";
/// The env var naming a python with metaworld and mujoco.
pub const PYTHON_ENV_VAR: &str = "MASKRL_CW_PYTHON";
/// The env var choosing the Meta-World stack that python has ([`Suite`]).
pub const SUITE_ENV_VAR: &str = "MASKRL_CW_SUITE";

/// Which Meta-World the worker serves.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Suite {
    /// metaworld 3.1.1 and mujoco 3.3.0 from PyPI, the `-v3` tasks (the port's default).
    #[default]
    V3,
    /// The paper's stack: Meta-World at 18118a28 on mujoco-py 2.1, the `-v2` tasks. Not on
    /// PyPI; its python must have that tree and mujoco-py importable.
    V2,
}

impl Suite {
    /// `MASKRL_CW_SUITE` (`v3` or `v2`), else v3.
    pub fn from_env() -> Result<Suite, EnvError> {
        match std::env::var(SUITE_ENV_VAR) {
            Err(std::env::VarError::NotPresent) => Ok(Suite::V3),
            Ok(v) if v == "v3" => Ok(Suite::V3),
            Ok(v) if v == "v2" => Ok(Suite::V2),
            Ok(v) => Err(EnvError::invalid(SUITE_ENV_VAR, v, "expected v3 or v2")),
            Err(e) => Err(EnvError::invalid(
                SUITE_ENV_VAR,
                "(not UTF-8)",
                e.to_string(),
            )),
        }
    }

    /// Its name, as `MASKRL_CW_SUITE` spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            Suite::V3 => "v3",
            Suite::V2 => "v2",
        }
    }

    /// The ten CW10 task names in this suite, in curriculum order.
    pub fn tasks(self) -> &'static [&'static str; 10] {
        match self {
            Suite::V3 => &TASKS,
            Suite::V2 => &TASKS_V2,
        }
    }
}
/// Failures of one request in a row before the env gives up.
pub const MAX_CONSECUTIVE_FAILURES: u32 = 3;

const HOW_TO_GET_IT: &str = "run scripts/setup-metaworld.sh (it creates a Python environment with \
     metaworld 3.1.1 and mujoco 3.3.0 from PyPI and prints its python), or set MASKRL_CW_PYTHON \
     to a python that has them";
const HOW_TO_GET_V2: &str = "run scripts/setup-metaworld-v2.sh (it builds the paper's Meta-World \
     18118a28 + mujoco-py 2.1 stack and prints its python), or set MASKRL_CW_PYTHON to a python \
     that has them";

/// The set-up script's directory: `$MASKRL_CACHE/metaworld-3.1.1`, else
/// `$HOME/.cache/maskrl/metaworld-3.1.1`.
pub fn cache_dir() -> Option<PathBuf> {
    Some(crate::cache_root()?.join(format!("metaworld-{METAWORLD_VERSION}")))
}

/// What a suite's set-up script leaves.
struct Setup {
    /// Its directory.
    dir: Option<PathBuf>,
    /// Its python, relative to `dir`.
    python: &'static str,
    /// Its MT50 task-record cache, relative to `dir`.
    task_cache: &'static str,
    /// How to make it, for errors.
    how_to_get_it: &'static str,
}

impl Setup {
    fn of(suite: Suite) -> Setup {
        match suite {
            Suite::V3 => Setup {
                dir: cache_dir(),
                python: "venv/bin/python",
                task_cache: "cw10-tasks-mt50-seed1.pkl",
                how_to_get_it: HOW_TO_GET_IT,
            },
            Suite::V2 => Setup {
                dir: crate::cache_root().map(|r| r.join("metaworld-v2-18118a28")),
                python: "python",
                task_cache: "cw10-v2-tasks-mt50-seed1.pkl",
                how_to_get_it: HOW_TO_GET_V2,
            },
        }
    }
}

impl WorkerCommand {
    /// The set-up's python (`MASKRL_CW_PYTHON`, else the set-up script's venv), suite
    /// (`MASKRL_CW_SUITE`, else v3) and task cache (`MASKRL_CW_CACHE`, else beside the venv),
    /// with the default deadlines: 15 minutes to start (building MT50 when the cache is
    /// missing) and 60 s per request.
    pub fn from_setup() -> Result<WorkerCommand, EnvError> {
        let suite = Suite::from_env()?;
        let Setup {
            dir,
            python: python_in_dir,
            task_cache: cache_file,
            how_to_get_it,
        } = Setup::of(suite);
        let python = match std::env::var_os(PYTHON_ENV_VAR) {
            Some(p) => {
                let p = PathBuf::from(p);
                if !p.is_file() {
                    return Err(EnvError::invalid(
                        PYTHON_ENV_VAR,
                        p.display(),
                        format!("no such file; {how_to_get_it}"),
                    ));
                }
                p
            }
            None => match dir.as_ref().map(|d| d.join(python_in_dir)) {
                Some(p) if p.is_file() => p,
                other => {
                    return Err(EnvError::invalid(
                        "Meta-World python",
                        format!(
                            "not found ({PYTHON_ENV_VAR} unset, nothing at {})",
                            other.map_or_else(
                                || "$HOME/.cache/maskrl/... ($HOME unset)".into(),
                                |p| p.display().to_string()
                            )
                        ),
                        how_to_get_it,
                    ));
                }
            },
        };
        let task_cache = match std::env::var_os("MASKRL_CW_CACHE") {
            Some(p) => PathBuf::from(p),
            None => dir.unwrap_or_else(|| PathBuf::from(".")).join(cache_file),
        };
        Ok(WorkerCommand {
            python,
            suite,
            task_cache,
            fault: None,
            startup_timeout: Duration::from_secs(900),
            request_timeout: Duration::from_secs(60),
        })
    }
}

/// The current episode, enough to replay it on a new worker.
#[derive(Clone, Debug, Default)]
struct Episode {
    task: usize,
    actions: Vec<[f64; ACT_DIM]>,
    success: bool,
}

/// CW10 as one [`Env`]: one worker process, ten tasks.
pub struct MetaWorld {
    command: WorkerCommand,
    worker: Option<Worker>,
    /// The task the next reset uses.
    task: usize,
    /// The task the worker has selected, if known.
    worker_task: Option<usize>,
    episode: Episode,
    raw: [f64; OBS_DIM],
    obs_spec: ObsSpec,
    action_spec: ActionSpec,
    /// Workers replaced after a failure.
    restarts: u64,
    /// A step begun by [`Env::begin_step`]: its clipped action and whether it was sent.
    in_flight: Option<([f64; ACT_DIM], Result<(), WorkerError>)>,
}

impl MetaWorld {
    /// The task names of this env's suite.
    fn task_names(&self) -> &'static [&'static str; 10] {
        self.command.suite.tasks()
    }

    /// CW10 on the set-up's worker ([`WorkerCommand::from_setup`]).
    pub fn cw10() -> Result<MetaWorld, EnvError> {
        MetaWorld::new(WorkerCommand::from_setup()?)
    }

    /// Starts a worker with `command` and checks it serves the ten tasks in order.
    pub fn new(command: WorkerCommand) -> Result<MetaWorld, EnvError> {
        let worker = Worker::spawn(&command)?;
        let tasks: Vec<&str> = worker.header().tasks.iter().map(String::as_str).collect();
        let expected = command.suite.tasks();
        if tasks != expected {
            return Err(EnvError::invalid(
                "Meta-World worker tasks",
                format!("{tasks:?}"),
                format!(
                    "expected CW10's {expected:?} ({}={})",
                    SUITE_ENV_VAR,
                    command.suite.as_str()
                ),
            ));
        }
        Ok(MetaWorld {
            command,
            worker: Some(worker),
            task: 0,
            worker_task: None,
            episode: Episode::default(),
            raw: [0.0; OBS_DIM],
            obs_spec: ObsSpec {
                shape: vec![OBS_DIM + TASKS.len()],
                low: f32::NEG_INFINITY,
                high: f32::INFINITY,
            },
            action_spec: ActionSpec::Continuous {
                dim: ACT_DIM,
                low: -1.0,
                high: 1.0,
            },
            restarts: 0,
            in_flight: None,
        })
    }

    /// Whether any step of the current (or just finished) episode succeeded.
    pub fn episode_success(&self) -> bool {
        self.episode.success
    }

    /// Meta-World's observation of the last reset or step, as the worker sent it.
    pub fn raw_obs(&self) -> &[f64; OBS_DIM] {
        &self.raw
    }

    /// Workers replaced after a failure so far.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }

    /// Resets to the current task; `Err` only after the retries.
    pub fn try_reset(&mut self) -> Result<(), WorkerError> {
        self.episode = Episode {
            task: self.task,
            ..Episode::default()
        };
        self.with_recovery(|env| {
            env.select(env.episode.task)?;
            let worker = env.worker.as_mut().expect("a live worker");
            worker.reset(&mut env.raw)
        })
    }

    /// One step with `action`, clipped to [−1, 1]; `Err` only after the retries.
    pub fn try_step(&mut self, action: &[f32]) -> Result<StepReply, WorkerError> {
        let (a, sent) = self.send_step(action);
        self.finish_step(a, sent)
    }

    /// Clips `action` and sends it; a failure to send is dealt with by [`Self::finish_step`].
    fn send_step(&mut self, action: &[f32]) -> ([f64; ACT_DIM], Result<(), WorkerError>) {
        let mut a = [0.0f64; ACT_DIM];
        for (dst, &src) in a.iter_mut().zip(action) {
            *dst = f64::from(src).clamp(-1.0, 1.0);
        }
        let sent = match self.worker.as_mut() {
            Some(w) => w.send_step(&a),
            None => Err(WorkerError::Protocol {
                request: worker::Request::Step,
                detail: "no live worker (the last one failed)".into(),
            }),
        };
        (a, sent)
    }

    /// Reads the answer to the step `a` that was sent (or failed to be); recovers as
    /// [`Self::with_recovery`] does.
    fn finish_step(
        &mut self,
        a: [f64; ACT_DIM],
        sent: Result<(), WorkerError>,
    ) -> Result<StepReply, WorkerError> {
        let first = sent.and_then(|()| {
            let worker = self.worker.as_mut().expect("a live worker after a send");
            worker.read_step(&mut self.raw)
        });
        let reply = match first {
            Ok(r) => r,
            Err(err) => {
                self.failed(&err, 1);
                self.restarts += 1;
                self.recover_from(1, |env| {
                    let worker = env.worker.as_mut().expect("a live worker");
                    worker.step(&a, &mut env.raw)
                })?
            }
        };
        self.episode.actions.push(a);
        self.episode.success |= reply.success > 0.0;
        Ok(reply)
    }

    fn select(&mut self, task: usize) -> Result<(), WorkerError> {
        if self.worker_task != Some(task) {
            let worker = self.worker.as_mut().expect("a live worker");
            worker.set_task(task as u8)?;
            self.worker_task = Some(task);
        }
        Ok(())
    }

    /// Runs `request`; on a worker failure starts a new worker, brings it to where the
    /// episode was, and runs `request` again, up to [`MAX_CONSECUTIVE_FAILURES`] times.
    fn with_recovery<T>(
        &mut self,
        request: impl FnMut(&mut MetaWorld) -> Result<T, WorkerError>,
    ) -> Result<T, WorkerError> {
        self.recover_from(0, request)
    }

    fn recover_from<T>(
        &mut self,
        mut failures: u32,
        mut request: impl FnMut(&mut MetaWorld) -> Result<T, WorkerError>,
    ) -> Result<T, WorkerError> {
        loop {
            let attempt = match self.worker.is_some() {
                true => request(self),
                false => self.restore().and_then(|()| request(self)),
            };
            match attempt {
                Ok(out) => return Ok(out),
                Err(err) => {
                    failures += 1;
                    self.failed(&err, failures);
                    if failures >= MAX_CONSECUTIVE_FAILURES {
                        return Err(err);
                    }
                    self.restarts += 1;
                }
            }
        }
    }

    /// Drops the failed worker and says so.
    fn failed(&mut self, err: &WorkerError, failures: u32) {
        self.worker = None;
        self.worker_task = None;
        tracing::warn!(
            task = self.task_names()[self.episode.task],
            step = self.episode.actions.len(),
            failures,
            error = %err,
            "Meta-World worker failed; starting a new one and replaying the episode"
        );
    }

    /// A new worker, at the current episode's state (its reset and actions replayed).
    fn restore(&mut self) -> Result<(), WorkerError> {
        self.worker = Some(Worker::spawn(&self.command)?);
        self.select(self.episode.task)?;
        let worker = self.worker.as_mut().expect("a live worker");
        let mut raw = [0.0; OBS_DIM];
        worker.reset(&mut raw)?;
        for a in &self.episode.actions {
            worker.step(a, &mut raw)?;
        }
        Ok(())
    }

    fn write_obs(&self, obs: &mut [f32]) {
        let (meta, label) = obs.split_at_mut(OBS_DIM);
        for (o, &r) in meta.iter_mut().zip(&self.raw) {
            *o = r as f32;
        }
        label.fill(0.0);
        label[self.episode.task] = 1.0;
    }
}

fn continuous(action: Action<'_>) -> &[f32] {
    let Action::Continuous(a) = action else {
        panic!("CW10 takes continuous actions of {ACT_DIM} values");
    };
    assert_eq!(a.len(), ACT_DIM, "CW10 takes {ACT_DIM} action values");
    a
}

fn to_step(reply: StepReply) -> Step {
    Step {
        reward: reply.reward as f32,
        done: reply.terminated || reply.truncated,
        truncated: reply.truncated && !reply.terminated,
        success: reply.success > 0.0,
    }
}

impl Env for MetaWorld {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    /// The 39 Meta-World features; the one-hot label after them is not normalised.
    fn running_stats_features(&self) -> Option<usize> {
        Some(OBS_DIM)
    }

    fn num_tasks(&self) -> usize {
        TASKS.len()
    }

    fn task_name(&self, task: usize) -> String {
        self.task_names()
            .get(task)
            .map_or_else(|| format!("task{task}"), |t| t.to_string())
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        if task >= TASKS.len() {
            return Err(EnvError::TaskOutOfRange {
                env: "cw10".into(),
                task,
                num_tasks: TASKS.len(),
            });
        }
        self.task = task;
        Ok(())
    }

    fn task(&self) -> usize {
        self.task
    }

    /// Nothing to seed: every reset of a task is the same state (its goal is fixed), and the
    /// physics is deterministic.
    fn seed(&mut self, _seed: u64) {}

    fn reset(&mut self, obs: &mut [f32]) {
        if let Err(e) = self.try_reset() {
            panic!("CW10 task {}: {e}", self.task_names()[self.episode.task]);
        }
        self.write_obs(obs);
    }

    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        let reply = match self.try_step(continuous(action)) {
            Ok(r) => r,
            Err(e) => panic!("CW10 task {}: {e}", self.task_names()[self.episode.task]),
        };
        self.write_obs(obs);
        to_step(reply)
    }

    fn begin_step(&mut self, action: Action<'_>) -> bool {
        let a = continuous(action);
        let sent = self.send_step(a);
        self.in_flight = Some(sent);
        true
    }

    fn end_step(&mut self, obs: &mut [f32]) -> Step {
        let (a, sent) = self.in_flight.take().expect("end_step after begin_step");
        let reply = match self.finish_step(a, sent) {
            Ok(r) => r,
            Err(e) => panic!("CW10 task {}: {e}", self.task_names()[self.episode.task]),
        };
        self.write_obs(obs);
        to_step(reply)
    }

    fn render_ascii(&self) -> String {
        let r = &self.raw;
        format!(
            "{} step {}{}\nhand     ({:+.3}, {:+.3}, {:+.3})  gripper {:.3}\nobject 1 ({:+.3}, {:+.3}, {:+.3})\nobject 2 ({:+.3}, {:+.3}, {:+.3})\ngoal     ({:+.3}, {:+.3}, {:+.3})",
            self.task_names()[self.episode.task],
            self.episode.actions.len(),
            if self.episode.success {
                ", succeeded"
            } else {
                ""
            },
            r[0],
            r[1],
            r[2],
            r[3],
            r[4],
            r[5],
            r[6],
            r[11],
            r[12],
            r[13],
            r[36],
            r[37],
            r[38]
        )
    }

    /// A top view (x across, y up) of the hand (red), the objects (green, yellow) and the goal
    /// (blue): no renderer runs headless.
    fn render_rgb(&self) -> Image {
        const SIDE: usize = 64;
        let mut img = Image::new(SIDE, SIDE);
        let r = &self.raw;
        let points = [
            ((r[36], r[37]), [40, 80, 255]),
            ((r[11], r[12]), [230, 200, 40]),
            ((r[4], r[5]), [40, 200, 60]),
            ((r[0], r[1]), [230, 40, 40]),
        ];
        for ((x, y), rgb) in points {
            // The reachable table: x in [−0.5, 0.5], y in [0.3, 1.0].
            let col = ((x + 0.5) / 1.0 * (SIDE - 1) as f64).round();
            let row = ((1.0 - y) / 0.7 * (SIDE - 1) as f64).round();
            for dr in -1i64..=1 {
                for dc in -1i64..=1 {
                    let (rr, cc) = (row as i64 + dr, col as i64 + dc);
                    if (0..SIDE as i64).contains(&rr) && (0..SIDE as i64).contains(&cc) {
                        let i = 3 * (rr as usize * SIDE + cc as usize);
                        img.rgb[i..i + 3].copy_from_slice(&rgb);
                    }
                }
            }
        }
        img
    }
}
