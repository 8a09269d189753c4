//! Policy heads: distributions over actions built from network outputs, with gradients with
//! respect to those outputs.

pub mod categorical;
pub mod gaussian;

pub use categorical::{Categorical, log_softmax, log_softmax_backward};
pub use gaussian::{DiagGaussian, LOG_STD_MAX, LOG_STD_MIN};
