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
//! …clip `grads`, then step `policy.bank_mut().params_mut()` with `grads.get(key)`…
//! ```
//!
//! The network's forward signature differs per architecture (MLP, Gaussian, Nature CNN), so
//! the policy lends out the network and the effective weights together instead of wrapping
//! every forward.

use ndarray::ArrayViewD;

use crate::arch::{Form, Network};
use crate::maskbank::{MaskBank, MaskBankConfig, MaskBankError, MaskGrads};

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
}

impl<N: Network> MaskedPolicy<N> {
    /// A new bank for `net`'s masked layers (their shapes, in the network's layer order).
    pub fn new(net: N, config: MaskBankConfig) -> Result<Self, PolicyError> {
        if net.form() != Form::Masked {
            return Err(PolicyError::NotMasked { form: net.form() });
        }
        let bank = MaskBank::new(config, &net.masked_shapes())?;
        Ok(Self { bank, net })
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
        Ok(Self { bank, net })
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

    pub fn into_parts(self) -> (MaskBank, N) {
        (self.bank, self.net)
    }
}
