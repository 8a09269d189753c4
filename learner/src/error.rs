//! The learner's error type: what was wrong with the input, naming the field and the value.

/// An input rejected by a learner algorithm; [`Error::kind`] says which rule it broke.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}")]
pub struct Error {
    kind: ErrorKind,
}

/// Why an input was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ErrorKind {
    /// An array's shape disagrees with the unroll's `[T, B]` (or is empty).
    #[error("{field} has shape {actual:?}, expected {expected}")]
    Shape {
        /// The argument, as named in the function signature.
        field: &'static str,
        /// The shape that was passed.
        actual: Vec<usize>,
        /// The expected shape, with where its sizes come from.
        expected: String,
    },
    /// An action index lies outside `0..n_actions`.
    #[error("actions[{t}][{b}] = {action} is out of range 0..{n_actions}")]
    ActionOutOfRange {
        /// Time step of the offending entry.
        t: usize,
        /// Batch column of the offending entry.
        b: usize,
        /// The action index found.
        action: usize,
        /// A, the number of logits per step.
        n_actions: usize,
    },
    /// A scalar parameter breaks its rule.
    #[error("{field} = {value} is invalid: {rule}")]
    Parameter {
        /// The parameter's name.
        field: &'static str,
        /// The value passed (as f64 for display).
        value: f64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// The network or mask bank rejected an operation (shapes, task order).
    #[error("network: {0}")]
    Network(String),
}

impl Error {
    /// Which rule the input broke.
    pub fn kind(&self) -> &ErrorKind {
        &self.kind
    }
}

impl From<nn::Error> for Error {
    fn from(e: nn::Error) -> Self {
        ErrorKind::Network(e.to_string()).into()
    }
}

impl From<ErrorKind> for Error {
    fn from(kind: ErrorKind) -> Self {
        Self { kind }
    }
}

/// Checks that `actual` equals `expected`, else a [`ErrorKind::Shape`] error.
pub(crate) fn check_shape(
    field: &'static str,
    actual: &[usize],
    expected: &[usize],
    origin: &str,
) -> Result<(), Error> {
    if actual == expected {
        return Ok(());
    }
    Err(ErrorKind::Shape {
        field,
        actual: actual.to_vec(),
        expected: format!("{expected:?} ({origin})"),
    }
    .into())
}

/// Rejects an empty unroll: with T = 0 or B = 0 there is nothing to compute,
/// and the caller has a bug upstream.
pub(crate) fn check_non_empty(field: &'static str, shape: &[usize]) -> Result<(), Error> {
    if shape.iter().all(|&n| n > 0) {
        return Ok(());
    }
    Err(ErrorKind::Shape {
        field,
        actual: shape.to_vec(),
        expected: "every dimension >= 1".to_string(),
    }
    .into())
}
