//! [`MaskedPolicy`]: a mask-form network from [`crate::arch`] together with the
//! [`MaskBank`] that supplies its effective weights (SPEC §1.1, §4.8).
//!
//! One training step, for the network `net` of task k:
//!
//! ```text
//! let (effective, net) = policy.split(k)?;      // W ⊙ M_k per masked layer, cached
//! let out = net.forward(&effective, x)?;        // arch-specific inputs
//! …loss and its output gradients…
//! net.backward(&effective, d_logits, d_value)?; // ∂L/∂(W ⊙ M), kept in net.grads()
//! let grads = policy.mask_grads(k)?;            // → ∂L/∂S_k and ∂L/∂β_ℓ[k, ·]
//! …clip `grads`…
//! let steps = policy.optimiser_inputs(&grads, ZeroGrad::Retain)?;
//! …optimiser.step(steps: id, param, grad)…
//! ```
//!
//! The network's forward signature differs per architecture (MLP, Gaussian, Nature CNN), so
//! the policy lends out the network and the effective weights together instead of wrapping
//! every forward.

use std::collections::BTreeSet;
use std::sync::Arc;

use ndarray::{ArrayD, ArrayViewD, ArrayViewMutD, CowArray, IxDyn};

use crate::Threads;
use crate::arch::{Form, Network};
use crate::maskbank::{MaskBank, MaskBankConfig, MaskBankError, MaskGrads, ParamKey};
use crate::optim::{Rmsprop, clip_coefficient};
use crate::team::Team;

/// Which parameters an optimiser step sees (SPEC §3.5, §4.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ZeroGrad {
    /// PyTorch 1.12 `zero_grad()`: a parameter that ever had a gradient keeps a zero one and
    /// is still stepped (Adam keeps moving it; RMSprop's square average decays).
    Retain,
    /// `zero_grad(set_to_none=True)`: only this step's gradients are stepped.
    SetToNone,
}

/// One parameter for an optimiser step.
#[derive(Debug)]
pub struct ParamStep<'a> {
    pub key: ParamKey,
    /// [`ParamKey::id`], stable as the bank grows.
    pub id: usize,
    /// The parameter, updated in place: a layer's weight shape for scores, `[len]` for β.
    pub param: ArrayViewMutD<'a, f32>,
    /// Its gradient, same shape (zeros for a [`ZeroGrad::Retain`] parameter without one).
    pub grad: CowArray<'a, f32, IxDyn>,
}

/// Errors of [`MaskedPolicy`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PolicyError {
    /// The network owns its weights; only mask-form networks take effective weights.
    #[error("the network is in {form:?} form; a masked policy needs Form::Masked")]
    NotMasked { form: Form },
    /// The bank's layers do not match the network's masked layers.
    #[error("the bank holds layer shapes {bank:?} but the network's masked layers are {network:?}")]
    ShapeMismatch {
        bank: Vec<Vec<usize>>,
        network: Vec<Vec<usize>>,
    },
    /// Gradients computed before the bank grew no longer fit its parameters.
    #[error(
        "gradient of {key:?} has {found} entries but the parameter has {expected}; recompute it after the bank grows"
    )]
    StaleGrads {
        key: ParamKey,
        expected: usize,
        found: usize,
    },
    #[error(transparent)]
    Bank(#[from] MaskBankError),
    #[error(transparent)]
    Network(#[from] crate::Error),
}

/// A mask-form network and its mask bank.
#[derive(Debug, Clone)]
pub struct MaskedPolicy<N: Network> {
    bank: MaskBank,
    net: N,
    /// Parameters that have had a gradient, for [`ZeroGrad::Retain`].
    ever_had_grad: BTreeSet<ParamKey>,
    /// The gradient buffers of [`MaskedPolicy::rmsprop_step`], reused step after step.
    scratch: MaskGrads,
    /// Threads for [`MaskedPolicy::rmsprop_step`]'s passes and the network's products, when
    /// more than one.
    team: Option<Arc<Team>>,
}

impl<N: Network> MaskedPolicy<N> {
    /// A new bank for `net`'s masked layers (their shapes, in the network's layer order).
    pub fn new(net: N, config: MaskBankConfig) -> Result<Self, PolicyError> {
        if net.form() != Form::Masked {
            return Err(PolicyError::NotMasked { form: net.form() });
        }
        let bank = MaskBank::new(config, &net.masked_shapes())?;
        Ok(Self {
            bank,
            net,
            ever_had_grad: BTreeSet::new(),
            scratch: MaskGrads::empty(),
            team: None,
        })
    }

    /// Pairs `net` with an existing bank (e.g. one loaded from a snapshot).
    pub fn from_parts(bank: MaskBank, net: N) -> Result<Self, PolicyError> {
        if net.form() != Form::Masked {
            return Err(PolicyError::NotMasked { form: net.form() });
        }
        if bank.layer_shapes() != net.masked_shapes() {
            return Err(PolicyError::ShapeMismatch {
                bank: bank.layer_shapes(),
                network: net.masked_shapes(),
            });
        }
        Ok(Self {
            bank,
            net,
            ever_had_grad: BTreeSet::new(),
            scratch: MaskGrads::empty(),
            team: None,
        })
    }

    /// The effective weights `W ⊙ M` of `task` (views, in layer order) and the network, for
    /// one forward or backward pass.
    pub fn split(
        &mut self,
        task: usize,
    ) -> Result<(Vec<ArrayViewD<'_, f32>>, &mut N), PolicyError> {
        let effective = self.bank.effective_weights(task)?;
        Ok((effective.iter().map(|w| w.view()).collect(), &mut self.net))
    }

    /// Maps the gradients of the network's last backward pass (`∂L/∂(W ⊙ M)`, aligned with
    /// the effective weights) to the gradients of `task`'s scores and β row.
    pub fn mask_grads(&self, task: usize) -> Result<MaskGrads, PolicyError> {
        Ok(self.bank.backward(task, self.net.grads())?)
    }

    /// The parameters an optimiser steps with `grads` (from [`MaskedPolicy::mask_grads`],
    /// possibly clipped), in [`MaskBank::param_keys`] order. Invalidates the effective-weight
    /// cache, since the caller is about to change the parameters.
    pub fn optimiser_inputs<'a>(
        &'a mut self,
        grads: &'a MaskGrads,
        zero_grad: ZeroGrad,
    ) -> Result<Vec<ParamStep<'a>>, PolicyError> {
        let n_layers = self.bank.n_layers();
        let shapes = self.bank.layer_shapes();
        let mut steps = Vec::new();
        for (key, values) in self.bank.params_mut() {
            let shape = match key {
                ParamKey::Scores { layer, .. } => shapes[layer].clone(),
                ParamKey::Beta { .. } => vec![values.len()],
            };
            let grad = match grads.get(key) {
                Some(g) if g.len() != values.len() => {
                    return Err(PolicyError::StaleGrads {
                        key,
                        expected: values.len(),
                        found: g.len(),
                    });
                }
                Some(g) => {
                    self.ever_had_grad.insert(key);
                    CowArray::from(
                        ArrayViewD::from_shape(IxDyn(&shape), g).expect("length checked"),
                    )
                }
                None if zero_grad == ZeroGrad::Retain && self.ever_had_grad.contains(&key) => {
                    CowArray::from(ArrayD::zeros(IxDyn(&shape)))
                }
                None => continue,
            };
            let param = ArrayViewMutD::from_shape(IxDyn(&shape), values)
                .expect("parameters have their layer's shape");
            steps.push(ParamStep {
                key,
                id: key.id(n_layers),
                param,
                grad,
            });
        }
        Ok(steps)
    }

    /// One optimiser step from the network's last backward pass, fused: the mask grads of
    /// `task`, global-norm clipping to `max_norm`, RMSprop on the parameters `zero_grad`
    /// names and the task's effective weights for the next forward pass, in two passes over
    /// each layer, reusing its gradient tensors; under [`ZeroGrad::Retain`] the parameters that once
    /// had a gradient take their zero-gradient step, which only decays their square average.
    /// The numbers are those of [`MaskedPolicy::mask_grads`] → `clip_grad_norm` →
    /// [`MaskedPolicy::optimiser_inputs`] → `Rmsprop::step` → [`MaskedPolicy::split`], bit
    /// for bit. Returns the norm before clipping.
    pub fn rmsprop_step(
        &mut self,
        task: usize,
        optimiser: &mut Rmsprop,
        max_norm: f32,
        zero_grad: ZeroGrad,
    ) -> Result<f32, PolicyError> {
        let team = self.team.as_deref();
        let squares = self
            .bank
            .backward_on(team, task, self.net.grads(), &mut self.scratch)?;
        let (norm, coef) = clip_coefficient(&squares, max_norm)?;
        self.bank
            .rmsprop_step_slot(team, &mut self.scratch, coef, optimiser)?;
        if zero_grad == ZeroGrad::Retain {
            for &key in &self.ever_had_grad {
                if self.scratch.get(key).is_none() {
                    self.bank.rmsprop_zero_grad_step(key, optimiser)?;
                }
            }
        }
        self.ever_had_grad
            .extend(self.scratch.iter().map(|(key, _)| key));
        Ok(norm)
    }

    /// Threads for the passes of [`MaskedPolicy::rmsprop_step`] over the bank and for the
    /// network's short products ([`Network::set_team`]: a layer's forward, or its backward's
    /// two products, in one hand-over); the same numbers on any count, and clones share them.
    /// One thread by default; a learner gives it its cores.
    pub fn set_step_threads(&mut self, threads: Threads) {
        self.team = (threads.count() > 1).then(|| Arc::new(Team::new(threads.count())));
        self.net.set_team(self.team.clone());
    }

    /// Parameters that have had a gradient so far (checkpoint this with the optimiser state).
    pub fn ever_had_grad(&self) -> &BTreeSet<ParamKey> {
        &self.ever_had_grad
    }

    /// Restores [`MaskedPolicy::ever_had_grad`] on resume.
    pub fn set_ever_had_grad(&mut self, keys: BTreeSet<ParamKey>) {
        self.ever_had_grad = keys;
    }

    pub fn bank(&self) -> &MaskBank {
        &self.bank
    }

    /// The bank, for task starts and ends and for optimiser steps.
    pub fn bank_mut(&mut self) -> &mut MaskBank {
        &mut self.bank
    }

    pub fn net(&self) -> &N {
        &self.net
    }

    pub fn net_mut(&mut self) -> &mut N {
        &mut self.net
    }

    /// The bank and the network (the zero-grad bookkeeping is dropped).
    pub fn into_parts(self) -> (MaskBank, N) {
        (self.bank, self.net)
    }
}
