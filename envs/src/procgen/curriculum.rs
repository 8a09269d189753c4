//! The paper's ProcGen curriculum (SPEC §6.3, CORA `procgen_6_tasks_5_cycles`) and the
//! observation the ProcGen networks see (SPEC §2.3, §4.2).
//!
//! Tasks in curriculum order, CORA ids: game i's train task (200 levels from 0, easy) is task
//! 2i and its test task (the full level distribution, never trained) is task 2i + 1; both
//! share mask slot i ([`mask_slot`]).

use super::{CURRICULUM_GAMES, Procgen, ProcgenLib, ProcgenOptions};
use crate::{Action, ActionSpec, Env, EnvError, ObsSpec, Step, render};

/// The 12 tasks: train and test task of each game, interleaved.
pub fn paper_tasks() -> Vec<ProcgenOptions> {
    CURRICULUM_GAMES
        .iter()
        .flat_map(|g| [ProcgenOptions::train(g), ProcgenOptions::test(g)])
        .collect()
}

/// Whether curriculum task `task` is trained (the even ids) or only evaluated.
pub fn is_train_task(task: usize) -> bool {
    task.is_multiple_of(2)
}

/// The mask (and game) of curriculum task `task`: train and test variants share it.
pub fn mask_slot(task: usize) -> usize {
    task / 2
}

/// The registry's `procgen`: the 12-task curriculum with the previous reward and action
/// appended to each observation.
pub fn paper_curriculum() -> Result<WithPrevious<Procgen>, EnvError> {
    let env = Procgen::new(ProcgenLib::locate()?, paper_tasks())?;
    Ok(WithPrevious::new(env))
}

/// Appends `[previous reward, previous action]` to every observation, as torchbeast's
/// environment wrapper feeds the network (SPEC §4.2): both start at 0 and carry over episode
/// boundaries (the first frame of an episode sees the last reward and action of the one
/// before). The network clamps the reward and one-hot encodes the action.
pub struct WithPrevious<E> {
    inner: E,
    obs_spec: ObsSpec,
    prev_reward: f32,
    prev_action: usize,
}

impl<E: Env> WithPrevious<E> {
    pub fn new(inner: E) -> Self {
        let mut obs_spec = inner.obs_spec().clone();
        let n = obs_spec.len();
        obs_spec.shape = vec![n + 2];
        Self {
            inner,
            obs_spec,
            prev_reward: 0.0,
            prev_action: 0,
        }
    }

    /// Width of the wrapped observation (without the two appended values).
    pub fn frame_len(&self) -> usize {
        self.obs_spec.len() - 2
    }

    fn write_previous(&self, obs: &mut [f32]) {
        let n = self.frame_len();
        obs[n] = self.prev_reward;
        obs[n + 1] = self.prev_action as f32;
    }
}

impl<E: Env> Env for WithPrevious<E> {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        self.inner.action_spec()
    }

    fn num_tasks(&self) -> usize {
        self.inner.num_tasks()
    }

    fn task_name(&self, task: usize) -> String {
        self.inner.task_name(task)
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        self.inner.set_task(task)
    }

    fn task(&self) -> usize {
        self.inner.task()
    }

    fn seed(&mut self, seed: u64) {
        self.inner.seed(seed);
    }

    fn reset(&mut self, obs: &mut [f32]) {
        let n = self.frame_len();
        self.inner.reset(&mut obs[..n]);
        self.write_previous(obs);
    }

    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        let n = self.frame_len();
        let step = self.inner.step(action, &mut obs[..n]);
        self.prev_reward = step.reward;
        if let Action::Discrete(a) = action {
            self.prev_action = a;
        }
        self.write_previous(obs);
        step
    }

    fn expert_action(&self) -> Option<usize> {
        self.inner.expert_action()
    }

    fn render_ascii(&self) -> String {
        self.inner.render_ascii()
    }

    fn render_rgb(&self) -> render::Image {
        self.inner.render_rgb()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ctgraph::{CtGraph, CtGraphConfig};

    #[test]
    fn task_ids_follow_cora() {
        let tasks = paper_tasks();
        assert_eq!(tasks.len(), 12);
        for (i, t) in tasks.iter().enumerate() {
            assert_eq!(t.env_name, CURRICULUM_GAMES[i / 2]);
            assert_eq!(t.num_levels, if is_train_task(i) { 200 } else { 0 });
            assert_eq!(mask_slot(i), i / 2);
        }
    }

    #[test]
    fn previous_reward_and_action_carry_over_episodes() {
        // A CT-graph stands in for procgen (no library needed): rewards and dones are known.
        let mut env = WithPrevious::new(CtGraph::new(CtGraphConfig::paper(2).unwrap()).unwrap());
        let n = env.obs_spec().len();
        let mut obs = vec![0.0f32; n];
        env.reset(&mut obs);
        assert_eq!(&obs[n - 2..], &[0.0, 0.0]);
        let mut last = (0.0, 0);
        for i in 0..40 {
            let a = i % 3;
            let s = env.step(Action::Discrete(a), &mut obs);
            assert_eq!(&obs[n - 2..], &[s.reward, a as f32]);
            last = (s.reward, a);
            if s.done {
                env.reset(&mut obs);
                assert_eq!(
                    &obs[n - 2..],
                    &[last.0, last.1 as f32],
                    "carried over the reset"
                );
            }
        }
        assert!(last.1 < 3);
    }
}
