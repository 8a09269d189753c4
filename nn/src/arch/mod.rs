//! The networks of SPEC §2, each in mask form (effective weights supplied per masked layer, no
//! biases) or plain form (own weights and biases, optionally one set of heads per task).
//!
//! | network | benchmark | masked layers, in order |
//! |---|---|---|
//! | [`MlpActorCritic`] | CT-graph, MG10 (§2.1) | L1, L2, L3, actor head, critic head |
//! | [`GaussianActorCritic`] | CW10 (§2.2) | actor L1, actor L2, critic L1, critic L2, mean head, log-std head, value head |
//! | [`NatureCnn`] | ProcGen (§2.3) | conv1, conv2, conv3, fc, policy head, baseline head |
//!
//! Every network implements [`Network`] (shapes, parameters, gradients, head selection) and has
//! its own `forward(effective, inputs…)` and `backward(effective, d_outputs…)`. `effective` is
//! the list of `W ⊙ M` tensors in the order above (masked form; shapes from
//! [`Network::masked_shapes`], standard layout) or empty (plain form). `backward` returns the
//! gradients aligned with `effective` (masked form) or with [`Network::params`] (plain form).

mod cw;
mod dense;
mod mlp;
mod nature_cnn;
pub mod pnc;
mod store;

pub use cw::{CwConfig, GaussianActorCritic, GaussianValue};
pub use mlp::{MlpActorCritic, MlpConfig, PolicyValue};
pub use nature_cnn::{Activations, Lateral, NatureCnn, NatureCnnConfig, PreActivationGrads};
pub use pnc::{ProgressCompressNet, ProgressCompressSnapshot};
pub use store::Form;

use std::ops::Range;

use ndarray::{ArrayD, ArrayViewD};

use crate::error::Result;
use crate::matmul::Threads;

/// What every network exposes besides its forward and backward passes.
pub trait Network {
    /// Mask or plain form.
    fn form(&self) -> Form;
    /// Shapes of the effective weights `forward` expects, in order (empty in plain form).
    fn masked_shapes(&self) -> Vec<Vec<usize>>;
    /// Names of the masked layers, aligned with [`Network::masked_shapes`].
    fn masked_names(&self) -> Vec<String>;
    /// Shapes of the owned parameters (empty in mask form).
    fn param_shapes(&self) -> Vec<Vec<usize>>;
    /// Names of the owned parameters, e.g. `l1.weight`, `actor.3.bias` (task 3's actor head).
    fn param_names(&self) -> Vec<String>;
    /// The owned parameters (plain form), in [`Network::param_names`] order.
    fn params(&self) -> &[ArrayD<f32>];
    /// The owned parameters, mutable (for the optimiser and checkpoint loading).
    fn params_mut(&mut self) -> &mut [ArrayD<f32>];
    /// The gradients of the last `backward`: aligned with the effective weights (mask form)
    /// or the parameters (plain form).
    fn grads(&self) -> &[ArrayD<f32>];
    /// Mutable gradients (for clipping in place).
    fn grads_mut(&mut self) -> &mut [ArrayD<f32>];
    /// Both at once, for an optimiser step.
    fn params_and_grads_mut(&mut self) -> (&mut [ArrayD<f32>], &[ArrayD<f32>]);
    /// Both at once, the gradients mutable: for a penalty's gradient (EWC) at the parameters.
    fn params_with_grads_mut(&mut self) -> (&[ArrayD<f32>], &mut [ArrayD<f32>]);
    /// Head sets of the plain form (1 in mask form).
    fn n_heads(&self) -> usize;
    /// Selects the output heads of task `task_idx` (plain multi-head form; otherwise only 0).
    fn select_head(&mut self, task_idx: usize) -> Result<()>;
    /// The selected head.
    fn head(&self) -> usize;
    /// Indices into [`Network::params`] that the current head's backward fills: the body and
    /// the selected heads. Other heads get zero gradients.
    fn active_params(&self) -> Vec<usize>;
    /// Indices into [`Network::params`] of task `task_idx`'s heads.
    fn head_params(&self, task_idx: usize) -> Range<usize>;
    /// Threads for the products.
    fn set_threads(&mut self, threads: Threads);
    /// A team for the short products of small-batch training steps (`None`: this thread
    /// alone); the same bits either way. Architectures without such products ignore it.
    fn set_team(&mut self, team: Option<std::sync::Arc<crate::team::Team>>) {
        let _ = team;
    }
}

/// Floating-point operations of a network's matrix products for one batch, counted as
/// `2·m·n·k` per product (what GFLOP/s figures divide): the forward pass, and the backward
/// pass's weight gradients and input gradients (none for the first layer, whose input is the
/// data). The element-wise work (activations, masks, optimiser) is not counted.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ProductFlops {
    pub forward: f64,
    pub backward: f64,
}

impl ProductFlops {
    /// Forward and backward: one train step.
    pub fn train_step(self) -> f64 {
        self.forward + self.backward
    }

    /// Adds a layer whose forward is one `[rows, inner] × [inner, out]` product.
    fn add(&mut self, rows: usize, inner: usize, out: usize, first: bool) {
        let product = 2.0 * rows as f64 * inner as f64 * out as f64;
        self.forward += product;
        self.backward += if first { product } else { 2.0 * product };
    }
}

/// Views of owned tensors, for passing a stored list of effective weights to `forward`.
pub fn views(tensors: &[ArrayD<f32>]) -> Vec<ArrayViewD<'_, f32>> {
    tensors.iter().map(ArrayD::view).collect()
}

/// Implements [`Network`] for a struct with fields `store: store::ParamStore` and
/// `threads: Threads`; trailing tokens are further methods of the impl (overridden defaults).
macro_rules! impl_network {
    ($ty:ty $(, $($extra:tt)*)?) => {
        impl $crate::arch::Network for $ty {
            $($($extra)*)?
            fn form(&self) -> $crate::arch::Form {
                self.store.form()
            }
            fn masked_shapes(&self) -> Vec<Vec<usize>> {
                self.store.masked_shapes()
            }
            fn masked_names(&self) -> Vec<String> {
                self.store.masked_names()
            }
            fn param_shapes(&self) -> Vec<Vec<usize>> {
                self.store.param_shapes()
            }
            fn param_names(&self) -> Vec<String> {
                self.store.param_names()
            }
            fn params(&self) -> &[ndarray::ArrayD<f32>] {
                self.store.params()
            }
            fn params_mut(&mut self) -> &mut [ndarray::ArrayD<f32>] {
                self.store.params_mut()
            }
            fn grads(&self) -> &[ndarray::ArrayD<f32>] {
                self.store.grads()
            }
            fn grads_mut(&mut self) -> &mut [ndarray::ArrayD<f32>] {
                self.store.grads_mut()
            }
            fn params_and_grads_mut(
                &mut self,
            ) -> (&mut [ndarray::ArrayD<f32>], &[ndarray::ArrayD<f32>]) {
                self.store.params_and_grads_mut()
            }
            fn params_with_grads_mut(
                &mut self,
            ) -> (&[ndarray::ArrayD<f32>], &mut [ndarray::ArrayD<f32>]) {
                self.store.params_with_grads_mut()
            }
            fn n_heads(&self) -> usize {
                self.store.n_heads()
            }
            fn select_head(&mut self, task_idx: usize) -> $crate::error::Result<()> {
                self.store.select_head(task_idx)
            }
            fn head(&self) -> usize {
                self.store.head()
            }
            fn active_params(&self) -> Vec<usize> {
                self.store.active_params()
            }
            fn head_params(&self, task_idx: usize) -> std::ops::Range<usize> {
                self.store.head_params(task_idx)
            }
            fn set_threads(&mut self, threads: $crate::matmul::Threads) {
                self.threads = threads;
            }
        }
    };
}
pub(crate) use impl_network;
