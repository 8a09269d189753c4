use ndarray::ArrayView2;
use rand::Rng;

use envs::{Unroll, VecEnv};
use nn::Policy;

use crate::sample::sample_categorical;

/// Steps `venv` for `unroll_len` steps on `task` with actions sampled from
/// `policy` (SPEC §3.1) and returns the unroll, including the observation and
/// value after the last step for bootstrapping.
pub fn collect_unroll(
    policy: &dyn Policy,
    venv: &mut VecEnv,
    task: usize,
    policy_version: u64,
    unroll_len: usize,
    rng: &mut impl Rng,
) -> Unroll {
    let (n_envs, obs_len) = (venv.len(), venv.obs_len());
    let mut unroll = Unroll::with_capacity(task, policy_version, unroll_len, n_envs, obs_len);
    let mut actions = vec![0usize; n_envs];
    for _ in 0..unroll_len {
        let obs = ArrayView2::from_shape((n_envs, obs_len), venv.obs()).expect("VecEnv obs are [N][obs_len]");
        let (logits, values) = policy.infer(task, obs);
        unroll.obs.extend_from_slice(venv.obs());
        unroll.values.extend(values.iter());
        for (n, a) in actions.iter_mut().enumerate() {
            let (action, log_prob) = sample_categorical(logits.row(n), rng);
            *a = action;
            unroll.actions.push(action);
            unroll.log_probs.push(log_prob);
        }
        for s in venv.step_discrete(&actions) {
            unroll.rewards.push(s.reward);
            unroll.dones.push(s.done);
            unroll.episode_returns.extend(s.episode_return);
        }
    }
    let obs = ArrayView2::from_shape((n_envs, obs_len), venv.obs()).expect("VecEnv obs are [N][obs_len]");
    let (_, values) = policy.infer(task, obs);
    unroll.obs.extend_from_slice(venv.obs());
    unroll.values.extend(values.iter());
    unroll
}
