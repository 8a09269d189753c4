//! Optimisers with PyTorch 1.12 semantics (SPEC §3.4, §4.6) and global grad-norm clipping.
//!
//! An optimiser keeps per-parameter state keyed by a caller-chosen id (an index into the
//! caller's parameter list) and steps only the [`ParamGrad`]s it is given. State is created on
//! a parameter's first step, as PyTorch creates it lazily on the first non-`None` gradient.
//! So the PyTorch 1.12 `zero_grad` behaviour (SPEC §3.5) is the caller's choice: pass a zero
//! gradient for every parameter that has ever had one (faithful), or pass only the parameters
//! that got a gradient this step (`set_to_none`).

mod adam;
mod clip;
mod rmsprop;

pub use adam::{Adam, AdamConfig, AdamState};
pub use clip::{clip_grad_norm, total_norm};
pub use rmsprop::{Rmsprop, RmspropConfig};

use ndarray::{ArrayViewD, ArrayViewMutD};

/// One parameter to update: its id in the optimiser state, the tensor and its gradient.
#[derive(Debug)]
pub struct ParamGrad<'a> {
    /// Stable index of this parameter (same id every step).
    pub id: usize,
    /// The parameter, updated in place.
    pub param: ArrayViewMutD<'a, f32>,
    /// Its gradient (same shape).
    pub grad: ArrayViewD<'a, f32>,
}

impl<'a> ParamGrad<'a> {
    /// Bundles a parameter with its gradient.
    pub fn new(id: usize, param: ArrayViewMutD<'a, f32>, grad: ArrayViewD<'a, f32>) -> Self {
        Self { id, param, grad }
    }
}

/// `ParamGrad`s for every parameter of a flat list (ids 0..n), e.g. a plain network's
/// `params_and_grads_mut()`.
pub fn all_params<'a>(
    params: &'a mut [ndarray::ArrayD<f32>],
    grads: &'a [ndarray::ArrayD<f32>],
) -> impl Iterator<Item = ParamGrad<'a>> {
    params
        .iter_mut()
        .zip(grads)
        .enumerate()
        .map(|(id, (p, g))| ParamGrad::new(id, p.view_mut(), g.view()))
}

fn check_param(p: &ParamGrad<'_>) -> crate::error::Result<()> {
    crate::error::check_shape(
        &format!("gradient of parameter {}", p.id),
        p.grad.shape(),
        p.param.shape(),
    )
}

fn check_state(
    id: usize,
    state_shape: &[usize],
    param_shape: &[usize],
) -> crate::error::Result<()> {
    crate::error::check_shape(
        &format!("optimiser state of parameter {id}"),
        state_shape,
        param_shape,
    )
}
