//! Task inference without an oracle: act on a task whose identity is not given.
//!
//! SupSup (Wortsman et al., 2020) picks, among the learned masks, the one whose output is the
//! most confident on the data at hand. Here, for RL: over the first `scoring_steps` steps of an
//! episode every candidate task k sees the observation as it would under task k (its own
//! one-hot label written in, [`Relabel`]), and a [`Score`] is summed (its policy's entropy, or
//! minus its value estimate); the agent acts greedily with the candidate of the lowest sum so
//! far and keeps the lowest one after the scoring steps. Every episode infers anew. With `eliminate_below`, a deployed agent that
//! meets the same unknown task episode after episode also learns from its returns: a
//! candidate whose episode scored below the threshold is not tried again (unless it is the
//! last). The learner is untouched; this is an evaluation mode.

use ndarray::ArrayView2;

use envs::{Action, Env};
use nn::heads::categorical::Categorical;
use nn::{ActionDist, Policy};

use crate::continual::{
    EpisodeRule, EpisodeValue, EvalError, argmax, episode_stream, evaluate_task,
};
use crate::store::InferenceRecord;

/// Writes "the observation as task k would show it" (its label) into an observation; `None`:
/// as no task would (the label cleared).
pub type Relabel<'a> = &'a dyn Fn(&mut [f32], Option<usize>);

/// A [`Relabel`] owned, to keep for a whole run.
pub type OwnedRelabel = Box<dyn Fn(&mut [f32], Option<usize>) + Send>;

/// What a candidate is scored by on each observation (the lowest sum wins).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Score {
    /// The entropy of its policy: the most confident mask (SupSup's criterion).
    #[default]
    Entropy,
    /// Minus its value estimate: the mask that expects the most return here.
    Value,
}

/// How the tasks are inferred.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InferenceRule {
    pub score: Score,
    /// Steps at the start of each episode over which every remaining candidate is scored.
    pub scoring_steps: usize,
    /// Score every candidate on the observation with its own label (`true`) or with none;
    /// the chosen one always acts with its own.
    pub score_with_own_label: bool,
    /// Across the episodes of one task: drop a candidate whose episode was worth less.
    pub eliminate_below: Option<f64>,
}

/// One episode under inference.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct InferredEpisode {
    /// The candidate acted with after the scoring steps.
    pub chosen: usize,
    /// The episode's worth (return or success), as [`EpisodeRule::value`] says.
    pub value: f64,
    /// The step at which the final choice was first made (0: the first observation decided).
    pub decided_at: usize,
    /// Candidates left when the episode began.
    pub candidates: usize,
}

/// One task evaluated twice: told its identity (the oracle) and with it hidden.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskComparison {
    pub task: usize,
    /// The oracle's mean episode value.
    pub oracle: f64,
    pub inferred: Vec<InferredEpisode>,
}

impl TaskComparison {
    /// The mean value of the inferred episodes.
    pub fn inferred_mean(&self) -> f64 {
        value_mean(&self.inferred)
    }

    /// The fraction of episodes that chose the task's own mask.
    pub fn accuracy(&self) -> f64 {
        accuracy(self.task, &self.inferred)
    }

    /// The mean step at which the choice settled.
    pub fn decided_at(&self) -> f64 {
        decided_at(&self.inferred)
    }

    /// The first episode worth at least `threshold` (what elimination is after), if any.
    pub fn first_reaching(&self, threshold: f64) -> Option<usize> {
        self.inferred.iter().position(|e| e.value >= threshold)
    }
}

fn value_mean(episodes: &[InferredEpisode]) -> f64 {
    mean(episodes.iter().map(|e| e.value))
}

fn decided_at(episodes: &[InferredEpisode]) -> f64 {
    mean(episodes.iter().map(|e| e.decided_at as f64))
}

/// The fraction of `episodes` of hidden `task` that chose its own mask.
fn accuracy(task: usize, episodes: &[InferredEpisode]) -> f64 {
    mean(
        episodes
            .iter()
            .map(|e| f64::from(u8::from(e.chosen == task))),
    )
}

fn mean(xs: impl Iterator<Item = f64>) -> f64 {
    let (n, s) = xs.fold((0usize, 0.0), |(n, s), x| (n + 1, s + x));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

/// Task inference at every eval point of a run (the evaluator's `--task-inference` mode):
/// beside the oracle's evaluation of every task, each task seen so far is evaluated with its
/// identity hidden among the seen ones, on an environment of its own (so that the oracle's
/// episodes are those of a run without it), reseeded at every point.
pub struct InferenceEval {
    pub rule: InferenceRule,
    pub relabel: OwnedRelabel,
    pub env: Box<dyn Env + Send>,
}

impl InferenceEval {
    /// The records of one eval point taken while `train_task` trained in `cycle`.
    pub fn point(
        &mut self,
        policy: &dyn Policy,
        episodes: &EpisodeRule,
        eval_index: u64,
        (train_task, cycle): (usize, u32),
    ) -> Result<Vec<InferenceRecord>, EvalError> {
        let candidates = seen_tasks(train_task, cycle, self.env.num_tasks());
        self.env.seed(envs::derive_seed(
            envs::derive_seed(episodes.seed, 0x1AFE),
            eval_index,
        ));
        candidates
            .iter()
            .map(|&task| {
                let inferred = evaluate_task_inferred(
                    policy,
                    self.env.as_mut(),
                    task,
                    &candidates,
                    &*self.relabel,
                    episodes,
                    &self.rule,
                )?;
                Ok(InferenceRecord {
                    task_k: task as u32,
                    candidates: candidates.len() as u32,
                    inferred_mean: value_mean(&inferred),
                    accuracy: accuracy(task, &inferred),
                    decided_at: decided_at(&inferred),
                })
            })
            .collect()
    }
}

/// The tasks an eval point taken while `train_task` trained in `cycle` has seen, curriculum
/// order being training order: 0..=train_task in the first cycle, all of them after.
pub fn seen_tasks(train_task: usize, cycle: u32, n_tasks: usize) -> Vec<usize> {
    match cycle {
        0 => (0..=train_task.min(n_tasks.saturating_sub(1))).collect(),
        _ => (0..n_tasks).collect(),
    }
}

/// Every task of `candidates` evaluated by the oracle (as at eval point 0, [`evaluate_task`])
/// and with its identity hidden among `candidates` ([`evaluate_task_inferred`]).
pub fn compare_with_oracle(
    policy: &dyn Policy,
    env: &mut dyn Env,
    candidates: &[usize],
    relabel: Relabel<'_>,
    rule: &EpisodeRule,
    inference: &InferenceRule,
) -> Result<Vec<TaskComparison>, EvalError> {
    candidates
        .iter()
        .map(|&task| {
            let mut rng = episode_stream(rule.seed, 0, task);
            let oracle = evaluate_task(policy, env, task, rule, &mut rng)?;
            let inferred =
                evaluate_task_inferred(policy, env, task, candidates, relabel, rule, inference)?;
            Ok(TaskComparison {
                task,
                oracle: mean(oracle.into_iter()),
                inferred,
            })
        })
        .collect()
}

/// `rule.episodes` episodes of `task` with its identity hidden: each infers a task among
/// `candidates` (the learned ones) as the module says. Categorical policies only (the
/// entropy of a Gaussian head barely depends on the state).
pub fn evaluate_task_inferred(
    policy: &dyn Policy,
    env: &mut dyn Env,
    task: usize,
    candidates: &[usize],
    relabel: Relabel<'_>,
    rule: &EpisodeRule,
    inference: &InferenceRule,
) -> Result<Vec<InferredEpisode>, EvalError> {
    if !matches!(policy.action_dist(), ActionDist::Categorical { .. }) {
        return Err(EvalError::Policy(nn::Error::value(
            "task inference",
            "a Gaussian policy",
            "needs a categorical policy (CT-graph, Minigrid, ProcGen)",
        )));
    }
    if candidates.is_empty() {
        return Err(EvalError::Policy(nn::Error::value(
            "candidates",
            "[]",
            "task inference needs at least one learned task",
        )));
    }
    env.set_task(task)?;
    let obs_len = env.obs_spec().len();
    let mut obs = vec![0.0f32; obs_len];
    let mut input = vec![0.0f32; obs_len];
    let mut alive: Vec<usize> = candidates.to_vec();
    let mut out = Vec::with_capacity(rule.episodes);
    for _ in 0..rule.episodes {
        env.reset(&mut obs);
        let mut score = vec![0.0f64; alive.len()];
        let mut current = 0usize;
        let mut decided_at = 0usize;
        let (mut ret, mut success) = (0.0f64, false);
        for t in 0..rule.max_steps {
            let logits = if t < inference.scoring_steps {
                let mut chosen_logits = Vec::new();
                let mut all = Vec::with_capacity(alive.len());
                let label = |k| inference.score_with_own_label.then_some(k);
                for (i, &k) in alive.iter().enumerate() {
                    let (l, value) = outputs_under(policy, &obs, &mut input, k, label(k), relabel)?;
                    score[i] += match inference.score {
                        Score::Entropy => f64::from(entropy_of(&l)?),
                        Score::Value => -f64::from(value),
                    };
                    all.push(l);
                }
                let best = argmin(&score);
                if best != current {
                    current = best;
                    decided_at = t;
                }
                if inference.score_with_own_label {
                    std::mem::swap(&mut chosen_logits, &mut all[current]);
                    chosen_logits
                } else {
                    let k = alive[current];
                    outputs_under(policy, &obs, &mut input, k, Some(k), relabel)?.0
                }
            } else {
                let k = alive[current];
                outputs_under(policy, &obs, &mut input, k, Some(k), relabel)?.0
            };
            let s = env.step(Action::Discrete(argmax(&logits)), &mut obs);
            ret += f64::from(s.reward);
            success |= s.success;
            if s.done {
                break;
            }
        }
        let value = match rule.value {
            EpisodeValue::Return => ret,
            EpisodeValue::Success => f64::from(u8::from(success)),
        };
        let chosen = alive[current];
        out.push(InferredEpisode {
            chosen,
            value,
            decided_at,
            candidates: alive.len(),
        });
        if let Some(threshold) = inference.eliminate_below
            && value < threshold
            && alive.len() > 1
        {
            alive.retain(|&k| k != chosen);
        }
    }
    Ok(out)
}

/// Mask `k`'s logits and value for `obs` labelled as `label` says.
fn outputs_under(
    policy: &dyn Policy,
    obs: &[f32],
    input: &mut [f32],
    k: usize,
    label: Option<usize>,
    relabel: Relabel<'_>,
) -> Result<(Vec<f32>, f32), EvalError> {
    input.copy_from_slice(obs);
    relabel(input, label);
    if let Some(n) = policy.normaliser() {
        n.standardise(input)?;
    }
    let view = ArrayView2::from_shape((1, input.len()), &*input).expect("one observation");
    let (out, values) = policy.infer(k, view)?;
    Ok((out.row(0).to_vec(), values[0]))
}

/// The entropy of the categorical distribution over one row of logits.
fn entropy_of(logits: &[f32]) -> Result<f32, EvalError> {
    let row = ArrayView2::from_shape((1, logits.len()), logits).expect("one row");
    Ok(Categorical::from_logits(row)?.entropy()[0])
}

/// The first minimum.
fn argmin(xs: &[f64]) -> usize {
    let mut best = 0;
    for (i, &x) in xs.iter().enumerate() {
        if x < xs[best] {
            best = i;
        }
    }
    best
}
