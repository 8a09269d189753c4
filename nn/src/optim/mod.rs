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
pub(crate) use clip::clip_coefficient;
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

/// A moment that decays below `f32::MIN_POSITIVE` (1.2e-38) becomes 0.
///
/// Without it, the moments of parameters whose gradient has stopped (old inputs that are
/// zero, dead units) decay geometrically into the subnormal range, where every x86 operation
/// on them takes a microcode assist: RMSprop then took 85% of a CT8 run. The parameters are
/// unchanged bit for bit: `√v + ε` equals ε already for v < (ε·2⁻²⁴)² ≈ 3.6e-31 at ε = 1e-8,
/// and Adam's m/(…+ε) of a subnormal m is below half an ulp of any parameter that matters.
#[inline(always)]
fn flush_subnormal(x: f32) -> f32 {
    if x.abs() < f32::MIN_POSITIVE { 0.0 } else { x }
}

/// Zero-extends a 1-D state tensor to a 1-D parameter that grew by appending entries: the mask
/// bank's flat β grows by k+1 entries when slot k is added, and a pre-allocated tensor (the
/// original's K×K β) holds zero state for entries that never had a gradient. Any other shape
/// change is left for [`check_state`] to reject.
fn grow_state(state: &mut ndarray::ArrayD<f32>, param_shape: &[usize]) {
    if let (&[old], &[new]) = (state.shape(), param_shape)
        && old < new
    {
        let mut grown = vec![0.0f32; new];
        grown[..old].copy_from_slice(state.as_slice().expect("state is kept contiguous"));
        *state = ndarray::ArrayD::from_shape_vec(ndarray::IxDyn(&[new]), grown)
            .expect("length is the new shape");
    }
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

#[cfg(test)]
mod tests {
    use ndarray::{ArrayD, IxDyn, arr1};

    use super::*;

    /// A flat parameter that grows from 3 to 6 entries between steps must end exactly where a
    /// parameter pre-allocated at 6 entries (zero gradient on the 3 new ones before) ends.
    fn grown_equals_preallocated(mut step: impl FnMut(usize, &mut ArrayD<f32>, &ArrayD<f32>)) {
        let g_small = arr1(&[0.3f32, -0.1, 0.2]).into_dyn();
        let g_big = arr1(&[0.1f32, 0.4, -0.2, 0.5, -0.3, 0.05]).into_dyn();
        let g_small_padded = arr1(&[0.3f32, -0.1, 0.2, 0.0, 0.0, 0.0]).into_dyn();

        let mut grown = arr1(&[1.0f32, 2.0, 3.0]).into_dyn();
        step(0, &mut grown, &g_small);
        let mut extended = grown.iter().copied().collect::<Vec<_>>();
        extended.extend([4.0, 5.0, 6.0]);
        let mut grown = ArrayD::from_shape_vec(IxDyn(&[6]), extended).unwrap();
        step(0, &mut grown, &g_big);

        let mut pre = arr1(&[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0]).into_dyn();
        step(1, &mut pre, &g_small_padded);
        step(1, &mut pre, &g_big);
        assert_eq!(grown, pre);
    }

    #[test]
    fn rmsprop_state_grows_with_a_flat_parameter() {
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        grown_equals_preallocated(|id, p, g| {
            opt.step([ParamGrad::new(id, p.view_mut(), g.view())])
                .unwrap()
        });
    }

    #[test]
    fn adam_state_grows_with_a_flat_parameter() {
        let mut opt = Adam::new(AdamConfig::cw10()).unwrap();
        grown_equals_preallocated(|id, p, g| {
            opt.step([ParamGrad::new(id, p.view_mut(), g.view())])
                .unwrap()
        });
    }

    #[test]
    fn decayed_moments_are_flushed_without_moving_the_parameter_differently() {
        // One large gradient, then zeros: v decays by α per step into the subnormal range.
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        let mut theta = arr1(&[0.5f32]).into_dyn();
        let mut theta_ref = 0.5f32;
        let mut v_ref = 0.0f32;
        let cfg = RmspropConfig::ppo();
        for step in 0..20_000 {
            let g = if step == 0 { 1e-3f32 } else { 0.0 };
            let grad = arr1(&[g]).into_dyn();
            opt.step([ParamGrad::new(0, theta.view_mut(), grad.view())])
                .unwrap();
            // The unflushed update, as torch computes it.
            v_ref = cfg.alpha * v_ref + (1.0 - cfg.alpha) * (g * g);
            theta_ref -= cfg.lr * (g / (v_ref.sqrt() + cfg.eps));
        }
        assert!(
            v_ref > 0.0 && v_ref < f32::MIN_POSITIVE,
            "the reference went subnormal"
        );
        assert_eq!(opt.square_avg(0).unwrap()[[0]], 0.0);
        assert_eq!(theta[[0]].to_bits(), theta_ref.to_bits());
    }

    #[test]
    fn other_shape_changes_are_rejected() {
        let mut opt = Rmsprop::new(RmspropConfig::ppo()).unwrap();
        let mut p = arr1(&[1.0f32, 2.0, 3.0]).into_dyn();
        let g = arr1(&[0.1f32, 0.1, 0.1]).into_dyn();
        opt.step([ParamGrad::new(0, p.view_mut(), g.view())])
            .unwrap();
        let mut shrunk = arr1(&[1.0f32, 2.0]).into_dyn();
        let g2 = arr1(&[0.1f32, 0.1]).into_dyn();
        assert!(
            opt.step([ParamGrad::new(0, shrunk.view_mut(), g2.view())])
                .is_err()
        );
    }
}
