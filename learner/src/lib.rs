//! The maskrl learner: its algorithms (arrays in, arrays out, no IO) and the lifelong
//! engine that runs them over a curriculum.
//!
//! - [`vtrace`]: V-trace targets for IMPALA (SPEC §4.4): [`vtrace::from_logits`]
//!   and [`vtrace::from_importance_weights`], exactly as torchbeast.
//! - [`gae`]: PPO n-step returns and GAE advantages (SPEC §3.2):
//!   [`gae::returns_and_advantages`] and [`gae::normalize_advantages`], exactly
//!   as mask-lrl.
//!
//! - [`impala`]: one IMPALA learner step over an unroll: V-trace, summed losses, clip 40
//!   (SPEC §4), and the per-task linear LR schedule.
//! - [`ppo`]: one PPO iteration's update over an unroll (SPEC §3.2–3.3).
//! - [`checkpoint`]: a trainer's learning state as an atomically written directory (the
//!   one module here that does file IO).
//! - [`method`]: what a lifelong method does at the moments the loops give it (task start,
//!   each batch, each gradient step, task end, checkpoint).
//! - [`lifelong`]: the engine — the curriculum's loops (PPO lock-step, IMPALA asynchronous),
//!   eval points and checkpoints — talking to actors and the evaluator through the links.
//! - [`trainer`]: the trained networks behind [`trainer::TrainablePolicy`] (mask-form MLP
//!   with its mask bank, plain MLP baseline) and the run's optimiser.
//!
//! All arrays are time-major (`[T, B]`, `x[t][b]`). The functions are generic
//! over `f32` (the learner's tensors) and `f64` (the reference precision).
//! Bad shapes, action indices or parameters give an [`Error`] naming the field.
//!
//! ```
//! use learner::vtrace::{VtraceClip, from_importance_weights};
//! use ndarray::array;
//!
//! // On-policy (log ρ = 0): v_s is the n-step return bootstrapped from V(x_T).
//! let log_rhos = array![[0.0f32], [0.0]];
//! let discounts = array![[0.5f32], [0.5]];
//! let rewards = array![[1.0f32], [2.0]];
//! let values = array![[0.0f32], [0.0]];
//! let bootstrap_value = array![10.0f32];
//! let out = from_importance_weights(
//!     log_rhos.view(), discounts.view(), rewards.view(), values.view(),
//!     bootstrap_value.view(), VtraceClip::torchbeast(),
//! )?;
//! // v_1 = 2 + 0.5·10 = 7, v_0 = 1 + 0.5·7 = 4.5
//! assert_eq!(out.vs, array![[4.5], [7.0]]);
//! # Ok::<(), learner::Error>(())
//! ```

mod bytes;
pub mod checkpoint;
pub mod clear;
pub mod config;
pub mod ewc;
pub mod gae;
pub mod impala;
pub mod lifelong;
pub mod losses;
pub mod method;
pub mod online_ewc;
pub mod pnc;
pub mod ppo;
pub mod replay;
pub mod trainer;
pub mod vtrace;

mod error;

pub use error::{Error, ErrorKind};
