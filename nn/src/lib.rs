//! Masked networks on ndarray (f32), with hand-written backward passes.
//!
//! Layers never own the backbone: a masked layer is computed with an *effective
//! weight* `W ⊙ m` that the [`maskbank`] provides, and its backward pass returns
//! the gradient with respect to that effective weight, which the mask bank maps
//! back to scores (straight-through) and β coefficients.
//!
//! Numeric core:
//! - [`matmul`]: `C ← αC + βAB` over ndarray views via the `gemm` crate, with [`Threads`];
//!   products with a batch of at most 16 rows by its own AVX2/FMA kernels.
//! - [`layers`]: [`layers::Linear`], [`layers::Conv2d`] (im2col + GEMM), ReLU, Tanh, flatten.
//!
//! Masks:
//! - [`backbone`]: the frozen signed Kaiming constant weights and the seeded streams.
//! - [`maskbank`]: [`maskbank::MaskBank`], scores per task, β (LC/BLC), consolidation.
//! - [`snapshot`]: save/load a bank as safetensors; [`bitpack`]: 1-bit mask export.
//!
//! Training: [`optim`] (RMSprop, Adam with PyTorch semantics, global grad-norm clipping) and
//! [`policy`] (a mask bank and a mask-form architecture as one trainable policy).
//!
//! Acting: [`infer`] ([`Policy`], and [`MlpSnapshot`], a pinned copy for actors and the evaluator).

pub mod arch;
pub mod backbone;
pub mod bitpack;
pub mod buffer;
pub mod error;
pub mod fpenv;
pub mod heads;
pub mod infer;
pub mod init;
pub mod layers;
pub mod maskbank;
pub mod matmul;
pub mod normalise;
pub mod optim;
pub mod policy;
pub mod snapshot;
pub mod team;
pub mod wire;

pub mod simd;

#[cfg(test)]
pub(crate) mod gradcheck;

pub use buffer::Buffer;
pub use error::{Error, ErrorKind, Result};
pub use infer::{ActionDist, MlpSnapshot, NetSnapshot, NormalisedPolicy, Policy, RowNet};
pub use matmul::{Threads, set_thread_budget};
pub use normalise::Normaliser;
