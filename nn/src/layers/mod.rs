//! Layers with hand-written backward passes. None owns its weight: the caller passes the
//! effective weight `W ⊙ M` (masked form) or its own weight and bias (plain form).

pub mod activation;
pub mod conv;
pub mod flatten;
pub mod linear;
pub mod space_to_depth;

pub use activation::{relu_backward, relu_inplace, tanh_backward, tanh_inplace};
pub use conv::Conv2d;
pub use flatten::{flatten_nchw, unflatten_nchw};
pub use linear::Linear;
pub use space_to_depth::SpaceToDepthConv;
