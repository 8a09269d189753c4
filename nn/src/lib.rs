//! Masked networks on ndarray (f32), with hand-written backward passes.
//!
//! Layers never own the backbone: a masked layer is computed with an *effective
//! weight* `W ⊙ m` that the [`maskbank`] provides, and its backward pass returns
//! the gradient with respect to that effective weight, which the mask bank maps
//! back to scores (straight-through) and β coefficients.

pub mod backbone;
pub mod bitpack;
pub mod maskbank;
pub mod snapshot;
