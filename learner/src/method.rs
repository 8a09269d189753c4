//! The lifelong method: what a run does beyond its base algorithm (PPO or IMPALA) at the
//! moments the loops of [`crate::lifelong`] give it, and never more. The loops call a
//! [`Method`] and never look past it, so a new baseline is a new implementation of this
//! trait, not a change to the loops.
//!
//! | moment | hook |
//! |---|---|
//! | a task visit opens | [`Method::start_task`] |
//! | a batch arrives, before the update | [`Method::batch`] (see it, keep it, extend it) |
//! | an IMPALA step, instead of its loss | [`Method::own_backward`] |
//! | an IMPALA step's forward pass, before its backward | [`Method::output_loss`] |
//! | every gradient step, after backward, before the optimiser | [`Method::before_step`] |
//! | a task visit closes | [`Method::end_task`] (consolidation) |
//! | a checkpoint | [`Method::state`] / [`Method::restore`] |
//!
//! Today's methods: [`TrainerEvents`], which hands the task events to the trainer — the mask
//! bank's (MASK RI / LC / BLC: new scores, β initialisation, consolidation, SPEC §1.5–1.7)
//! or nothing (plain PPO / IMPALA) —, [`crate::ewc::Ewc`], [`crate::online_ewc::OnlineEwc`],
//! [`crate::pnc::ProgressCompress`] and [`crate::clear::Clear`]. The paper's baselines fit it as follows:
//!
//! - **EWC (PPO, SPEC §5.2)**: `batch` keeps the task's processed rollouts; `end_task`
//!   runs the Fisher pass over them (full PPO loss, one shuffled pass per rollout, g²/|mb|
//!   summed), merges it with the moving average (α) and stores θ*; `before_step` adds
//!   λ·2F⊙(θ−θ*) to every parameter gradient and returns λ·ΣF⊙(θ−θ*)²; `state` holds F and
//!   θ*. EWC_MH's per-task heads are extra parameters it steps in `before_step`.
//! - **Online EWC (IMPALA, SPEC §5.3)**: [`crate::online_ewc::OnlineEwc`]. `batch` fills
//!   FIFO rings ([`crate::replay`]); `start_task` of a new task id takes the Fisher (100 ×
//!   32 replayed unrolls), merges it with γ = 0.99 and row-normalises it; `before_step`
//!   adds the penalty (λ = 175).
//! - **Progress & Compress (SPEC §5.4)**: [`crate::pnc::ProgressCompress`] on the two-column
//!   trainer [`crate::pnc::PncTrainer`]. `start_task` of a new task id re-initialises the
//!   active column; `batch` fills a FIFO replay; in the progress phase the IMPALA loss trains
//!   the active column; in the compress phase `own_backward` replaces it with the KL
//!   distillation from the replay into the knowledge base plus online EWC on the KB.
//! - **CLEAR (SPEC §5.5)**: [`crate::clear::Clear`]. `batch` adds 32 reservoir-sampled
//!   replayed unrolls to the 32 new ones (V-trace over all 64 with their stored μ);
//!   `output_loss` adds the policy- and value-cloning gradients of the replayed half on the
//!   step's own forward pass; `state` holds the reservoir.

use std::collections::BTreeMap;

use crate::Error;
use crate::replay::Rings;
use crate::trainer::TrainablePolicy;
use transport::Unroll;

/// A forward pass's outputs and the gradients the backward pass will take
/// ([`Method::output_loss`]).
pub struct Outputs<'a> {
    pub logits: ndarray::ArrayView2<'a, f32>,
    pub values: ndarray::ArrayView1<'a, f32>,
    pub d_logits: &'a mut ndarray::Array2<f32>,
    pub d_values: &'a mut ndarray::Array1<f32>,
}

/// A lifelong method's hooks (see the module documentation).
pub trait Method: Send {
    /// A visit of curriculum task `task` opens.
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error>;

    /// The batch an update is about to train on; returns the batch to train on instead
    /// (replay methods keep it, CLEAR appends replayed unrolls). The default trains on it.
    fn batch(&mut self, batch: Unroll) -> Result<Unroll, Error> {
        Ok(batch)
    }

    /// Takes over an IMPALA step's forward and backward pass where the method trains on
    /// something other than the batch's loss (P&C's compress phase distils into its knowledge
    /// base from its replay): computes the gradients and returns the loss, or `None` to let
    /// the IMPALA loss run. Called once a step, after [`Self::batch`]. The default: `None`.
    fn own_backward(
        &mut self,
        _trainer: &mut dyn TrainablePolicy,
        _batch: &Unroll,
    ) -> Result<Option<f32>, Error> {
        Ok(None)
    }

    /// Loss terms on the step's own forward pass (IMPALA): given its logits `[rows][A]` and
    /// values `[rows]` over the rows of the batch [`Self::batch`] returned, adds their
    /// gradients to `d_logits` and `d_values` before the backward pass and returns their
    /// value (CLEAR's cloning of its replayed columns). The default adds nothing.
    fn output_loss(&mut self, _outputs: Outputs<'_>) -> Result<f32, Error> {
        Ok(0.0)
    }

    /// After a gradient step's backward pass, before the optimiser steps: adds the method's
    /// loss terms' gradients to the trainer's and returns their value (0: none).
    fn before_step(&mut self, _trainer: &mut dyn TrainablePolicy) -> Result<f32, Error> {
        Ok(0.0)
    }

    /// The visit of the current task closes (consolidation).
    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error>;

    /// What a checkpoint must hold of the method beyond the trainer's state: named files.
    fn state(&self) -> BTreeMap<String, Vec<u8>> {
        BTreeMap::new()
    }

    /// Continues from a checkpoint's [`Self::state`].
    fn restore(&mut self, _files: &BTreeMap<String, Vec<u8>>) -> Result<(), Error> {
        Ok(())
    }

    /// The name of the method's replay in a checkpoint, if it keeps one. The replay is
    /// written from memory and read back in pieces, not through [`Self::state`]: it is
    /// gigabytes, and a copy would double the run's memory at every checkpoint.
    fn replay_file(&self) -> Option<&'static str> {
        None
    }

    /// The replay so far (`None`: nothing collected yet).
    fn replay(&self) -> Option<&Rings> {
        None
    }

    /// Continues from a checkpoint's replay (`None`: it held none), after [`Self::restore`].
    fn restore_replay(&mut self, _rings: Option<Rings>) {}
}

/// The method whose task events are the trainer's own: the mask methods (the bank adds,
/// initialises and consolidates scores) and the plain baselines (nothing to do).
#[derive(Clone, Copy, Debug, Default)]
pub struct TrainerEvents;

impl Method for TrainerEvents {
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error> {
        trainer.start_task(task)
    }

    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        trainer.end_task()
    }
}
