use ndarray::ArrayView2;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

use envs::VecEnv;
use nn::heads::Categorical;
use nn::heads::gaussian::DiagGaussian;
use nn::{ActionDist, Normaliser, Policy};
use transport::Unroll;

/// What the policy sees of a visit's environments: their current observations, normalised
/// with the visit's running statistics where the policy's inputs are (CW10, SPEC §3.6). The
/// statistics start from the policy's (the learner keeps them across tasks), count every
/// training observation and reward once, in order, and travel back with each unroll.
///
/// It also numbers the visit's steps: a Gaussian policy's noise at step s is drawn from a
/// stream of its own, seeded by (`noise_seed`, s), so that a visit rebuilt at any step
/// (`transport::tape`) samples on exactly as it would have.
#[derive(Clone, Debug, Default)]
pub struct Inputs {
    normaliser: Option<Normaliser>,
    /// The current rows, normalised (empty without a normaliser: the rows are `venv.obs()`).
    rows: Vec<f32>,
    noise_seed: u64,
    /// Steps of the visit so far.
    steps: u64,
    /// Keep each step's behaviour logits in the unroll (categorical IMPALA actors, for
    /// learners that replay the whole behaviour policy: CLEAR).
    pub keep_logits: bool,
    /// The behaviour logits `[N][A]` and values `[N]` of the last step acted, the next
    /// unroll's lead (torchbeast's buffer index 0).
    lead: Option<(Vec<f32>, Vec<f32>)>,
}

impl Inputs {
    /// For environments just reset: their first observations are training observations,
    /// counted before they are normalised.
    pub fn fresh(policy: &dyn Policy, venv: &VecEnv, noise_seed: u64) -> Result<Self, nn::Error> {
        Self::start(policy, venv, None, noise_seed)
    }

    /// For environments brought back to where a run was (a replayed tape): their current
    /// observations were counted when the run first saw them, and the policy's statistics
    /// are those of that moment, so they are normalised without counting. `steps`: the
    /// visit's steps so far.
    pub fn resumed(
        policy: &dyn Policy,
        venv: &VecEnv,
        noise_seed: u64,
        steps: u64,
    ) -> Result<Self, nn::Error> {
        Self::start(policy, venv, Some(steps), noise_seed)
    }

    fn start(
        policy: &dyn Policy,
        venv: &VecEnv,
        resumed_at: Option<u64>,
        noise_seed: u64,
    ) -> Result<Self, nn::Error> {
        let (count, steps) = (resumed_at.is_none(), resumed_at.unwrap_or(0));
        let Some(mut normaliser) = policy.normaliser().cloned() else {
            return Ok(Self {
                noise_seed,
                steps,
                ..Self::default()
            });
        };
        let mut rows = venv.obs().to_vec();
        for row in rows.chunks_mut(venv.obs_len()) {
            if count {
                normaliser.observe(row)?;
            } else {
                normaliser.standardise(row)?;
            }
        }
        Ok(Self {
            normaliser: Some(normaliser),
            rows,
            noise_seed,
            steps,
            ..Self::default()
        })
    }

    /// The rows the policy takes now.
    pub fn rows<'a>(&'a self, venv: &'a VecEnv) -> &'a [f32] {
        if self.normaliser.is_some() {
            &self.rows
        } else {
            venv.obs()
        }
    }

    /// This step's own noise stream (Gaussian policies).
    fn noise(&self) -> Pcg64 {
        Pcg64::seed_from_u64(envs::derive_seed(self.noise_seed, self.steps))
    }

    /// The environments stepped: counts and normalises their new observations.
    fn stepped(&mut self, venv: &VecEnv) -> Result<(), nn::Error> {
        self.steps += 1;
        let Some(normaliser) = self.normaliser.as_mut() else {
            return Ok(());
        };
        self.rows.copy_from_slice(venv.obs());
        for row in self.rows.chunks_mut(venv.obs_len()) {
            normaliser.observe(row)?;
        }
        Ok(())
    }

    /// A training reward as the learner trains on it.
    fn reward(&mut self, r: f32) -> f32 {
        match self.normaliser.as_mut() {
            Some(n) => n.reward(r),
            None => r,
        }
    }
}

/// Steps `venv` for `unroll_len` steps on `task` with actions sampled from
/// `policy` (SPEC §3.1) and returns the unroll, including the observation and
/// value after the last step for bootstrapping. Categorical policies draw one uniform per
/// action from `rng`; Gaussian ones (CW10) draw from each step's own stream ([`Inputs`]) and
/// store the unclipped sample, which the environment clips.
/// Episode returns are raw; the unroll's rewards are normalised where `inputs` normalise.
///
/// An error means the policy does not fit the environments (observation width, task).
pub fn collect_unroll(
    policy: &dyn Policy,
    venv: &mut VecEnv,
    inputs: &mut Inputs,
    (task, policy_version): (usize, u64),
    unroll_len: usize,
    rng: &mut impl Rng,
) -> Result<Unroll, nn::Error> {
    let (n_envs, obs_len) = (venv.len(), venv.obs_len());
    let dist = policy.action_dist();
    let mut unroll = Unroll::with_capacity(task, policy_version, unroll_len, n_envs, obs_len);
    if let ActionDist::Gaussian { dim } = dist {
        unroll = unroll.with_action_dim(dim);
    }
    for _ in 0..unroll_len {
        let rows = inputs.rows(venv);
        let obs = ArrayView2::from_shape((n_envs, obs_len), rows).expect("[N][obs_len] rows");
        let (out, values) = policy.infer(task, obs)?;
        unroll.obs.extend_from_slice(rows);
        unroll.values.extend(values.iter());
        let steps = match dist {
            ActionDist::Categorical { .. } => {
                if inputs.keep_logits {
                    let logits = out.as_slice().expect("standard layout");
                    let values = values.as_slice().expect("standard layout");
                    // An env's first unroll leads with its own first step (torchbeast's
                    // `initial()` output); later ones with the step before.
                    let (lead_logits, lead_values) = inputs
                        .lead
                        .take()
                        .unwrap_or_else(|| (logits.to_vec(), values.to_vec()));
                    if unroll.logits.is_empty() {
                        unroll.lead_logits = lead_logits;
                        unroll.lead_values = lead_values;
                    }
                    unroll.logits.extend_from_slice(logits);
                    inputs.lead = Some((logits.to_vec(), values.to_vec()));
                }
                let dist = Categorical::from_logits(out.view())?;
                let actions = dist.sample(rng);
                unroll.log_probs.extend(dist.log_prob(&actions)?.iter());
                unroll.actions.extend_from_slice(&actions);
                venv.step_discrete(&actions)
            }
            ActionDist::Gaussian { dim } => {
                let (mean, log_std) = out.view().split_at(ndarray::Axis(1), dim);
                let dist = DiagGaussian::new(mean, log_std)?;
                let actions = dist.sample(&mut inputs.noise());
                unroll
                    .log_probs
                    .extend(dist.log_prob(actions.view())?.iter());
                let flat = actions.as_slice().expect("standard layout");
                unroll.continuous_actions.extend_from_slice(flat);
                venv.step_continuous(flat)
            }
        };
        for (n, s) in steps.iter().enumerate() {
            unroll.rewards.push(inputs.reward(s.reward));
            unroll.dones.push(s.done);
            if let Some(ret) = s.episode_return {
                unroll.episode_returns.push(ret);
                unroll.episode_envs.push(n);
            }
        }
        inputs.stepped(venv)?;
    }
    let rows = inputs.rows(venv);
    let obs = ArrayView2::from_shape((n_envs, obs_len), rows).expect("[N][obs_len] rows");
    let (_, values) = policy.infer(task, obs)?;
    unroll.obs.extend_from_slice(rows);
    unroll.values.extend(values.iter());
    unroll.normaliser = inputs.normaliser.clone();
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
        let unroll = collect_unroll(
            &policy,
            &mut venv,
            &mut Inputs::default(),
            (2, 5),
            16,
            &mut rng,
        )
        .unwrap();
        unroll.validate().unwrap();
        assert_eq!(unroll.obs.len(), 17 * 3 * venv.obs_len());
        assert_eq!(unroll.values.len(), 17 * 3);
        assert_eq!((unroll.task, unroll.policy_version), (2, 5));
        assert!(unroll.log_probs.iter().all(|&l| l <= 0.0 && l.is_finite()));
    }

    #[test]
    fn kept_logits_lead_with_the_step_before_the_unroll() {
        let envs: Vec<Box<dyn envs::Env>> = (0..2)
            .map(|_| envs::registry::make("ct8").unwrap())
            .collect();
        let mut venv = VecEnv::new(envs, 7);
        let mut rng = Pcg64::seed_from_u64(1);
        let net = MlpActorCritic::plain(MlpConfig::ctgraph_minigrid(venv.obs_len()), 1, &mut rng)
            .unwrap();
        let policy = MlpSnapshot::plain(&net, 8);
        let mut inputs = Inputs {
            keep_logits: true,
            ..Inputs::default()
        };
        let first = collect_unroll(&policy, &mut venv, &mut inputs, (2, 0), 4, &mut rng).unwrap();
        let second = collect_unroll(&policy, &mut venv, &mut inputs, (2, 0), 4, &mut rng).unwrap();
        for u in [&first, &second] {
            u.validate().unwrap();
            assert_eq!(u.logit_width(), 3);
        }
        // The first leads with its own first step; the second with the first's last step.
        let (n, a) = (2, 3);
        assert_eq!(first.lead_logits, first.logits[..n * a]);
        assert_eq!(first.lead_values, first.values[..n]);
        assert_eq!(second.lead_logits, first.logits[3 * n * a..]);
        assert_eq!(second.lead_values, first.values[3 * n..4 * n]);
        // Each step's log-probability is its kept logits' at the action taken.
        for (i, &act) in second.actions.iter().enumerate() {
            let z = &second.logits[i * a..(i + 1) * a];
            let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
            let lse = max + z.iter().map(|&x| (x - max).exp()).sum::<f32>().ln();
            assert!((z[act] - lse - second.log_probs[i]).abs() < 1e-5);
        }
    }

    #[test]
    fn a_policy_of_the_wrong_width_is_an_error() {
        let envs: Vec<Box<dyn envs::Env>> = vec![envs::registry::make("ct8").unwrap()];
        let mut venv = VecEnv::new(envs, 7);
        let mut rng = Pcg64::seed_from_u64(1);
        let net = MlpActorCritic::plain(MlpConfig::ctgraph_minigrid(10), 1, &mut rng).unwrap();
        let policy = MlpSnapshot::plain(&net, 8);
        assert!(
            collect_unroll(
                &policy,
                &mut venv,
                &mut Inputs::default(),
                (0, 0),
                4,
                &mut rng
            )
            .is_err()
        );
    }
}
