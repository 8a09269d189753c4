//! One IMPALA learner step over an unroll (SPEC §4; torchbeast MonoBeast `learn`): V-trace
//! targets from the behaviour policy's log-probabilities, the summed policy-gradient,
//! baseline and entropy losses, global grad-norm clipping at 40, one optimiser step.
//!
//! Layout: the unroll's observations and values are `[T + 1][N]` (the last row bootstraps),
//! actions, rewards, dones and behaviour log-probabilities `[T][N]`, so entry t is
//! (x_t, a_t, r_t, done_t) with r_t the reward for a_t. torchbeast's buffers store the same
//! transitions shifted by one (entry 0 repeats the previous unroll's last frame).

use ndarray::{Array1, Array2, ArrayView2, s};

use transport::Unroll;

use crate::losses::{ImpalaCoefficients, ImpalaLoss, OutputGrads, impala_categorical};
use crate::method::{Method, Outputs, TrainerEvents};
use crate::trainer::TrainablePolicy;
use crate::vtrace::{VtraceClip, from_importance_weights};
use crate::{Error, ErrorKind};

/// IMPALA hyper-parameters (SPEC §4.9, appendix Table 15).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImpalaConfig {
    /// γ.
    pub discount: f32,
    /// Rewards are clipped to `[-reward_clip, reward_clip]` (`abs_one`: 1); `None` leaves
    /// them as they are.
    pub reward_clip: Option<f32>,
    pub baseline_cost: f32,
    pub entropy_cost: f32,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
    pub vtrace: VtraceClip<f32>,
}

impl Default for ImpalaConfig {
    /// torchbeast's values as the ProcGen runs use them: γ 0.99, rewards clipped to ±1,
    /// baseline cost 0.5, entropy cost 0.01, grad clip 40, ρ̄ = c̄ = 1.
    fn default() -> Self {
        Self {
            discount: 0.99,
            reward_clip: Some(1.0),
            baseline_cost: 0.5,
            entropy_cost: 0.01,
            grad_clip: 40.0,
            vtrace: VtraceClip::torchbeast(),
        }
    }
}

/// What one learner step reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ImpalaStepStats {
    pub loss: ImpalaLoss,
    /// The global gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean of ρ_t = π/μ at the taken actions (1 on-policy, and where the method took the
    /// step over: [`Method::own_backward`]).
    pub mean_rho: f32,
    /// The method's own loss terms ([`Method::own_backward`], [`Method::output_loss`],
    /// [`Method::before_step`]).
    pub method_loss: f32,
}

/// One learner step on `unroll`, collected by a (possibly older) behaviour policy.
pub fn impala_step(
    policy: &mut dyn TrainablePolicy,
    unroll: &Unroll,
    cfg: &ImpalaConfig,
) -> Result<ImpalaStepStats, Error> {
    impala_step_with(policy, &mut TrainerEvents, unroll, cfg)
}

/// [`impala_step`] with `method`'s loss terms added before the optimiser steps
/// ([`Method::before_step`]; their value is `stats.method_loss`).
pub fn impala_step_with(
    policy: &mut dyn TrainablePolicy,
    method: &mut dyn Method,
    unroll: &Unroll,
    cfg: &ImpalaConfig,
) -> Result<ImpalaStepStats, Error> {
    let (loss, mean_rho, output_loss) = match method.own_backward(policy, unroll)? {
        Some(own) => (ImpalaLoss::default(), 1.0, own),
        None => backward(policy, method, unroll, cfg)?,
    };
    let method_loss = output_loss + method.before_step(policy)?;
    let grad_norm = policy.step(cfg.grad_clip)?;
    Ok(ImpalaStepStats {
        loss,
        grad_norm,
        method_loss,
        mean_rho,
    })
}

/// The forward and backward pass of one learner step on `unroll`, without stepping: the
/// losses of SPEC §4.5 (the entropy term weighted by `cfg.entropy_cost`, so 0 leaves it out
/// as the online-EWC Fisher does) and the mean ρ at the taken actions. The gradients are
/// the policy's until its next backward or step.
pub fn impala_backward(
    policy: &mut dyn TrainablePolicy,
    unroll: &Unroll,
    cfg: &ImpalaConfig,
) -> Result<(ImpalaLoss, f32), Error> {
    let (loss, mean_rho, _) = backward(policy, &mut TrainerEvents, unroll, cfg)?;
    Ok((loss, mean_rho))
}

/// [`impala_backward`] with `method`'s [`Method::output_loss`] terms in the backward pass;
/// also returns their value.
pub fn impala_backward_with(
    policy: &mut dyn TrainablePolicy,
    method: &mut dyn Method,
    unroll: &Unroll,
    cfg: &ImpalaConfig,
) -> Result<(ImpalaLoss, f32, f32), Error> {
    backward(policy, method, unroll, cfg)
}

fn backward(
    policy: &mut dyn TrainablePolicy,
    method: &mut dyn Method,
    unroll: &Unroll,
    cfg: &ImpalaConfig,
) -> Result<(ImpalaLoss, f32, f32), Error> {
    unroll
        .validate()
        .map_err(|e| ErrorKind::Network(format!("unroll rejected: {e}")))?;
    let (t_len, n, obs_len) = (unroll.unroll_len, unroll.n_envs, unroll.obs_len);
    let rows = (t_len + 1) * n;
    let obs = ArrayView2::from_shape((rows, obs_len), &unroll.obs).expect("validated unroll");
    let (logits, values) = policy.forward_train(unroll.task, obs)?;
    let n_actions = logits.ncols();

    let steps = t_len * n;
    let mut log_rhos = Array2::<f32>::zeros((t_len, n));
    for (i, lr) in log_rhos.iter_mut().enumerate() {
        let a = unroll.actions[i];
        if a >= n_actions {
            return Err(ErrorKind::ActionOutOfRange {
                t: i / n,
                b: i % n,
                action: a,
                n_actions,
            }
            .into());
        }
        *lr =
            log_softmax_at(logits.row(i).as_slice().expect("contiguous"), a) - unroll.log_probs[i];
    }
    let discounts = Array2::from_shape_fn((t_len, n), |(t, b)| {
        if unroll.dones[t * n + b] {
            0.0
        } else {
            cfg.discount
        }
    });
    let rewards = Array2::from_shape_fn((t_len, n), |(t, b)| {
        let r = unroll.rewards[t * n + b];
        cfg.reward_clip.map_or(r, |c| r.clamp(-c, c))
    });
    let value_rows = values
        .view()
        .into_shape_with_order((t_len + 1, n))
        .expect("one value per row");
    let targets = from_importance_weights(
        log_rhos.view(),
        discounts.view(),
        rewards.view(),
        value_rows.slice(s![..t_len, ..]),
        value_rows.row(t_len),
        cfg.vtrace,
    )?;
    let vs: Array1<f32> = targets.vs.iter().copied().collect();
    let pg: Array1<f32> = targets.pg_advantages.iter().copied().collect();
    let (loss, grads) = impala_categorical(
        logits.slice(s![..steps, ..]),
        values.slice(s![..steps]),
        &unroll.actions,
        pg.view(),
        vs.view(),
        ImpalaCoefficients {
            baseline_cost: cfg.baseline_cost,
            entropy_cost: cfg.entropy_cost,
        },
    );
    // The bootstrap row only feeds the (gradient-free) V-trace targets.
    let mut d_logits = Array2::<f32>::zeros((rows, n_actions));
    d_logits.slice_mut(s![..steps, ..]).assign(&grads.d_logits);
    let mut d_values = Array1::<f32>::zeros(rows);
    d_values.slice_mut(s![..steps]).assign(&grads.d_values);
    let output_loss = method.output_loss(Outputs {
        logits: logits.view(),
        values: values.view(),
        d_logits: &mut d_logits,
        d_values: &mut d_values,
    })?;
    policy.backward(&OutputGrads { d_logits, d_values })?;
    Ok((
        loss,
        log_rhos.mapv(f32::exp).mean().unwrap_or(1.0),
        output_loss,
    ))
}

/// torchbeast's per-task linear schedule (SPEC §4.6): `lr0 · (1 − min(step, total)/total)`,
/// `step` counted in frames from the start of the current task visit.
pub fn linear_decay_lr(lr0: f32, step: u64, total: u64) -> f32 {
    if total == 0 {
        return lr0;
    }
    let done = step.min(total) as f64 / total as f64;
    (f64::from(lr0) * (1.0 - done)) as f32
}

/// log softmax(logits)[a], with the max subtracted first.
fn log_softmax_at(logits: &[f32], a: usize) -> f32 {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let sum: f32 = logits.iter().map(|&l| (l - max).exp()).sum();
    logits[a] - max - sum.ln()
}
