//! Elastic weight consolidation for PPO (SPEC §5.2; mask-lrl branch `ewc`, `LLAgentEWC`):
//! the Fisher pass at a task's end, its moving-average merge, and the penalty every later
//! minibatch pays. Arrays in, arrays out, in the network's parameter order; the method that
//! stores the task's rollouts and calls these at the right moments is built on them.
//!
//! [`Ewc`] is the lifelong method (EWC_SH, EWC_MH) built on them: it keeps the task's
//! processed rollouts ([`Method::batch`]), adds the penalty's gradient to every minibatch's
//! ([`Method::before_step`]) and consolidates at the task's end.
//!
//! ```text
//! task end:   F_new = Σ_rollouts Σ_minibatches (∇θ L_ppo)² / |minibatch|   at θ_end
//!             F ← α·F + (1 − α)·F_new,   θ* ← θ_end
//! every step: L += λ·Σ F ⊙ (θ − θ*)²,    ∇θ += (2λ·F) ⊙ (θ − θ*)
//! ```
//! L_ppo is the full PPO loss of the training step (clipped surrogate, −c_ent·mean(H),
//! 0.5·mean((R − V)²)) against each stored rollout's own behaviour log-probabilities and
//! returns, its advantages standardised per rollout. The Fisher is a sum over every
//! minibatch of every rollout of the task, never averaged; only one anchor θ* is kept.

use std::collections::BTreeMap;

use ndarray::{Array2, ArrayD, Zip};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_pcg::Pcg64;

use transport::Unroll;

use crate::bytes::{Reader, json_file, put, tensors_from_bytes, tensors_to_bytes};
use crate::config::{PpoConfig, RunConfig};
use crate::losses::PpoCoefficients;
use crate::method::Method;
use crate::ppo::{Samples, minibatch_backward, rollout_targets};
use crate::trainer::{ParamsAndGrads, TrainablePolicy};
use crate::{Error, ErrorKind};

/// What consolidation keeps between tasks: the merged Fisher and the anchor, both aligned
/// with the network's parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct Consolidated {
    pub fisher: Vec<ArrayD<f32>>,
    pub anchor: Vec<ArrayD<f32>>,
}

impl Consolidated {
    /// Adds F and θ* to a method's checkpoint files as `{prefix}_fisher.bin` and
    /// `{prefix}_anchor.bin`.
    pub(crate) fn insert_files(&self, files: &mut BTreeMap<String, Vec<u8>>, prefix: &str) {
        files.insert(
            format!("{prefix}_fisher.bin"),
            tensors_to_bytes(&self.fisher),
        );
        files.insert(
            format!("{prefix}_anchor.bin"),
            tensors_to_bytes(&self.anchor),
        );
    }

    /// What [`Self::insert_files`] wrote, `None` where neither file is there.
    pub(crate) fn from_files(
        files: &BTreeMap<String, Vec<u8>>,
        prefix: &str,
    ) -> Result<Option<Self>, String> {
        let (fisher, anchor) = (
            format!("{prefix}_fisher.bin"),
            format!("{prefix}_anchor.bin"),
        );
        match (files.get(&fisher), files.get(&anchor)) {
            (Some(f), Some(a)) => Ok(Some(Consolidated {
                fisher: tensors_from_bytes(f).map_err(|e| format!("{fisher}: {e}"))?,
                anchor: tensors_from_bytes(a).map_err(|e| format!("{anchor}: {e}"))?,
            })),
            (None, None) => Ok(None),
            _ => Err("the Fisher and the anchor come as a pair".into()),
        }
    }
}

/// Adds one minibatch's squared gradients: `F += g² / batch` (torch: `grad ** 2 / batch`).
pub fn accumulate_fisher(
    fisher: &mut [ArrayD<f32>],
    grads: &[ArrayD<f32>],
    batch: usize,
) -> Result<(), Error> {
    check_aligned("grads", fisher, grads)?;
    let b = batch as f32;
    for (f, g) in fisher.iter_mut().zip(grads) {
        Zip::from(f).and(g).for_each(|f, &g| *f += g * g / b);
    }
    Ok(())
}

/// The moving-average merge `α·F_old + (1 − α)·F_new`, in f32 as the original computes it.
pub fn merge(
    old: &[ArrayD<f32>],
    new: &[ArrayD<f32>],
    alpha: f32,
) -> Result<Vec<ArrayD<f32>>, Error> {
    check_aligned("fisher_new", old, new)?;
    let beta = 1.0 - alpha;
    Ok(old
        .iter()
        .zip(new)
        .map(|(o, n)| {
            let mut out = o.clone();
            Zip::from(&mut out)
                .and(n)
                .for_each(|m, &n| *m = alpha * *m + beta * n);
            out
        })
        .collect())
}

impl Consolidated {
    /// Nothing consolidated yet: F = 0 (no penalty) and the anchor at `params`.
    pub fn empty(params: &[ArrayD<f32>]) -> Self {
        Self {
            fisher: params.iter().map(|p| ArrayD::zeros(p.raw_dim())).collect(),
            anchor: params.to_vec(),
        }
    }

    /// The penalty `λ·Σ F ⊙ (θ − θ*)²` at `params`, in f64 (the original's f32 sums are
    /// within 1e-6 of it).
    pub fn penalty(&self, params: &[ArrayD<f32>], lambda: f32) -> Result<f64, Error> {
        check_aligned("params", &self.fisher, params)?;
        let mut total = 0.0f64;
        for ((f, a), p) in self.fisher.iter().zip(&self.anchor).zip(params) {
            let mut sum = 0.0f64;
            Zip::from(f).and(a).and(p).for_each(|&f, &a, &p| {
                let d = f64::from(p) - f64::from(a);
                sum += f64::from(f) * d * d;
            });
            total += sum;
        }
        Ok(f64::from(lambda) * total)
    }

    /// Adds the penalty's gradient `(2λ·F) ⊙ (θ − θ*)` to `grads`.
    pub fn add_penalty_grad(
        &self,
        params: &[ArrayD<f32>],
        grads: &mut [ArrayD<f32>],
        lambda: f32,
    ) -> Result<(), Error> {
        check_aligned("params", &self.fisher, params)?;
        check_aligned("grads", &self.fisher, grads)?;
        let two_lambda = 2.0 * lambda;
        for (((f, a), p), g) in self
            .fisher
            .iter()
            .zip(&self.anchor)
            .zip(params)
            .zip(grads.iter_mut())
        {
            Zip::from(g)
                .and(f)
                .and(a)
                .and(p)
                .for_each(|g, &f, &a, &p| *g += (two_lambda * f) * (p - a));
        }
        Ok(())
    }

    /// The task-end consolidation: F ← α·F + (1 − α)·F_new and θ* ← `params`.
    pub fn consolidate(
        &mut self,
        fisher_new: &[ArrayD<f32>],
        params: &[ArrayD<f32>],
        alpha: f32,
    ) -> Result<(), Error> {
        check_aligned("params", &self.fisher, params)?;
        self.fisher = merge(&self.fisher, fisher_new, alpha)?;
        self.anchor = params.to_vec();
        Ok(())
    }
}

/// EWC_SH / EWC_MH as a lifelong method: the penalty from the second task on, the Fisher pass
/// over the task's rollouts at its end. The heads (one set, or one per task for EWC_MH) are
/// the trainer's; every parameter is regularised, heads included, as the original does.
pub struct Ewc {
    alpha: f32,
    lambda: f32,
    ppo: PpoConfig,
    seed: u64,
    consolidated: Option<Consolidated>,
    /// The current task's rollouts, in order: what the Fisher pass reads.
    replay: Vec<Unroll>,
    /// Task ends so far; each Fisher pass shuffles with its own stream, derived from it.
    consolidations: u64,
}

impl Ewc {
    pub fn new(cfg: &RunConfig) -> Self {
        Self {
            alpha: cfg.ewc.alpha,
            lambda: cfg.ewc.lambda,
            ppo: cfg.ppo.clone(),
            seed: cfg.seed,
            consolidated: None,
            replay: Vec::new(),
            consolidations: 0,
        }
    }

    /// F_new over the replay at the trainer's current θ: one shuffled pass of minibatches
    /// per rollout (the PPO update's size), Σ g²/|minibatch|.
    fn fisher_pass(&self, trainer: &mut dyn TrainablePolicy) -> Result<Vec<ArrayD<f32>>, Error> {
        let mut rng = Pcg64::seed_from_u64(envs::derive_seed(
            self.seed ^ FISHER_STREAM,
            self.consolidations,
        ));
        let coef = PpoCoefficients {
            ratio_clip: self.ppo.ratio_clip,
            entropy_weight: self.ppo.entropy_weight,
        };
        let mut fisher: Vec<ArrayD<f32>> = plain(trainer)?
            .0
            .iter()
            .map(|p| ArrayD::zeros(p.raw_dim()))
            .collect();
        let mut rows = Array2::<f32>::zeros((0, 0));
        for unroll in &self.replay {
            let (adv, ret) = rollout_targets(unroll, &self.ppo)?;
            let n_samples = unroll.unroll_len * unroll.n_envs;
            let mb_size = (n_samples / self.ppo.n_minibatches).max(1);
            let mut indices: Vec<usize> = (0..n_samples).collect();
            indices.shuffle(&mut rng);
            let samples = Samples {
                unroll,
                advantages: &adv,
                returns: &ret,
            };
            for chunk in indices.chunks(mb_size) {
                minibatch_backward(trainer, samples, chunk, &mut rows, coef)?;
                accumulate_fisher(&mut fisher, plain(trainer)?.1, chunk.len())?;
            }
        }
        Ok(fisher)
    }
}

/// Seeds the Fisher passes' shuffling apart from every other stream of the run ("EWC").
const FISHER_STREAM: u64 = 0x0045_5743;

fn plain(trainer: &mut dyn TrainablePolicy) -> Result<ParamsAndGrads<'_>, Error> {
    trainer.plain_params().ok_or_else(|| {
        ErrorKind::Network("EWC needs a plain network (the PPO baseline's), not masks".into())
            .into()
    })
}

/// The prefix of the Fisher and anchor files ([`Consolidated::insert_files`]).
const CONSOLIDATED_FILES: &str = "ewc";
const REPLAY_FILE: &str = "ewc_replay.bin";
const STATE_FILE: &str = "ewc.json";

impl Method for Ewc {
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error> {
        self.replay.clear();
        trainer.start_task(task)
    }

    fn batch(&mut self, batch: Unroll) -> Result<Unroll, Error> {
        self.replay.push(batch.clone());
        Ok(batch)
    }

    fn before_step(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<f32, Error> {
        let Some(c) = &self.consolidated else {
            return Ok(0.0);
        };
        let (params, grads) = plain(trainer)?;
        let value = c.penalty(params, self.lambda)?;
        c.add_penalty_grad(params, grads, self.lambda)?;
        Ok(value as f32)
    }

    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        let fisher = self.fisher_pass(trainer)?;
        let (params, _) = plain(trainer)?;
        let c = self
            .consolidated
            .get_or_insert_with(|| Consolidated::empty(params));
        c.consolidate(&fisher, params, self.alpha)?;
        self.replay.clear();
        self.consolidations += 1;
        trainer.end_task()
    }

    fn state(&self) -> BTreeMap<String, Vec<u8>> {
        let mut files = BTreeMap::new();
        let json = serde_json::json!({ "consolidations": self.consolidations });
        files.insert(STATE_FILE.into(), json.to_string().into_bytes());
        if let Some(c) = &self.consolidated {
            c.insert_files(&mut files, CONSOLIDATED_FILES);
        }
        if !self.replay.is_empty() {
            files.insert(REPLAY_FILE.into(), replay_to_bytes(&self.replay));
        }
        files
    }

    fn restore(&mut self, files: &BTreeMap<String, Vec<u8>>) -> Result<(), Error> {
        let bad = |what: String| Error::from(ErrorKind::Network(format!("EWC checkpoint: {what}")));
        let state = json_file(files, STATE_FILE).map_err(bad)?;
        self.consolidations = state["consolidations"]
            .as_u64()
            .ok_or_else(|| bad(format!("{STATE_FILE}: no `consolidations`")))?;
        self.consolidated = Consolidated::from_files(files, CONSOLIDATED_FILES).map_err(bad)?;
        self.replay = match files.get(REPLAY_FILE) {
            Some(b) => replay_from_bytes(b).map_err(|e| bad(format!("{REPLAY_FILE}: {e}")))?,
            None => Vec::new(),
        };
        Ok(())
    }
}

/// The fields of each rollout the Fisher pass reads.
fn replay_to_bytes(replay: &[Unroll]) -> Vec<u8> {
    let mut out = Vec::new();
    put(&mut out, replay.len() as u64);
    for u in replay {
        for v in [
            u.task,
            u.policy_version as usize,
            u.unroll_len,
            u.n_envs,
            u.obs_len,
        ] {
            put(&mut out, v as u64);
        }
        for xs in [&u.obs, &u.log_probs, &u.values, &u.rewards] {
            out.extend(xs.iter().flat_map(|x| x.to_le_bytes()));
        }
        out.extend(u.actions.iter().flat_map(|&a| (a as u32).to_le_bytes()));
        out.extend(u.dones.iter().map(|&d| u8::from(d)));
    }
    out
}

fn replay_from_bytes(bytes: &[u8]) -> Result<Vec<Unroll>, String> {
    let mut r = Reader::new(bytes);
    let n = r.u64()? as usize;
    let mut replay = Vec::with_capacity(n);
    for _ in 0..n {
        let task = r.u64()? as usize;
        let policy_version = r.u64()?;
        let (t, envs, obs_len) = (r.u64()? as usize, r.u64()? as usize, r.u64()? as usize);
        let mut u = Unroll::with_capacity(task, policy_version, t, envs, obs_len);
        u.obs = r.f32s((t + 1) * envs * obs_len)?;
        u.log_probs = r.f32s(t * envs)?;
        u.values = r.f32s((t + 1) * envs)?;
        u.rewards = r.f32s(t * envs)?;
        u.actions = (0..t * envs)
            .map(|_| r.u32().map(|a| a as usize))
            .collect::<Result<_, _>>()?;
        u.dones = r.take(t * envs)?.iter().map(|&d| d != 0).collect();
        u.validate().map_err(|e| e.to_string())?;
        replay.push(u);
    }
    r.finish()?;
    Ok(replay)
}

fn check_aligned(
    field: &'static str,
    want: &[ArrayD<f32>],
    got: &[ArrayD<f32>],
) -> Result<(), Error> {
    let fits = want.len() == got.len() && want.iter().zip(got).all(|(a, b)| a.shape() == b.shape());
    if fits {
        return Ok(());
    }
    Err(ErrorKind::Shape {
        field,
        actual: got.iter().map(ArrayD::len).collect(),
        expected: format!(
            "{} tensors of sizes {:?} (the network's parameters)",
            want.len(),
            want.iter().map(ArrayD::len).collect::<Vec<_>>()
        ),
    }
    .into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::arr1;

    #[test]
    fn the_penalty_and_its_gradient_agree_with_finite_differences() {
        let params = vec![arr1(&[0.5f32, -1.0, 2.0]).into_dyn()];
        let mut c = Consolidated::empty(&params);
        c.fisher = vec![arr1(&[0.3f32, 1.2, 0.0]).into_dyn()];
        let theta = vec![arr1(&[0.6f32, -1.5, 7.0]).into_dyn()];
        let lambda = 100.0;
        let mut grad = vec![ArrayD::zeros(theta[0].raw_dim())];
        c.add_penalty_grad(&theta, &mut grad, lambda).unwrap();
        for i in 0..3 {
            let h = 1e-3f32;
            let (mut up, mut down) = (theta.clone(), theta.clone());
            up[0][i] += h;
            down[0][i] -= h;
            let fd = (c.penalty(&up, lambda).unwrap() - c.penalty(&down, lambda).unwrap())
                / f64::from(2.0 * h);
            assert!(
                (fd - f64::from(grad[0][i])).abs() < 1e-2,
                "{i}: {fd} vs {}",
                grad[0][i]
            );
        }
        // A zero Fisher costs nothing, wherever θ is.
        assert_eq!(
            Consolidated::empty(&params)
                .penalty(&theta, lambda)
                .unwrap(),
            0.0
        );
        let wrong = vec![arr1(&[1.0f32]).into_dyn()];
        assert!(c.penalty(&wrong, lambda).is_err());
    }
}
