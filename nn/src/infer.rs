//! Inference on pinned policy snapshots: what actors and the evaluator run.
//!
//! A snapshot is immutable once taken: the effective weights `W ⊙ M_k` of every task are
//! computed when it is made, so a learner that keeps training never changes what an eval
//! point or an in-flight unroll sees (SPEC §8.1, "pinned at each eval boundary").

use std::sync::Mutex;

use ndarray::{Array1, Array2, ArrayD, ArrayView2, ArrayViewD};

use crate::arch::{MlpActorCritic, Network};
use crate::error::Result;
use crate::maskbank::{MaskBank, MaskBankError};
use crate::matmul::Threads;

/// A policy that maps observations to action logits and state values.
pub trait Policy: Send + Sync {
    /// Width of one observation row (observation plus task label).
    fn obs_dim(&self) -> usize;
    /// Number of discrete actions (the logits' width).
    fn n_actions(&self) -> usize;
    /// Logits `[B, A]` and values `[B]` of `obs` (`[B, obs_dim]`) for `task`.
    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)>;
}

/// A frozen copy of the CT-graph/Minigrid actor-critic MLP (SPEC §2.1).
///
/// Mask form: one list of effective weights per task, taken from the bank at snapshot time
/// (unseen tasks get the slot the bank's [`crate::maskbank::UnseenTaskPolicy`] names).
/// Plain form: the network's own parameters, the same for every task (the task label is part
/// of the observation).
#[derive(Debug)]
pub struct MlpSnapshot {
    /// `[task][layer]`; empty in plain form.
    effective: Vec<Vec<ArrayD<f32>>>,
    n_tasks: usize,
    obs_dim: usize,
    n_actions: usize,
    /// The forward pass keeps activations in the network's buffers, hence the lock; actors
    /// and the evaluator each hold their own snapshot, so it is never contended in practice.
    net: Mutex<MlpActorCritic>,
}

impl MlpSnapshot {
    /// Snapshot of a mask-form `net` with the masks of tasks `0..n_tasks` from `bank`.
    pub fn masked(
        bank: &MaskBank,
        net: &MlpActorCritic,
        n_tasks: usize,
    ) -> std::result::Result<Self, MaskBankError> {
        let effective = (0..n_tasks)
            .map(|task| bank.compute_effective_weights(task))
            .collect::<std::result::Result<_, _>>()?;
        Ok(Self::new(effective, n_tasks, net))
    }

    /// Snapshot of a plain-form (single-head) `net`, valid for any of `n_tasks` tasks.
    pub fn plain(net: &MlpActorCritic, n_tasks: usize) -> Self {
        Self::new(Vec::new(), n_tasks, net)
    }

    fn new(effective: Vec<Vec<ArrayD<f32>>>, n_tasks: usize, net: &MlpActorCritic) -> Self {
        let mut net = net.clone();
        // Inference batches are small (one row per env); threads would cost more than they save.
        net.set_threads(Threads::single());
        Self {
            effective,
            n_tasks,
            obs_dim: net.config().input_dim,
            n_actions: net.config().n_actions,
            net: Mutex::new(net),
        }
    }

    /// Number of tasks the snapshot answers for.
    pub fn n_tasks(&self) -> usize {
        self.n_tasks
    }
}

impl Policy for MlpSnapshot {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn n_actions(&self) -> usize {
        self.n_actions
    }

    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)> {
        if task >= self.n_tasks {
            return Err(crate::Error::value(
                "task",
                task,
                format!("the snapshot holds tasks 0..{}", self.n_tasks),
            ));
        }
        let effective: Vec<ArrayViewD<'_, f32>> = match self.effective.get(task) {
            Some(weights) => weights.iter().map(ArrayD::view).collect(),
            None => Vec::new(),
        };
        // A poisoned lock only means another thread panicked mid-forward; the buffers are
        // overwritten by the next forward, so the network is still usable.
        let mut net = self.net.lock().unwrap_or_else(|e| e.into_inner());
        let out = net.forward(&effective, obs)?;
        Ok((out.logits.to_owned(), out.value.to_owned()))
    }
}
