//! `Unroll`: T steps of N environments as plain arrays, the unit actors send
//! to the learner.

/// T steps of N environments, time-major.
///
/// Observations include the one after the last step (`[T + 1][N][obs_len]`), so
/// the learner can bootstrap; `values` likewise hold V(s_T) in their last row.
#[derive(Clone, Debug, PartialEq)]
pub struct Unroll {
    /// Internal task index k the unroll was collected on.
    pub task: usize,
    /// The policy version that acted.
    pub policy_version: u64,
    /// T.
    pub unroll_len: usize,
    /// N.
    pub n_envs: usize,
    pub obs_len: usize,
    /// `[T + 1][N][obs_len]`.
    pub obs: Vec<f32>,
    /// Discrete action indices, `[T][N]` (empty when `action_dim > 0`).
    pub actions: Vec<usize>,
    /// 0: discrete actions (`actions`). D > 0: continuous actions of D values each, in
    /// `continuous_actions`.
    pub action_dim: usize,
    /// The sampled (unclipped) continuous actions, `[T][N][D]` (empty when discrete).
    pub continuous_actions: Vec<f32>,
    /// The actor's observation and reward statistics after the unroll, where the run
    /// normalises them (CW10, SPEC §3.6): the learner publishes them with its next policy.
    pub normaliser: Option<nn::Normaliser>,
    /// log μ(a_t|s_t) of the acting policy, `[T][N]`.
    pub log_probs: Vec<f32>,
    /// V(s_t) of the acting policy, `[T + 1][N]`.
    pub values: Vec<f32>,
    /// `[T][N]`.
    pub rewards: Vec<f32>,
    /// The step ended an episode, `[T][N]`.
    pub dones: Vec<bool>,
    /// Returns of the episodes that finished during the unroll, in order.
    pub episode_returns: Vec<f32>,
    /// The env (worker) index of each entry of `episode_returns`.
    pub episode_envs: Vec<usize>,
    /// The behaviour logits of each step, `[T][N][A]`: kept where a learner needs the whole
    /// behaviour policy (CLEAR's policy cloning); empty otherwise.
    pub logits: Vec<f32>,
    /// With `logits`: the behaviour logits `[N][A]` and value `[N]` of the step before the
    /// unroll's first, as torchbeast's buffers keep them in index 0 (an env's first unroll
    /// repeats its own first step's).
    pub lead_logits: Vec<f32>,
    pub lead_values: Vec<f32>,
}

impl Unroll {
    /// An empty unroll with room for `unroll_len` steps of `n_envs` envs.
    pub fn with_capacity(
        task: usize,
        policy_version: u64,
        unroll_len: usize,
        n_envs: usize,
        obs_len: usize,
    ) -> Self {
        let steps = unroll_len * n_envs;
        Unroll {
            task,
            policy_version,
            unroll_len,
            n_envs,
            obs_len,
            obs: Vec::with_capacity((steps + n_envs) * obs_len),
            actions: Vec::with_capacity(steps),
            action_dim: 0,
            continuous_actions: Vec::new(),
            normaliser: None,
            log_probs: Vec::with_capacity(steps),
            values: Vec::with_capacity(steps + n_envs),
            rewards: Vec::with_capacity(steps),
            dones: Vec::with_capacity(steps),
            episode_returns: Vec::new(),
            episode_envs: Vec::new(),
            logits: Vec::new(),
            lead_logits: Vec::new(),
            lead_values: Vec::new(),
        }
    }

    /// Actions of the stored behaviour logits (0 when there are none).
    pub fn logit_width(&self) -> usize {
        self.logits
            .len()
            .checked_div(self.unroll_len * self.n_envs)
            .unwrap_or(0)
    }

    /// The unroll for continuous actions of `dim` values each.
    pub fn with_action_dim(mut self, dim: usize) -> Self {
        let steps = self.unroll_len * self.n_envs;
        self.action_dim = dim;
        self.actions = Vec::new();
        self.continuous_actions = Vec::with_capacity(steps * dim);
        self
    }

    /// The D continuous values of sample `i` (index t·N + n).
    pub fn continuous_action(&self, i: usize) -> &[f32] {
        let d = self.action_dim;
        &self.continuous_actions[i * d..(i + 1) * d]
    }

    /// The unrolls side by side: one unroll whose env columns are theirs, in order (the
    /// IMPALA learner's batch of B columns). They must share task, length, observation
    /// width and action kind; the policy version is the oldest. Unrolls with normaliser
    /// statistics cannot be joined: each actor counted its own observations.
    pub fn concat_envs(parts: &[Unroll]) -> Result<Unroll, String> {
        let first = parts.first().ok_or("no unrolls to concatenate")?;
        for (i, u) in parts.iter().enumerate() {
            u.validate().map_err(|e| format!("unroll {i}: {e}"))?;
            if u.normaliser.is_some() && parts.len() > 1 {
                return Err(format!(
                    "unroll {i} carries normaliser statistics; a normalised run has one actor shard"
                ));
            }
            if u.logit_width() != first.logit_width() {
                return Err(format!(
                    "unroll {i} keeps behaviour logits of {} actions, unroll 0 of {}",
                    u.logit_width(),
                    first.logit_width()
                ));
            }
            if u.action_dim != first.action_dim {
                return Err(format!(
                    "unroll {i} has action_dim {}, unroll 0 {}",
                    u.action_dim, first.action_dim
                ));
            }
            if (u.task, u.unroll_len, u.obs_len) != (first.task, first.unroll_len, first.obs_len) {
                return Err(format!(
                    "unroll {i} has (task, T, obs_len) = {:?}, unroll 0 {:?}",
                    (u.task, u.unroll_len, u.obs_len),
                    (first.task, first.unroll_len, first.obs_len)
                ));
            }
        }
        let n_envs = parts.iter().map(|u| u.n_envs).sum();
        let version = parts.iter().map(|u| u.policy_version).min().unwrap_or(0);
        let mut out =
            Unroll::with_capacity(first.task, version, first.unroll_len, n_envs, first.obs_len);
        if first.action_dim > 0 {
            out = out.with_action_dim(first.action_dim);
        }
        let t_len = first.unroll_len;
        for t in 0..=t_len {
            for u in parts {
                let (n, d) = (u.n_envs, u.obs_len);
                out.obs
                    .extend_from_slice(&u.obs[t * n * d..(t + 1) * n * d]);
                out.values.extend_from_slice(&u.values[t * n..(t + 1) * n]);
                if t < t_len {
                    if u.action_dim == 0 {
                        out.actions
                            .extend_from_slice(&u.actions[t * n..(t + 1) * n]);
                    } else {
                        let d = u.action_dim;
                        out.continuous_actions
                            .extend_from_slice(&u.continuous_actions[t * n * d..(t + 1) * n * d]);
                    }
                    out.log_probs
                        .extend_from_slice(&u.log_probs[t * n..(t + 1) * n]);
                    let a = u.logit_width();
                    out.logits
                        .extend_from_slice(&u.logits[t * n * a..(t + 1) * n * a]);
                    out.rewards
                        .extend_from_slice(&u.rewards[t * n..(t + 1) * n]);
                    out.dones.extend_from_slice(&u.dones[t * n..(t + 1) * n]);
                }
            }
        }
        out.normaliser = first.normaliser.clone();
        let mut offset = 0;
        for u in parts {
            out.lead_logits.extend_from_slice(&u.lead_logits);
            out.lead_values.extend_from_slice(&u.lead_values);
            out.episode_returns.extend_from_slice(&u.episode_returns);
            out.episode_envs
                .extend(u.episode_envs.iter().map(|&e| e + offset));
            offset += u.n_envs;
        }
        Ok(out)
    }

    /// The training-curve value of this unroll (SPEC §8.5, mask-lrl `iteration_reward/avg`):
    /// per worker the mean return of its episodes that finished here, 0 for a worker whose
    /// episodes did not finish, then the mean over workers.
    pub fn iteration_return(&self) -> f64 {
        let mut sums = vec![0.0f64; self.n_envs];
        let mut counts = vec![0usize; self.n_envs];
        for (&env, &ret) in self.episode_envs.iter().zip(&self.episode_returns) {
            sums[env] += f64::from(ret);
            counts[env] += 1;
        }
        let per_worker = sums
            .iter()
            .zip(&counts)
            .map(|(&s, &c)| if c == 0 { 0.0 } else { s / c as f64 });
        per_worker.sum::<f64>() / self.n_envs.max(1) as f64
    }

    /// Checks that every array has the length its shape says, naming the first that doesn't.
    pub fn validate(&self) -> Result<(), String> {
        let steps = self.unroll_len * self.n_envs;
        let checks = [
            ("obs", self.obs.len(), (steps + self.n_envs) * self.obs_len),
            (
                "actions",
                self.actions.len(),
                if self.action_dim == 0 { steps } else { 0 },
            ),
            (
                "continuous_actions",
                self.continuous_actions.len(),
                steps * self.action_dim,
            ),
            ("log_probs", self.log_probs.len(), steps),
            ("values", self.values.len(), steps + self.n_envs),
            ("rewards", self.rewards.len(), steps),
            ("dones", self.dones.len(), steps),
            (
                "episode_envs",
                self.episode_envs.len(),
                self.episode_returns.len(),
            ),
        ];
        let a = self.logit_width();
        let logit_checks = [
            ("logits", self.logits.len(), steps * a),
            ("lead_logits", self.lead_logits.len(), self.n_envs * a),
            (
                "lead_values",
                self.lead_values.len(),
                if a > 0 { self.n_envs } else { 0 },
            ),
        ];
        for (field, actual, expected) in checks.into_iter().chain(logit_checks) {
            if actual != expected {
                return Err(format!(
                    "unroll field `{field}` has {actual} values, expected {expected} \
                     (T = {}, N = {}, obs_len = {})",
                    self.unroll_len, self.n_envs, self.obs_len
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn filled(n_envs: usize, tag: f32) -> Unroll {
        let mut u = Unroll::with_capacity(1, tag as u64, 2, n_envs, 1);
        for t in 0..=2 {
            for n in 0..n_envs {
                let x = tag + (t * 10 + n) as f32;
                u.obs.push(x);
                u.values.push(x);
                if t < 2 {
                    u.actions.push(n);
                    u.log_probs.push(-x);
                    u.rewards.push(x);
                    u.dones.push(n == 0);
                }
            }
        }
        u.episode_returns = vec![tag];
        u.episode_envs = vec![n_envs - 1];
        u
    }

    #[test]
    fn concatenated_unrolls_keep_time_major_columns() {
        let (a, b) = (filled(2, 100.0), filled(1, 200.0));
        let c = Unroll::concat_envs(&[a, b]).unwrap();
        c.validate().unwrap();
        assert_eq!(c.n_envs, 3);
        assert_eq!(
            c.obs,
            vec![
                100.0, 101.0, 200.0, 110.0, 111.0, 210.0, 120.0, 121.0, 220.0
            ]
        );
        assert_eq!(c.rewards, vec![100.0, 101.0, 200.0, 110.0, 111.0, 210.0]);
        assert_eq!(c.episode_envs, vec![1, 2]);
        assert_eq!(c.policy_version, 100);
        let mut other = filled(1, 300.0);
        other.task = 2;
        assert!(
            Unroll::concat_envs(&[filled(1, 1.0), other])
                .unwrap_err()
                .contains("task")
        );
    }

    #[test]
    fn iteration_return_averages_per_worker_then_over_workers() {
        let mut u = Unroll::with_capacity(0, 0, 1, 3, 1);
        // Worker 0: episodes 1.0 and 0.0 (mean 0.5); worker 1: none (0); worker 2: 0.9.
        u.episode_returns = vec![1.0, 0.9, 0.0];
        u.episode_envs = vec![0, 2, 0];
        assert!((u.iteration_return() - (0.5 + 0.0 + 0.9) / 3.0).abs() < 1e-6);
        (u.obs, u.values) = (vec![0.0; 6], vec![0.0; 6]);
        (u.actions, u.log_probs) = (vec![0; 3], vec![0.0; 3]);
        (u.rewards, u.dones) = (vec![0.0; 3], vec![false; 3]);
        u.validate().unwrap();
        u.episode_envs.pop();
        assert!(u.validate().unwrap_err().contains("episode_envs"));
    }
}
