//! Continual evaluation on pinned snapshots (SPEC §8.1–8.2).
//!
//! Every eval point evaluates **all** curriculum tasks, seen and unseen, on an
//! immutable snapshot taken right after the iteration that triggered it, so
//! evaluation can run beside training without changing any value.

use ndarray::ArrayView2;

use envs::{Action, Env, EnvError};
use nn::Policy;

/// Why an eval point could not be computed.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    #[error("evaluation environment: {0}")]
    Env(#[from] EnvError),
    #[error("evaluated policy: {0}")]
    Policy(#[from] nn::Error),
}

/// Greedy (argmax, first maximum) episodes of `task`; returns each episode's return.
///
/// `max_steps` bounds an episode that never ends under the greedy policy.
pub fn evaluate_task(
    policy: &dyn Policy,
    env: &mut dyn Env,
    task: usize,
    episodes: usize,
    max_steps: usize,
) -> Result<Vec<f64>, EvalError> {
    env.set_task(task)?;
    let obs_len = env.obs_spec().len();
    let mut obs = vec![0.0f32; obs_len];
    let mut returns = Vec::with_capacity(episodes);
    for _ in 0..episodes {
        env.reset(&mut obs);
        let mut ret = 0.0f64;
        for _ in 0..max_steps {
            let view = ArrayView2::from_shape((1, obs_len), &obs).expect("one observation");
            let (logits, _) = policy.infer(task, view)?;
            let action = argmax(logits.row(0).as_slice().expect("contiguous logits"));
            let s = env.step(Action::Discrete(action), &mut obs);
            ret += f64::from(s.reward);
            if s.done {
                break;
            }
        }
        returns.push(ret);
    }
    Ok(returns)
}

/// One eval point: [`evaluate_task`] for every curriculum task of `env`, `[task][episode]`.
pub fn evaluate_all(
    policy: &dyn Policy,
    env: &mut dyn Env,
    episodes: usize,
    max_steps: usize,
) -> Result<Vec<Vec<f64>>, EvalError> {
    (0..env.num_tasks())
        .map(|task| evaluate_task(policy, env, task, episodes, max_steps))
        .collect()
}

fn argmax(xs: &[f32]) -> usize {
    let mut best = 0;
    for (i, &x) in xs.iter().enumerate() {
        if x > xs[best] {
            best = i;
        }
    }
    best
}
