//! Read access to the bank's tensors, mutable access to its trainable parameters for an
//! optimiser, and memory accounting (SPEC §1.10).

use ndarray::ArrayD;

use super::{MaskBank, MaskBankError, MemoryPerTask, ParamKey, beta_row_offset};

impl MaskBank {
    /// W_ℓ, the frozen backbone weight of a layer. There is no mutable access to it.
    pub fn backbone(&self, layer: usize) -> Result<&ArrayD<f32>, MaskBankError> {
        self.check_layer(layer)?;
        Ok(&self.layers[layer].weight)
    }

    /// S_ℓ,k as stored (consolidated for learned LC/BLC slots).
    pub fn scores(&self, layer: usize, slot: usize) -> Result<&ArrayD<f32>, MaskBankError> {
        self.check_layer(layer)?;
        self.check_slot(slot)?;
        Ok(&self.layers[layer].scores[slot])
    }

    /// β_ℓ[k, 0..=k], the logits of slot k's combination.
    pub fn beta_row(&self, layer: usize, slot: usize) -> Result<&[f32], MaskBankError> {
        self.check_layer(layer)?;
        self.check_slot(slot)?;
        let offset = beta_row_offset(slot);
        Ok(&self.layers[layer].beta[offset..=offset + slot])
    }

    /// Every trainable parameter, in a fixed order: for each layer its scores by slot, then
    /// each layer's β (LC/BLC only; MASK RI has no β parameter).
    pub fn param_keys(&self) -> Vec<ParamKey> {
        let mut keys: Vec<ParamKey> = (0..self.layers.len())
            .flat_map(|layer| (0..self.n_slots).map(move |slot| ParamKey::Scores { layer, slot }))
            .collect();
        if self.has_beta() {
            keys.extend((0..self.layers.len()).map(|layer| ParamKey::Beta { layer }));
        }
        keys
    }

    /// One parameter's values, flat (standard layout).
    pub fn param(&self, key: ParamKey) -> Result<&[f32], MaskBankError> {
        match key {
            ParamKey::Scores { layer, slot } => Ok(self
                .scores(layer, slot)?
                .as_slice()
                .expect("scores are kept in standard layout")),
            ParamKey::Beta { layer } => {
                self.check_layer(layer)?;
                Ok(&self.layers[layer].beta)
            }
        }
    }

    /// Every trainable parameter, mutably, in [`MaskBank::param_keys`] order, so that an
    /// optimiser can step the current task's parameters (`MaskGrads::get(key)` is `Some`)
    /// and, with PyTorch 1.12 semantics (SPEC §3.5), the ones that once had a gradient.
    /// Invalidates the effective-weight cache.
    pub fn params_mut(&mut self) -> Vec<(ParamKey, &mut [f32])> {
        self.cache.clear();
        let has_beta = self.has_beta();
        let mut scores = Vec::new();
        let mut betas = Vec::new();
        for (layer, bank) in self.layers.iter_mut().enumerate() {
            for (slot, s) in bank.scores.iter_mut().enumerate() {
                scores.push((
                    ParamKey::Scores { layer, slot },
                    s.as_slice_mut()
                        .expect("scores are kept in standard layout"),
                ));
            }
            if has_beta {
                betas.push((ParamKey::Beta { layer }, bank.beta.as_mut_slice()));
            }
        }
        scores.extend(betas);
        scores
    }

    /// Storage of one task slot (SPEC §1.10).
    pub fn memory_per_task(&self) -> MemoryPerTask {
        let numels: Vec<usize> = self.layers.iter().map(|l| l.weight.len()).collect();
        let n_masked_weights = numels.iter().sum();
        MemoryPerTask {
            n_masked_weights,
            score_bytes: 4 * n_masked_weights,
            bitpacked_bytes: numels.iter().map(|n| n.div_ceil(8)).sum(),
        }
    }

    /// β floats stored now (lower triangles of n_slots rows per layer; 0 for MASK RI). The
    /// original allocates `n_layers · K²` (SPEC §1.10 table).
    pub fn beta_floats(&self) -> usize {
        if self.has_beta() {
            self.layers.iter().map(|l| l.beta.len()).sum()
        } else {
            0
        }
    }

    /// Whether β is a parameter (LC/BLC).
    pub(crate) fn has_beta(&self) -> bool {
        self.config.method != super::MaskMethod::Ri
    }
}
