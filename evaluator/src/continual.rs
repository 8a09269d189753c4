//! Continual evaluation on pinned snapshots (SPEC §8.1–8.2).
//!
//! Every eval point evaluates **all** curriculum tasks, seen and unseen, on an
//! immutable snapshot taken right after the iteration that triggered it, so
//! evaluation can run beside training without changing any value.

use ndarray::ArrayView2;
use rand::SeedableRng;
use rand_pcg::Pcg64;

use envs::{Action, Env, EnvError};
use nn::heads::gaussian::DiagGaussian;
use nn::{ActionDist, Policy};

/// Why an eval point could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("evaluation environment: {0}")]
    Env(#[from] EnvError),
    #[error("evaluated policy: {0}")]
    Policy(#[from] nn::Error),
}

/// What one evaluation episode is worth (SPEC §8.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EpisodeValue {
    /// The undiscounted return (CT-graph, Minigrid, ProcGen).
    #[default]
    Return,
    /// 1 if any step succeeded, else 0 (Continual World).
    Success,
}

/// How the episodes of a task are run and valued.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeRule {
    pub episodes: usize,
    /// Bound on an episode that never ends (under a greedy policy, say).
    pub max_steps: usize,
    pub value: EpisodeValue,
    /// Seeds the action samples of a stochastic policy; each eval point and task draws
    /// from its own stream ([`episode_stream`]).
    pub seed: u64,
}

/// The sampling stream of eval point `eval_index`'s episodes of `task`: reproducible, and
/// the same whichever process evaluates.
pub fn episode_stream(seed: u64, eval_index: u64, task: usize) -> Pcg64 {
    let point = envs::derive_seed(envs::derive_seed(seed, 0xE7A1), eval_index);
    Pcg64::seed_from_u64(envs::derive_seed(point, task as u64))
}

/// Episodes of `task`, each worth what `rule.value` says: greedy (argmax, first maximum) for
/// a categorical policy, sampled for a Gaussian one as the original's
/// `run_episode_metaworld(deterministic = False)` (SPEC §3.7). Observations are normalised
/// with the policy's statistics, read-only (SPEC §3.6, §8.2).
pub fn evaluate_task(
    policy: &dyn Policy,
    env: &mut dyn Env,
    task: usize,
    rule: &EpisodeRule,
    rng: &mut Pcg64,
) -> Result<Vec<f64>, EvalError> {
    evaluate_task_watched(policy, env, task, rule, rng, &mut |_| {})
}

/// [`evaluate_task`], with `watch` shown the environment after every reset and step (to
/// render it: `maskrl enjoy`).
pub fn evaluate_task_watched(
    policy: &dyn Policy,
    env: &mut dyn Env,
    task: usize,
    rule: &EpisodeRule,
    rng: &mut Pcg64,
    watch: &mut dyn FnMut(&dyn Env),
) -> Result<Vec<f64>, EvalError> {
    env.set_task(task)?;
    let obs_len = env.obs_spec().len();
    let mut obs = vec![0.0f32; obs_len];
    let mut input = vec![0.0f32; obs_len];
    let mut values = Vec::with_capacity(rule.episodes);
    for _ in 0..rule.episodes {
        env.reset(&mut obs);
        watch(env);
        let (mut ret, mut success) = (0.0f64, false);
        for _ in 0..rule.max_steps {
            input.copy_from_slice(&obs);
            if let Some(n) = policy.normaliser() {
                n.standardise(&mut input)?;
            }
            let view = ArrayView2::from_shape((1, obs_len), &input).expect("one observation");
            let (out, _) = policy.infer(task, view)?;
            let s = match policy.action_dist() {
                ActionDist::Categorical { .. } => {
                    let action = argmax(out.row(0).as_slice().expect("contiguous logits"));
                    env.step(Action::Discrete(action), &mut obs)
                }
                ActionDist::Gaussian { dim } => {
                    let (mean, log_std) = out.view().split_at(ndarray::Axis(1), dim);
                    let action = DiagGaussian::new(mean, log_std)?.sample(rng);
                    let action = action.as_slice().expect("standard layout");
                    env.step(Action::Continuous(action), &mut obs)
                }
            };
            watch(env);
            ret += f64::from(s.reward);
            success |= s.success;
            if s.done {
                break;
            }
        }
        values.push(match rule.value {
            EpisodeValue::Return => ret,
            EpisodeValue::Success => f64::from(u8::from(success)),
        });
    }
    Ok(values)
}

/// One eval point: [`evaluate_task`] for every curriculum task of `env`, `[task][episode]`.
pub fn evaluate_all(
    policy: &dyn Policy,
    env: &mut dyn Env,
    rule: &EpisodeRule,
    eval_index: u64,
) -> Result<Vec<Vec<f64>>, EvalError> {
    (0..env.num_tasks())
        .map(|task| {
            let mut rng = episode_stream(rule.seed, eval_index, task);
            evaluate_task(policy, env, task, rule, &mut rng)
        })
        .collect()
}

/// The first maximum, as the greedy evaluator takes it.
pub(crate) fn argmax(xs: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in xs.iter().enumerate() {
        if x > xs[best] {
            best = i;
        }
    }
    best
}
