//! Parameter identities and the gradients one backward pass produces for them.

use ndarray::ArrayD;

/// A trainable tensor of the mask bank. The backbone is never one (SPEC §1.1).
///
/// Each key is one parameter in the PyTorch sense, so that optimiser state (Adam's step
/// counter, RMSprop's square average) is kept per key exactly as torch keeps it per
/// `nn.Parameter`: one per score tensor `scores[layer][slot]` (a `ParameterList` entry), and
/// one for the whole β matrix of a layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ParamKey {
    /// S_ℓ,k: the score tensor of layer `layer` for task slot `slot`, with the layer's weight shape.
    Scores { layer: usize, slot: usize },
    /// β_ℓ of layer `layer`, stored as its lower triangle row by row: row k occupies
    /// `[k(k+1)/2, k(k+1)/2 + k]`. The original's K×K matrix is zero above the diagonal,
    /// never reads it and never gives it a gradient, so dropping it changes no number.
    /// The flat parameter grows by k+1 entries when slot k is added; an optimiser extends
    /// its state for this key with zeros (what torch holds for those entries).
    Beta { layer: usize },
}

impl ParamKey {
    /// A dense integer id that never changes as slots are added, for optimisers that key
    /// their state by index: `Beta { layer }` → `layer`, `Scores { layer, slot }` →
    /// `n_layers · (1 + slot) + layer`.
    pub fn id(self, n_layers: usize) -> usize {
        match self {
            ParamKey::Beta { layer } => layer,
            ParamKey::Scores { layer, slot } => n_layers * (1 + slot) + layer,
        }
    }
}

/// The gradients of one backward pass (SPEC §1.6), for the parameters on the gradient path of
/// the slot that was used: the scores of that slot, and, when the slot was combined, the β
/// matrix of each layer (zero outside row `slot`). Everything else has no gradient (`None`
/// from [`MaskGrads::get`]), which is not the same as a zero gradient for PyTorch-style
/// optimisers (SPEC §3.5).
#[derive(Debug, Clone, PartialEq)]
pub struct MaskGrads {
    /// The slot whose forward pass was differentiated.
    pub slot: usize,
    /// ∂L/∂S_ℓ,slot, per layer, each with the layer's weight shape.
    pub scores: Vec<ArrayD<f32>>,
    /// ∂L/∂β_ℓ per layer, flat in the [`ParamKey::Beta`] layout; `None` when the slot was not
    /// combined (MASK_RI, slot 0, or a learned slot).
    pub beta: Option<Vec<Vec<f32>>>,
}

impl MaskGrads {
    /// No gradients yet: a buffer for [`super::MaskBank::backward_into`] to fill.
    pub fn empty() -> Self {
        Self {
            slot: 0,
            scores: Vec::new(),
            beta: None,
        }
    }

    /// The gradient of one parameter, or `None` if it is not on this pass's gradient path.
    pub fn get(&self, key: ParamKey) -> Option<&[f32]> {
        match key {
            ParamKey::Scores { layer, slot } if slot == self.slot => {
                self.scores.get(layer).map(|g| {
                    g.as_slice()
                        .expect("gradients are built in standard layout")
                })
            }
            ParamKey::Scores { .. } => None,
            ParamKey::Beta { layer } => self.beta.as_ref()?.get(layer).map(Vec::as_slice),
        }
    }

    /// Every gradient with its key, scores first (layer order), then β.
    pub fn iter(&self) -> impl Iterator<Item = (ParamKey, &[f32])> {
        let slot = self.slot;
        let scores = self.scores.iter().enumerate().map(move |(layer, g)| {
            (
                ParamKey::Scores { layer, slot },
                g.as_slice()
                    .expect("gradients are built in standard layout"),
            )
        });
        let beta = self
            .beta
            .iter()
            .flatten()
            .enumerate()
            .map(|(layer, g)| (ParamKey::Beta { layer }, g.as_slice()));
        scores.chain(beta)
    }

    /// Every gradient, mutably (for global-norm clipping or accumulation).
    pub fn iter_mut(&mut self) -> impl Iterator<Item = (ParamKey, &mut [f32])> {
        let slot = self.slot;
        let scores = self.scores.iter_mut().enumerate().map(move |(layer, g)| {
            (
                ParamKey::Scores { layer, slot },
                g.as_slice_mut()
                    .expect("gradients are built in standard layout"),
            )
        });
        let beta = self
            .beta
            .iter_mut()
            .flatten()
            .enumerate()
            .map(|(layer, g)| (ParamKey::Beta { layer }, g.as_mut_slice()));
        scores.chain(beta)
    }

    /// Σ g² over all gradients, in f64.
    pub fn squared_norm(&self) -> f64 {
        self.iter().map(|(_, g)| crate::simd::sum_sq(g)).sum()
    }
}

/// Offset of row k in the flat lower-triangular β layout.
pub(crate) fn beta_row_offset(k: usize) -> usize {
    k * (k + 1) / 2
}

/// Length of a flat β holding rows 0..n_slots.
pub(crate) fn beta_len(n_slots: usize) -> usize {
    beta_row_offset(n_slots)
}
