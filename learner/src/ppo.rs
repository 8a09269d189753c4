//! The PPO update of one iteration (SPEC §3.2–3.3; mask-lrl
//! `PPOContinualLearnerAgent.iteration`): returns and GAE advantages over the
//! rollout, then `epochs × n_minibatches` clipped-surrogate gradient steps.

use ndarray::{Array1, Array2, ArrayView1, ArrayView2};
use rand::Rng;
use rand::seq::SliceRandom;

use crate::config::PpoConfig;
use crate::gae::{MASK_LRL_ADVANTAGE_STD_EPS, normalize_advantages, returns_and_advantages};
use crate::losses::{PpoCoefficients, PpoLoss, ppo_categorical, ppo_gaussian};
use crate::method::{Method, TrainerEvents};
use crate::trainer::TrainablePolicy;
use transport::Unroll;

/// Diagnostics of one PPO iteration's update, averaged over its gradient steps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct PpoUpdateStats {
    pub loss: PpoLoss,
    pub grad_norm: f32,
    /// 1 − Var(R − V)/Var(R) over the rollout, before the update.
    pub explained_variance: f32,
    pub gradient_steps: usize,
    /// The method's own loss terms ([`Method::before_step`]), 0 for the mask methods.
    pub method_loss: f32,
}

/// Runs the PPO update for `unroll` (every env's T steps, collected with the
/// current parameters).
pub fn ppo_update(
    policy: &mut dyn TrainablePolicy,
    unroll: &Unroll,
    cfg: &PpoConfig,
    rng: &mut impl Rng,
) -> Result<PpoUpdateStats, crate::Error> {
    ppo_update_with(policy, &mut TrainerEvents, unroll, cfg, rng)
}

/// [`ppo_update`] with `method`'s loss terms added to every gradient step
/// ([`Method::before_step`]); their mean value is `stats.method_loss`.
pub fn ppo_update_with(
    policy: &mut dyn TrainablePolicy,
    method: &mut dyn Method,
    unroll: &Unroll,
    cfg: &PpoConfig,
    rng: &mut impl Rng,
) -> Result<PpoUpdateStats, crate::Error> {
    let obs_len = unroll.obs_len;
    let n_samples = unroll.unroll_len * unroll.n_envs;
    let (adv, ret) = rollout_targets(unroll, cfg)?;
    let explained_variance = explained_variance(&ret, &unroll.values[..n_samples]);

    let coef = PpoCoefficients {
        ratio_clip: cfg.ratio_clip,
        entropy_weight: cfg.entropy_weight,
    };
    let mb_size = (n_samples / cfg.n_minibatches).max(1);
    let mut indices: Vec<usize> = (0..n_samples).collect();
    let mut stats = PpoUpdateStats {
        explained_variance,
        ..Default::default()
    };
    let mut mb_obs = Array2::<f32>::zeros((mb_size, obs_len));
    for _ in 0..epochs_run(cfg) {
        indices.shuffle(rng);
        // DeepRL `random_sample`: full chunks, then the remainder as a last chunk.
        for chunk in indices.chunks(mb_size) {
            let samples = Samples {
                unroll,
                advantages: &adv,
                returns: &ret,
            };
            let loss = minibatch_backward(policy, samples, chunk, &mut mb_obs, coef)?;
            stats.method_loss += method.before_step(policy)?;
            stats.grad_norm += policy.step(cfg.grad_clip)?;
            accumulate(&mut stats.loss, &loss);
            stats.gradient_steps += 1;
        }
    }
    let k = stats.gradient_steps.max(1) as f32;
    stats.grad_norm /= k;
    stats.method_loss /= k;
    scale(&mut stats.loss, 1.0 / k);
    Ok(stats)
}

/// The rollout's standardised GAE advantages and its returns, flattened as DeepRL stores
/// samples (index t·N + n).
pub(crate) fn rollout_targets(
    unroll: &Unroll,
    cfg: &PpoConfig,
) -> Result<(Vec<f32>, Vec<f32>), crate::Error> {
    let (t_len, n_envs) = (unroll.unroll_len, unroll.n_envs);
    let rewards =
        ArrayView2::from_shape((t_len, n_envs), &unroll.rewards).expect("validated unroll");
    let masks = Array2::from_shape_fn((t_len, n_envs), |(t, n)| {
        if unroll.dones[t * n_envs + n] {
            0.0f32
        } else {
            1.0
        }
    });
    let values =
        ArrayView2::from_shape((t_len + 1, n_envs), &unroll.values).expect("validated unroll");
    let targets = returns_and_advantages(rewards, masks.view(), values, cfg.gamma, cfg.gae_tau)?;
    let mut advantages = targets.advantages;
    normalize_advantages(&mut advantages, MASK_LRL_ADVANTAGE_STD_EPS as f32)?;
    Ok((
        advantages.iter().copied().collect(),
        targets.returns.iter().copied().collect(),
    ))
}

/// A rollout's samples with the targets [`rollout_targets`] made for them.
#[derive(Clone, Copy)]
pub(crate) struct Samples<'a> {
    pub(crate) unroll: &'a Unroll,
    pub(crate) advantages: &'a [f32],
    pub(crate) returns: &'a [f32],
}

/// The PPO loss of minibatch `chunk` (sample indices) at `policy`'s current parameters, and
/// its backward pass: the gradients are the policy's until its next backward. `rows` is the
/// observation buffer, resized to the chunk.
pub(crate) fn minibatch_backward(
    policy: &mut dyn TrainablePolicy,
    s: Samples<'_>,
    chunk: &[usize],
    rows: &mut Array2<f32>,
    coef: PpoCoefficients,
) -> Result<PpoLoss, crate::Error> {
    let (unroll, obs_len) = (s.unroll, s.unroll.obs_len);
    if rows.dim() != (chunk.len(), obs_len) {
        *rows = Array2::zeros((chunk.len(), obs_len));
    }
    for (row, &i) in chunk.iter().enumerate() {
        rows.row_mut(row)
            .as_slice_mut()
            .expect("standard layout")
            .copy_from_slice(&unroll.obs[i * obs_len..(i + 1) * obs_len]);
    }
    let gather = |src: &[f32]| Array1::from_iter(chunk.iter().map(|&i| src[i]));
    let (out, v) = policy.forward_train(unroll.task, rows.view())?;
    let (loss, grads) = if unroll.action_dim == 0 {
        let actions: Vec<usize> = chunk.iter().map(|&i| unroll.actions[i]).collect();
        ppo_categorical(
            out.view(),
            v.view(),
            &actions,
            gather(&unroll.log_probs).view(),
            gather(s.advantages).view(),
            gather(s.returns).view(),
            coef,
        )
    } else {
        let d = unroll.action_dim;
        let actions = Array2::from_shape_fn((chunk.len(), d), |(row, j)| {
            unroll.continuous_action(chunk[row])[j]
        });
        if out.ncols() != 2 * d {
            return Err(crate::ErrorKind::Network(format!(
                "the unroll has {d} continuous action values; the policy's output row has {}",
                out.ncols()
            ))
            .into());
        }
        ppo_gaussian(
            out.view(),
            v.view(),
            actions.view(),
            gather(&unroll.log_probs).view(),
            gather(s.advantages).view(),
            gather(s.returns).view(),
            coef,
        )
    };
    policy.backward(&grads)?;
    Ok(loss)
}

/// The epochs that take gradient steps: all of them, or only the first as in mask-lrl
/// (see [`PpoConfig::batcher_resets_each_epoch`]).
pub fn epochs_run(cfg: &PpoConfig) -> usize {
    if cfg.batcher_resets_each_epoch {
        cfg.epochs
    } else {
        cfg.epochs.min(1)
    }
}

fn accumulate(acc: &mut PpoLoss, l: &PpoLoss) {
    acc.pg += l.pg;
    acc.value += l.value;
    acc.entropy += l.entropy;
    acc.total += l.total;
    acc.approx_kl += l.approx_kl;
    acc.clipfrac += l.clipfrac;
}

fn scale(acc: &mut PpoLoss, s: f32) {
    acc.pg *= s;
    acc.value *= s;
    acc.entropy *= s;
    acc.total *= s;
    acc.approx_kl *= s;
    acc.clipfrac *= s;
}

/// 1 − Var(R − V)/Var(R); NaN-free (0 when Var(R) = 0).
fn explained_variance(returns: &[f32], values: &[f32]) -> f32 {
    let var = |x: ArrayView1<f32>| x.var(0.0);
    let r = ArrayView1::from(returns);
    let diff: Array1<f32> = returns.iter().zip(values).map(|(r, v)| r - v).collect();
    let var_r = var(r);
    if var_r == 0.0 {
        0.0
    } else {
        1.0 - var(diff.view()) / var_r
    }
}
