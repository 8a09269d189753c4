use ndarray::ArrayView2;
use rand::Rng;

use envs::VecEnv;
use nn::Policy;
use nn::heads::Categorical;
use transport::Unroll;

/// Steps `venv` for `unroll_len` steps on `task` with actions sampled from
/// `policy` (SPEC §3.1) and returns the unroll, including the observation and
/// value after the last step for bootstrapping.
///
/// An error means the policy does not fit the environments (observation width, task).
pub fn collect_unroll(
    policy: &dyn Policy,
    venv: &mut VecEnv,
    task: usize,
    policy_version: u64,
    unroll_len: usize,
    rng: &mut impl Rng,
) -> Result<Unroll, nn::Error> {
    let (n_envs, obs_len) = (venv.len(), venv.obs_len());
    let mut unroll = Unroll::with_capacity(task, policy_version, unroll_len, n_envs, obs_len);
    for _ in 0..unroll_len {
        let obs = ArrayView2::from_shape((n_envs, obs_len), venv.obs())
            .expect("VecEnv obs are [N][obs_len]");
        let (logits, values) = policy.infer(task, obs)?;
        let dist = Categorical::from_logits(logits.view())?;
        let actions = dist.sample(rng);
        let log_probs = dist.log_prob(&actions)?;
        unroll.obs.extend_from_slice(venv.obs());
        unroll.values.extend(values.iter());
        unroll.actions.extend_from_slice(&actions);
        unroll.log_probs.extend(log_probs.iter());
        for (n, s) in venv.step_discrete(&actions).iter().enumerate() {
            unroll.rewards.push(s.reward);
            unroll.dones.push(s.done);
            if let Some(ret) = s.episode_return {
                unroll.episode_returns.push(ret);
                unroll.episode_envs.push(n);
            }
        }
    }
    let obs =
        ArrayView2::from_shape((n_envs, obs_len), venv.obs()).expect("VecEnv obs are [N][obs_len]");
    let (_, values) = policy.infer(task, obs)?;
    unroll.obs.extend_from_slice(venv.obs());
    unroll.values.extend(values.iter());
    Ok(unroll)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nn::MlpSnapshot;
    use nn::arch::{MlpActorCritic, MlpConfig};
    use rand::SeedableRng;
    use rand_pcg::Pcg64;

    #[test]
    fn an_unroll_has_t_plus_one_observations_and_validates() {
        let envs: Vec<Box<dyn envs::Env>> = (0..3)
            .map(|_| envs::registry::make("ct8").unwrap())
            .collect();
        let mut venv = VecEnv::new(envs, 7);
        let mut rng = Pcg64::seed_from_u64(1);
        let net = MlpActorCritic::plain(MlpConfig::ctgraph_minigrid(venv.obs_len()), 1, &mut rng)
            .unwrap();
        let policy = MlpSnapshot::plain(&net, 8);
        let unroll = collect_unroll(&policy, &mut venv, 2, 5, 16, &mut rng).unwrap();
        unroll.validate().unwrap();
        assert_eq!(unroll.obs.len(), 17 * 3 * venv.obs_len());
        assert_eq!(unroll.values.len(), 17 * 3);
        assert_eq!((unroll.task, unroll.policy_version), (2, 5));
        assert!(unroll.log_probs.iter().all(|&l| l <= 0.0 && l.is_finite()));
    }

    #[test]
    fn a_policy_of_the_wrong_width_is_an_error() {
        let envs: Vec<Box<dyn envs::Env>> = vec![envs::registry::make("ct8").unwrap()];
        let mut venv = VecEnv::new(envs, 7);
        let mut rng = Pcg64::seed_from_u64(1);
        let net = MlpActorCritic::plain(MlpConfig::ctgraph_minigrid(10), 1, &mut rng).unwrap();
        let policy = MlpSnapshot::plain(&net, 8);
        assert!(collect_unroll(&policy, &mut venv, 0, 0, 4, &mut rng).is_err());
    }
}
