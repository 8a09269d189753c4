//! The crate's error type: an [`Error`] carrying a non-exhaustive [`ErrorKind`].

/// An error from an `nn` operation; see [`ErrorKind`] for the cases.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{kind}")]
pub struct Error {
    kind: ErrorKind,
}

/// What went wrong.
#[non_exhaustive]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ErrorKind {
    /// An array's shape does not fit the operation.
    #[error("{name} has shape {actual:?}, expected {expected:?}")]
    Shape {
        /// Which argument or tensor.
        name: String,
        /// The shape that was passed.
        actual: Vec<usize>,
        /// The shape the operation needs.
        expected: Vec<usize>,
    },
    /// A list of tensors has the wrong length.
    #[error("{name} holds {actual} tensors, expected {expected}")]
    Count {
        /// Which list.
        name: String,
        /// Its length.
        actual: usize,
        /// The length the operation needs.
        expected: usize,
    },
    /// A scalar argument breaks its rule.
    #[error("{name} = {value} is invalid: {rule}")]
    Value {
        /// Which argument.
        name: String,
        /// The value, printed.
        value: String,
        /// The rule it breaks.
        rule: String,
    },
}

impl Error {
    /// What went wrong.
    pub fn kind(&self) -> &ErrorKind {
        &self.kind
    }

    /// A shape mismatch on `name`.
    pub fn shape(name: impl Into<String>, actual: &[usize], expected: &[usize]) -> Self {
        ErrorKind::Shape {
            name: name.into(),
            actual: actual.to_vec(),
            expected: expected.to_vec(),
        }
        .into()
    }

    /// A wrong number of tensors in `name`.
    pub fn count(name: impl Into<String>, actual: usize, expected: usize) -> Self {
        ErrorKind::Count {
            name: name.into(),
            actual,
            expected,
        }
        .into()
    }

    /// A scalar `name = value` that breaks `rule`.
    pub fn value(
        name: impl Into<String>,
        value: impl std::fmt::Display,
        rule: impl Into<String>,
    ) -> Self {
        ErrorKind::Value {
            name: name.into(),
            value: value.to_string(),
            rule: rule.into(),
        }
        .into()
    }
}

impl From<ErrorKind> for Error {
    fn from(kind: ErrorKind) -> Self {
        Self { kind }
    }
}

/// `Result` with this crate's [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Checks that `actual` equals `expected`, naming the tensor in the error.
pub(crate) fn check_shape(name: &str, actual: &[usize], expected: &[usize]) -> Result<()> {
    if actual == expected {
        Ok(())
    } else {
        Err(Error::shape(name, actual, expected))
    }
}
