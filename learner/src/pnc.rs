//! Progress & Compress for IMPALA (SPEC §5.4; CORA `progress_and_compress`, as the ProcGen
//! baseline of the paper runs it): [`PncTrainer`], the two columns of
//! [`nn::arch::ProgressCompressNet`] with one RMSprop over both, and [`ProgressCompress`],
//! the method that switches between the phases.
//!
//! ```text
//! a new task id:      the active column (AC) is re-initialised; steps_since_boundary ← 0
//! every batch:        its env columns go into one FIFO replay (1e5 frames)
//! steps 0..=3906:     progress — the IMPALA loss on the AC's outputs (the knowledge base's
//!                     activations feed it through the adaptors; the KB does not move)
//! later steps:        compress — the batch is ignored: on B replayed unrolls,
//!                     L = λ·½·ΣF⊙(θ_KB − θ*)² + Σ_{all T+1 rows} KL(π_AC ‖ π_KB)
//!                     (θ*, F taken at the first compress step of each new task id, from the
//!                     replay, online-merged with γ and normalised per tensor)
//! evaluation:         on the KB
//! ```
//! What the code does and the SPEC's prose does not say, all kept (SPEC §5.4 notes,
//! `vectors/README.md`): the adaptors are never re-initialised; the first task compresses too
//! (KL only); the KB's tensors are twice in the optimiser's list; the KB's Fisher is taken
//! from the one replay, which by then holds the new task's progress-phase unrolls; the compress
//! loss has no IMPALA term, so the KB's baseline head never moves.
//!
//! Gradients follow PyTorch 1.12's `zero_grad()`: a column that ever had a gradient keeps a
//! zero one, so in the other phase RMSprop still decays its square average (the KB's twice a
//! step).

use std::collections::BTreeMap;
use std::sync::Arc;

use ndarray::{Array1, Array2, ArrayD, ArrayView2, ArrayViewD};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use nn::arch::{NatureCnnConfig, Network, ProgressCompressNet, ProgressCompressSnapshot};
use nn::optim::{ParamGrad, Rmsprop, RmspropConfig, total_norm};
use nn::wire::PolicyWeights;
use nn::{NetSnapshot, Policy, Threads};

use transport::Unroll;

use crate::bytes::json_file;
use crate::checkpoint::{OptimiserState, TrainerState};
use crate::config::{ImpalaRunConfig, PncConfig, RunConfig};
use crate::ewc::Consolidated;
use crate::impala::ImpalaConfig;
use crate::lifelong::step_config;
use crate::losses::OutputGrads;
use crate::method::Method;
use crate::online_ewc::{Consolidation, consolidate, penalty};
use crate::replay::{RingPlan, Rings};
use crate::trainer::{ParamsAndGrads, TrainablePolicy};
use crate::{Error, ErrorKind};

/// Which column [`PncTrainer`]'s forward, backward and plain parameters address.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Column {
    /// The active column with its adaptors (the progress phase; what actors act with).
    Active,
    /// The knowledge base (the compress phase's distillation and Fisher; what is evaluated).
    KnowledgeBase,
}

/// Parameter groups, by their first optimiser id: CORA's `named_parameters()` order.
const KB: usize = 0;
const AC: usize = nn::arch::pnc::COLUMN_TENSORS;
const ADAPTORS: usize = 2 * nn::arch::pnc::COLUMN_TENSORS;
const ALL: usize = ADAPTORS + nn::arch::pnc::ADAPTOR_TENSORS;

/// The two columns, the adaptors and their optimiser.
#[derive(Debug)]
pub struct PncTrainer {
    net: ProgressCompressNet,
    optimiser: Rmsprop,
    column: Column,
    /// Whether each group (KB; AC and adaptors) got a gradient since the last step.
    fresh: [bool; 2],
    kb_listed_twice: bool,
}

impl PncTrainer {
    /// Both columns at PyTorch's default init from `seed`, RMSprop as IMPALA's.
    pub fn new(im: &ImpalaRunConfig, pnc: &PncConfig, seed: u64) -> Result<Self, Error> {
        let mut rng = Pcg64::seed_from_u64(seed);
        let mut net = ProgressCompressNet::new(NatureCnnConfig::procgen(), &mut rng)?;
        // The convs' batch-640 products on every core, as the masked trainer's.
        net.set_threads(Threads::all_cores());
        let optimiser = Rmsprop::new(RmspropConfig {
            lr: im.lr,
            alpha: im.rmsprop_alpha,
            eps: im.eps,
        })?;
        let mut trainer = Self {
            net,
            optimiser,
            column: Column::Active,
            fresh: [false; 2],
            kb_listed_twice: pnc.kb_listed_twice,
        };
        trainer.select(Column::Active);
        Ok(trainer)
    }

    pub fn net(&self) -> &ProgressCompressNet {
        &self.net
    }

    pub fn net_mut(&mut self) -> &mut ProgressCompressNet {
        &mut self.net
    }

    /// Points forward, backward and [`TrainablePolicy::plain_params`] at `column`; the
    /// other column's forward passes keep nothing for a backward pass.
    pub fn select(&mut self, column: Column) {
        self.column = column;
        let kb = column == Column::KnowledgeBase;
        self.net.set_trained(kb, !kb);
    }

    pub fn column(&self) -> Column {
        self.column
    }

    /// The KB's gradients from dL/dlogits and dL/dV of the KB outputs that the last active
    /// forward computed on its way ([`ProgressCompressNet::knowledge_base_outputs`]).
    pub fn backward_knowledge_base(
        &mut self,
        d_logits: ArrayView2<'_, f32>,
        d_values: ndarray::ArrayView1<'_, f32>,
    ) -> Result<(), Error> {
        self.net
            .knowledge_base_mut()
            .backward(&[], d_logits, d_values)?;
        self.fresh[0] = true;
        Ok(())
    }

    /// Re-initialises the active column (and the adaptors where `adaptors`) from `rng`.
    pub fn reset_active_column(&mut self, rng: &mut Pcg64, adaptors: bool) -> Result<(), Error> {
        self.net.reset_active_column(rng)?;
        if adaptors {
            let fresh = ProgressCompressNet::new(self.net.config().clone(), rng)?;
            self.net
                .adaptor_params_mut()
                .clone_from_slice(fresh.adaptor_params());
        }
        Ok(())
    }

    /// Whether optimiser id `id` has state: PyTorch's "has had a gradient".
    fn ever(&self, id: usize) -> bool {
        self.optimiser.square_avg(id).is_some()
    }

    /// Zeroes the gradients of a group that had one before but none this step.
    fn zero_stale(&mut self) {
        let (kb_stale, ac_stale) = (
            !self.fresh[0] && self.ever(KB),
            !self.fresh[1] && self.ever(AC),
        );
        let zero = |g: &mut [ArrayD<f32>]| g.iter_mut().for_each(|g| g.fill(0.0));
        if kb_stale {
            zero(self.net.knowledge_base_mut().grads_mut());
        }
        if ac_stale {
            zero(self.net.active_column_mut().grads_mut());
            zero(self.net.adaptor_grads_mut());
        }
    }
}

impl TrainablePolicy for PncTrainer {
    fn forward_train(
        &mut self,
        _task: usize,
        obs: ArrayView2<'_, f32>,
    ) -> Result<(Array2<f32>, Array1<f32>), Error> {
        use nn::RowNet;
        Ok(match self.column {
            Column::Active => self.net.forward_rows(obs)?,
            Column::KnowledgeBase => self.net.knowledge_base_mut().forward_rows(&[], obs)?,
        })
    }

    fn backward(&mut self, grads: &OutputGrads) -> Result<(), Error> {
        let (d_logits, d_values) = (grads.d_logits.view(), grads.d_values.view());
        match self.column {
            Column::Active => {
                self.net.backward_rows(d_logits, d_values)?;
                self.fresh[1] = true;
            }
            Column::KnowledgeBase => self.backward_knowledge_base(d_logits, d_values)?,
        }
        Ok(())
    }

    /// CORA's step over its parameter list `[AC, adaptors, KB, KB]`: the global norm counts
    /// the KB twice, clipping scales it twice, RMSprop steps it twice (one state).
    fn step(&mut self, max_grad_norm: f32) -> Result<f32, Error> {
        if self.fresh == [false; 2] {
            return Err(ErrorKind::Parameter {
                field: "step",
                value: f64::NAN,
                rule: "called without a backward pass since the last step",
            }
            .into());
        }
        self.zero_stale();
        let kb_on = self.fresh[0] || self.ever(KB);
        let ac_on = self.fresh[1] || self.ever(AC);
        let kb_times = if self.kb_listed_twice { 2 } else { 1 };
        let norm = {
            let mut views: Vec<ArrayViewD<'_, f32>> = Vec::with_capacity(ALL + AC);
            if ac_on {
                views.extend(self.net.active_column().grads().iter().map(|g| g.view()));
                views.extend(self.net.adaptor_grads().iter().map(|g| g.view()));
            }
            for _ in 0..if kb_on { kb_times } else { 0 } {
                views.extend(self.net.knowledge_base().grads().iter().map(|g| g.view()));
            }
            total_norm(&views)
        };
        if max_grad_norm.is_nan() || max_grad_norm < 0.0 {
            return Err(ErrorKind::Parameter {
                field: "impala.grad_clip",
                value: f64::from(max_grad_norm),
                rule: "must be >= 0",
            }
            .into());
        }
        let coef = max_grad_norm / (norm + 1e-6);
        if coef < 1.0 {
            let scale = |g: &mut [ArrayD<f32>], c: f32| g.iter_mut().for_each(|g| *g *= c);
            scale(self.net.active_column_mut().grads_mut(), coef);
            scale(self.net.adaptor_grads_mut(), coef);
            scale(
                self.net.knowledge_base_mut().grads_mut(),
                coef.powi(kb_times),
            );
        }
        if ac_on {
            let (p, g) = self.net.active_column_mut().params_and_grads_mut();
            self.optimiser.step(steps(p, g, AC))?;
            let (p, g) = self.net.adaptor_params_and_grads_mut();
            self.optimiser.step(steps(p, g, ADAPTORS))?;
        }
        for _ in 0..if kb_on { kb_times } else { 0 } {
            let (p, g) = self.net.knowledge_base_mut().params_and_grads_mut();
            self.optimiser.step(steps(p, g, KB))?;
        }
        self.fresh = [false; 2];
        Ok(norm)
    }

    fn start_task(&mut self, _task: usize) -> Result<(), Error> {
        Ok(())
    }

    fn end_task(&mut self) -> Result<(), Error> {
        Ok(())
    }

    /// The selected column's 12 tensors (the adaptors belong to neither).
    fn plain_params(&mut self) -> Option<ParamsAndGrads<'_>> {
        Some(match self.column {
            Column::Active => self.net.active_column_mut().params_with_grads_mut(),
            Column::KnowledgeBase => self.net.knowledge_base_mut().params_with_grads_mut(),
        })
    }

    fn snapshot(&self, n_tasks: usize, _tasks: &[usize]) -> Result<Arc<dyn Policy>, Error> {
        Ok(ProgressCompressSnapshot::new(&self.net, n_tasks))
    }

    fn eval_snapshot(
        &self,
        n_tasks: usize,
        _tasks: &[usize],
    ) -> Result<Option<Arc<dyn Policy>>, Error> {
        let kb = NetSnapshot::plain(self.net.knowledge_base(), n_tasks);
        Ok(Some(Arc::new(kb)))
    }

    /// All 44 tensors (what an actor acts with).
    fn publish(&self, _tasks: &[usize]) -> Result<PolicyWeights, Error> {
        Ok(PolicyWeights::Plain {
            params: self.net.params(),
        })
    }

    fn evaluated_weight_names(&self) -> Vec<String> {
        self.net.knowledge_base().param_names()
    }

    /// The KB's 12 tensors.
    fn publish_eval(&self, _tasks: &[usize]) -> Result<Option<PolicyWeights>, Error> {
        Ok(Some(PolicyWeights::Plain {
            params: self.net.knowledge_base().params().to_vec(),
        }))
    }

    /// The acting snapshot from [`Self::publish`]'s 44 tensors, the evaluated KB from
    /// [`Self::publish_eval`]'s 12.
    fn snapshot_from(
        &self,
        weights: PolicyWeights,
        n_tasks: usize,
    ) -> Result<Arc<dyn Policy>, Error> {
        let PolicyWeights::Plain { params } = weights else {
            return Err(ErrorKind::Network(
                "mask weights were sent to a Progress & Compress actor".into(),
            )
            .into());
        };
        if params.len() == AC {
            let weights = PolicyWeights::Plain { params };
            return Ok(Arc::new(
                weights.into_snapshot(self.net.knowledge_base(), n_tasks)?,
            ));
        }
        let mut net = self.net.clone();
        net.set_params(&params)?;
        Ok(ProgressCompressSnapshot::new(&net, n_tasks))
    }

    fn set_lr(&mut self, lr: f32) -> Result<(), Error> {
        Ok(self.optimiser.set_lr(lr)?)
    }

    fn progress_compress(&mut self) -> Option<&mut PncTrainer> {
        Some(self)
    }

    fn state(&self) -> TrainerState {
        TrainerState {
            bank: None,
            net_params: self.net.params(),
            optimiser: OptimiserState::Rmsprop(self.optimiser.state().to_vec()),
            ever_had_grad: Vec::new(),
            normaliser: None,
        }
    }

    fn restore(&mut self, state: TrainerState) -> Result<(), Error> {
        if state.bank.is_some() {
            return Err(ErrorKind::Network(
                "the checkpoint holds a mask bank, but the method is Progress & Compress".into(),
            )
            .into());
        }
        let OptimiserState::Rmsprop(square_avg) = state.optimiser else {
            return Err(
                ErrorKind::Network("the checkpoint's optimiser is not RMSprop".into()).into(),
            );
        };
        self.net.set_params(&state.net_params)?;
        self.optimiser.load_state(square_avg);
        self.fresh = [false; 2];
        Ok(())
    }
}

/// Optimiser steps for a group whose ids start at `first`.
fn steps<'a>(
    params: &'a mut [ArrayD<f32>],
    grads: &'a [ArrayD<f32>],
    first: usize,
) -> impl Iterator<Item = ParamGrad<'a>> {
    params
        .iter_mut()
        .zip(grads)
        .enumerate()
        .map(move |(i, (p, g))| ParamGrad::new(first + i, p.view_mut(), g.view()))
}

/// Σ over rows of KL(softmax(targets) ‖ softmax(logits)) as `KLDivLoss(reduction = "sum")`
/// on `log_softmax(logits)` (each element `xlogy(p, p) − p·log q`), and its gradient w.r.t.
/// `logits` (the targets are constants).
pub fn kl_sum(targets: ArrayView2<'_, f32>, logits: ArrayView2<'_, f32>) -> (f32, Array2<f32>) {
    let mut grad = Array2::<f32>::zeros(logits.raw_dim());
    let mut loss = 0.0f32;
    for ((t, l), mut g) in targets
        .rows()
        .into_iter()
        .zip(logits.rows())
        .zip(grad.rows_mut())
    {
        let p = softmax(t.iter().copied());
        let log_q = log_softmax(l.iter().copied());
        for (&p, &lq) in p.iter().zip(&log_q) {
            let xlogy = if p == 0.0 { 0.0 } else { p * p.ln() };
            loss += xlogy - p * lq;
        }
        // d/dl of −Σ p·log_softmax(l): −p + softmax(l)·Σp, as autograd takes it.
        let sum_p: f32 = p.iter().sum();
        for ((g, &p), &lq) in g.iter_mut().zip(&p).zip(&log_q) {
            *g = -p + lq.exp() * sum_p;
        }
    }
    (loss, grad)
}

fn log_softmax(x: impl Iterator<Item = f32> + Clone) -> Vec<f32> {
    let max = x.clone().fold(f32::NEG_INFINITY, f32::max);
    let lse = x.clone().map(|v| (v - max).exp()).sum::<f32>().ln();
    x.map(|v| v - max - lse).collect()
}

fn softmax(x: impl Iterator<Item = f32> + Clone) -> Vec<f32> {
    let max = x.clone().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = x.map(|v| (v - max).exp()).collect();
    let s: f32 = e.iter().sum();
    e.into_iter().map(|v| v / s).collect()
}

/// Which phase a learner step is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Phase {
    Progress,
    Compress,
}

/// The method (see the module documentation).
pub struct ProgressCompress {
    cfg: PncConfig,
    step: ImpalaConfig,
    batch_size: usize,
    progress_steps: u64,
    replay: RingPlan,
    seed: u64,
    rings: Option<Rings>,
    consolidated: Option<Consolidated>,
    /// CORA's `_train_steps_since_boundary`.
    steps_since_boundary: u64,
    /// CORA's `_previous_pnc_task_id`: the task of the last visit (the boundary test).
    prev_task: Option<usize>,
    /// EWC's `_prev_task_id`: the task the KB last consolidated for (the Fisher test).
    ewc_prev_task: Option<usize>,
    boundaries: u64,
    resets: u64,
    /// Draws of the distillation's replay batches.
    sampler: Pcg64,
    sampled: u64,
}

impl ProgressCompress {
    pub fn new(cfg: &RunConfig) -> Self {
        let im = &cfg.impala;
        Self {
            cfg: cfg.pnc.clone(),
            step: step_config(im),
            batch_size: im.batch_size,
            progress_steps: cfg.pnc_progress_steps(),
            replay: RingPlan::of(cfg, cfg.pnc.replay_frames),
            seed: cfg.seed,
            rings: None,
            consolidated: None,
            steps_since_boundary: 0,
            prev_task: None,
            ewc_prev_task: None,
            boundaries: 0,
            resets: 0,
            sampler: sampler(cfg.seed, 0),
            sampled: 0,
        }
    }

    /// The phase of the next learner step.
    pub fn phase(&self) -> Phase {
        if self.steps_since_boundary <= self.progress_steps {
            Phase::Progress
        } else {
            Phase::Compress
        }
    }

    /// The replay, once a batch has arrived.
    pub fn rings(&self) -> Option<&Rings> {
        self.rings.as_ref()
    }

    /// The KB's Fisher and anchor, after its first consolidation.
    pub fn consolidated(&self) -> Option<&Consolidated> {
        self.consolidated.as_ref()
    }

    /// One compress step's gradients on the KB: the consolidation where the task id is
    /// new to EWC, the distillation from a replayed batch, the penalty. Returns the loss.
    fn compress(&mut self, trainer: &mut PncTrainer, task: usize) -> Result<f32, Error> {
        let Some(rings) = &self.rings else {
            return Err(
                ErrorKind::Network("P&C compresses before any batch was kept".into()).into(),
            );
        };
        trainer.select(Column::KnowledgeBase);
        if self.ewc_prev_task.is_some_and(|prev| prev != task) {
            let started = std::time::Instant::now();
            let mut rng = Pcg64::seed_from_u64(envs::derive_seed(
                self.seed ^ FISHER_STREAM,
                self.boundaries,
            ));
            let how = Consolidation {
                samples: self.cfg.fisher_samples,
                batch_size: self.batch_size,
                gamma: self.cfg.gamma,
                normalise: self.cfg.normalise,
                row_dim: 0,
                step: &self.step,
            };
            let old = self.consolidated.take();
            self.consolidated = Some(consolidate(trainer, rings, old, &how, &mut rng)?);
            self.boundaries += 1;
            tracing::info!(
                boundary = self.boundaries,
                replay_frames = rings.frames(),
                seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
                "P&C: knowledge-base Fisher taken"
            );
        }
        self.ewc_prev_task = Some(task);
        let picks = rings.sample(self.batch_size, &mut self.sampler);
        self.sampled += 1;
        let batch = rings
            .batch(&picks)
            .map_err(|e| ErrorKind::Network(format!("P&C replay: {e}")))?;
        let kl = distil(trainer, &batch, self.cfg.kl_scale)?;
        let ewc = match &self.consolidated {
            Some(c) => {
                let (params, grads) = trainer.net.knowledge_base_mut().params_with_grads_mut();
                penalty(c, params, grads, self.cfg.lambda)? as f32
            }
            None => 0.0,
        };
        Ok(ewc + self.cfg.kl_scale * kl)
    }
}

/// The distillation's gradients on the KB from one replayed `batch`: the full AC forward
/// (with the KB's on its way) gives the targets, `kl_scale`·Σ KL(π_AC ‖ π_KB) over every row
/// the KB's logits. Returns Σ KL.
pub fn distil(trainer: &mut PncTrainer, batch: &Unroll, kl_scale: f32) -> Result<f32, Error> {
    trainer.select(Column::KnowledgeBase);
    let rows = (batch.unroll_len + 1) * batch.n_envs;
    let obs = ArrayView2::from_shape((rows, batch.obs_len), &batch.obs)
        .map_err(|e| ErrorKind::Network(format!("P&C replay batch: {e}")))?;
    let (targets, _) = trainer.net.forward_rows(obs)?;
    let (kb_logits, _) = trainer.net.knowledge_base_outputs();
    let (kl, mut d_logits) = kl_sum(targets.view(), kb_logits.view());
    d_logits.mapv_inplace(|g| g * kl_scale);
    let d_values = Array1::<f32>::zeros(rows);
    trainer.backward_knowledge_base(d_logits.view(), d_values.view())?;
    Ok(kl)
}

/// Seeds the Fisher's replay draws apart from the run's other streams ("PNCF").
const FISHER_STREAM: u64 = 0x504e_4346;
/// The distillation's replay draws ("PNCD").
const SAMPLER_STREAM: u64 = 0x504e_4344;
/// The active column's re-initialisations ("PNCR").
const RESET_STREAM: u64 = 0x504e_4352;

fn sampler(seed: u64, sampled: u64) -> Pcg64 {
    // A restored run continues with a fresh stream keyed by the draws so far.
    Pcg64::seed_from_u64(envs::derive_seed(seed ^ SAMPLER_STREAM, sampled))
}

fn pnc(trainer: &mut dyn TrainablePolicy) -> Result<&mut PncTrainer, Error> {
    trainer.progress_compress().ok_or_else(|| {
        ErrorKind::Network("Progress & Compress needs its two-column network".into()).into()
    })
}

const STATE_FILE: &str = "pnc.json";
const CONSOLIDATED_FILES: &str = "pnc";
const REPLAY_FILE: &str = "pnc_replay.bin";

impl Method for ProgressCompress {
    /// CORA's boundary: a task id other than the last visit's re-initialises the AC and
    /// restarts the phases.
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error> {
        if self.prev_task.is_some_and(|prev| prev != task) {
            let mut rng =
                Pcg64::seed_from_u64(envs::derive_seed(self.seed ^ RESET_STREAM, self.resets));
            pnc(trainer)?.reset_active_column(&mut rng, self.cfg.reset_adaptors)?;
            self.resets += 1;
            self.steps_since_boundary = 0;
        }
        // EWC's first call only remembers the task.
        if self.ewc_prev_task.is_none() {
            self.ewc_prev_task = Some(task);
        }
        self.prev_task = Some(task);
        trainer.start_task(task)
    }

    fn batch(&mut self, batch: Unroll) -> Result<Unroll, Error> {
        self.replay.push_fifo(&mut self.rings, &batch, "pnc")?;
        Ok(batch)
    }

    fn own_backward(
        &mut self,
        trainer: &mut dyn TrainablePolicy,
        batch: &Unroll,
    ) -> Result<Option<f32>, Error> {
        let phase = self.phase();
        self.steps_since_boundary += 1;
        let trainer = pnc(trainer)?;
        match phase {
            Phase::Progress => {
                trainer.select(Column::Active);
                Ok(None)
            }
            // The visit's task (the batch's, in a run).
            Phase::Compress => Ok(Some(
                self.compress(trainer, self.prev_task.unwrap_or(batch.task))?,
            )),
        }
    }

    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        pnc(trainer)?.select(Column::Active);
        trainer.end_task()
    }

    fn state(&self) -> BTreeMap<String, Vec<u8>> {
        let mut files = BTreeMap::new();
        let json = serde_json::json!({
            "steps_since_boundary": self.steps_since_boundary,
            "prev_task": self.prev_task,
            "ewc_prev_task": self.ewc_prev_task,
            "boundaries": self.boundaries,
            "resets": self.resets,
            "sampled": self.sampled,
        });
        files.insert(STATE_FILE.into(), json.to_string().into_bytes());
        if let Some(c) = &self.consolidated {
            c.insert_files(&mut files, CONSOLIDATED_FILES);
        }
        files
    }

    fn restore(&mut self, files: &BTreeMap<String, Vec<u8>>) -> Result<(), Error> {
        let bad = |what: String| Error::from(ErrorKind::Network(format!("P&C checkpoint: {what}")));
        let state = json_file(files, STATE_FILE).map_err(bad)?;
        let count = |key: &str| {
            state[key]
                .as_u64()
                .ok_or_else(|| bad(format!("{STATE_FILE}: `{key}` = {}", state[key])))
        };
        let task = |key: &str| match &state[key] {
            serde_json::Value::Null => Ok(None),
            v => v
                .as_u64()
                .map(|t| Some(t as usize))
                .ok_or_else(|| bad(format!("{STATE_FILE}: `{key}` = {v}"))),
        };
        self.steps_since_boundary = count("steps_since_boundary")?;
        self.boundaries = count("boundaries")?;
        self.resets = count("resets")?;
        self.sampled = count("sampled")?;
        self.prev_task = task("prev_task")?;
        self.ewc_prev_task = task("ewc_prev_task")?;
        self.sampler = sampler(self.seed, self.sampled);
        self.consolidated = Consolidated::from_files(files, CONSOLIDATED_FILES).map_err(bad)?;
        Ok(())
    }

    fn replay_file(&self) -> Option<&'static str> {
        Some(REPLAY_FILE)
    }

    fn replay(&self) -> Option<&Rings> {
        self.rings.as_ref()
    }

    fn restore_replay(&mut self, rings: Option<Rings>) {
        self.rings = rings;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::array;

    fn kb_grads_of(t: &mut PncTrainer, g: f32) {
        for x in t.net.knowledge_base_mut().grads_mut() {
            x.fill(g);
        }
        t.fresh[0] = true;
    }

    /// CORA's list `[AC, adaptors, KB, KB]`: the KB counts twice in the norm, is scaled by
    /// the clip factor twice and stepped twice; afterwards its zero gradient still decays
    /// its square average (twice) while the active column trains.
    #[test]
    fn the_knowledge_base_is_clipped_and_stepped_twice_and_then_kept_with_zero_grads() {
        let im = ImpalaRunConfig::default();
        for twice in [true, false] {
            let pnc = PncConfig {
                kb_listed_twice: twice,
                ..PncConfig::default()
            };
            let mut t = PncTrainer::new(&im, &pnc, 3).unwrap();
            let theta0 = t.net.knowledge_base().params()[0].as_slice().unwrap()[7];
            let ac0 = t.net.active_column().params()[0].clone();
            kb_grads_of(&mut t, 1.0);
            let n: usize = t
                .net
                .knowledge_base()
                .params()
                .iter()
                .map(|p| p.len())
                .sum();
            let times = if twice { 2 } else { 1 };
            let norm = t.step(40.0).unwrap();
            let want_norm = ((times * n) as f64).sqrt() as f32;
            assert!(
                (norm - want_norm).abs() < 1e-3 * want_norm,
                "{norm} vs {want_norm}"
            );
            let g = (40.0 / (want_norm + 1e-6)).powi(times as i32);
            let (lr, eps) = (im.lr, im.eps);
            let (mut theta, mut v) = (theta0, 0.0f32);
            for _ in 0..times {
                v = 0.99 * v + 0.01 * g * g;
                theta -= lr * g / (v.sqrt() + eps);
            }
            let got = t.net.knowledge_base().params()[0].as_slice().unwrap()[7];
            assert!(
                (got - theta).abs() < 1e-6,
                "twice {twice}: {got} vs {theta}"
            );
            assert_eq!(t.net.active_column().params()[0], ac0, "no AC gradient yet");
            assert!(!t.ever(AC));

            // A progress step: the AC trains, the KB keeps its values and decays its v.
            for x in t.net.active_column_mut().grads_mut() {
                x.fill(0.5);
            }
            t.fresh[1] = true;
            let kb_before = t.net.knowledge_base().params()[0].clone();
            let v_before = t.optimiser.square_avg(KB).unwrap().as_slice().unwrap()[7];
            t.step(40.0).unwrap();
            assert_eq!(t.net.knowledge_base().params()[0], kb_before);
            let v_after = t.optimiser.square_avg(KB).unwrap().as_slice().unwrap()[7];
            let decay = 0.99f32.powi(times as i32);
            assert!(
                (v_after - decay * v_before).abs() < 1e-9,
                "{v_after} vs {v_before}"
            );
            assert_ne!(t.net.active_column().params()[0], ac0);
            assert!(t.ever(AC) && t.ever(ADAPTORS));
            assert!(t.step(40.0).is_err(), "a step needs a backward");
        }
    }

    /// What a remote actor and a remote evaluator rebuild from the published weights acts
    /// and evaluates as the learner's own snapshots: the active column for acting, the
    /// knowledge base for evaluation; and a checkpoint restores both columns and the adaptors.
    #[test]
    fn published_weights_rebuild_the_acting_and_the_evaluated_policies() {
        let im = ImpalaRunConfig::default();
        let learner = PncTrainer::new(&im, &PncConfig::default(), 1).unwrap();
        let template = PncTrainer::new(&im, &PncConfig::default(), 2).unwrap();
        let obs_len = 64 * 64 * 3 + 2;
        let obs = Array2::from_shape_fn((3, obs_len), |(r, c)| match c {
            c if c == obs_len - 1 => r as f32,
            c if c == obs_len - 2 => 0.5,
            c => ((r * 31 + c * 7) % 256) as f32,
        });
        let acting = learner.snapshot(6, &[0]).unwrap();
        let remote = template
            .snapshot_from(learner.publish(&[0]).unwrap(), 6)
            .unwrap();
        let (a, _) = acting.infer(0, obs.view()).unwrap();
        assert_eq!(a, remote.infer(0, obs.view()).unwrap().0);
        let eval = learner.eval_snapshot(6, &[0]).unwrap().unwrap();
        let weights = learner.publish_eval(&[0]).unwrap().unwrap();
        let remote_eval = template.snapshot_from(weights, 6).unwrap();
        let (e, _) = eval.infer(0, obs.view()).unwrap();
        assert_eq!(e, remote_eval.infer(0, obs.view()).unwrap().0);
        assert_ne!(a, e, "the active column is not the knowledge base");
        let mut restored = PncTrainer::new(&im, &PncConfig::default(), 3).unwrap();
        restored.restore(learner.state()).unwrap();
        assert_eq!(restored.net.params(), learner.net.params());
    }

    #[test]
    fn the_phases_follow_the_step_counter_and_the_state_round_trips() {
        let cfg = RunConfig::from_toml(
            "curriculum = 'procgen'\nmethod = 'pnc'\nalgorithm = 'impala'\n[pnc]\nprogress_steps = 2\n",
        )
        .unwrap();
        let mut m = ProgressCompress::new(&cfg);
        let phases: Vec<Phase> = (0..5)
            .map(|_| {
                let p = m.phase();
                m.steps_since_boundary += 1;
                p
            })
            .collect();
        use Phase::{Compress as C, Progress as P};
        assert_eq!(phases, [P, P, P, C, C], "steps 0..=2 progress");
        m.prev_task = Some(3);
        m.ewc_prev_task = Some(1);
        m.resets = 4;
        m.sampled = 9;
        let files = m.state();
        let mut back = ProgressCompress::new(&cfg);
        back.restore(&files).unwrap();
        assert_eq!(
            (
                back.steps_since_boundary,
                back.prev_task,
                back.ewc_prev_task,
                back.resets,
                back.sampled
            ),
            (5, Some(3), Some(1), 4, 9)
        );
        let mut broken = files.clone();
        broken.insert(
            STATE_FILE.into(),
            b"{\"steps_since_boundary\": -1}".to_vec(),
        );
        let err = back.restore(&broken).unwrap_err().to_string();
        assert!(err.contains("steps_since_boundary"), "{err}");
    }

    #[test]
    fn the_kl_is_zero_at_the_target_and_its_gradient_is_q_minus_p() {
        let t = array![[1.0f32, 2.0, 0.5]];
        let (kl, g) = kl_sum(t.view(), t.view());
        assert!(kl.abs() < 1e-6, "{kl}");
        assert!(g.iter().all(|g| g.abs() < 1e-6));
        let l = array![[0.0f32, 0.0, 0.0]];
        let (kl, g) = kl_sum(t.view(), l.view());
        let p = softmax(t.iter().copied());
        let want: f32 = p.iter().map(|&p| p * (p.ln() - (1.0f32 / 3.0).ln())).sum();
        assert!((kl - want).abs() < 1e-6);
        for (g, p) in g.iter().zip(&p) {
            assert!((g - (1.0 / 3.0 - p)).abs() < 1e-6);
        }
    }
}
