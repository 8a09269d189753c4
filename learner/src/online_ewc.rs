//! Online EWC for IMPALA (SPEC §5.3; CORA `ewc_monobeast.py` with `online_ewc`, as the
//! ProcGen baseline of the paper runs it): one anchor, a Fisher merged online at every task
//! change, a penalty on every learner step.
//!
//! ```text
//! every batch:       its env columns go into the replay rings (FIFO, sized in frames)
//! a new task id:     θ* ← θ
//!                    F_new = (1/S) Σ_{s=1..S} (∇θ [L_pg + L_v](replayed batch s))²     S = 100
//!                    F ← normalise(γ·F + F_new)        (F_new alone the first time), γ = 0.99
//! every step:        L += λ·½·Σ F ⊙ (θ − θ*)²,   ∇θ += λ·F ⊙ (θ − θ*),   λ = 175
//! ```
//! Each replayed batch is `impala.batch_size` unrolls drawn as CORA draws them (a random ring,
//! then a random filled entry), and its loss is the learner's V-trace loss without the
//! entropy term, with the stored behaviour log-probabilities as μ. "row" normalisation is
//! `torch.nn.functional.normalize(F, dim = d)` with CORA's d (see
//! [`crate::config::OnlineEwcConfig::fisher_row_dim`]).
//!
//! CORA takes the Fisher inside the new task's first learner step; this one takes it when
//! the visit opens, before that step, on the same parameters. Its rings are filled by the
//! actors as they finish unrolls, so at that moment they also hold the handful of new-task
//! unrolls the actors made before the learner's first step (about one in 800 entries with
//! 64 actors); these rings hold only what the learner consumed before the change.

use std::collections::BTreeMap;

use ndarray::{ArrayD, Axis};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use transport::Unroll;

use crate::bytes::json_file;
use crate::config::{FisherNorm, OnlineEwcConfig, RunConfig};
use crate::ewc::Consolidated;
use crate::impala::{ImpalaConfig, impala_backward};
use crate::lifelong::step_config;
use crate::losses::ImpalaLoss;
use crate::method::Method;
use crate::replay::{RingPlan, Rings};
use crate::trainer::{ParamsAndGrads, TrainablePolicy};
use crate::{Error, ErrorKind};

/// torch's `F.normalize` ε.
const NORMALISE_EPS: f32 = 1e-12;

/// F_new over `samples` (each a list of replay picks) at the trainer's current θ:
/// `(1/S) Σ_s g_s²`, g_s the gradient of the V-trace loss without entropy on sample s. Also
/// returns each sample's loss. An empty sample (every drawn ring empty) adds nothing but
/// still counts in S.
pub fn fisher(
    trainer: &mut dyn TrainablePolicy,
    rings: &Rings,
    samples: &[Vec<(usize, usize)>],
    step: &ImpalaConfig,
) -> Result<(Vec<ArrayD<f32>>, Vec<ImpalaLoss>), Error> {
    let no_entropy = ImpalaConfig {
        entropy_cost: 0.0,
        ..*step
    };
    let mut f: Vec<ArrayD<f32>> = plain(trainer)?
        .0
        .iter()
        .map(|p| ArrayD::zeros(p.raw_dim()))
        .collect();
    let mut losses = Vec::with_capacity(samples.len());
    for picks in samples.iter().filter(|p| !p.is_empty()) {
        let batch = rings
            .batch(picks)
            .map_err(|e| ErrorKind::Network(format!("online EWC replay: {e}")))?;
        let (loss, _) = impala_backward(trainer, &batch, &no_entropy)?;
        losses.push(loss);
        for (f, g) in f.iter_mut().zip(plain(trainer)?.1.iter()) {
            ndarray::Zip::from(f).and(g).for_each(|f, &g| *f += g * g);
        }
    }
    let s = samples.len().max(1) as f32;
    for f in &mut f {
        f.mapv_inplace(|x| x / s);
    }
    Ok((f, losses))
}

/// The online merge `γ·F_old + F_new` (P&C eq. 9), or `F_new` at the first boundary.
pub fn merge_online(
    old: Option<&[ArrayD<f32>]>,
    new: Vec<ArrayD<f32>>,
    gamma: f32,
) -> Vec<ArrayD<f32>> {
    match old {
        None => new,
        Some(old) => old
            .iter()
            .zip(new)
            .map(|(o, mut n)| {
                ndarray::Zip::from(&mut n)
                    .and(o)
                    .for_each(|n, &o| *n += gamma * o);
                n
            })
            .collect(),
    }
}

/// CORA's `normalize_fisher_method`, in place. "row": each lane along `row_dim` (along 0
/// for 1-D tensors) divided by max(its 2-norm, 1e-12); "full": each tensor by its 2-norm.
pub fn normalise(f: &mut [ArrayD<f32>], how: FisherNorm, row_dim: usize) -> Result<(), Error> {
    for t in f.iter_mut() {
        match how {
            FisherNorm::None => {}
            FisherNorm::Full => {
                let n = norm(t.iter()).max(NORMALISE_EPS);
                t.mapv_inplace(|x| x / n);
            }
            FisherNorm::Row => {
                let d = if t.ndim() == 1 { 0 } else { row_dim };
                if d >= t.ndim() {
                    return Err(ErrorKind::Parameter {
                        field: "online_ewc.fisher_row_dim",
                        value: row_dim as f64,
                        rule: "must be a dimension of every weight tensor",
                    }
                    .into());
                }
                for mut lane in t.lanes_mut(Axis(d)) {
                    let n = norm(lane.iter()).max(NORMALISE_EPS);
                    lane.mapv_inplace(|x| x / n);
                }
            }
        }
    }
    Ok(())
}

/// CORA's penalty `λ·½·Σ F ⊙ (θ − θ*)²` at `params` (in f64), its gradient `λ·F ⊙ (θ − θ*)`
/// added to `grads`.
pub fn penalty(
    c: &Consolidated,
    params: &[ArrayD<f32>],
    grads: &mut [ArrayD<f32>],
    lambda: f32,
) -> Result<f64, Error> {
    // Consolidated's λ'·ΣF(θ−θ*)² with λ' = λ/2.
    let half = 0.5 * lambda;
    let value = c.penalty(params, half)?;
    c.add_penalty_grad(params, grads, half)?;
    Ok(value)
}

/// ‖x‖₂, summed in f64 and rounded once.
fn norm<'a>(x: impl Iterator<Item = &'a f32>) -> f32 {
    x.map(|&v| f64::from(v) * f64::from(v)).sum::<f64>().sqrt() as f32
}

/// The lifelong method (see the module documentation).
pub struct OnlineEwc {
    cfg: OnlineEwcConfig,
    step: ImpalaConfig,
    batch_size: usize,
    replay: RingPlan,
    seed: u64,
    rings: Option<Rings>,
    consolidated: Option<Consolidated>,
    prev_task: Option<usize>,
    boundaries: u64,
}

impl OnlineEwc {
    pub fn new(cfg: &RunConfig) -> Self {
        let im = &cfg.impala;
        Self {
            cfg: cfg.online_ewc.clone(),
            step: step_config(im),
            batch_size: im.batch_size,
            replay: RingPlan::of(cfg, cfg.online_ewc.replay_frames),
            seed: cfg.seed,
            rings: None,
            consolidated: None,
            prev_task: None,
            boundaries: 0,
        }
    }

    /// The replay rings, once a batch has arrived.
    pub fn rings(&self) -> Option<&Rings> {
        self.rings.as_ref()
    }

    /// The stored Fisher and anchor, after the first task change.
    pub fn consolidated(&self) -> Option<&Consolidated> {
        self.consolidated.as_ref()
    }

    /// CORA's `checkpoint_task`: θ*, F_new from the replay, the online merge, normalisation.
    fn checkpoint_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        let started = std::time::Instant::now();
        let Some(rings) = &self.rings else {
            tracing::warn!("online EWC: a task changed before any batch was replayed; no Fisher");
            return Ok(());
        };
        let mut rng = Pcg64::seed_from_u64(envs::derive_seed(
            self.seed ^ FISHER_STREAM,
            self.boundaries,
        ));
        let how = Consolidation {
            samples: self.cfg.fisher_samples,
            batch_size: self.batch_size,
            gamma: self.cfg.gamma,
            normalise: self.cfg.normalise,
            row_dim: self.cfg.fisher_row_dim,
            step: &self.step,
        };
        let old = self.consolidated.take();
        self.consolidated = Some(consolidate(trainer, rings, old, &how, &mut rng)?);
        self.boundaries += 1;
        tracing::info!(
            boundary = self.boundaries,
            replay_frames = rings.frames(),
            replay_mb = rings.bytes() / 1_000_000,
            seconds = format!("{:.1}", started.elapsed().as_secs_f64()),
            "online EWC: Fisher taken"
        );
        Ok(())
    }
}

/// How [`consolidate`] takes and stores a Fisher.
pub struct Consolidation<'a> {
    /// Replayed batches the Fisher averages over.
    pub samples: usize,
    /// Unrolls a replayed batch.
    pub batch_size: usize,
    pub gamma: f32,
    pub normalise: FisherNorm,
    pub row_dim: usize,
    /// The learner step's settings (the Fisher's loss leaves the entropy out).
    pub step: &'a ImpalaConfig,
}

/// CORA's online `checkpoint_task` at the trainer's current (plain) parameters: θ* ← θ, the
/// Fisher of `how.samples` batches drawn from `rings` with `rng`, merged into `old`'s and
/// normalised.
pub fn consolidate(
    trainer: &mut dyn TrainablePolicy,
    rings: &Rings,
    old: Option<Consolidated>,
    how: &Consolidation<'_>,
    rng: &mut Pcg64,
) -> Result<Consolidated, Error> {
    let samples: Vec<Vec<(usize, usize)>> = (0..how.samples)
        .map(|_| rings.sample(how.batch_size, rng))
        .collect();
    let (new, _) = fisher(trainer, rings, &samples, how.step)?;
    let mut merged = merge_online(old.as_ref().map(|c| c.fisher.as_slice()), new, how.gamma);
    normalise(&mut merged, how.normalise, how.row_dim)?;
    let anchor = plain(trainer)?.0.to_vec();
    Ok(Consolidated {
        fisher: merged,
        anchor,
    })
}

/// Seeds the replay draws of the Fisher apart from every other stream of the run ("OEWC").
const FISHER_STREAM: u64 = 0x4f45_5743;

fn plain(trainer: &mut dyn TrainablePolicy) -> Result<ParamsAndGrads<'_>, Error> {
    trainer.plain_params().ok_or_else(|| {
        ErrorKind::Network("online EWC needs the plain IMPALA network, not masks".into()).into()
    })
}

const STATE_FILE: &str = "online_ewc.json";
/// The prefix of the Fisher and anchor files ([`Consolidated::insert_files`]).
const CONSOLIDATED_FILES: &str = "online_ewc";
const REPLAY_FILE: &str = "online_ewc_replay.bin";

impl Method for OnlineEwc {
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error> {
        if self.prev_task.is_some_and(|prev| prev != task) {
            self.checkpoint_task(trainer)?;
        }
        self.prev_task = Some(task);
        trainer.start_task(task)
    }

    fn batch(&mut self, batch: Unroll) -> Result<Unroll, Error> {
        self.replay
            .push_fifo(&mut self.rings, &batch, "online_ewc")?;
        Ok(batch)
    }

    fn before_step(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<f32, Error> {
        let Some(c) = &self.consolidated else {
            return Ok(0.0);
        };
        let (params, grads) = plain(trainer)?;
        Ok(penalty(c, params, grads, self.cfg.lambda)? as f32)
    }

    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        trainer.end_task()
    }

    fn state(&self) -> BTreeMap<String, Vec<u8>> {
        let mut files = BTreeMap::new();
        let json = serde_json::json!({
            "prev_task": self.prev_task,
            "boundaries": self.boundaries,
        });
        files.insert(STATE_FILE.into(), json.to_string().into_bytes());
        if let Some(c) = &self.consolidated {
            c.insert_files(&mut files, CONSOLIDATED_FILES);
        }
        files
    }

    fn restore(&mut self, files: &BTreeMap<String, Vec<u8>>) -> Result<(), Error> {
        let bad = |what: String| {
            Error::from(ErrorKind::Network(format!("online EWC checkpoint: {what}")))
        };
        let state = json_file(files, STATE_FILE).map_err(bad)?;
        self.boundaries = state["boundaries"]
            .as_u64()
            .ok_or_else(|| bad(format!("{STATE_FILE}: no `boundaries`")))?;
        self.prev_task = match &state["prev_task"] {
            serde_json::Value::Null => None,
            v => Some(
                v.as_u64()
                    .ok_or_else(|| bad(format!("{STATE_FILE}: `prev_task` = {v}")))?
                    as usize,
            ),
        };
        self.consolidated = Consolidated::from_files(files, CONSOLIDATED_FILES).map_err(bad)?;
        Ok(())
    }

    fn replay_file(&self) -> Option<&'static str> {
        Some(REPLAY_FILE)
    }

    fn replay(&self) -> Option<&Rings> {
        self.rings.as_ref()
    }

    fn restore_replay(&mut self, rings: Option<Rings>) {
        self.rings = rings;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{ArrayD, IxDyn, array};

    #[test]
    fn row_normalisation_follows_torch_normalize_along_the_dimension() {
        // A [2, 3] weight along dim 0: each column over its 2 outputs.
        let mut f = vec![
            array![[3.0f32, 0.0, 1.0], [4.0, 0.0, 1.0]].into_dyn(),
            array![3.0f32, 4.0].into_dyn(),
        ];
        normalise(&mut f, FisherNorm::Row, 0).unwrap();
        assert_eq!(
            f[0],
            array![
                [0.6f32, 0.0, 1.0 / 2f32.sqrt()],
                [0.8, 0.0, 1.0 / 2f32.sqrt()]
            ]
            .into_dyn()
        );
        assert_eq!(f[1], array![0.6f32, 0.8].into_dyn());
        // Along dim 1: each row over its inputs; a bias still as a whole.
        let mut f = vec![array![[3.0f32, 4.0], [0.0, 2.0]].into_dyn()];
        normalise(&mut f, FisherNorm::Row, 1).unwrap();
        assert_eq!(f[0], array![[0.6f32, 0.8], [0.0, 1.0]].into_dyn());
        let mut f = vec![array![[3.0f32, 4.0]].into_dyn()];
        normalise(&mut f, FisherNorm::Full, 0).unwrap();
        assert_eq!(f[0], array![[0.6f32, 0.8]].into_dyn());
        let mut f = vec![ArrayD::<f32>::zeros(IxDyn(&[2, 2]))];
        assert!(normalise(&mut f, FisherNorm::Row, 2).is_err());
    }

    #[test]
    fn the_online_merge_decays_the_old_fisher() {
        let old = vec![array![1.0f32, 2.0].into_dyn()];
        let new = vec![array![0.5f32, 0.0].into_dyn()];
        assert_eq!(merge_online(None, new.clone(), 0.9), new);
        let merged = merge_online(Some(&old), new, 0.5);
        assert_eq!(merged[0], array![1.0f32, 1.0].into_dyn());
    }
}
