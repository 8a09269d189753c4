use thiserror::Error;

/// Shape of an observation. Observations are always handed out as `f32`,
/// flattened in row-major order of `shape`.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsSpec {
    /// Dimensions, outermost first (e.g. `[7, 7, 3]` for a Minigrid view).
    pub shape: Vec<usize>,
    /// Inclusive lower bound of every element.
    pub low: f32,
    /// Inclusive upper bound of every element.
    pub high: f32,
}

impl ObsSpec {
    /// Number of `f32` elements in one observation.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The action space of an environment.
#[derive(Clone, Debug, PartialEq)]
pub enum ActionSpec {
    /// Actions `0..n`.
    Discrete(usize),
    /// A box `[low, high]^dim`.
    Continuous { dim: usize, low: f32, high: f32 },
}

/// One action handed to [`crate::Env::step`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action<'a> {
    Discrete(usize),
    Continuous(&'a [f32]),
}

/// What one `step` returns besides the observation.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Step {
    pub reward: f32,
    /// The episode ended (terminal state or time limit).
    pub done: bool,
    /// The episode ended only because of a time limit (the value should bootstrap).
    pub truncated: bool,
    /// The step met the task's success criterion (Meta-World's `info['success']`); always
    /// false for environments without one. An episode succeeds if any of its steps does.
    pub success: bool,
}

/// Errors raised by environments and their configuration.
#[derive(Debug, Error)]
pub enum EnvError {
    #[error("unknown environment `{name}`; known: {known}")]
    UnknownEnv { name: String, known: String },
    #[error("task index {task} out of range: `{env}` has {num_tasks} tasks (0..{num_tasks})")]
    TaskOutOfRange {
        env: String,
        task: usize,
        num_tasks: usize,
    },
    #[error("invalid config field `{field}` = {value}: {reason}")]
    InvalidConfig {
        field: String,
        value: String,
        reason: String,
    },
    #[error("cannot parse config {path}: {message}")]
    ConfigParse { path: String, message: String },
    #[error("I/O error on {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("test-vector file {path}: {message}")]
    Vector { path: String, message: String },
    #[error(transparent)]
    Worker(#[from] crate::metaworld::WorkerError),
}

impl EnvError {
    /// Shorthand for [`EnvError::InvalidConfig`].
    pub fn invalid(field: &str, value: impl std::fmt::Display, reason: impl Into<String>) -> Self {
        EnvError::InvalidConfig {
            field: field.to_owned(),
            value: value.to_string(),
            reason: reason.into(),
        }
    }
}
