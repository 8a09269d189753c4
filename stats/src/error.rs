//! The stats error type: which input broke which rule, with the value.

/// An input the statistics cannot be computed from; [`Error::kind`] says why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}")]
pub struct Error {
    kind: ErrorKind,
}

/// Why an input was rejected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ErrorKind {
    /// A sample or curve is shorter than the statistic needs.
    #[error("{field} has {n} value(s), needs at least {min}")]
    TooFewValues {
        /// The argument, as named in the function signature.
        field: &'static str,
        /// How many values it has.
        n: usize,
        /// The least number the statistic is defined for.
        min: usize,
    },
    /// A value is NaN or infinite.
    #[error("{field}[{index}] = {value} is not finite")]
    NonFinite {
        /// The argument holding the value.
        field: &'static str,
        /// The value's position (row-major for matrices).
        index: usize,
        /// The value itself.
        value: f64,
    },
    /// A parameter breaks its rule.
    #[error("{field} = {value} is invalid: {rule}")]
    Parameter {
        /// The parameter's name.
        field: &'static str,
        /// The value passed (as f64 for display).
        value: f64,
        /// The rule it breaks.
        rule: &'static str,
    },
    /// A curve's steps go backwards, so "first reaches" has no meaning.
    #[error("{field} is not sorted by step: step {step} at index {index} follows step {previous}")]
    Unsorted {
        /// The curve argument.
        field: &'static str,
        /// Position of the first out-of-order point.
        index: usize,
        /// Its step.
        step: u64,
        /// The step of the point before it.
        previous: u64,
    },
    /// One of several equal-length inputs has another length.
    #[error("{field}[{index}] has {len} value(s), expected {expected} like {field}[0]")]
    LengthMismatch {
        /// The argument holding the inputs.
        field: &'static str,
        /// Position of the first input of the wrong length.
        index: usize,
        /// Its length.
        len: usize,
        /// The length of the first input.
        expected: usize,
    },
    /// A line of a log the statistics read does not have the form the log's writer gives it.
    #[error("{log} line {line}: {rule}: {text:?}")]
    MalformedLog {
        /// Which log (the writer's file name).
        log: &'static str,
        /// 1-based line number.
        line: usize,
        /// What the line should have held.
        rule: &'static str,
        /// The line (cut to 120 characters).
        text: String,
    },
    /// Forward transfer divides by 1 − AUC_ref, which is 0 here.
    #[error("forward transfer is undefined: the reference AUC is {auc_ref}, so 1 − AUC_ref = 0")]
    ReferenceAucIsOne {
        /// The reference (single-task expert) AUC.
        auc_ref: f64,
    },
}

impl Error {
    /// Which rule the input broke.
    pub fn kind(&self) -> &ErrorKind {
        &self.kind
    }
}

impl From<ErrorKind> for Error {
    fn from(kind: ErrorKind) -> Self {
        Self { kind }
    }
}

/// Rejects a NaN or infinite entry, naming the first one.
pub(crate) fn check_finite<'a>(
    field: &'static str,
    values: impl IntoIterator<Item = &'a f64>,
) -> Result<(), Error> {
    match values.into_iter().enumerate().find(|(_, v)| !v.is_finite()) {
        None => Ok(()),
        Some((index, &value)) => Err(ErrorKind::NonFinite {
            field,
            index,
            value,
        }
        .into()),
    }
}

/// Rejects a sample with fewer than `min` values.
pub(crate) fn check_len(field: &'static str, n: usize, min: usize) -> Result<(), Error> {
    if n >= min {
        return Ok(());
    }
    Err(ErrorKind::TooFewValues { field, n, min }.into())
}
