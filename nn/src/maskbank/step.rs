//! The optimiser step of the trained slot in one pass per layer: RMSprop on its scores, then
//! its effective weights from the updated scores (what the next forward pass needs), written
//! straight into the effective-weight cache.
//!
//! The numbers are those of `clip_grad_norm` → `Rmsprop::step` → [`MaskBank::effective_weights`]
//! (tested bit for bit in `policy`); only the number of passes over memory changes, which is
//! what a CT-graph PPO update of 512 batch-8 steps per iteration spends its time on.

use ndarray::{ArrayD, ArrayViewD, ArrayViewMutD, IxDyn};

use super::{MaskBank, MaskGrads, ParamKey, combine};
use crate::optim::{ParamGrad, Rmsprop};
use crate::simd::BLOCK;
use crate::team::{self, Team};

impl MaskBank {
    /// Steps the parameters `grads` holds gradients for (`grads.slot`'s scores and, when
    /// combined, every layer's β) with RMSprop, each gradient first scaled by `coef` when
    /// given (global-norm clipping), and caches `grads.slot`'s new effective weights. Other
    /// slots' cached weights are dropped, as any parameter change drops them. Each layer's
    /// entries are shared out to `team` when given (element-wise work: the same numbers).
    pub(crate) fn rmsprop_step_slot(
        &mut self,
        team: Option<&Team>,
        grads: &mut MaskGrads,
        coef: Option<f32>,
        optimiser: &mut Rmsprop,
    ) -> crate::Result<()> {
        let slot = grads.slot;
        let n_layers = self.layers.len();
        // Every check first, so that a bad gradient or optimiser state changes nothing.
        for (layer, bank) in self.layers.iter().enumerate() {
            let g = &grads.scores[layer];
            if g.len() != bank.weight.len() || !g.is_standard_layout() {
                return Err(crate::Error::shape(
                    "score gradient",
                    g.shape(),
                    bank.weight.shape(),
                ));
            }
            optimiser.state_for(
                ParamKey::Scores { layer, slot }.id(n_layers),
                bank.weight.shape(),
            )?;
            if let Some(g) = grads.beta.as_ref().map(|b| &b[layer]) {
                if g.len() != bank.beta.len() {
                    return Err(crate::Error::shape(
                        "β gradient",
                        &[g.len()],
                        &[bank.beta.len()],
                    ));
                }
                optimiser.state_for(ParamKey::Beta { layer }.id(n_layers), &[bank.beta.len()])?;
            }
        }
        // β first: the slot's combination weights come from the updated rows.
        if let Some(beta_grads) = grads.beta.as_mut() {
            for (layer, (bank, g)) in self
                .layers
                .iter_mut()
                .zip(beta_grads.iter_mut())
                .enumerate()
            {
                if let Some(c) = coef {
                    g.iter_mut().for_each(|v| *v *= c);
                }
                let id = ParamKey::Beta { layer }.id(n_layers);
                let param = ArrayViewMutD::from_shape(IxDyn(&[bank.beta.len()]), &mut bank.beta)
                    .expect("a flat parameter");
                // `step` checks the gradient's length against the parameter's.
                let grad = ArrayViewD::from_shape(IxDyn(&[g.len()]), g.as_slice())
                    .expect("a flat gradient");
                optimiser.step([ParamGrad::new(id, param, grad)])?;
            }
        }
        let combined = grads.beta.is_some();
        let mut effective = self.cache.remove(&slot).unwrap_or_default();
        self.cache.clear();
        if effective.len() != n_layers
            || effective
                .iter()
                .zip(&self.layers)
                .any(|(e, l)| e.shape() != l.weight.shape())
        {
            effective = self
                .layers
                .iter()
                .map(|l| ArrayD::zeros(l.weight.raw_dim()))
                .collect();
        }
        let rmsprop = optimiser.config();
        let kind = self.config.kind;
        for (layer, out) in effective.iter_mut().enumerate() {
            let b = combined.then(|| self.weights_of_slots(layer, slot));
            let bank = &mut self.layers[layer];
            let shape = bank.weight.shape().to_vec();
            let g = grads.scores[layer]
                .as_slice()
                .expect("checked standard layout");
            let id = ParamKey::Scores { layer, slot }.id(n_layers);
            let square_avg = optimiser
                .state_for(id, &shape)?
                .as_slice_mut()
                .expect("state is kept contiguous");
            let (old, rest) = bank.scores.split_at_mut(slot);
            let scores = rest[0]
                .as_slice_mut()
                .expect("scores are kept in standard layout");
            let old: Vec<&[f32]> = old
                .iter()
                .map(|s| s.as_slice().expect("scores are kept in standard layout"))
                .collect();
            let weight = bank
                .weight
                .as_slice()
                .expect("backbone is kept in standard layout");
            let out = out
                .as_slice_mut()
                .expect("cache is built in standard layout");
            // Element-wise: any split gives the same numbers.
            let parts = team::block_parts(weight.len(), BLOCK, team::parts_for(team));
            let scores = team::split_parts(scores, &parts, 1);
            let square_avg = team::split_parts(square_avg, &parts, 1);
            let outs = team::split_parts(out, &parts, 1);
            team::run_parts(team, parts.len(), &|w| {
                let r = parts[w].clone();
                let old: Vec<&[f32]> = old.iter().map(|s| &s[r.clone()]).collect();
                combine::rmsprop_then_effective(
                    kind,
                    rmsprop,
                    &weight[r.clone()],
                    team::take_part(&scores, w),
                    team::take_part(&square_avg, w),
                    &g[r],
                    coef,
                    b.as_deref().map(|b| (b, old.as_slice())),
                    team::take_part(&outs, w),
                );
            });
        }
        self.cache.insert(slot, effective);
        Ok(())
    }

    /// The zero-gradient RMSprop step of `key` ([`crate::policy::ZeroGrad::Retain`]): its
    /// square average decays, its values stay as they are (so the cache stays valid).
    pub(crate) fn rmsprop_zero_grad_step(
        &mut self,
        key: ParamKey,
        optimiser: &mut Rmsprop,
    ) -> crate::Result<()> {
        let n_layers = self.layers.len();
        let id = key.id(n_layers);
        match key {
            ParamKey::Scores { layer, .. } => {
                optimiser.zero_grad_step(id, self.layers[layer].weight.shape())
            }
            // β grows with the bank: `step` grows its state as the unfused path does.
            ParamKey::Beta { layer } => {
                let beta = &mut self.layers[layer].beta;
                let zeros = vec![0.0f32; beta.len()];
                let param = ArrayViewMutD::from_shape(IxDyn(&[beta.len()]), beta)
                    .expect("a flat parameter");
                let grad =
                    ArrayViewD::from_shape(IxDyn(&[zeros.len()]), &zeros).expect("a flat gradient");
                optimiser.step([ParamGrad::new(id, param, grad)])
            }
        }
    }
}
