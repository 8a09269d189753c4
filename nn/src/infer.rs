//! Inference on pinned policy snapshots: what actors and the evaluator run.
//!
//! A snapshot is immutable once taken: the effective weights `W ⊙ M_k` of every task are
//! computed when it is made, so a learner that keeps training never changes what an eval
//! point or an in-flight unroll sees (SPEC §8.1, "pinned at each eval boundary").
//!
//! Actors, learners and the evaluator pass observations as flat rows (`[B, obs_dim]`, what
//! the environments write); [`RowNet`] adapts each architecture's inputs to them.

use std::fmt;
use std::sync::Mutex;

use ndarray::{Array1, Array2, ArrayD, ArrayView1, ArrayView2, ArrayViewD};

use crate::arch::{GaussianActorCritic, MlpActorCritic, NatureCnn, Network};
use crate::error::{Error, Result};
use crate::maskbank::{MaskBank, MaskBankError};
use crate::matmul::Threads;
use crate::normalise::Normaliser;

/// What a policy's output row parameterises.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionDist {
    /// Logits of `n` discrete actions.
    Categorical { n: usize },
    /// A diagonal Gaussian over `dim` continuous actions: the row is μ (`dim` values) then the
    /// clamped log σ (`dim` values), SPEC §2.2.
    Gaussian { dim: usize },
}

impl ActionDist {
    /// Width of the output row.
    pub fn width(self) -> usize {
        match self {
            ActionDist::Categorical { n } => n,
            ActionDist::Gaussian { dim } => 2 * dim,
        }
    }
}

/// A policy that maps observations to action logits and state values.
pub trait Policy: Send + Sync {
    /// Width of one observation row.
    fn obs_dim(&self) -> usize;
    /// Width of the output row (the number of discrete actions for a categorical policy).
    fn n_actions(&self) -> usize;
    /// What the output row parameterises.
    fn action_dist(&self) -> ActionDist {
        ActionDist::Categorical {
            n: self.n_actions(),
        }
    }
    /// The observation and reward statistics the policy was trained with, where its inputs
    /// are normalised (CW10, SPEC §3.6); callers standardise observations with them.
    fn normaliser(&self) -> Option<&Normaliser> {
        None
    }
    /// Output rows `[B, width]` (logits, or μ and log σ) and values `[B]` of `obs`
    /// (`[B, obs_dim]`, normalised where [`Policy::normaliser`] says) for `task`.
    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)>;
}

/// An actor-critic network fed with observation rows.
pub trait RowNet: Network + Clone + Send + fmt::Debug {
    /// Width of one observation row.
    fn obs_dim(&self) -> usize;
    /// Width of the output row.
    fn n_actions(&self) -> usize;
    /// What the output row parameterises.
    fn action_dist(&self) -> ActionDist {
        ActionDist::Categorical {
            n: self.n_actions(),
        }
    }
    /// Output rows `[B, width]` and values `[B]`, keeping what `backward_rows` needs.
    fn forward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>)>;
    /// Gradients of the last forward given dL/dlogits and dL/dV (kept in `grads()`).
    fn backward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_logits: ArrayView2<'_, f32>,
        d_values: ArrayView1<'_, f32>,
    ) -> Result<()>;
    /// Readies a copy that will only run forward passes (snapshots), where an architecture
    /// has a faster way to run them that keeps nothing for `backward_rows`.
    fn prepare_for_inference(&mut self) {}
}

/// CT-graph / Minigrid rows: observation ++ one-hot task label (SPEC §2.1).
impl RowNet for MlpActorCritic {
    fn obs_dim(&self) -> usize {
        self.config().input_dim
    }

    fn n_actions(&self) -> usize {
        self.config().n_actions
    }

    fn forward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>)> {
        let out = self.forward(effective, obs)?;
        Ok((out.logits.to_owned(), out.value.to_owned()))
    }

    fn backward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_logits: ArrayView2<'_, f32>,
        d_values: ArrayView1<'_, f32>,
    ) -> Result<()> {
        self.backward(effective, d_logits, d_values).map(|_| ())
    }
}

/// ProcGen rows (`envs::procgen::curriculum::WithPrevious`): the 64×64×3 frame in HWC order
/// with values 0..255, then the previous reward and the previous action (SPEC §2.3, §4.2).
impl RowNet for NatureCnn {
    fn obs_dim(&self) -> usize {
        let c = self.config();
        c.in_channels * c.image_size * c.image_size + 2
    }

    fn n_actions(&self) -> usize {
        self.config().n_actions
    }

    fn forward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>)> {
        let dim = RowNet::obs_dim(self);
        crate::error::check_shape("procgen observation rows", obs.shape(), &[obs.nrows(), dim])?;
        let (c, side) = (self.config().in_channels, self.config().image_size);
        let b = obs.nrows();
        let frame = c * side * side;
        let mut prev_reward = Array1::<f32>::zeros(b);
        let mut prev_action = vec![0usize; b];
        for (i, row) in obs.rows().into_iter().enumerate() {
            prev_reward[i] = row[frame];
            let a = row[frame + 1];
            if !(a >= 0.0 && a.fract() == 0.0) {
                return Err(Error::value(
                    "previous action",
                    a,
                    "must be a non-negative integer",
                ));
            }
            prev_action[i] = a as usize;
        }
        let out = self.forward_hwc_rows(effective, obs, prev_reward.view(), &prev_action)?;
        Ok((out.logits.to_owned(), out.value.to_owned()))
    }

    fn backward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_logits: ArrayView2<'_, f32>,
        d_values: ArrayView1<'_, f32>,
    ) -> Result<()> {
        self.backward(effective, d_logits, d_values).map(|_| ())
    }

    fn prepare_for_inference(&mut self) {
        self.set_inference_only(true);
        // A snapshot's weights never change.
        self.set_pinned_weights(true);
    }
}

/// Continual World rows: normalised observation ++ one-hot task label (SPEC §2.2); the output
/// row is μ then the clamped log σ, and its gradient row is ∂L/∂μ then ∂L/∂log σ.
impl RowNet for GaussianActorCritic {
    fn obs_dim(&self) -> usize {
        self.config().input_dim
    }

    fn n_actions(&self) -> usize {
        2 * self.config().action_dim
    }

    fn action_dist(&self) -> ActionDist {
        ActionDist::Gaussian {
            dim: self.config().action_dim,
        }
    }

    fn forward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>)> {
        let out = self.forward(effective, obs)?;
        let dist = ndarray::concatenate(ndarray::Axis(1), &[out.mean, out.log_std])
            .expect("mean and log-std have one shape");
        Ok((dist, out.value.to_owned()))
    }

    fn backward_rows(
        &mut self,
        effective: &[ArrayViewD<'_, f32>],
        d_rows: ArrayView2<'_, f32>,
        d_values: ArrayView1<'_, f32>,
    ) -> Result<()> {
        let dim = self.config().action_dim;
        crate::error::check_shape(
            "gaussian output gradients",
            d_rows.shape(),
            &[d_rows.nrows(), 2 * dim],
        )?;
        let (d_mean, d_log_std) = d_rows.split_at(ndarray::Axis(1), dim);
        self.backward(effective, d_mean, d_log_std, d_values)
            .map(|_| ())
    }
}

/// A policy whose inputs are normalised with `normaliser`'s statistics (pinned with it).
pub struct NormalisedPolicy {
    pub inner: std::sync::Arc<dyn Policy>,
    pub normaliser: Normaliser,
}

impl Policy for NormalisedPolicy {
    fn obs_dim(&self) -> usize {
        self.inner.obs_dim()
    }

    fn n_actions(&self) -> usize {
        self.inner.n_actions()
    }

    fn action_dist(&self) -> ActionDist {
        self.inner.action_dist()
    }

    fn normaliser(&self) -> Option<&Normaliser> {
        Some(&self.normaliser)
    }

    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)> {
        self.inner.infer(task, obs)
    }
}

/// A frozen copy of a [`RowNet`].
///
/// Mask form: one list of effective weights per curriculum task, taken from the bank at
/// snapshot time from the task's mask slot (unseen slots as the bank's
/// [`crate::maskbank::UnseenTaskPolicy`] says). Plain form: the network's own parameters, the
/// same for every task (the CT/MG task label is part of the observation).
#[derive(Debug)]
pub struct NetSnapshot<N: RowNet> {
    /// `[task][layer]` (`None`: the snapshot was not given that task's weights); empty in
    /// plain form.
    effective: Vec<Option<Vec<ArrayD<f32>>>>,
    n_tasks: usize,
    obs_dim: usize,
    n_actions: usize,
    action_dist: ActionDist,
    normaliser: Option<Normaliser>,
    /// The forward pass keeps activations in the network's buffers, hence the lock; actors
    /// and the evaluator each hold their own snapshot, so it is rarely contended.
    net: Mutex<N>,
}

/// The CT-graph / Minigrid MLP snapshot.
pub type MlpSnapshot = NetSnapshot<MlpActorCritic>;

impl<N: RowNet> NetSnapshot<N> {
    /// Snapshot of a mask-form `net` with the masks of tasks `0..n_tasks` from `bank`.
    pub fn masked(
        bank: &MaskBank,
        net: &N,
        n_tasks: usize,
    ) -> std::result::Result<Self, MaskBankError> {
        let tasks: Vec<(usize, usize)> = (0..n_tasks).map(|k| (k, k)).collect();
        Self::masked_slots(bank, net, n_tasks, &tasks)
    }

    /// As [`NetSnapshot::masked`], for the curriculum tasks of `tasks` only, given as
    /// `(task, bank slot)` (ProcGen: a game's train and test task share one slot); the other
    /// tasks of `0..n_tasks` answer with an error. Each slot's effective weights are computed
    /// once: an actor needs only the trained task's, after every learner step.
    pub fn masked_slots(
        bank: &MaskBank,
        net: &N,
        n_tasks: usize,
        tasks: &[(usize, usize)],
    ) -> std::result::Result<Self, MaskBankError> {
        let mut effective: Vec<Option<Vec<ArrayD<f32>>>> = vec![None; n_tasks];
        for (i, &(task, slot)) in tasks.iter().enumerate() {
            assert!(task < n_tasks, "task {task} of a {n_tasks}-task snapshot");
            let weights = match tasks[..i].iter().find(|&&(_, s)| s == slot) {
                Some(&(twin, _)) => effective[twin].clone().expect("filled at its turn"),
                None => bank.compute_effective_weights(slot)?,
            };
            effective[task] = Some(weights);
        }
        Ok(Self::new(effective, n_tasks, net))
    }

    /// Snapshot of a mask-form `net` from effective weights received for some of the tasks
    /// `0..n_tasks` (`(task, [layer])`); the others answer with an error.
    pub fn for_tasks(
        net: &N,
        n_tasks: usize,
        weights: Vec<(usize, Vec<ArrayD<f32>>)>,
    ) -> Result<Self> {
        let shapes = net.masked_shapes();
        let mut effective = vec![None; n_tasks];
        for (task, layers) in weights {
            if task >= n_tasks {
                return Err(Error::value(
                    "task",
                    task,
                    format!("the curriculum has tasks 0..{n_tasks}"),
                ));
            }
            if layers.len() != shapes.len() {
                return Err(Error::count(
                    "effective weights",
                    layers.len(),
                    shapes.len(),
                ));
            }
            for (w, shape) in layers.iter().zip(&shapes) {
                crate::error::check_shape("effective weight", w.shape(), shape)?;
            }
            effective[task] = Some(layers);
        }
        Ok(Self::new(effective, n_tasks, net))
    }

    /// Snapshot of a plain-form (single-head) `net`, valid for any of `n_tasks` tasks.
    pub fn plain(net: &N, n_tasks: usize) -> Self {
        Self::new(Vec::new(), n_tasks, net)
    }

    fn new(effective: Vec<Option<Vec<ArrayD<f32>>>>, n_tasks: usize, net: &N) -> Self {
        let mut net = net.clone();
        // Inference batches are small (one row per env); threads would cost more than they save.
        net.set_threads(Threads::single());
        net.set_team(None);
        net.prepare_for_inference();
        Self {
            effective,
            n_tasks,
            obs_dim: RowNet::obs_dim(&net),
            n_actions: RowNet::n_actions(&net),
            action_dist: RowNet::action_dist(&net),
            normaliser: None,
            net: Mutex::new(net),
        }
    }

    /// Number of tasks the snapshot answers for.
    pub fn n_tasks(&self) -> usize {
        self.n_tasks
    }

    /// The snapshot with the observation statistics its inputs are normalised with.
    pub fn with_normaliser(mut self, normaliser: Option<Normaliser>) -> Self {
        self.normaliser = normaliser;
        self
    }
}

impl<N: RowNet> Policy for NetSnapshot<N> {
    fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    fn n_actions(&self) -> usize {
        self.n_actions
    }

    fn action_dist(&self) -> ActionDist {
        self.action_dist
    }

    fn normaliser(&self) -> Option<&Normaliser> {
        self.normaliser.as_ref()
    }

    fn infer(&self, task: usize, obs: ArrayView2<'_, f32>) -> Result<(Array2<f32>, Array1<f32>)> {
        if task >= self.n_tasks {
            return Err(Error::value(
                "task",
                task,
                format!("the snapshot holds tasks 0..{}", self.n_tasks),
            ));
        }
        let effective: Vec<ArrayViewD<'_, f32>> = match self.effective.get(task) {
            Some(Some(weights)) => weights.iter().map(ArrayD::view).collect(),
            Some(None) => {
                return Err(Error::value(
                    "task",
                    task,
                    "this snapshot was sent without that task's weights",
                ));
            }
            None => Vec::new(),
        };
        // A poisoned lock only means another thread panicked mid-forward; the buffers are
        // overwritten by the next forward, so the network is still usable.
        let mut net = self.net.lock().unwrap_or_else(|e| e.into_inner());
        // A multi-head plain network (EWC_MH) acts with the task's own heads.
        if net.n_heads() > 1 {
            net.select_head(task)?;
        }
        net.forward_rows(&effective, obs)
    }
}
