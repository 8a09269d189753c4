//! Environments for maskrl.
//!
//! Every environment implements [`Env`]: a single, seeded, task-switchable
//! environment that writes observations into caller-owned buffers (so the
//! hot loop allocates nothing). [`VecEnv`] steps N of them with gym3-style
//! auto-reset, and [`registry`] builds them by name.
//!
//! The ports are exact: CT-graph ([`ctgraph`]) reproduces `soltoggio/CT-graph@dev`
//! including its numpy MT19937 draws, Minigrid crossing ([`minigrid`]) reproduces
//! `gym_minigrid==1.0.2` layouts for any seed through a numpy-compatible PCG64. ProcGen
//! ([`procgen`]) runs procgen's own C library; Continual World ([`metaworld`]) runs the real
//! Meta-World in Python worker processes.
//! [`vectors`] replays the golden files produced with the Python originals.

pub mod ctgraph;
pub mod curriculum;
pub mod metaworld;
pub mod minigrid;
pub mod procgen;
pub mod registry;
pub mod render;
mod seed;
mod spec;
mod vec_env;
pub mod vectors;

pub use seed::derive_seed;

/// The cache the set-up scripts fill (`scripts/fetch-procgen.sh`, `scripts/setup-metaworld.sh`):
/// `$MASKRL_CACHE`, else `$HOME/.cache/maskrl`; `None` without either.
pub fn cache_root() -> Option<std::path::PathBuf> {
    match std::env::var_os("MASKRL_CACHE") {
        Some(dir) => Some(dir.into()),
        None => Some(std::path::PathBuf::from(std::env::var_os("HOME")?).join(".cache/maskrl")),
    }
}
pub use spec::{Action, ActionSpec, EnvError, ObsSpec, Step};
pub use vec_env::{VecEnv, VecStep};

/// One environment instance.
///
/// The contract mirrors the original gym envs the paper used: `reset` starts an
/// episode of the current task, `step` advances it, and after `done` the caller
/// must `reset` (the [`VecEnv`] does this automatically). `set_task` takes effect
/// at the next `reset`.
pub trait Env: Send {
    /// Shape and meaning of the observation written by `reset` / `step`.
    fn obs_spec(&self) -> &ObsSpec;

    /// The action space.
    fn action_spec(&self) -> &ActionSpec;

    /// Number of tasks this environment can be switched between.
    fn num_tasks(&self) -> usize;

    /// Human-readable name of task `task` (for logs and renders).
    fn task_name(&self, task: usize) -> String {
        format!("task{task}")
    }

    /// Selects the task used from the next `reset` on.
    fn set_task(&mut self, task: usize) -> Result<(), EnvError>;

    /// The task that the next (or current) episode uses.
    fn task(&self) -> usize;

    /// Reseeds the environment's random streams, exactly as the original's `seed(seed)`.
    fn seed(&mut self, seed: u64);

    /// Starts an episode and writes its first observation into `obs`
    /// (`obs.len() == self.obs_spec().len()`).
    fn reset(&mut self, obs: &mut [f32]);

    /// Applies `action` and writes the next observation into `obs`.
    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step;

    /// Starts a step that [`Env::end_step`] finishes, for environments stepped by another
    /// process: [`VecEnv`] begins every environment's step before it waits for any, so their
    /// processes step at once. `false` (the default): this environment steps only in
    /// [`Env::step`], and nothing was started.
    fn begin_step(&mut self, _action: Action<'_>) -> bool {
        false
    }

    /// Finishes the step [`Env::begin_step`] started, as [`Env::step`] would have.
    fn end_step(&mut self, _obs: &mut [f32]) -> Step {
        unreachable!("end_step without a step begun by begin_step")
    }

    /// The action an optimal policy takes now, where the environment knows one
    /// (CT-graph: the high-reward path; Minigrid: a shortest path). Used for
    /// scripted rollouts and as a sanity baseline in benchmarks.
    fn expert_action(&self) -> Option<usize> {
        None
    }

    /// How many leading observation features the original normalises with running
    /// statistics, its rewards scaled alike (CW10's 39, SPEC §3.6); `None` (the default): the
    /// observation comes scaled already and rewards pass unchanged.
    fn running_stats_features(&self) -> Option<usize> {
        None
    }

    /// An ASCII picture of the current state, for `maskrl envs show`.
    fn render_ascii(&self) -> String;

    /// An RGB picture of the current state (`height`, `width`, row-major RGB bytes),
    /// for `maskrl envs show --png`.
    fn render_rgb(&self) -> render::Image;
}
