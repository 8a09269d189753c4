use crate::{Action, Env};

/// What [`VecEnv::step_discrete`] reports for one environment.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct VecStep {
    pub reward: f32,
    /// The step ended an episode; the observation now in the buffer is the
    /// first one of the next episode (gym3's `first`).
    pub done: bool,
    /// The episode ended by time limit only.
    pub truncated: bool,
    /// On `done`: the undiscounted return of the finished episode.
    pub episode_return: Option<f32>,
    /// On `done`: the length of the finished episode.
    pub episode_len: Option<u32>,
    /// On `done`: whether any step of the finished episode succeeded ([`crate::Step::success`]).
    pub episode_success: Option<bool>,
}

/// N environments stepped together, with automatic reset.
///
/// Observations live in one contiguous `[n][obs_len]` buffer, so a learner can
/// hand them to a network without copying. Stepping is single-threaded: one
/// `VecEnv` per core is the way to use more cores (actors do exactly that).
pub struct VecEnv {
    envs: Vec<Box<dyn Env>>,
    obs_len: usize,
    obs: Vec<f32>,
    first: Vec<bool>,
    running_return: Vec<f32>,
    running_len: Vec<u32>,
    running_success: Vec<bool>,
    last: Vec<VecStep>,
    /// Scratch: the environments whose step is in flight.
    begun: Vec<usize>,
    /// Where kept ([`VecEnv::keep_final_obs`]): each environment's last observation of the
    /// episode its latest step ended.
    final_obs: Option<Vec<f32>>,
}

impl VecEnv {
    /// Wraps `envs` (all of the same observation length) and resets them all.
    /// Environment `i` is seeded with `seed + i`, as DeepRL's `Task` does.
    pub fn new(mut envs: Vec<Box<dyn Env>>, seed: u64) -> Self {
        assert!(!envs.is_empty(), "a VecEnv needs at least one environment");
        let obs_len = envs[0].obs_spec().len();
        assert!(
            envs.iter().all(|e| e.obs_spec().len() == obs_len),
            "all environments of a VecEnv must share the observation length"
        );
        let n = envs.len();
        let mut obs = vec![0.0; n * obs_len];
        for (i, (env, o)) in envs
            .iter_mut()
            .zip(obs.chunks_exact_mut(obs_len))
            .enumerate()
        {
            env.seed(seed + i as u64);
            env.reset(o);
        }
        VecEnv {
            envs,
            obs_len,
            obs,
            first: vec![true; n],
            running_return: vec![0.0; n],
            running_len: vec![0; n],
            running_success: vec![false; n],
            last: vec![VecStep::default(); n],
            begun: Vec::with_capacity(n),
            final_obs: None,
        }
    }

    /// Keeps the last observation of every episode that ends (before the automatic reset
    /// overwrites it), for callers that bootstrap from it (Gymnasium's `final_obs`).
    pub fn keep_final_obs(mut self) -> Self {
        self.final_obs = Some(vec![0.0; self.obs.len()]);
        self
    }

    /// `[n][obs_len]`: row i is environment i's final observation of the episode its latest
    /// step ended (stale where that step did not end one); `None` unless kept.
    pub fn final_obs(&self) -> Option<&[f32]> {
        self.final_obs.as_deref()
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    pub fn obs_len(&self) -> usize {
        self.obs_len
    }

    /// The current observations, `[n][obs_len]` row-major.
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// What each environment's latest step reported.
    pub fn last_steps(&self) -> &[VecStep] {
        &self.last
    }

    /// Whether each current observation starts an episode.
    pub fn first(&self) -> &[bool] {
        &self.first
    }

    pub fn envs(&self) -> &[Box<dyn Env>] {
        &self.envs
    }

    /// Switches every environment to `task` and starts new episodes.
    pub fn set_task(&mut self, task: usize) -> Result<(), crate::EnvError> {
        for (env, o) in self
            .envs
            .iter_mut()
            .zip(self.obs.chunks_exact_mut(self.obs_len))
        {
            env.set_task(task)?;
            env.reset(o);
        }
        self.first.fill(true);
        self.running_return.fill(0.0);
        self.running_len.fill(0);
        self.running_success.fill(false);
        Ok(())
    }

    /// Steps every environment with its discrete action.
    pub fn step_discrete(&mut self, actions: &[usize]) -> &[VecStep] {
        assert_eq!(actions.len(), self.envs.len(), "one action per environment");
        self.step_all(|i| Action::Discrete(actions[i]));
        &self.last
    }

    /// Steps every environment with its continuous action (`[n][dim]` row-major).
    pub fn step_continuous(&mut self, actions: &[f32]) -> &[VecStep] {
        let dim = actions.len() / self.envs.len();
        assert_eq!(
            dim * self.envs.len(),
            actions.len(),
            "one action per environment"
        );
        self.step_all(|i| Action::Continuous(&actions[i * dim..(i + 1) * dim]));
        &self.last
    }

    /// Begins every environment's step that can run elsewhere ([`Env::begin_step`]), steps
    /// the others, then finishes the begun ones in order.
    fn step_all<'a>(&mut self, action: impl Fn(usize) -> Action<'a>) {
        let mut begun = std::mem::take(&mut self.begun);
        begun.clear();
        for i in 0..self.envs.len() {
            if self.envs[i].begin_step(action(i)) {
                begun.push(i);
            } else {
                let o = &mut self.obs[i * self.obs_len..(i + 1) * self.obs_len];
                let s = self.envs[i].step(action(i), o);
                self.record(i, s);
            }
        }
        for &i in &begun {
            let o = &mut self.obs[i * self.obs_len..(i + 1) * self.obs_len];
            let s = self.envs[i].end_step(o);
            self.record(i, s);
        }
        self.begun = begun;
    }

    /// Books step `s` of environment `i`, resetting it at the end of an episode.
    fn record(&mut self, i: usize, s: crate::Step) {
        let o = &mut self.obs[i * self.obs_len..(i + 1) * self.obs_len];
        let env = &mut self.envs[i];
        self.running_return[i] += s.reward;
        self.running_len[i] += 1;
        self.running_success[i] |= s.success;
        let mut out = VecStep {
            reward: s.reward,
            done: s.done,
            truncated: s.truncated,
            episode_return: None,
            episode_len: None,
            episode_success: None,
        };
        if s.done {
            out.episode_return = Some(std::mem::take(&mut self.running_return[i]));
            out.episode_len = Some(std::mem::take(&mut self.running_len[i]));
            out.episode_success = Some(std::mem::take(&mut self.running_success[i]));
            if let Some(f) = &mut self.final_obs {
                f[i * self.obs_len..(i + 1) * self.obs_len].copy_from_slice(o);
            }
            env.reset(o);
        }
        self.first[i] = s.done;
        self.last[i] = out;
    }
}
