//! The networks a learner trains, behind [`TrainablePolicy`]: the mask-form MLP with its
//! mask bank (MASK RI / LC / BLC) and the plain MLP of the PPO baseline (SPEC §2.1, §5.1).
//!
//! One optimiser lives for the whole run (SPEC §3.4), as in mask-lrl.

use std::sync::Arc;

use ndarray::{Array1, Array2, ArrayD, ArrayView2, ArrayViewMutD};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use nn::arch::{
    CwConfig, GaussianActorCritic, MlpActorCritic, MlpConfig, NatureCnn, NatureCnnConfig,
};
use nn::maskbank::{Combine, MaskBank, MaskBankConfig, MaskKind, MaskMethod, UnseenTaskPolicy};
use nn::optim::{Adam, AdamConfig, ParamGrad, Rmsprop, RmspropConfig, all_params, clip_grad_norm};
use nn::policy::{MaskedPolicy, ZeroGrad};
use nn::wire::PolicyWeights;
use nn::{NetSnapshot, NormalisedPolicy, Normaliser, Policy, RowNet, Threads};

use crate::checkpoint::{OptimiserState, TrainerState};
use crate::config::{ImpalaRunConfig, MaskKindConfig, Method, OptimizerKind, PpoConfig};
use crate::losses::OutputGrads;
use crate::{Error, ErrorKind};

/// What the PPO update and the run loop need from a network.
pub trait TrainablePolicy {
    /// Forward pass of `obs` `[B, D]` on `task`, keeping what [`Self::backward`] needs.
    /// Returns logits `[B, A]` and values `[B]`.
    fn forward_train(
        &mut self,
        task: usize,
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>), Error>;
    /// The parameter gradients of the last `forward_train`, given dL/dlogits and dL/dV.
    fn backward(&mut self, grads: &OutputGrads) -> Result<(), Error>;
    /// Clips the global gradient norm to `max_grad_norm` (PyTorch semantics), steps the
    /// optimiser and drops the gradients. Returns the norm before clipping.
    fn step(&mut self, max_grad_norm: f32) -> Result<f32, Error>;
    /// Task-start event: the curriculum switches training to `task`.
    fn start_task(&mut self, task: usize) -> Result<(), Error>;
    /// Task-end event (mask consolidation, SPEC §1.7).
    fn end_task(&mut self) -> Result<(), Error>;
    /// A plain network's parameters and the gradients of its last backward (mutable), in
    /// [`nn::arch::Network::params`] order, for a method's penalty (EWC); `None` in mask form.
    fn plain_params(&mut self) -> Option<ParamsAndGrads<'_>> {
        None
    }
    /// An immutable copy for acting and evaluating curriculum `tasks` (of `0..n_tasks`; the
    /// others answer with an error). Mask methods compute each mask slot's effective weights
    /// once: actors need the trained task's after every learner step, the evaluator every
    /// task's at eval points only.
    fn snapshot(&self, n_tasks: usize, tasks: &[usize]) -> Result<Arc<dyn Policy>, Error>;
    /// The weights of curriculum `tasks` for another process (`nn::wire`): bit-packed
    /// binary masks, float effective weights, or the plain network's parameters.
    fn publish(&self, tasks: &[usize]) -> Result<PolicyWeights, Error>;
    /// The snapshot that `weights` (from [`Self::publish`] of a trainer of the same config)
    /// describe: what a remote actor or evaluator acts with.
    fn snapshot_from(
        &self,
        weights: PolicyWeights,
        n_tasks: usize,
    ) -> Result<Arc<dyn Policy>, Error>;
    /// The snapshot the evaluator evaluates `tasks` with where it is not the acting one
    /// ([`Self::snapshot`]): Progress & Compress evaluates its knowledge base while its
    /// actors act with the active column. `None`: the acting snapshot.
    fn eval_snapshot(
        &self,
        _n_tasks: usize,
        _tasks: &[usize],
    ) -> Result<Option<Arc<dyn Policy>>, Error> {
        Ok(None)
    }
    /// The weights a remote evaluator rebuilds [`Self::eval_snapshot`] from (through
    /// [`Self::snapshot_from`]); `None`: those of [`Self::publish`].
    fn publish_eval(&self, _tasks: &[usize]) -> Result<Option<PolicyWeights>, Error> {
        Ok(None)
    }
    /// The names of the tensors that the evaluated weights ([`Self::publish_eval`], else
    /// [`Self::publish`]) hold, in their order: the masked layers' (`l1`, …, `critic`) for a
    /// mask method, the parameters' (`l1.weight`, `l1.bias`, …) for a plain network.
    fn evaluated_weight_names(&self) -> Vec<String>;
    /// Progress & Compress's two columns, for its method ([`crate::pnc`]); `None` for every
    /// other network.
    fn progress_compress(&mut self) -> Option<&mut crate::pnc::PncTrainer> {
        None
    }
    /// Sets the optimiser's learning rate (IMPALA's per-task schedule).
    fn set_lr(&mut self, lr: f32) -> Result<(), Error>;
    /// The learning state, for a checkpoint.
    fn state(&self) -> TrainerState;
    /// Continues from a checkpoint's state (same method, shapes and optimiser).
    fn restore(&mut self, state: TrainerState) -> Result<(), Error>;
    /// The observation and reward statistics of a normalised run ([`Normalised`]).
    fn normaliser(&self) -> Option<&Normaliser> {
        None
    }
    /// Adopts the statistics an actor counted with its rollout: published with the next
    /// policy, checkpointed. Only a normalised run takes them.
    fn set_normaliser(&mut self, _normaliser: Normaliser) -> Result<(), Error> {
        Err(ErrorKind::Network(
            "an unroll carries normaliser statistics, but the run does not normalise".into(),
        )
        .into())
    }
}

/// A plain network's parameters and, mutable, the gradients of its last backward.
pub type ParamsAndGrads<'a> = (&'a [ArrayD<f32>], &'a mut [ArrayD<f32>]);

/// The optimiser of a run.
#[derive(Debug)]
pub enum Optimiser {
    /// RMSprop, and whether tasks are revisited (see [`Optimiser::zero_grad`]).
    Rmsprop(Rmsprop, bool),
    Adam(Adam),
}

/// Which optimiser a run uses, with its hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OptimiserSpec {
    pub kind: OptimizerKind,
    pub lr: f32,
    /// RMSprop α (ignored by Adam).
    pub rmsprop_alpha: f32,
    pub eps: f32,
    /// Whether a task is trained again after other tasks (ProcGen cycles): then PyTorch
    /// 1.12's zero-gradient semantics are kept exactly (see [`Optimiser::zero_grad`]).
    pub revisits: bool,
}

impl From<&PpoConfig> for OptimiserSpec {
    fn from(c: &PpoConfig) -> Self {
        Self {
            kind: c.optimizer,
            lr: c.lr,
            rmsprop_alpha: c.rmsprop_alpha,
            eps: c.eps,
            revisits: false,
        }
    }
}

impl From<&ImpalaRunConfig> for OptimiserSpec {
    /// IMPALA always uses RMSprop (SPEC §4.6).
    fn from(c: &ImpalaRunConfig) -> Self {
        Self {
            kind: OptimizerKind::Rmsprop,
            lr: c.lr,
            rmsprop_alpha: c.rmsprop_alpha,
            eps: c.eps,
            revisits: false,
        }
    }
}

impl Optimiser {
    /// The optimiser `spec` names, with its learning rate and ε.
    pub fn new(spec: impl Into<OptimiserSpec>) -> Result<Self, Error> {
        let cfg = spec.into();
        Ok(match cfg.kind {
            OptimizerKind::Rmsprop => Optimiser::Rmsprop(
                Rmsprop::new(RmspropConfig {
                    lr: cfg.lr,
                    alpha: cfg.rmsprop_alpha,
                    eps: cfg.eps,
                })?,
                cfg.revisits,
            ),
            OptimizerKind::Adam => Optimiser::Adam(Adam::new(AdamConfig {
                lr: cfg.lr,
                eps: cfg.eps,
                ..AdamConfig::cw10()
            })?),
        })
    }

    /// Which parameters a step sees. PyTorch 1.12 keeps a zero gradient on every parameter
    /// that ever had one, so old tasks' scores are still stepped (SPEC §3.5, §4.6). Under
    /// RMSprop a zero gradient leaves the parameter unchanged and only decays its square
    /// average, which matters only if the task is trained again: without revisits, stepping
    /// only this step's gradients gives the same parameters at a fraction of the cost. With
    /// revisits (ProcGen cycles), and always under Adam (whose moments keep moving such a
    /// parameter), the faithful behaviour is kept.
    fn zero_grad(&self) -> ZeroGrad {
        match self {
            Optimiser::Rmsprop(_, false) => ZeroGrad::SetToNone,
            Optimiser::Rmsprop(_, true) | Optimiser::Adam(_) => ZeroGrad::Retain,
        }
    }

    fn set_lr(&mut self, lr: f32) -> Result<(), Error> {
        match self {
            Optimiser::Rmsprop(o, _) => o.set_lr(lr)?,
            Optimiser::Adam(o) => o.set_lr(lr)?,
        }
        Ok(())
    }

    fn state(&self) -> OptimiserState {
        match self {
            Optimiser::Rmsprop(o, _) => OptimiserState::Rmsprop(o.state().to_vec()),
            Optimiser::Adam(o) => OptimiserState::Adam(o.state().to_vec()),
        }
    }

    fn restore(&mut self, state: OptimiserState) -> Result<(), Error> {
        match (self, state) {
            (Optimiser::Rmsprop(o, _), OptimiserState::Rmsprop(s)) => o.load_state(s),
            (Optimiser::Adam(o), OptimiserState::Adam(s)) => o.load_state(s),
            _ => {
                return Err(ErrorKind::Network(
                    "the checkpoint's optimiser is not the config's".into(),
                )
                .into());
            }
        }
        Ok(())
    }

    fn step<'a>(&mut self, params: impl IntoIterator<Item = ParamGrad<'a>>) -> Result<(), Error> {
        match self {
            Optimiser::Rmsprop(o, _) => o.step(params)?,
            Optimiser::Adam(o) => o.step(params)?,
        }
        Ok(())
    }
}

/// How a mask method's bank forms its masks: the binarisation and, for LC/BLC, what a new
/// task is combined with. A bare [`MaskKindConfig`] means the paper's combination.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MaskOptions {
    pub kind: MaskKindConfig,
    pub combine: Combine,
}

impl From<MaskKindConfig> for MaskOptions {
    fn from(kind: MaskKindConfig) -> Self {
        MaskOptions {
            kind,
            combine: Combine::AllMasks,
        }
    }
}

/// Builds the network and optimiser for `method` on observations of width `obs_dim` (a
/// curriculum of `n_tasks` tasks: EWC_MH has a head set per task).
pub fn for_method(
    method: Method,
    mask: impl Into<MaskOptions>,
    (obs_dim, n_actions, n_tasks): (usize, usize, usize),
    seed: u64,
    optimiser: impl Into<OptimiserSpec>,
) -> Result<Box<dyn TrainablePolicy + Send>, Error> {
    let config = MlpConfig {
        n_actions,
        ..MlpConfig::ctgraph_minigrid(obs_dim)
    };
    let optimiser = Optimiser::new(optimiser)?;
    let Some(mask_method) = mask_method(method) else {
        let mut rng = Pcg64::seed_from_u64(seed);
        let net = MlpActorCritic::plain(config, method.heads(n_tasks), &mut rng)?;
        return Ok(Box::new(Plain::new(net, optimiser)));
    };
    let bank = ppo_code_bank(mask_method, mask.into(), seed);
    let net = MlpActorCritic::masked(config)?;
    Ok(Box::new(Masked::new(net, bank, optimiser, Vec::new())?))
}

/// Builds the ProcGen Nature CNN (SPEC §2.3) and optimiser for `method`. Curriculum task k
/// trains and evaluates with the mask of task `slots[k]` (a game's train and test task share
/// one); as the ProcGen code, an unseen task uses its own slot and β rows start at zero.
pub fn for_procgen(
    method: Method,
    mask: impl Into<MaskOptions>,
    seed: u64,
    optimiser: impl Into<OptimiserSpec>,
    slots: Vec<usize>,
) -> Result<Box<dyn TrainablePolicy + Send>, Error> {
    let config = NatureCnnConfig::procgen();
    let optimiser = Optimiser::new(optimiser)?;
    let Some(mask_method) = mask_method(method) else {
        let mut rng = Pcg64::seed_from_u64(seed);
        let net = NatureCnn::plain(config, 1, &mut rng)?;
        // The conv net's batch-640 products on every core, as the masked trainer's.
        let plain = Plain::new(net, optimiser).with_threads(Threads::all_cores());
        return Ok(Box::new(plain));
    };
    let mask = mask.into();
    let bank = MaskBankConfig {
        method: mask_method,
        kind: mask_kind_of(mask.kind),
        seed,
        unseen_task_policy: UnseenTaskPolicy::OwnSlot,
        init_beta_on_new_task: false,
        combine: mask.combine,
    };
    let net = NatureCnn::masked(config)?;
    Ok(Box::new(Masked::new(net, bank, optimiser, slots)?))
}

/// Builds the Continual World Gaussian actor-critic (SPEC §2.2) and optimiser for `method`
/// on observations of width `obs_dim` (39 features and the one-hot label) with `action_dim`
/// actions; EWC_MH has a mean, log-std and value head per task. As mask-lrl's PPO code,
/// unseen tasks use mask 0 and new tasks initialise their β row.
pub fn for_cw(
    method: Method,
    mask: impl Into<MaskOptions>,
    (obs_dim, action_dim, n_tasks): (usize, usize, usize),
    seed: u64,
    optimiser: impl Into<OptimiserSpec>,
) -> Result<Box<dyn TrainablePolicy + Send>, Error> {
    let config = CwConfig {
        input_dim: obs_dim,
        action_dim,
        ..CwConfig::cw10()
    };
    let optimiser = Optimiser::new(optimiser)?;
    let Some(mask_method) = mask_method(method) else {
        let mut rng = Pcg64::seed_from_u64(seed);
        let net = GaussianActorCritic::plain(config, method.heads(n_tasks), &mut rng)?;
        return Ok(Box::new(Plain::new(net, optimiser)));
    };
    let bank = ppo_code_bank(mask_method, mask.into(), seed);
    let net = GaussianActorCritic::masked(config)?;
    Ok(Box::new(Masked::new(net, bank, optimiser, Vec::new())?))
}

/// A trainer whose inputs are normalised with running statistics (CW10, SPEC §3.6): the
/// statistics the actors count come back with their unrolls, and travel with every snapshot,
/// publication and checkpoint of the policy; the network is `inner`'s.
pub struct Normalised {
    inner: Box<dyn TrainablePolicy + Send>,
    normaliser: Normaliser,
}

impl Normalised {
    /// `inner` with fresh statistics over the first `features` observation values.
    pub fn new(inner: Box<dyn TrainablePolicy + Send>, features: usize) -> Self {
        Self {
            inner,
            normaliser: Normaliser::new(features),
        }
    }
}

impl TrainablePolicy for Normalised {
    fn forward_train(
        &mut self,
        task: usize,
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>), Error> {
        self.inner.forward_train(task, obs)
    }

    fn backward(&mut self, grads: &OutputGrads) -> Result<(), Error> {
        self.inner.backward(grads)
    }

    fn step(&mut self, max_grad_norm: f32) -> Result<f32, Error> {
        self.inner.step(max_grad_norm)
    }

    fn start_task(&mut self, task: usize) -> Result<(), Error> {
        self.inner.start_task(task)
    }

    fn end_task(&mut self) -> Result<(), Error> {
        self.inner.end_task()
    }

    fn plain_params(&mut self) -> Option<ParamsAndGrads<'_>> {
        self.inner.plain_params()
    }

    fn eval_snapshot(
        &self,
        n_tasks: usize,
        tasks: &[usize],
    ) -> Result<Option<Arc<dyn Policy>>, Error> {
        let Some(inner) = self.inner.eval_snapshot(n_tasks, tasks)? else {
            return Ok(None);
        };
        Ok(Some(Arc::new(NormalisedPolicy {
            inner,
            normaliser: self.normaliser.clone(),
        })))
    }

    fn evaluated_weight_names(&self) -> Vec<String> {
        self.inner.evaluated_weight_names()
    }

    fn publish_eval(&self, tasks: &[usize]) -> Result<Option<PolicyWeights>, Error> {
        Ok(self
            .inner
            .publish_eval(tasks)?
            .map(|weights| PolicyWeights::Normalised {
                normaliser: self.normaliser.clone(),
                weights: Box::new(weights),
            }))
    }

    fn progress_compress(&mut self) -> Option<&mut crate::pnc::PncTrainer> {
        self.inner.progress_compress()
    }

    fn snapshot(&self, n_tasks: usize, tasks: &[usize]) -> Result<Arc<dyn Policy>, Error> {
        Ok(Arc::new(NormalisedPolicy {
            inner: self.inner.snapshot(n_tasks, tasks)?,
            normaliser: self.normaliser.clone(),
        }))
    }

    fn publish(&self, tasks: &[usize]) -> Result<PolicyWeights, Error> {
        Ok(self
            .inner
            .publish(tasks)?
            .with_normaliser(Some(self.normaliser.clone())))
    }

    fn snapshot_from(
        &self,
        weights: PolicyWeights,
        n_tasks: usize,
    ) -> Result<Arc<dyn Policy>, Error> {
        let (weights, normaliser) = weights.split_normaliser();
        let Some(normaliser) = normaliser else {
            return Err(ErrorKind::Network(
                "weights without normaliser statistics were sent to a normalised run".into(),
            )
            .into());
        };
        self.check_width(&normaliser)?;
        Ok(Arc::new(NormalisedPolicy {
            inner: self.inner.snapshot_from(weights, n_tasks)?,
            normaliser,
        }))
    }

    fn set_lr(&mut self, lr: f32) -> Result<(), Error> {
        self.inner.set_lr(lr)
    }

    fn state(&self) -> TrainerState {
        TrainerState {
            normaliser: Some(self.normaliser.clone()),
            ..self.inner.state()
        }
    }

    fn restore(&mut self, mut state: TrainerState) -> Result<(), Error> {
        let Some(normaliser) = state.normaliser.take() else {
            return Err(ErrorKind::Network(
                "the checkpoint holds no normaliser statistics, but the run normalises".into(),
            )
            .into());
        };
        self.check_width(&normaliser)?;
        self.inner.restore(state)?;
        self.normaliser = normaliser;
        Ok(())
    }

    fn normaliser(&self) -> Option<&Normaliser> {
        Some(&self.normaliser)
    }

    fn set_normaliser(&mut self, normaliser: Normaliser) -> Result<(), Error> {
        self.check_width(&normaliser)?;
        self.normaliser = normaliser;
        Ok(())
    }
}

impl Normalised {
    fn check_width(&self, n: &Normaliser) -> Result<(), Error> {
        let want = self.normaliser.obs.width();
        if n.obs.width() != want {
            return Err(ErrorKind::Network(format!(
                "normaliser statistics over {} features; the run normalises {want}",
                n.obs.width()
            ))
            .into());
        }
        Ok(())
    }
}

/// The bank of mask-lrl's PPO code (CT, MG, CW10): unseen tasks use mask 0, new tasks
/// initialise their β row.
fn ppo_code_bank(method: MaskMethod, mask: MaskOptions, seed: u64) -> MaskBankConfig {
    MaskBankConfig {
        method,
        kind: mask_kind_of(mask.kind),
        seed,
        unseen_task_policy: UnseenTaskPolicy::MaskZero,
        init_beta_on_new_task: true,
        combine: mask.combine,
    }
}

fn mask_method(method: Method) -> Option<MaskMethod> {
    match method {
        Method::Ppo => None,
        Method::MaskRi => Some(MaskMethod::Ri),
        Method::MaskLc => Some(MaskMethod::Lc),
        Method::MaskBlc => Some(MaskMethod::Blc),
        Method::EwcSh | Method::EwcMh | Method::OnlineEwc | Method::Clear | Method::Pnc => None,
    }
}

fn mask_kind_of(kind: MaskKindConfig) -> MaskKind {
    match kind {
        MaskKindConfig::Binary => MaskKind::Binary,
        MaskKindConfig::Continuous => MaskKind::Continuous,
    }
}

/// A mask-form network and its mask bank; only the current task's scores and β row train.
#[derive(Debug)]
pub struct Masked<N: RowNet> {
    policy: MaskedPolicy<N>,
    optimiser: Optimiser,
    /// The bank task of the last backward pass not yet stepped.
    backward_of: Option<usize>,
    /// The bank task (mask slot) being trained.
    task: Option<usize>,
    /// Curriculum task → bank task; empty means the identity.
    slots: Vec<usize>,
}

impl<N: RowNet> Masked<N> {
    pub fn new(
        net: N,
        bank: MaskBankConfig,
        optimiser: Optimiser,
        slots: Vec<usize>,
    ) -> Result<Self, Error> {
        let policy = MaskedPolicy::new(net, bank).map_err(policy_error)?;
        Ok(Self::from_policy(policy, optimiser, slots))
    }

    /// A trainer over a bank made elsewhere ([`nn::maskbank::MaskBank::from_tensors`]: the
    /// original's tensors, a golden vector) instead of one drawn from its config's seed.
    pub fn from_bank(
        net: N,
        bank: MaskBank,
        optimiser: Optimiser,
        slots: Vec<usize>,
    ) -> Result<Self, Error> {
        let policy = MaskedPolicy::from_parts(bank, net).map_err(policy_error)?;
        Ok(Self::from_policy(policy, optimiser, slots))
    }

    fn from_policy(mut policy: MaskedPolicy<N>, optimiser: Optimiser, slots: Vec<usize>) -> Self {
        // The learner's products on every core: the conv net's batch-640 step 106 → 63 ms
        // (`bench nn`), a ProcGen two-task run with one gRPC actor on this 2-core machine
        // 81 → 71 s; the MLP's batch-8 products take the short kernels, which share out to
        // the team instead.
        policy.net_mut().set_threads(Threads::all_cores());
        // The bank's passes stream every score set of the step from L3; a second core
        // adds its own bandwidth (CT8 LC batch-8 step: 180 → 143 µs at task 7).
        policy.set_step_threads(Threads::all_cores());
        Self {
            policy,
            optimiser,
            backward_of: None,
            task: None,
            slots,
        }
    }

    /// The policy, for snapshots to disk and inspection.
    pub fn policy(&self) -> &MaskedPolicy<N> {
        &self.policy
    }

    /// The bank task of curriculum task `task`.
    fn slot(&self, task: usize) -> usize {
        self.slots.get(task).copied().unwrap_or(task)
    }

    fn current_task(&self, task: usize) -> Result<usize, Error> {
        let task = self.slot(task);
        match self.task {
            Some(t) if t == task => Ok(t),
            other => Err(ErrorKind::Parameter {
                field: "task",
                value: task as f64,
                rule: if other.is_some() {
                    "is not the task being trained"
                } else {
                    "no task is being trained (start_task first)"
                },
            }
            .into()),
        }
    }
}

impl<N: RowNet + Sync + 'static> TrainablePolicy for Masked<N> {
    fn forward_train(
        &mut self,
        task: usize,
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>), Error> {
        let task = self.current_task(task)?;
        let (effective, net) = self.policy.split(task).map_err(policy_error)?;
        Ok(net.forward_rows(&effective, obs)?)
    }

    fn backward(&mut self, grads: &OutputGrads) -> Result<(), Error> {
        let task = self.task.ok_or(ErrorKind::Parameter {
            field: "task",
            value: f64::NAN,
            rule: "no task is being trained (start_task first)",
        })?;
        let (effective, net) = self.policy.split(task).map_err(policy_error)?;
        net.backward_rows(&effective, grads.d_logits.view(), grads.d_values.view())?;
        self.backward_of = Some(task);
        Ok(())
    }

    fn step(&mut self, max_grad_norm: f32) -> Result<f32, Error> {
        let Some(task) = self.backward_of.take() else {
            return Err(ErrorKind::Parameter {
                field: "step",
                value: f64::NAN,
                rule: "called without a backward pass since the last step",
            }
            .into());
        };
        let zero_grad = self.optimiser.zero_grad();
        if let Optimiser::Rmsprop(rmsprop, _) = &mut self.optimiser {
            // The fused path (same numbers).
            return self
                .policy
                .rmsprop_step(task, rmsprop, max_grad_norm, zero_grad)
                .map_err(policy_error);
        }
        let mut grads = self.policy.mask_grads(task).map_err(policy_error)?;
        let norm = {
            let mut views: Vec<ArrayViewMutD<'_, f32>> = grads
                .iter_mut()
                .map(|(_, g)| ndarray::ArrayViewMut1::from(g).into_dyn())
                .collect();
            clip_grad_norm(&mut views, max_grad_norm)?
        };
        let zero_grad = self.optimiser.zero_grad();
        let mut steps = self
            .policy
            .optimiser_inputs(&grads, zero_grad)
            .map_err(policy_error)?;
        self.optimiser.step(
            steps
                .iter_mut()
                .map(|s| ParamGrad::new(s.id, s.param.view_mut(), s.grad.view())),
        )?;
        Ok(norm)
    }

    fn start_task(&mut self, task: usize) -> Result<(), Error> {
        let slot = self.slot(task);
        self.policy
            .bank_mut()
            .start_task(slot)
            .map_err(|e| policy_error(e.into()))?;
        self.task = Some(slot);
        Ok(())
    }

    fn end_task(&mut self) -> Result<(), Error> {
        self.policy
            .bank_mut()
            .task_train_end()
            .map_err(|e| policy_error(e.into()))?;
        self.task = None;
        Ok(())
    }

    fn snapshot(&self, n_tasks: usize, tasks: &[usize]) -> Result<Arc<dyn Policy>, Error> {
        let slots: Vec<(usize, usize)> = tasks.iter().map(|&k| (k, self.slot(k))).collect();
        let snap =
            NetSnapshot::masked_slots(self.policy.bank(), self.policy.net(), n_tasks, &slots)
                .map_err(|e| policy_error(e.into()))?;
        Ok(Arc::new(snap))
    }

    fn publish(&self, tasks: &[usize]) -> Result<PolicyWeights, Error> {
        let slots: Vec<usize> = tasks.iter().map(|&k| self.slot(k)).collect();
        Ok(PolicyWeights::from_bank(self.policy.bank(), tasks, &slots)?)
    }

    fn evaluated_weight_names(&self) -> Vec<String> {
        self.policy.net().masked_names()
    }

    fn snapshot_from(
        &self,
        weights: PolicyWeights,
        n_tasks: usize,
    ) -> Result<Arc<dyn Policy>, Error> {
        if matches!(weights, PolicyWeights::Plain { .. }) {
            return Err(ErrorKind::Network(
                "plain-network weights were sent to a mask-method actor".into(),
            )
            .into());
        }
        Ok(Arc::new(weights.into_snapshot(self.policy.net(), n_tasks)?))
    }

    fn set_lr(&mut self, lr: f32) -> Result<(), Error> {
        self.optimiser.set_lr(lr)
    }

    fn state(&self) -> TrainerState {
        TrainerState {
            bank: Some(self.policy.bank().clone()),
            net_params: Vec::new(),
            optimiser: self.optimiser.state(),
            ever_had_grad: self.policy.ever_had_grad().iter().copied().collect(),
            normaliser: None,
        }
    }

    fn restore(&mut self, state: TrainerState) -> Result<(), Error> {
        let Some(bank) = state.bank else {
            return Err(ErrorKind::Network(
                "the checkpoint holds no mask bank, but the method is a mask method".into(),
            )
            .into());
        };
        if bank.config() != self.policy.bank().config() {
            return Err(ErrorKind::Network(format!(
                "the checkpoint's mask bank is {:?}, the config's {:?}",
                bank.config(),
                self.policy.bank().config()
            ))
            .into());
        }
        let net = self.policy.net().clone();
        let mut policy = MaskedPolicy::from_parts(bank, net).map_err(policy_error)?;
        policy.set_ever_had_grad(state.ever_had_grad.into_iter().collect());
        policy.set_step_threads(Threads::all_cores());
        self.optimiser.restore(state.optimiser)?;
        self.task = policy.bank().current_visit().map(|v| v.task);
        self.policy = policy;
        self.backward_of = None;
        Ok(())
    }
}

/// The PPO baseline: a plain network (own weights and biases), one head; on CT/MG the task
/// label is part of the input.
#[derive(Debug)]
pub struct Plain<N: RowNet> {
    net: N,
    optimiser: Optimiser,
    has_grads: bool,
}

impl<N: RowNet> Plain<N> {
    /// The network's products on one thread (the MLPs' short products cost more shared).
    pub fn new(mut net: N, optimiser: Optimiser) -> Self {
        net.set_threads(Threads::single());
        Self {
            net,
            optimiser,
            has_grads: false,
        }
    }

    /// The network's products on `threads`.
    pub fn with_threads(mut self, threads: Threads) -> Self {
        self.net.set_threads(threads);
        self
    }
}

impl<N: RowNet + Sync + 'static> TrainablePolicy for Plain<N> {
    fn forward_train(
        &mut self,
        task: usize,
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>), Error> {
        // EWC_MH trains the task's own heads (also right after a resume within the task).
        if self.net.n_heads() > 1 {
            self.net.select_head(task)?;
        }
        Ok(self.net.forward_rows(&[], obs)?)
    }

    fn backward(&mut self, grads: &OutputGrads) -> Result<(), Error> {
        self.net
            .backward_rows(&[], grads.d_logits.view(), grads.d_values.view())?;
        self.has_grads = true;
        Ok(())
    }

    fn step(&mut self, max_grad_norm: f32) -> Result<f32, Error> {
        if !std::mem::take(&mut self.has_grads) {
            return Err(ErrorKind::Parameter {
                field: "step",
                value: f64::NAN,
                rule: "called without a backward pass since the last step",
            }
            .into());
        }
        let norm = {
            let mut views: Vec<ArrayViewMutD<'_, f32>> = self
                .net
                .grads_mut()
                .iter_mut()
                .map(|g| g.view_mut())
                .collect();
            clip_grad_norm(&mut views, max_grad_norm)?
        };
        let (params, grads) = self.net.params_and_grads_mut();
        self.optimiser.step(all_params(params, grads))?;
        Ok(norm)
    }

    fn start_task(&mut self, _task: usize) -> Result<(), Error> {
        Ok(())
    }

    fn end_task(&mut self) -> Result<(), Error> {
        Ok(())
    }

    fn plain_params(&mut self) -> Option<ParamsAndGrads<'_>> {
        Some(self.net.params_with_grads_mut())
    }

    fn snapshot(&self, n_tasks: usize, _tasks: &[usize]) -> Result<Arc<dyn Policy>, Error> {
        Ok(Arc::new(NetSnapshot::plain(&self.net, n_tasks)))
    }

    fn publish(&self, _tasks: &[usize]) -> Result<PolicyWeights, Error> {
        Ok(PolicyWeights::Plain {
            params: self.net.params().to_vec(),
        })
    }

    fn evaluated_weight_names(&self) -> Vec<String> {
        self.net.param_names()
    }

    fn snapshot_from(
        &self,
        weights: PolicyWeights,
        n_tasks: usize,
    ) -> Result<Arc<dyn Policy>, Error> {
        if !matches!(weights, PolicyWeights::Plain { .. }) {
            return Err(ErrorKind::Network(
                "mask weights were sent to a plain-network actor".into(),
            )
            .into());
        }
        Ok(Arc::new(weights.into_snapshot(&self.net, n_tasks)?))
    }

    fn set_lr(&mut self, lr: f32) -> Result<(), Error> {
        self.optimiser.set_lr(lr)
    }

    fn state(&self) -> TrainerState {
        TrainerState {
            bank: None,
            net_params: self.net.params().to_vec(),
            optimiser: self.optimiser.state(),
            ever_had_grad: Vec::new(),
            normaliser: None,
        }
    }

    fn restore(&mut self, state: TrainerState) -> Result<(), Error> {
        if state.bank.is_some() {
            return Err(ErrorKind::Network(
                "the checkpoint holds a mask bank, but the method is the plain baseline".into(),
            )
            .into());
        }
        let shapes: Vec<&[usize]> = state.net_params.iter().map(|p| p.shape()).collect();
        let expected: Vec<&[usize]> = self.net.params().iter().map(|p| p.shape()).collect();
        if shapes != expected {
            return Err(ErrorKind::Network(format!(
                "the checkpoint's parameter shapes {shapes:?} are not the network's {expected:?}"
            ))
            .into());
        }
        self.optimiser.restore(state.optimiser)?;
        for (p, saved) in self.net.params_mut().iter_mut().zip(state.net_params) {
            *p = saved;
        }
        self.has_grads = false;
        Ok(())
    }
}

fn policy_error(e: nn::policy::PolicyError) -> Error {
    ErrorKind::Network(e.to_string()).into()
}
