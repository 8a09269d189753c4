//! The mask bank (SPEC §1): the frozen backbone of every masked layer, the per-task score
//! tensors, the per-layer β coefficients of MASK LC/BLC, and the task bookkeeping
//! (`n_learned`, consolidation, revisits, the unseen-task policy).
//!
//! Layers never see scores: [`MaskBank::effective_weights`] gives `W ⊙ M` for a task, the
//! layer's backward returns `∂L/∂(W ⊙ M)`, and [`MaskBank::backward`] maps that to the
//! gradients of the current task's scores and β row ([`MaskGrads`]).
//!
//! Tasks are internal slot indices k (0-based, curriculum order; SPEC §0). The bank grows
//! when a task is first seen instead of being allocated for K tasks up front; every slot's
//! initial scores come from their own seeded stream, and β rows past the first k+1 entries
//! are never read, so the numbers are those of the original's pre-allocated K×K version.
//!
//! ```
//! use nn::maskbank::{MaskBank, MaskBankConfig, MaskKind, MaskMethod, UnseenTaskPolicy};
//!
//! let config = MaskBankConfig {
//!     method: MaskMethod::Lc,
//!     kind: MaskKind::Binary,
//!     seed: 86,
//!     unseen_task_policy: UnseenTaskPolicy::MaskZero,
//!     init_beta_on_new_task: true,
//!     combine: Default::default(),
//! };
//! let mut bank = MaskBank::new(config, &[vec![200, 152], vec![3, 200]])?;
//! for task in 0..2 {
//!     bank.start_task(task)?;
//!     // Per minibatch: forward with W ⊙ M, backward to ∂L/∂(W ⊙ M), then the mask grads.
//!     let effective = bank.effective_weights(task)?.to_vec();
//!     let grads = bank.backward(task, &effective)?; // (any ∂L/∂W_eff of these shapes)
//!     for (key, p) in bank.params_mut() {
//!         if let Some(g) = grads.get(key) {
//!             p.iter_mut().zip(g).for_each(|(p, g)| *p -= 0.01 * g);
//!         }
//!     }
//!     bank.task_train_end()?; // consolidates task 1: S_1 ← S~
//! }
//! assert_eq!(bank.n_learned(), 2);
//! # Ok::<(), nn::maskbank::MaskBankError>(())
//! ```

mod combine;
mod forward;
mod grads;
mod params;
mod step;
mod tasks;

use std::collections::HashMap;

use ndarray::ArrayD;
use serde::{Deserialize, Serialize};

use crate::backbone::ShapeError;

pub use grads::{MaskGrads, ParamKey};
pub(crate) use grads::{beta_len, beta_row_offset};

/// How a new task's mask is formed (SPEC §1.5, §1.6).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MaskMethod {
    /// MASK RI: every task uses its own randomly initialised scores.
    Ri,
    /// MASK LC: a new task k > 0 combines the old scores with its own, uniform β init.
    Lc,
    /// MASK BLC: as LC, with β initialised to 0.5 for the new task and 0.5/k for each old one.
    Blc,
}

/// How scores become a mask (SPEC §1.3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MaskKind {
    /// `M = 1[S ≥ 0]` (`GetSubnetDiscrete`).
    Binary,
    /// `M = 1[S ≥ 0] · S` (`GetSubnetContinuous`).
    Continuous,
}

/// Which mask an evaluation of a task that has never been trained uses (SPEC §1.9, §11 #13).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum UnseenTaskPolicy {
    /// mask-lrl PPO code (CT, MG, CW): slot 0.
    MaskZero,
    /// ProcGen code: the task's own slot (random for RI, the §1.6 combination for LC/BLC).
    OwnSlot,
}

/// What a new LC/BLC task's scores are combined with (SPEC §1.6, §1.11).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Combine {
    /// Every earlier task's consolidated scores, one β coefficient each (the paper's LC/BLC).
    #[default]
    AllMasks,
    /// Appendix G1: the running average of the earlier tasks' consolidated scores, with two
    /// coefficients per layer (β_ℓ[k, 0] for the average, β_ℓ[k, k] for the task's own):
    /// `S~ = b_avg · mean_{j<k} S_j + b_k · S_k`, `b = softmax(β_ℓ[k, 0], β_ℓ[k, k])`.
    RunningAverage,
    /// Appendix G1's templates: at most `max` clusters of learned tasks, each combined as its
    /// running average through one coefficient per layer, at β_ℓ[k, t₀] for the cluster's
    /// first task t₀ (own scores at β_ℓ[k, k]). A consolidated task starts a new cluster
    /// while there are fewer than `max`, else joins the one whose average mask is nearest to
    /// its own in L2 over all layers. `max = 1` is the running average, `max ≥ K` is LC/BLC.
    Templates { max: usize },
}

impl Combine {
    /// The name of the variant, as configs and snapshots spell it.
    pub fn name(self) -> &'static str {
        match self {
            Combine::AllMasks => "all-masks",
            Combine::RunningAverage => "running-average",
            Combine::Templates { .. } => "templates",
        }
    }
}

/// Everything that fixes a bank's behaviour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaskBankConfig {
    pub method: MaskMethod,
    pub kind: MaskKind,
    /// Seed of the backbone and score streams (the original's `torch.manual_seed(config.seed)`).
    pub seed: u64,
    pub unseen_task_policy: UnseenTaskPolicy,
    /// Whether the first training visit of a task k > 0 writes its β row initialisation
    /// (mask-lrl `set_task(k, new_task=True)`: true). The ProcGen code never passes
    /// `new_task`, so its rows stay 0 and BLC behaves as LC (SPEC §4.8, §11 #11): false.
    pub init_beta_on_new_task: bool,
    /// What a combined task's scores are combined with; the paper: every earlier mask.
    #[serde(default)]
    pub combine: Combine,
}

/// The task being trained and whether this is its first visit (`new_task` in the original).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainingVisit {
    pub task: usize,
    pub first_visit: bool,
}

/// Storage per task (SPEC §1.10).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MemoryPerTask {
    /// Masked weights, over all layers.
    pub n_masked_weights: usize,
    /// float32 scores, as the original stores them: 4 bytes per weight.
    pub score_bytes: usize,
    /// A 1-bit mask export ([`crate::bitpack`]): ⌈numel/8⌉ bytes per layer.
    pub bitpacked_bytes: usize,
}

/// Errors of mask-bank operations; each names the offending value and the rule.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MaskBankError {
    /// A bank needs at least one masked layer.
    #[error("a mask bank needs at least one masked layer, got none")]
    NoLayers,
    /// A layer shape has no PyTorch fan-in.
    #[error("masked layer {layer}: {source}")]
    Shape { layer: usize, source: ShapeError },
    /// A layer index past the last layer.
    #[error("layer {layer} does not exist: the bank has {n_layers} masked layers")]
    UnknownLayer { layer: usize, n_layers: usize },
    /// A slot that has not been allocated with `ensure_task` / `start_task`.
    #[error("task slot {slot} is not allocated: the bank holds slots 0..{n_slots}")]
    SlotNotAllocated { slot: usize, n_slots: usize },
    /// The number of per-layer tensors passed in is wrong.
    #[error("expected one tensor per masked layer ({expected}), got {found}")]
    LayerCount { expected: usize, found: usize },
    /// A per-layer tensor has the wrong shape.
    #[error("layer {layer}: tensor has shape {found:?}, expected the weight shape {expected:?}")]
    TensorShape {
        layer: usize,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    /// A backbone entry that is not ±c_ℓ (SPEC §1.2).
    #[error(
        "masked layer {layer}: backbone entry {index} is {value}, a signed-constant backbone holds ±{c} (or 0)"
    )]
    NotSignedConstant {
        layer: usize,
        index: usize,
        value: f32,
        c: f32,
    },
    /// Layers given different numbers of score tensors.
    #[error(
        "masked layer {layer}: {found} score tensors, expected {expected} (one per slot, as layer 0)"
    )]
    SlotCount {
        layer: usize,
        expected: usize,
        found: usize,
    },
    /// `start_task` while another task is still training.
    #[error(
        "cannot start task {requested}: task {training} is still training (call task_train_end first)"
    )]
    AlreadyTraining { training: usize, requested: usize },
    /// `task_train_end` with no task training.
    #[error("task_train_end called while no task is training")]
    NotTraining,
    /// A first visit to a slot below `n_learned` under LC/BLC: the original would treat its
    /// random scores as learned and then fail its consolidation assert.
    #[error(
        "task {task} is new but below n_learned = {n_learned}: LC/BLC require new tasks in slot order (the original asserts here)"
    )]
    OutOfOrderNewTask { task: usize, n_learned: usize },
    /// `Combine::Templates { max: 0 }`: a consolidated task would have no cluster to join.
    #[error("mask templates: max must be at least 1, got 0")]
    NoTemplates,
}

/// One masked layer: its backbone, its scores per slot, and its β (LC/BLC).
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct LayerBank {
    pub(crate) weight: ArrayD<f32>,
    /// S_ℓ,k for k in 0..n_slots, each with the weight's shape.
    pub(crate) scores: Vec<ArrayD<f32>>,
    /// β_ℓ in the flat lower-triangular layout of [`ParamKey::Beta`], rows 0..n_slots.
    pub(crate) beta: Vec<f32>,
}

/// The mask bank. See the module documentation.
#[derive(Debug, Clone)]
pub struct MaskBank {
    config: MaskBankConfig,
    layers: Vec<LayerBank>,
    n_slots: usize,
    /// Tasks ever started (sorted), for the unseen-task policy.
    seen_tasks: Vec<usize>,
    /// Tasks whose first visit has ended, in order; `n_learned = trained_tasks.len()`.
    trained_tasks: Vec<usize>,
    current: Option<TrainingVisit>,
    /// Under [`Combine::Templates`]: the clusters of learned tasks, each in the order its
    /// members were consolidated; empty otherwise.
    templates: Vec<Vec<usize>>,
    /// Effective weights per slot, valid until the next mutation.
    cache: HashMap<usize, Vec<ArrayD<f32>>>,
}

/// Equality of the learning state; the effective-weight cache is not part of it.
impl PartialEq for MaskBank {
    fn eq(&self, other: &Self) -> bool {
        self.config == other.config
            && self.layers == other.layers
            && self.n_slots == other.n_slots
            && self.seen_tasks == other.seen_tasks
            && self.trained_tasks == other.trained_tasks
            && self.current == other.current
            && self.templates == other.templates
    }
}
