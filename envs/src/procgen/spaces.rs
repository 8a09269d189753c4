//! The libenv tensor types (spaces), as plain Rust values.

use std::fmt;

/// Element type of a tensor (`enum libenv_dtype`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    Uint8,
    Int32,
    Float32,
}

impl Dtype {
    /// The numpy-style name used by the vector files (`uint8`, `int32`, `float32`).
    pub fn as_str(self) -> &'static str {
        match self {
            Dtype::Uint8 => "uint8",
            Dtype::Int32 => "int32",
            Dtype::Float32 => "float32",
        }
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Whether a tensor's values are real or discrete (`enum libenv_scalar_type`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ScalarType {
    Real,
    Discrete,
}

/// A bound of a tensor's values, typed by its [`Dtype`] (`union libenv_value`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    Uint8(u8),
    Int32(i32),
    Float32(f32),
}

/// One key of a space (`struct libenv_tensortype`).
#[derive(Clone, Debug, PartialEq)]
pub struct TensorType {
    pub name: String,
    pub scalar_type: ScalarType,
    pub dtype: Dtype,
    /// Dimensions, outermost first; empty for a scalar.
    pub shape: Vec<usize>,
    pub low: Value,
    pub high: Value,
}

impl TensorType {
    /// `[name, shape, dtype]`, the form the vector files list a key in.
    pub fn signature(&self) -> (String, Vec<usize>, &'static str) {
        (self.name.clone(), self.shape.clone(), self.dtype.as_str())
    }
}

/// The three spaces of a libenv instance, keys in tensortype order.
#[derive(Clone, Debug, PartialEq)]
pub struct Spaces {
    pub observation: Vec<TensorType>,
    pub action: Vec<TensorType>,
    pub info: Vec<TensorType>,
}
