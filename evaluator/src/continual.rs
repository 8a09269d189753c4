//! Continual evaluation on pinned snapshots (SPEC §8.1–8.2).
//!
//! Every eval point evaluates **all** curriculum tasks, seen and unseen, on an
//! immutable snapshot taken right after the iteration that triggered it, so
//! evaluation can run beside training without changing any value.

use std::sync::Arc;
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::thread::JoinHandle;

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

/// One eval point to run: where it sits in training, and the snapshot to use.
pub struct EvalRequest {
    pub eval_index: u64,
    pub global_step: u64,
    pub iteration: u64,
    pub train_task: usize,
    /// The curriculum cycle (0-based) of the training visit.
    pub cycle: u32,
    pub policy_version: u64,
    pub snapshot: Arc<dyn Policy>,
}

/// The outcome of an eval point: per task, the episode returns.
pub struct EvalOutcome {
    pub eval_index: u64,
    pub global_step: u64,
    pub iteration: u64,
    pub train_task: usize,
    /// The curriculum cycle (0-based) of the training visit.
    pub cycle: u32,
    pub policy_version: u64,
    /// `[task][episode]`.
    pub returns: Vec<Vec<f64>>,
}

/// The continual evaluator running on its own thread.
///
/// Requests queue in a bounded channel: when evaluation falls `capacity`
/// points behind, `submit` blocks, so a slow evaluator slows training rather
/// than growing memory without bound.
pub struct EvaluatorThread {
    requests: Option<SyncSender<EvalRequest>>,
    handle: Option<JoinHandle<Result<(), EvalError>>>,
}

impl EvaluatorThread {
    /// Starts the thread. `env` must offer every curriculum task; outcomes go to `outcomes`.
    pub fn spawn(
        mut env: Box<dyn Env>,
        episodes: usize,
        max_steps: usize,
        capacity: usize,
        outcomes: SyncSender<EvalOutcome>,
    ) -> Self {
        let (tx, rx): (SyncSender<EvalRequest>, Receiver<EvalRequest>) = sync_channel(capacity);
        let handle = std::thread::Builder::new()
            .name("evaluator".into())
            .spawn(move || {
                for req in rx {
                    let returns =
                        evaluate_all(req.snapshot.as_ref(), env.as_mut(), episodes, max_steps)?;
                    let outcome = EvalOutcome {
                        eval_index: req.eval_index,
                        global_step: req.global_step,
                        iteration: req.iteration,
                        train_task: req.train_task,
                        cycle: req.cycle,
                        policy_version: req.policy_version,
                        returns,
                    };
                    if outcomes.send(outcome).is_err() {
                        break;
                    }
                }
                Ok(())
            })
            .expect("spawn the evaluator thread");
        EvaluatorThread {
            requests: Some(tx),
            handle: Some(handle),
        }
    }

    /// Queues an eval point; blocks while the queue is full.
    pub fn submit(&self, req: EvalRequest) {
        self.requests
            .as_ref()
            .expect("submit after shutdown")
            .send(req)
            .expect("the evaluator thread stopped early; see its error from shutdown()");
    }

    /// Finishes the queued points and joins the thread.
    pub fn shutdown(mut self) -> Result<(), EvalError> {
        self.requests.take();
        self.handle
            .take()
            .expect("joined once")
            .join()
            .expect("the evaluator thread panicked")
    }
}
