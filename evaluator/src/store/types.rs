//! The store's domain rows: plain structs that serialise to JSON for the CLI.
//!
//! Counters (`global_step`, `policy_version`, `eval_index`, ...) are `u64` here and SQLite
//! `INTEGER` (i64) on disk; a write rejects a value above `i64::MAX` instead of wrapping it.

use serde::Serialize;

pub use transport::record::{BoundaryKind, Phase, TaskBoundary, TrainPoint};

/// What a run is, written once by `create_run` (SPEC §8.2: the benchmark is part of every eval
/// point's key and reaches it through the run).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunInfo {
    /// Unique id of the run within the store (the CLI uses the run directory's name).
    pub run_id: String,
    /// Benchmark / curriculum name, e.g. `CT8`, `MG10`, `procgen`.
    pub benchmark: String,
    /// Method name, e.g. `mask_lc`, `ppo`, `ewc`.
    pub method: String,
    /// The run seed every RNG is derived from.
    pub seed: u64,
    /// The full resolved config, as TOML text.
    pub config_toml: String,
    /// Start time as the caller formats it (RFC 3339 UTC by convention); the store keeps no clock
    /// of its own for this field, so tests stay deterministic.
    pub started_at: String,
    /// `maskrl` version (and commit, if the caller has it) that produced the run.
    pub maskrl_version: String,
}

/// Where a run stands. A crashed run stays `Running`: the store cannot tell it from a live one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    Running,
    Completed,
    Failed,
}

impl RunStatus {
    /// The on-disk spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            RunStatus::Running => "running",
            RunStatus::Completed => "completed",
            RunStatus::Failed => "failed",
        }
    }

    /// Parses the on-disk spelling.
    pub(crate) fn parse(text: &str) -> Option<RunStatus> {
        [RunStatus::Running, RunStatus::Completed, RunStatus::Failed]
            .into_iter()
            .find(|s| s.as_str() == text)
    }
}

/// A run as read back: its metadata plus its status.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StoredRun {
    #[serde(flatten)]
    pub info: RunInfo,
    pub status: RunStatus,
    /// Set by `finish_run` with a non-`Running` status (SQLite's clock, RFC 3339 UTC).
    pub finished_at: Option<String>,
}

/// One continual-evaluation point (SPEC §8.1-8.2): all tasks evaluated on one pinned snapshot.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalPoint {
    pub run_id: String,
    /// 0-based position of the point in the run's evaluation sequence.
    pub eval_index: u64,
    /// Environment steps trained so far (x axis of the CORA metrics, SPEC §8.6).
    pub global_step: u64,
    /// PPO: the global iteration counter i (SPEC §8.1); IMPALA: the learner step.
    pub learner_step: u64,
    /// The task being trained when the snapshot was taken.
    pub train_task_k: u32,
    /// Curriculum cycle of that task visit (0 for the PPO curricula).
    pub cycle: u32,
    /// Version of the pinned snapshot the point was evaluated on; never absent.
    pub policy_version: u64,
    /// Wall-clock seconds since the run started. Measurement metadata: a replayed identical
    /// point may carry another wall time and still counts as identical.
    pub wall_time_s: f64,
}

/// One task's result at one eval point: the raw per-episode values and their mean.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalRecord {
    pub eval_index: u64,
    pub task_k: u32,
    /// Raw per-episode values (returns; successes 0/1 for CW), in episode order.
    pub episode_returns: Vec<f64>,
    /// The logged value p_k(e) of SPEC §8.3: the arithmetic mean of `episode_returns`.
    pub mean: f64,
}

impl EvalRecord {
    /// Builds a record whose `mean` is the arithmetic mean of `episode_returns` (summed in
    /// episode order); an empty list gives a NaN mean, which the store rejects on insert.
    pub fn new(eval_index: u64, task_k: u32, episode_returns: Vec<f64>) -> Self {
        let mean = mean_of(&episode_returns);
        EvalRecord {
            eval_index,
            task_k,
            episode_returns,
            mean,
        }
    }
}

/// One task of an eval point evaluated with its identity hidden (task inference,
/// [`crate::inference`]), beside its [`EvalRecord`] (the oracle's).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct InferenceRecord {
    pub task_k: u32,
    /// The tasks it was inferred among (those seen by this point).
    pub candidates: u32,
    /// The mean episode value with the task hidden.
    pub inferred_mean: f64,
    /// The fraction of episodes that acted with the task's own mask.
    pub accuracy: f64,
    /// The mean step at which the choice settled.
    pub decided_at: f64,
}

/// One eval point's task-inference records, each beside the oracle's mean for its task.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct InferencePoint {
    pub eval_index: u64,
    pub global_step: u64,
    /// `(record, oracle mean of its task at this point)`, by task.
    pub tasks: Vec<(InferenceRecord, f64)>,
}

impl InferencePoint {
    /// The mean over the point's tasks of the oracle's return.
    pub fn oracle_mean(&self) -> f64 {
        self.mean_by(|(_, oracle)| *oracle)
    }

    /// The mean over the point's tasks of the inferred return.
    pub fn inferred_mean(&self) -> f64 {
        self.mean_by(|(r, _)| r.inferred_mean)
    }

    /// The mean over the point's tasks of the inference accuracy.
    pub fn accuracy(&self) -> f64 {
        self.mean_by(|(r, _)| r.accuracy)
    }

    fn mean_by(&self, value: impl Fn(&(InferenceRecord, f64)) -> f64) -> f64 {
        mean_of(&self.tasks.iter().map(value).collect::<Vec<_>>())
    }
}

/// The arithmetic mean, summed in order; NaN for an empty slice.
pub(crate) fn mean_of(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// Whether an idempotent write added a row or found the identical row already there (the
/// replay of a write after a crash-resume).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Inserted {
    New,
    AlreadyPresent,
}

/// Rows removed by `truncate_after`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Truncated {
    pub eval_points: usize,
    pub train_points: usize,
    pub task_boundaries: usize,
}

/// The eval means of a run as a dense matrix, the shape the metrics want (TPOT, SPEC §8.3:
/// `TPOT = Σ_e Σ_k means[e][k]`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalMatrix {
    /// `eval_index` of each row, ascending.
    pub eval_indices: Vec<u64>,
    /// `global_step` of each row.
    pub global_steps: Vec<u64>,
    /// `[point][task]`: the mean of task k at that point; every row has `n_tasks` entries.
    pub means: Vec<Vec<f64>>,
}

impl EvalMatrix {
    /// Number of tasks (columns); 0 for a run without eval points.
    pub fn n_tasks(&self) -> usize {
        self.means.first().map_or(0, Vec::len)
    }
}
