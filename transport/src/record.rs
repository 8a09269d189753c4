//! What a learner records about its run besides eval points — the training curve and the
//! task boundaries — and the [`RunRecorder`] it records them through (the results store
//! implements it; a test may keep them in memory).

use std::collections::BTreeMap;

use serde::Serialize;

/// Why a record could not be written (the recorder's own error, as text and source).
pub type RecordError = Box<dyn std::error::Error + Send + Sync>;

/// Where a learner writes its training curve and task boundaries.
pub trait RunRecorder: Send {
    fn train_points(&mut self, points: &[TrainPoint]) -> Result<(), RecordError>;
    fn task_boundary(&mut self, boundary: &TaskBoundary) -> Result<(), RecordError>;
    /// Adds `seconds` to each phase's running total for the run (a resumed run adds on).
    fn phase_seconds(&mut self, run_id: &str, seconds: &[(Phase, f64)]) -> Result<(), RecordError>;
}

/// Where a run's wall time goes. The learner's phases partition its own clock; `Eval` is
/// the evaluator's busy time, which runs beside the learner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Waiting for the actors' rollouts (PPO) or unrolls (IMPALA).
    Rollout,
    /// The method's batch, the gradient steps and the task-end work (EWC's Fisher pass).
    Update,
    /// Waiting at a task end for the evaluator to store the task's eval points.
    EvalWait,
    /// Everything else on the learner: publishing, snapshots, records, checkpoints.
    Bookkeeping,
    /// The evaluator evaluating eval points.
    Eval,
}

impl Phase {
    pub const ALL: [Phase; 5] = [
        Phase::Rollout,
        Phase::Update,
        Phase::EvalWait,
        Phase::Bookkeeping,
        Phase::Eval,
    ];

    /// The on-disk spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::Rollout => "rollout",
            Phase::Update => "update",
            Phase::EvalWait => "eval_wait",
            Phase::Bookkeeping => "bookkeeping",
            Phase::Eval => "eval",
        }
    }

    /// Parses the on-disk spelling.
    pub fn parse(text: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.as_str() == text)
    }
}

/// A point of the training curve (diagnostics, not a metric input).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TrainPoint {
    pub run_id: String,
    pub global_step: u64,
    /// The task being trained.
    pub task_k: u32,
    /// Mean return of the training episodes that ended since the previous point; `None` when
    /// none ended.
    pub episode_return_mean: Option<f64>,
    /// Number of training episodes that ended since the previous point.
    pub episodes: u64,
    /// Environment steps per second over the interval.
    pub fps: f64,
    /// Loss diagnostics keyed by metric name (PPO: `policy`, `value`, `entropy`, `approx_kl`,
    /// ...; IMPALA: `policy`, `baseline`, `mean_rho`, `policy_lag`, ...); stored as a
    /// JSON object in one column so new keys need no migration.
    pub losses: BTreeMap<String, f64>,
}

/// Whether a boundary opens or closes a task visit.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BoundaryKind {
    Start,
    End,
}

impl BoundaryKind {
    /// The on-disk spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            BoundaryKind::Start => "start",
            BoundaryKind::End => "end",
        }
    }

    /// Parses the on-disk spelling.
    pub fn parse(text: &str) -> Option<BoundaryKind> {
        [BoundaryKind::Start, BoundaryKind::End]
            .into_iter()
            .find(|k| k.as_str() == text)
    }
}

/// The start or end of one task visit, at a global step.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TaskBoundary {
    pub run_id: String,
    pub task_k: u32,
    pub cycle: u32,
    pub kind: BoundaryKind,
    pub global_step: u64,
}
