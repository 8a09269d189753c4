//! The CT-graph state machine (`CTgraph_env.py`, dev branch) behind [`crate::Env`].
//!
//! Two numpy streams drive it, as in the original:
//! - the *image stream* (`CTgraph_images.rnd`, seeded with `image_dataset.seed`)
//!   generates the dataset and then serves every read (`getNoisyImage`: per-pixel noise,
//!   then a rotation angle; with noise 0 and rotation 1 a read draws nothing);
//! - the *env stream* (`CTgraphEnv.rnd`, seeded with the image seed, then re-seeded with
//!   `general_seed`) draws the default high-reward path at construction, one `rand()` on
//!   every wait step with action 0, and random images in POMDP state types.

use super::config::{CtGraphConfig, Layout, RewardDistribution, StateType};
use super::images::{self, PIXELS, SIDE};
use super::mt19937::Mt19937;
use crate::{Action, ActionSpec, EnvError, ObsSpec, Step};

/// What the raw env's `step` returns besides the image (old gym 4-tuple, no info).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RawStep {
    pub reward: f64,
    pub done: bool,
}

/// One CT-graph environment: a tree of depth D and branching B whose B^D leaves are
/// the tasks (task k = the leaf whose path is k in base B, first decision = most
/// significant digit).
///
/// The observation is what mask-lrl's `MetaCTgraphFlatObs` feeds the network without
/// the task label: the image flattened row-major (144 values, or `nr_of_images + 1`
/// in 1-D mode) and scaled by DeepRL's `ImageNormalizer`, i.e. `f32(u8 · (1/255))`.
///
/// Episodes: there is no time limit; with `wait_prob = 0` every non-crashing
/// trajectory reaches a leaf in 2D + 2 steps and the next step ends the episode
/// (`done`, home image), 2D + 3 steps in all. A crash (a non-zero action at a wait
/// state, action 0 at a decision state) ends it at once (image 1). The raw env does
/// not reset itself on `done`; the caller (or [`crate::VecEnv`]) must `reset`.
pub struct CtGraph {
    config: CtGraphConfig,
    layout: Layout,
    obs_spec: ObsSpec,
    action_spec: ActionSpec,
    /// 2-D dataset, `[image][pixel]` (empty in 1-D mode, whose images are one-hot).
    dataset: Vec<u8>,
    obs_len: usize,
    high_value: i64,
    image_rng: Mt19937,
    env_rng: Mt19937,
    /// `ImageNormalizer` applied to each uint8 value.
    scale: [f32; 256],
    default_path: Vec<usize>,
    high_reward_path: Vec<usize>,
    /// The task of the current episode.
    episode_task: usize,
    /// The task the next `reset` starts (`set_task`).
    pending_task: usize,
    state: StateType,
    /// k: decisions taken in this episode.
    decisions: usize,
    /// `recorded_path`: the branch taken at each decision, −1 where none yet.
    path: Vec<i64>,
    image_idx: usize,
    /// The current observation as the raw env returns it (uint8 values).
    current: Vec<u8>,
    noise: Vec<i64>,
    noisy_in: Vec<f64>,
    noisy_out: Vec<f64>,
}

impl CtGraph {
    /// Builds the env as `CTgraphEnv.init(conf, CTgraph_images(conf))` does: generate the
    /// dataset, seed the env stream, draw the default high-reward path, and make the
    /// two reads of construction (they matter only when reads draw noise).
    pub fn new(config: CtGraphConfig) -> Result<CtGraph, EnvError> {
        let layout = config.validate()?;
        let high_value = 254 - layout.noise;
        let (obs_len, dataset, image_rng) = if layout.one_d {
            (
                layout.nr_of_images + 1,
                Vec::new(),
                Mt19937::new(layout.image_seed),
            )
        } else {
            let (generated, rng) =
                images::generate_dataset(layout.image_seed, layout.nr_of_images, layout.noise);
            let dataset = generated.iter().flat_map(|g| g.image_u8).collect();
            (PIXELS, dataset, rng)
        };
        let mut env_rng = Mt19937::new(layout.image_seed);
        env_rng.seed(layout.general_seed);
        let b = layout.branch as u64;
        let default_path: Vec<usize> = (0..layout.depth)
            .map(|_| env_rng.bounded(0, b - 1) as usize)
            .collect();
        let task = path_to_task(&default_path, layout.branch);
        let shape = if layout.one_d {
            vec![obs_len, 1]
        } else {
            vec![SIDE, SIDE]
        };
        let mut scale = [0f32; 256];
        for (v, s) in scale.iter_mut().enumerate() {
            *s = ((1.0f64 / 255.0) * v as f64) as f32;
        }
        let mut env = CtGraph {
            obs_spec: ObsSpec {
                shape,
                low: 0.0,
                high: 1.0,
            },
            action_spec: ActionSpec::Discrete(layout.branch + 1),
            dataset,
            obs_len,
            high_value,
            image_rng,
            env_rng,
            scale,
            high_reward_path: default_path.clone(),
            default_path,
            episode_task: task,
            pending_task: task,
            state: StateType::Home,
            decisions: 0,
            path: vec![-1; layout.depth],
            image_idx: 0,
            current: vec![0; obs_len],
            noise: vec![0; obs_len],
            noisy_in: vec![0.0; obs_len],
            noisy_out: vec![0.0; obs_len],
            config,
            layout,
        };
        // `complete_reset()` reads once, then `init` returns a second read.
        env.reset_episode();
        env.read_current();
        env.read_current();
        Ok(env)
    }

    pub fn config(&self) -> &CtGraphConfig {
        &self.config
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The high-reward path drawn from the env stream at construction.
    pub fn default_high_reward_path(&self) -> &[usize] {
        &self.default_path
    }

    /// The high-reward path of the current episode.
    pub fn high_reward_path(&self) -> &[usize] {
        &self.high_reward_path
    }

    /// The path of task `task` (its digits in base B, first decision first).
    pub fn task_path(&self, task: usize) -> Vec<usize> {
        task_to_path(task, self.layout.depth, self.layout.branch)
    }

    /// Selects the task whose path is `path` (`set_high_reward_path`), from the next
    /// `reset` on.
    pub fn set_high_reward_path(&mut self, path: &[usize]) -> Result<(), EnvError> {
        let l = &self.layout;
        if path.len() != l.depth || path.iter().any(|&p| p >= l.branch) {
            return Err(EnvError::invalid(
                "high_reward_path",
                format!("{path:?}"),
                format!("needs {} branches, each below {}", l.depth, l.branch),
            ));
        }
        self.pending_task = path_to_task(path, l.branch);
        Ok(())
    }

    pub fn state_type(&self) -> StateType {
        self.state
    }

    /// Decisions taken so far in this episode.
    pub fn decisions_taken(&self) -> usize {
        self.decisions
    }

    /// The dataset index of the current observation (`X()`).
    pub fn image_index(&self) -> usize {
        self.image_idx
    }

    /// The current observation as the raw env returns it (uint8 values, row-major).
    pub fn image(&self) -> &[u8] {
        &self.current
    }

    /// The stored 2-D dataset image `idx` (`None` in 1-D mode or out of range).
    pub fn dataset_image(&self, idx: usize) -> Option<&[u8]> {
        self.dataset.get(idx * PIXELS..(idx + 1) * PIXELS)
    }

    /// numpy's MT19937 `pos` of the image stream.
    pub fn image_rng_pos(&self) -> usize {
        self.image_rng.pos()
    }

    /// numpy's MT19937 `pos` of the env stream.
    pub fn env_rng_pos(&self) -> usize {
        self.env_rng.pos()
    }

    /// `reset()`: applies the selected task and starts an episode at home; the image
    /// is then in [`CtGraph::image`].
    pub fn reset_raw(&mut self) {
        self.episode_task = self.pending_task;
        let (depth, branch) = (self.layout.depth, self.layout.branch);
        let mut k = self.episode_task;
        for p in self.high_reward_path.iter_mut().rev().take(depth) {
            *p = k % branch;
            k /= branch;
        }
        self.reset_episode();
        self.read_current();
    }

    /// `step(action)` of the raw env; the returned image is then in [`CtGraph::image`].
    pub fn step_raw(&mut self, action: usize) -> RawStep {
        let crash = self.config.reward.crash_reward_value;
        let (reward, done) = match self.state {
            StateType::Home => {
                self.state = StateType::Wait;
                (0.0, false)
            }
            StateType::Wait if action == 0 => {
                // The draw is made even with wait_prob = 0: it moves the env stream.
                if self.env_rng.random_sample() < self.layout.wait_prob {
                    (0.0, false)
                } else if self.decisions == self.layout.depth {
                    self.state = StateType::End;
                    let reward = self.calculate_reward();
                    self.read_current();
                    self.add_reward_cue(reward / self.config.reward.high_reward_value);
                    return RawStep {
                        reward,
                        done: false,
                    };
                } else {
                    self.state = StateType::Decision;
                    (0.0, false)
                }
            }
            StateType::Wait => {
                self.state = StateType::Crash;
                (crash, true)
            }
            StateType::Decision if action > 0 => {
                self.path[self.decisions] = i64::try_from(action).unwrap_or(i64::MAX) - 1;
                self.decisions += 1;
                self.state = StateType::Wait;
                (0.0, false)
            }
            StateType::Decision => {
                self.state = StateType::Crash;
                (crash, true)
            }
            StateType::End => {
                // The original's internal `reset()` reads (and discards) an image too.
                self.reset_episode();
                self.read_current();
                (0.0, true)
            }
            StateType::Crash => {
                self.state = StateType::Home;
                (0.0, true)
            }
        };
        self.read_current();
        RawStep { reward, done }
    }

    fn reset_episode(&mut self) {
        self.state = StateType::Home;
        self.decisions = 0;
        self.path.fill(-1);
    }

    fn write_obs(&self, obs: &mut [f32]) {
        assert_eq!(
            obs.len(),
            self.obs_len,
            "observation buffer has {} values, expected {}",
            obs.len(),
            self.obs_len
        );
        for (o, &v) in obs.iter_mut().zip(&self.current) {
            *o = self.scale[usize::from(v)];
        }
    }

    /// `X()`: the dataset index shown in the current state.
    fn observation_index(&mut self) -> usize {
        let l = &self.layout;
        let o = &self.config.observations;
        let st = self.state.code();
        let [lo, hi] = l.obs_ranges[st];
        let random = |rng: &mut Mt19937| rng.bounded(lo as i64, (hi - lo) as u64) as usize;
        if !(o.mdp_decision_s || o.mdp_wait_s) {
            return random(&mut self.env_rng);
        }
        match self.state {
            StateType::Home => 0,
            StateType::Crash => 1,
            StateType::Wait if !o.mdp_wait_s => random(&mut self.env_rng),
            StateType::Decision if !o.mdp_decision_s => random(&mut self.env_rng),
            _ => {
                // Node id: B^k + (path prefix in base B), or 0 at the root.
                let b = l.branch as i64;
                let mut idx: i64 = 0;
                if self.decisions > 0 {
                    idx = b.wrapping_pow(self.decisions as u32);
                    let mut place = 1i64;
                    for &p in self.path[..self.decisions].iter().rev() {
                        idx = idx.wrapping_add(p.wrapping_mul(place));
                        place = place.wrapping_mul(b);
                    }
                }
                ((idx - 1).max(0) as u64 % l.set_sizes[st] as u64) as usize + lo
            }
        }
    }

    /// `getNoisyImage(X())` into `self.current`.
    fn read_current(&mut self) {
        let idx = self.observation_index();
        self.image_idx = idx;
        let noise_rng = self.layout.noise as u64;
        let draws_noise = noise_rng > 0;
        if draws_noise {
            self.image_rng
                .randint_fill(0, noise_rng as i64 + 1, &mut self.noise);
        }
        if self.layout.one_d {
            // One-hot column; no rotation in 1-D mode.
            self.current.fill(0);
            if idx < self.layout.nr_of_images {
                self.current[idx] = self.high_value as u8;
            }
            if draws_noise {
                for (c, &n) in self.current.iter_mut().zip(&self.noise) {
                    *c += n as u8;
                }
            }
            return;
        }
        let src = &self.dataset[idx * PIXELS..(idx + 1) * PIXELS];
        let angle = self
            .image_rng
            .bounded(0, (self.layout.small_rotation - 1) as u64);
        if angle == 0 {
            // rotate(·, 0) is the exact identity.
            self.current.copy_from_slice(src);
            if draws_noise {
                for (c, &n) in self.current.iter_mut().zip(&self.noise) {
                    *c += n as u8;
                }
            }
            return;
        }
        for ((x, &s), &n) in self.noisy_in.iter_mut().zip(src).zip(&self.noise) {
            *x = f64::from(s) + if draws_noise { n as f64 } else { 0.0 };
        }
        images::rotate(
            &self.noisy_in,
            SIDE,
            SIDE,
            angle as f64,
            &mut self.noisy_out,
        );
        for (c, &f) in self.current.iter_mut().zip(&self.noisy_out) {
            *c = f as u8;
        }
    }

    /// `add_reward_cue(img, reward / high)`: the central 6×6 square (2-D) or the last
    /// row (1-D) set to `high_value · ratio`, cast to uint8.
    fn add_reward_cue(&mut self, ratio: f64) {
        let v = numpy_f64_to_u8(self.high_value as f64 * ratio);
        if self.layout.one_d {
            if let Some(last) = self.current.last_mut() {
                *last = v;
            }
            return;
        }
        for r in 3..9 {
            self.current[r * SIDE + 3..r * SIDE + 9].fill(v);
        }
    }

    /// `calculate_reward()` at a leaf.
    fn calculate_reward(&self) -> f64 {
        let high = self.config.reward.high_reward_value;
        let depth = self.layout.depth;
        let diffs = self
            .high_reward_path
            .iter()
            .zip(&self.path)
            .map(|(&h, &p)| (h as i64).wrapping_sub(p));
        match self.config.reward.reward_distribution {
            RewardDistribution::NeedleInHaystack => {
                let denom = (self.layout.branch - 1) as f64;
                // depth <= 52 (B^D <= 2^52), so the terms fit on the stack.
                let mut terms = [0f64; 64];
                for (t, d) in terms.iter_mut().zip(diffs) {
                    *t = (d as f64 / denom).abs();
                }
                let sum = numpy_sum(&terms[..depth]);
                high * (1.0 - sum / depth as f64).floor()
            }
            RewardDistribution::Linear => {
                let weighted: i64 = diffs
                    .enumerate()
                    .map(|(i, d)| (depth - i) as i64 * (1 - d.wrapping_abs()))
                    .sum();
                let weights = (depth * (depth + 1) / 2) as i64;
                weighted as f64 / weights as f64 * high
            }
        }
    }
}

impl crate::Env for CtGraph {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn num_tasks(&self) -> usize {
        self.layout.n_leaves
    }

    /// mask-lrl's task name, `ctgraph_d{D}_b{B}_imgseed_{seed}_task_{k}`.
    fn task_name(&self, task: usize) -> String {
        let l = &self.layout;
        format!(
            "ctgraph_d{}_b{}_imgseed_{}_task_{task}",
            l.depth, l.branch, l.image_seed
        )
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        if task >= self.layout.n_leaves {
            return Err(EnvError::TaskOutOfRange {
                env: self.task_name(task),
                task,
                num_tasks: self.layout.n_leaves,
            });
        }
        self.pending_task = task;
        Ok(())
    }

    fn task(&self) -> usize {
        self.pending_task
    }

    /// The optimal script `[0, 0, p0+1, 0, p1+1, …, 0, p_{D−1}+1, 0, 0]`: advance
    /// everywhere except at a decision, where the high-reward branch is taken.
    fn expert_action(&self) -> Option<usize> {
        Some(match self.state {
            StateType::Decision => self.high_reward_path[self.decisions] + 1,
            _ => 0,
        })
    }

    /// The original's `seed()` is gym's base `Env.seed`, which never touches the
    /// CT-graph streams (they depend only on `image_dataset.seed` and `general_seed`),
    /// so this does nothing: every worker of a run sees the same streams, as in mask-lrl.
    fn seed(&mut self, _seed: u64) {}

    fn reset(&mut self, obs: &mut [f32]) {
        self.reset_raw();
        self.write_obs(obs);
    }

    /// A `Continuous` action is outside this env's space and is read as action 0.
    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        let a = match action {
            Action::Discrete(a) => a,
            Action::Continuous(_) => 0,
        };
        let raw = self.step_raw(a);
        self.write_obs(obs);
        Step {
            reward: raw.reward as f32,
            done: raw.done,
            truncated: false,
            success: false,
        }
    }

    fn render_ascii(&self) -> String {
        super::render::ascii(self)
    }

    fn render_rgb(&self) -> crate::render::Image {
        super::render::rgb(self)
    }
}

/// Task index of `path` (base-B digits, first decision most significant).
pub(crate) fn path_to_task(path: &[usize], branch: usize) -> usize {
    path.iter().fold(0, |k, &p| k * branch + p)
}

fn task_to_path(mut task: usize, depth: usize, branch: usize) -> Vec<usize> {
    let mut path = vec![0; depth];
    for p in path.iter_mut().rev() {
        *p = task % branch;
        task /= branch;
    }
    path
}

/// numpy's `add.reduce` of a float64 vector: the first element, plus the pairwise sum
/// of the rest (`DOUBLE_pairwise_sum`, blocks of 8 accumulators, split above 128).
fn numpy_sum(a: &[f64]) -> f64 {
    match a.split_first() {
        None => 0.0,
        Some((first, rest)) => first + pairwise_sum(rest),
    }
}

fn pairwise_sum(a: &[f64]) -> f64 {
    let n = a.len();
    if n < 8 {
        a.iter().fold(0.0, |s, &x| s + x)
    } else if n <= 128 {
        let mut r = [0f64; 8];
        r.copy_from_slice(&a[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for j in 0..8 {
                r[j] += a[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &x in &a[i..] {
            res += x;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        pairwise_sum(&a[..n2]) + pairwise_sum(&a[n2..])
    }
}

/// numpy's float64 → uint8 assignment cast on x86-64 (`cvttsd2si` to int32, low byte;
/// NaN and out-of-range values give the "integer indefinite" 0x80000000, i.e. 0).
fn numpy_f64_to_u8(v: f64) -> u8 {
    if v.is_finite() && v > -2_147_483_649.0 && v < 2_147_483_648.0 {
        (v as i32) as u8
    } else {
        0
    }
}
