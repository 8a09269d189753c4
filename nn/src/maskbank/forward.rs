//! Effective weights `W ⊙ M` for a task, and the backward map from `∂L/∂(W ⊙ M)` to the
//! gradients of scores and β (SPEC §1.3, §1.6).

use std::borrow::Cow;

use ndarray::ArrayD;

use super::{Combine, MaskBank, MaskBankError, MaskGrads, beta_len, beta_row_offset, combine};
use crate::backbone;
use crate::simd::BLOCK;
use crate::team::{self, Team};

impl MaskBank {
    /// `W_ℓ ⊙ M_ℓ` of every layer for `task` (slot chosen by [`MaskBank::eval_slot`]),
    /// computed once and cached until the bank next changes. The mask is a pure function of
    /// the scores, β and `n_learned`, so recomputing it on every forward (as the original
    /// does) gives the same values.
    pub fn effective_weights(&mut self, task: usize) -> Result<&[ArrayD<f32>], MaskBankError> {
        let slot = self.eval_slot(task);
        if !self.cache.contains_key(&slot) {
            let weights = self.compute_effective_weights(task)?;
            self.cache.insert(slot, weights);
        }
        Ok(&self.cache[&slot])
    }

    /// As [`MaskBank::effective_weights`], without the cache (for a shared, read-only bank).
    ///
    /// An unseen task under [`super::UnseenTaskPolicy::OwnSlot`] may name a slot that is not
    /// allocated yet: its scores are then the slot's initial random scores and its β row
    /// zeros, exactly what a bank pre-allocated for K tasks would hold there.
    pub fn compute_effective_weights(
        &self,
        task: usize,
    ) -> Result<Vec<ArrayD<f32>>, MaskBankError> {
        let slot = self.eval_slot(task);
        (0..self.layers.len())
            .map(|layer| {
                let weight = &self.layers[layer].weight;
                let w = weight
                    .as_slice()
                    .expect("backbone is kept in standard layout");
                let values = if self.is_combined(slot) {
                    let b = self.weights_of_slots(layer, slot);
                    let slots: Vec<Cow<'_, ArrayD<f32>>> =
                        (0..=slot).map(|j| self.slot_scores(layer, j)).collect();
                    let flat: Vec<&[f32]> = slots
                        .iter()
                        .map(|s| s.as_slice().expect("scores are kept in standard layout"))
                        .collect();
                    combine::effective_weight_combined(self.config.kind, w, &b, &flat)
                } else {
                    let scores = self.slot_scores(layer, slot);
                    combine::effective_weight(
                        self.config.kind,
                        w,
                        scores
                            .as_slice()
                            .expect("scores are kept in standard layout"),
                    )
                };
                Ok(ArrayD::from_shape_vec(weight.raw_dim(), values)
                    .expect("same size as the weight"))
            })
            .collect()
    }

    /// The masks `M_ℓ` (binary 0/1, or continuous values) of every layer for `task`.
    pub fn masks(&self, task: usize) -> Vec<ArrayD<f32>> {
        let slot = self.eval_slot(task);
        (0..self.layers.len())
            .map(|layer| {
                let combined = self.combined_scores_flat(layer, slot);
                let values = combined
                    .iter()
                    .map(|&s| combine::mask_value(self.config.kind, s))
                    .collect();
                ArrayD::from_shape_vec(self.layers[layer].weight.raw_dim(), values)
                    .expect("same size as the weight")
            })
            .collect()
    }

    /// The real-valued scores a slot's mask is binarised from: S~ when the slot is combined,
    /// otherwise S_k itself.
    pub fn combined_scores(&self, layer: usize, slot: usize) -> Result<ArrayD<f32>, MaskBankError> {
        self.check_layer(layer)?;
        let values = self.combined_scores_flat(layer, slot).into_owned();
        Ok(
            ArrayD::from_shape_vec(self.layers[layer].weight.raw_dim(), values)
                .expect("same size as the weight"),
        )
    }

    /// Backward through the masks of `task`'s slot: given `∂L/∂W_eff` per layer, the
    /// gradients of that slot's scores and, when it is combined, of β (row k only).
    /// Old scores are detached; the backbone gets nothing.
    pub fn backward(
        &self,
        task: usize,
        grads_wrt_effective: &[ArrayD<f32>],
    ) -> Result<MaskGrads, MaskBankError> {
        let mut grads = MaskGrads::empty();
        self.backward_into(task, grads_wrt_effective, &mut grads)?;
        Ok(grads)
    }

    /// As [`MaskBank::backward`], into `grads` (its buffers reused where they fit), in one
    /// pass over each layer. Returns `Σ g²` of every gradient tensor, in
    /// [`MaskGrads::iter`] order, summed as `simd::sum_sq` sums them (for clipping).
    pub fn backward_into(
        &self,
        task: usize,
        grads_wrt_effective: &[ArrayD<f32>],
        grads: &mut MaskGrads,
    ) -> Result<Vec<f64>, MaskBankError> {
        self.backward_on(None, task, grads_wrt_effective, grads)
    }

    /// [`MaskBank::backward_into`], each layer's blocks shared out to `team` (the same
    /// numbers: the sums are kept per block and added in block order).
    pub(crate) fn backward_on(
        &self,
        team: Option<&Team>,
        task: usize,
        grads_wrt_effective: &[ArrayD<f32>],
        grads: &mut MaskGrads,
    ) -> Result<Vec<f64>, MaskBankError> {
        let slot = self.eval_slot(task);
        self.check_slot(slot)?;
        self.check_per_layer(grads_wrt_effective)?;
        let combined = self.is_combined(slot);
        grads.slot = slot;
        let fits = grads.scores.len() == self.layers.len()
            && grads
                .scores
                .iter()
                .zip(&self.layers)
                .all(|(g, l)| g.shape() == l.weight.shape() && g.is_standard_layout());
        if !fits {
            grads.scores = self
                .layers
                .iter()
                .map(|l| ArrayD::zeros(l.weight.raw_dim()))
                .collect();
        }
        let mut beta_grads = grads.beta.take().filter(|_| combined).unwrap_or_default();
        beta_grads.resize_with(if combined { self.layers.len() } else { 0 }, Vec::new);
        let mut sum_sq = Vec::with_capacity(2 * self.layers.len());
        for (layer, (grad_eff, out)) in grads_wrt_effective
            .iter()
            .zip(&mut grads.scores)
            .enumerate()
        {
            let bank = &self.layers[layer];
            let weight = bank
                .weight
                .as_slice()
                .expect("backbone is kept in standard layout");
            let grad_eff = grad_eff.as_standard_layout();
            let grad_eff = grad_eff.as_slice().expect("standard layout");
            let out = out.as_slice_mut().expect("checked standard layout");
            let b = combined.then(|| self.weights_of_slots(layer, slot));
            let slots: Vec<&[f32]> = if combined {
                bank.scores[..=slot]
                    .iter()
                    .map(|s| s.as_slice().expect("scores are kept in standard layout"))
                    .collect()
            } else {
                Vec::new()
            };
            let n_dots = slots.len();
            let parts = team::block_parts(weight.len(), BLOCK, team::parts_for(team));
            let blocks: Vec<_> = parts
                .iter()
                .map(|r| r.start / BLOCK..r.end.div_ceil(BLOCK))
                .collect();
            let mut sums = vec![0.0f64; weight.len().div_ceil(BLOCK) * (n_dots + 1)];
            {
                let outs = team::split_parts(out, &parts, 1);
                let part_sums = team::split_parts(&mut sums, &blocks, n_dots + 1);
                team::run_parts(team, parts.len(), &|w| {
                    let r = parts[w].clone();
                    let part_slots: Vec<&[f32]> = slots.iter().map(|s| &s[r.clone()]).collect();
                    let combination = b.as_ref().map(|b| combine::Combination {
                        slots: &part_slots,
                        b_k: b[slot],
                    });
                    combine::score_grads_blocks(
                        &grad_eff[r.clone()],
                        &weight[r],
                        combination.as_ref(),
                        team::take_part(&outs, w),
                        team::take_part(&part_sums, w),
                    );
                });
            }
            let (grad_b, squares) = combine::reduce_block_sums(&sums, n_dots);
            sum_sq.push(squares);
            if b.is_some() {
                let grad_beta = &mut beta_grads[layer];
                grad_beta.clear();
                grad_beta.resize(beta_len(self.n_slots), 0.0);
                let offset = beta_row_offset(slot);
                grad_beta[offset..=offset + slot]
                    .copy_from_slice(&self.beta_row_grad(layer, slot, &grad_b));
            }
        }
        sum_sq.extend(beta_grads.iter().map(|g| crate::simd::sum_sq(g)));
        grads.beta = combined.then_some(beta_grads);
        Ok(sum_sq)
    }

    /// S~ (combined) or S_k of one layer, flat.
    pub(crate) fn combined_scores_flat(&self, layer: usize, slot: usize) -> Cow<'_, [f32]> {
        if !self.is_combined(slot) {
            return match self.slot_scores(layer, slot) {
                Cow::Borrowed(s) => {
                    Cow::Borrowed(s.as_slice().expect("scores are kept in standard layout"))
                }
                Cow::Owned(s) => Cow::Owned(s.into_raw_vec_and_offset().0),
            };
        }
        let b = self.weights_of_slots(layer, slot);
        let slots: Vec<Cow<'_, ArrayD<f32>>> =
            (0..=slot).map(|j| self.slot_scores(layer, j)).collect();
        let flat: Vec<&[f32]> = slots
            .iter()
            .map(|s| s.as_slice().expect("scores are kept in standard layout"))
            .collect();
        Cow::Owned(combine::combine(&b, &flat))
    }

    /// The scores of a slot, or its initial random scores if it is not allocated yet.
    fn slot_scores(&self, layer: usize, slot: usize) -> Cow<'_, ArrayD<f32>> {
        let bank = &self.layers[layer];
        match bank.scores.get(slot) {
            Some(s) => Cow::Borrowed(s),
            None => Cow::Owned(
                backbone::initial_scores(self.config.seed, layer, slot, bank.weight.shape())
                    .expect("the shape was validated when the bank was built"),
            ),
        }
    }

    /// The weight of every slot 0..=k in combined slot k's scores: `softmax(β_ℓ[k, 0..=k])`
    /// for the paper's combination; under [`Combine::RunningAverage`] and
    /// [`Combine::Templates`] `b_g / |g|` for each earlier slot of a group g and `b_k` for its
    /// own, `b = softmax(β_ℓ[k, g₀] for every group, β_ℓ[k, k])` (each group's mean weighted
    /// by its coefficient, as one sum over the slots). See [`Self::slot_groups`].
    pub fn slot_weights(&self, layer: usize, slot: usize) -> Result<Vec<f32>, MaskBankError> {
        self.check_layer(layer)?;
        Ok(self.weights_of_slots(layer, slot))
    }

    /// The groups of earlier slots whose means combined slot k's scores are made of, each
    /// sorted, the groups by their first slot g₀ (whose β entry holds the group's
    /// coefficient): a slot each for the paper's combination, one group for the running
    /// average, the templates as they stood when k was first trained (members below k), and
    /// alone each slot below k that is in no template (never learned: an unseen task's
    /// combination under the own-slot policy).
    pub fn slot_groups(&self, slot: usize) -> Vec<Vec<usize>> {
        match self.config.combine {
            Combine::AllMasks => (0..slot).map(|j| vec![j]).collect(),
            Combine::RunningAverage if slot == 0 => Vec::new(),
            Combine::RunningAverage => vec![(0..slot).collect()],
            Combine::Templates { .. } => {
                let mut groups: Vec<Vec<usize>> = self
                    .templates
                    .iter()
                    .map(|t| t.iter().copied().filter(|&j| j < slot).collect::<Vec<_>>())
                    .filter(|g| !g.is_empty())
                    .collect();
                let in_template = |j: &usize| self.templates.iter().any(|t| t.contains(j));
                groups.extend((0..slot).filter(|j| !in_template(j)).map(|j| vec![j]));
                groups.iter_mut().for_each(|g| g.sort_unstable());
                groups.sort_unstable_by_key(|g| g[0]);
                groups
            }
        }
    }

    pub(crate) fn weights_of_slots(&self, layer: usize, slot: usize) -> Vec<f32> {
        let row = self.beta_row_or_zeros(layer, slot);
        if self.config.combine == Combine::AllMasks {
            return combine::softmax(&row);
        }
        let groups = self.slot_groups(slot);
        let b = combine::softmax(&group_logits(&row, &groups, slot));
        let mut w = vec![0.0; slot + 1];
        for (g, &b_g) in groups.iter().zip(&b) {
            g.iter().for_each(|&j| w[j] = b_g / g.len() as f32);
        }
        w[slot] = b[groups.len()];
        w
    }

    /// `∂L/∂β_ℓ[k, 0..=k]` from `∂L/∂w` of [`Self::slot_weights`]: the softmax's backward,
    /// for groups through `w_j = b_g / |g|` (j ∈ g); the unused entries get 0.
    fn beta_row_grad(&self, layer: usize, slot: usize, grad_w: &[f32]) -> Vec<f32> {
        let row = self.beta_row_or_zeros(layer, slot);
        if self.config.combine == Combine::AllMasks {
            return combine::softmax_backward(&combine::softmax(&row), grad_w);
        }
        let groups = self.slot_groups(slot);
        let b = combine::softmax(&group_logits(&row, &groups, slot));
        let mut grad_b: Vec<f32> = groups
            .iter()
            .map(|g| g.iter().map(|&j| grad_w[j]).sum::<f32>() / g.len() as f32)
            .collect();
        grad_b.push(grad_w[slot]);
        let grad_logits = combine::softmax_backward(&b, &grad_b);
        let mut out = vec![0.0; slot + 1];
        for (g, &d) in groups.iter().zip(&grad_logits) {
            out[g[0]] = d;
        }
        out[slot] = grad_logits[groups.len()];
        out
    }

    /// β_ℓ[k, 0..=k], zeros if row k is not allocated.
    pub(crate) fn beta_row_or_zeros(&self, layer: usize, slot: usize) -> Vec<f32> {
        let offset = beta_row_offset(slot);
        self.layers[layer]
            .beta
            .get(offset..=offset + slot)
            .map_or_else(|| vec![0.0; slot + 1], <[f32]>::to_vec)
    }

    fn check_per_layer(&self, tensors: &[ArrayD<f32>]) -> Result<(), MaskBankError> {
        if tensors.len() != self.layers.len() {
            return Err(MaskBankError::LayerCount {
                expected: self.layers.len(),
                found: tensors.len(),
            });
        }
        for (layer, (t, bank)) in tensors.iter().zip(&self.layers).enumerate() {
            if t.shape() != bank.weight.shape() {
                return Err(MaskBankError::TensorShape {
                    layer,
                    expected: bank.weight.shape().to_vec(),
                    found: t.shape().to_vec(),
                });
            }
        }
        Ok(())
    }
}

/// The logits of a grouped combination: β_ℓ[k, g₀] of each group, then β_ℓ[k, k].
fn group_logits(row: &[f32], groups: &[Vec<usize>], slot: usize) -> Vec<f32> {
    groups
        .iter()
        .map(|g| row[g[0]])
        .chain([row[slot]])
        .collect()
}
