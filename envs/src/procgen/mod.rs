//! ProcGen: procgen 0.10.7's `libenv.so` driven through the gym3 libenv C API, with no Python
//! (SPEC.md §6.3).
//!
//! - [`library_path`] finds the library (`MASKRL_PROCGEN_LIB`, then the fetch script's cache),
//!   and [`ProcgenLib::open`] loads it.
//! - [`ProcgenVec`] is one libenv instance stepping `num_envs` games: libenv renders every frame
//!   straight into its `[num_envs][64][64][3]` byte buffer, which [`ProcgenVec::observe`] lends
//!   out, next to the rewards and gym3 `first` flags. It also tracks episode returns and lengths.
//! - [`Procgen`] is the single-game [`Env`] (observations as `f32` 0..255, HWC, flattened), for
//!   `maskrl envs show/rollout` and the generic [`crate::VecEnv`].
//! - [`vectors`] replays `procgen_*.json`.
//!
//! All `unsafe` code lives in `ffi`. The library itself is never committed: `scripts/fetch-procgen.sh`
//! downloads the wheel with pip and unpacks it into the cache.

pub mod curriculum;
mod ffi;
mod options;
mod spaces;
pub mod vectors;

use std::path::{Path, PathBuf};
use std::sync::Arc;

pub use ffi::{Library as ProcgenLib, OBS_BYTES};
pub use options::{CURRICULUM_GAMES, DistributionMode, GAMES, ProcgenOptions, random_seed};
pub use spaces::{Dtype, ScalarType, Spaces, TensorType, Value};

use crate::render::Image;
use crate::{Action, ActionSpec, Env, EnvError, ObsSpec, Step};

/// Procgen version whose library this module drives.
pub const PROCGEN_VERSION: &str = "0.10.7";
/// The environment variable naming `libenv.so` explicitly.
pub const LIB_ENV_VAR: &str = "MASKRL_PROCGEN_LIB";
/// Number of actions (button combos) of every procgen game.
pub const NUM_ACTIONS: usize = 15;
/// Observation side in pixels.
pub const OBS_SIDE: usize = 64;

const HOW_TO_GET_IT: &str = "run scripts/fetch-procgen.sh (it downloads the procgen 0.10.7 wheel with pip and unpacks \
     libenv.so and its assets into the cache), or set MASKRL_PROCGEN_LIB to an existing \
     procgen/data/prebuilt/libenv.so";

/// The cache directory the fetch script fills: `$MASKRL_CACHE/procgen-0.10.7`, else
/// `$HOME/.cache/maskrl/procgen-0.10.7`.
pub fn cache_dir() -> Option<PathBuf> {
    Some(crate::cache_root()?.join(format!("procgen-{PROCGEN_VERSION}")))
}

/// Where `libenv.so` is: `$MASKRL_PROCGEN_LIB` if set, else the fetch script's cache.
/// The error says how to get the library.
pub fn library_path() -> Result<PathBuf, EnvError> {
    if let Some(path) = std::env::var_os(LIB_ENV_VAR) {
        let path = PathBuf::from(path);
        return if path.is_file() {
            Ok(path)
        } else {
            Err(EnvError::invalid(
                LIB_ENV_VAR,
                path.display(),
                format!("no such file; {HOW_TO_GET_IT}"),
            ))
        };
    }
    let cached = cache_dir().map(|d| d.join("procgen/data/prebuilt/libenv.so"));
    match cached {
        Some(path) if path.is_file() => Ok(path),
        _ => Err(EnvError::invalid(
            "procgen library",
            format!(
                "not found ({LIB_ENV_VAR} unset, nothing at {})",
                cached.map_or_else(
                    || "$HOME/.cache/maskrl/... ($HOME unset)".into(),
                    |p| p.display().to_string()
                )
            ),
            HOW_TO_GET_IT,
        )),
    }
}

impl ProcgenLib {
    /// Opens the library [`library_path`] finds.
    pub fn locate() -> Result<Arc<ProcgenLib>, EnvError> {
        ProcgenLib::open(&library_path()?)
    }

    /// The wheel's assets directory beside this library (`<...>/data/prebuilt/libenv.so` →
    /// `<...>/data/assets`).
    pub fn assets_dir(&self) -> Result<PathBuf, EnvError> {
        let assets = self
            .path()
            .parent()
            .and_then(Path::parent)
            .map(|d| d.join("assets"));
        match assets {
            Some(dir) if dir.is_dir() => Ok(dir),
            _ => Err(EnvError::invalid(
                "resource_root",
                self.path().display(),
                format!(
                    "no `assets` folder beside the library's `prebuilt` folder; set resource_root, or {HOW_TO_GET_IT}"
                ),
            )),
        }
    }
}

/// Return and length of one finished episode.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct EpisodeStats {
    /// Sum of the raw rewards.
    pub episode_return: f32,
    /// Number of steps.
    pub episode_len: u32,
}

/// What the games show now: borrowed straight from libenv's buffers.
#[derive(Clone, Copy, Debug)]
pub struct VecObservation<'a> {
    /// `[num_envs][64][64][3]` RGB bytes, HWC row-major.
    pub rgb: &'a [u8],
    /// The reward of the last step, raw.
    pub reward: &'a [f32],
    /// 1 where the frame starts an episode: at creation, and after a step that ended one
    /// (the frame is then already the next episode's first).
    pub first: &'a [u8],
}

/// The level bookkeeping libenv reports per game (its info space).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LevelInfo {
    /// The level of the last step (the finished one on a `first` step).
    pub prev_level_seed: i32,
    /// The last step completed the level.
    pub prev_level_complete: bool,
    /// The level being played now.
    pub level_seed: i32,
}

/// One libenv instance stepping `num_envs` games of the same options.
///
/// Game `i` draws its level seeds from the `i`-th draw of a generator seeded with `rand_seed`,
/// so a vector is deterministic given its options. Episodes auto-reset.
pub struct ProcgenVec {
    env: ffi::Env,
    options: ProcgenOptions,
    rand_seed: i32,
    running: Vec<EpisodeStats>,
    finished: Vec<Option<EpisodeStats>>,
}

impl ProcgenVec {
    /// Makes `num_envs` games with `options` in one libenv instance and observes their first
    /// frames. An unset `rand_seed` is drawn from the OS ([`ProcgenVec::rand_seed`] tells which).
    pub fn new(
        lib: &Arc<ProcgenLib>,
        options: &ProcgenOptions,
        num_envs: usize,
    ) -> Result<Self, EnvError> {
        options.validate()?;
        let rand_seed = match options.rand_seed {
            Some(seed) => seed,
            None => random_seed()?,
        };
        let assets = match &options.resource_root {
            Some(root) => root.clone(),
            None => lib.assets_dir()?,
        };
        let libenv_options = options.to_libenv(rand_seed, &assets);
        let env = ffi::Env::new(Arc::clone(lib), num_envs, &libenv_options)?;
        Ok(ProcgenVec {
            env,
            options: options.clone(),
            rand_seed,
            running: vec![EpisodeStats::default(); num_envs],
            finished: vec![None; num_envs],
        })
    }

    pub fn num_envs(&self) -> usize {
        self.env.num_envs()
    }

    pub fn num_actions(&self) -> usize {
        self.env.num_actions()
    }

    pub fn options(&self) -> &ProcgenOptions {
        &self.options
    }

    /// The level-seed generator's seed actually used.
    pub fn rand_seed(&self) -> i32 {
        self.rand_seed
    }

    /// The spaces libenv reports.
    pub fn spaces(&self) -> &Spaces {
        self.env.spaces()
    }

    /// The current frames, rewards and `first` flags.
    pub fn observe(&self) -> VecObservation<'_> {
        VecObservation {
            rgb: self.env.obs(),
            reward: self.env.rewards(),
            first: self.env.firsts(),
        }
    }

    /// The current frame of game `i` (`[64][64][3]`).
    pub fn frame(&self, i: usize) -> &[u8] {
        &self.env.obs()[i * OBS_BYTES..(i + 1) * OBS_BYTES]
    }

    pub fn level_info(&self, i: usize) -> LevelInfo {
        LevelInfo {
            prev_level_seed: self.env.prev_level_seed()[i],
            prev_level_complete: self.env.prev_level_complete()[i] != 0,
            level_seed: self.env.level_seed()[i],
        }
    }

    /// Steps every game with its action (each in `0..15`), then observes.
    pub fn act(&mut self, actions: &[i32]) -> Result<(), EnvError> {
        self.env.act(actions)?;
        let (rewards, firsts) = (self.env.rewards(), self.env.firsts());
        for i in 0..self.running.len() {
            let run = &mut self.running[i];
            run.episode_return += rewards[i];
            run.episode_len += 1;
            self.finished[i] = (firsts[i] != 0).then(|| std::mem::take(run));
        }
        Ok(())
    }

    /// Per game: the episode the last [`act`](Self::act) finished, if it finished one.
    pub fn finished_episodes(&self) -> &[Option<EpisodeStats>] {
        &self.finished
    }

    /// Per game: the return and length of the episode in progress.
    pub fn running_episodes(&self) -> &[EpisodeStats] {
        &self.running
    }
}

/// A single procgen game as an [`Env`]: one libenv instance of one game, with the tasks being
/// option sets (e.g. the curriculum's games).
///
/// It follows gym3's `ToGymEnv`, as CORA's wrapper chain does: `reset` only observes, `step` is
/// act then observe, and `done` is libenv's `first`, so after `done` the observation is already
/// the next episode's first frame and the following `reset` just hands it out again.
///
/// A new task or seed starts a fresh libenv instance (and so a fresh episode): `set_task` makes
/// it at once, so that it can report errors; `seed` at the next `reset`. The registry name
/// `procgen:<game>` is [`Procgen::from_name`].
pub struct Procgen {
    lib: Arc<ProcgenLib>,
    tasks: Vec<ProcgenOptions>,
    task: usize,
    /// The seed for the next instance; `None` keeps each task's own `rand_seed`.
    seed: Option<i32>,
    /// `None` until the first `reset`, and after `set_task`/`seed`.
    vec: Option<ProcgenVec>,
    obs_spec: ObsSpec,
    action_spec: ActionSpec,
}

impl Procgen {
    /// A multi-task procgen env; every task is validated now.
    pub fn new(lib: Arc<ProcgenLib>, tasks: Vec<ProcgenOptions>) -> Result<Self, EnvError> {
        if tasks.is_empty() {
            return Err(EnvError::invalid(
                "tasks",
                "[]",
                "a procgen env needs at least one task",
            ));
        }
        for t in &tasks {
            t.validate()?;
            if t.num_actions as usize != NUM_ACTIONS {
                return Err(EnvError::invalid(
                    "num_actions",
                    t.num_actions,
                    "the single-game Env exposes Discrete(15)",
                ));
            }
        }
        let mut env = Procgen {
            lib,
            tasks,
            task: 0,
            seed: None,
            vec: None,
            obs_spec: ObsSpec {
                shape: vec![OBS_SIDE, OBS_SIDE, 3],
                low: 0.0,
                high: 255.0,
            },
            action_spec: ActionSpec::Discrete(NUM_ACTIONS),
        };
        // Made now so that a missing assets folder or a broken library is reported here.
        env.vec = Some(env.make_instance()?);
        Ok(env)
    }

    /// The registry's `procgen:<game>`: the paper's train task of `game`, from the located library.
    pub fn from_name(game: &str) -> Result<Self, EnvError> {
        let options = ProcgenOptions::train(game);
        options.validate()?;
        Procgen::new(ProcgenLib::locate()?, vec![options])
    }

    fn make_instance(&self) -> Result<ProcgenVec, EnvError> {
        let mut options = self.tasks[self.task].clone();
        if let Some(seed) = self.seed {
            options.rand_seed = Some(seed);
        }
        ProcgenVec::new(&self.lib, &options, 1)
    }

    /// The current instance, remade after `seed`.
    fn instance(&mut self) -> &mut ProcgenVec {
        if self.vec.is_none() {
            // The same library and options already made an instance in `new`/`set_task`, so
            // only the OS can fail here, and the `Env` trait has no error path for `reset`.
            let vec = self
                .make_instance()
                .unwrap_or_else(|e| panic!("cannot remake procgen env after seed(): {e}"));
            self.vec = Some(vec);
        }
        self.vec.as_mut().expect("made above")
    }

    /// The current libenv instance (`None` only between `seed` and the next `reset`).
    pub fn vec(&self) -> Option<&ProcgenVec> {
        self.vec.as_ref()
    }

    fn write_obs(vec: &ProcgenVec, obs: &mut [f32]) {
        assert_eq!(
            obs.len(),
            OBS_BYTES,
            "procgen observations are 64*64*3 floats"
        );
        for (o, &b) in obs.iter_mut().zip(vec.frame(0)) {
            *o = f32::from(b);
        }
    }
}

impl Env for Procgen {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn num_tasks(&self) -> usize {
        self.tasks.len()
    }

    fn task_name(&self, task: usize) -> String {
        let t = &self.tasks[task];
        format!(
            "{} ({} levels from {}, {})",
            t.env_name, t.num_levels, t.start_level, t.distribution_mode
        )
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        if task >= self.tasks.len() {
            return Err(EnvError::TaskOutOfRange {
                env: "procgen".into(),
                task,
                num_tasks: self.tasks.len(),
            });
        }
        if task != self.task || self.vec.is_none() {
            let previous = std::mem::replace(&mut self.task, task);
            match self.make_instance() {
                Ok(vec) => self.vec = Some(vec),
                Err(e) => {
                    self.task = previous;
                    return Err(e);
                }
            }
        }
        Ok(())
    }

    fn task(&self) -> usize {
        self.task
    }

    /// The seed becomes libenv's `rand_seed` (reduced to 31 bits) for the next instance.
    fn seed(&mut self, seed: u64) {
        self.seed = Some((seed & 0x7fff_ffff) as i32);
        self.vec = None;
    }

    fn reset(&mut self, obs: &mut [f32]) {
        let vec = self.instance();
        Self::write_obs(vec, obs);
    }

    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        let Action::Discrete(a) = action else {
            panic!("procgen takes discrete actions, got {action:?}");
        };
        assert!(
            a < NUM_ACTIONS,
            "procgen action {a} out of range 0..{NUM_ACTIONS}"
        );
        let vec = self.instance();
        vec.act(&[a as i32])
            .expect("a single in-range action is always accepted");
        Self::write_obs(vec, obs);
        let o = vec.observe();
        Step {
            reward: o.reward[0],
            done: o.first[0] != 0,
            // libenv does not say whether the game's own time limit ended the episode.
            truncated: false,
            success: false,
        }
    }

    fn render_ascii(&self) -> String {
        let t = &self.tasks[self.task];
        let Some(vec) = &self.vec else {
            return format!("procgen {} (reseeded, not reset yet)\n", t.env_name);
        };
        let info = vec.level_info(0);
        let mut out = format!(
            "procgen {} level {} (rand_seed {}), step {}\n",
            t.env_name,
            info.level_seed,
            vec.rand_seed(),
            vec.running_episodes()[0].episode_len
        );
        out.push_str(&ascii_art(vec.frame(0)));
        out
    }

    fn render_rgb(&self) -> Image {
        match &self.vec {
            Some(vec) => Image {
                width: OBS_SIDE,
                height: OBS_SIDE,
                rgb: vec.frame(0).to_vec(),
            },
            None => Image::new(OBS_SIDE, OBS_SIDE),
        }
    }
}

/// A 64×32 luminance picture of a 64×64 RGB frame (two rows per character line).
fn ascii_art(frame: &[u8]) -> String {
    const RAMP: &[u8] = b" .:-=+*#%@";
    let luma = |y: usize, x: usize| {
        let p = &frame[(y * OBS_SIDE + x) * 3..][..3];
        0.299 * f32::from(p[0]) + 0.587 * f32::from(p[1]) + 0.114 * f32::from(p[2])
    };
    let mut out = String::with_capacity(OBS_SIDE / 2 * (OBS_SIDE + 1));
    for y in (0..OBS_SIDE).step_by(2) {
        for x in 0..OBS_SIDE {
            let l = (luma(y, x) + luma(y + 1, x)) / 2.0;
            let i = ((l / 256.0) * RAMP.len() as f32) as usize;
            out.push(RAMP[i.min(RAMP.len() - 1)] as char);
        }
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests;
