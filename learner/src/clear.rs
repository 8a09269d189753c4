//! CLEAR for IMPALA (SPEC §5.5; CORA `clear_monobeast.py`, Rolnick et al. 2019): every
//! learner batch of new unrolls is joined by as many replayed ones, V-trace runs over all of
//! them with their stored behaviour log-probabilities as μ, and the replayed ones also pay
//! policy- and value-cloning losses towards their stored outputs.
//!
//! ```text
//! every batch:  each new env column enters its reservoir ring (key u ~ U(0.001, 1): a free
//!               slot, else the smallest key's slot if u is larger);
//!               B·ratio replayed columns, each from another ring, join the B new ones
//! loss:         V-trace losses over all 2B columns
//!               + 0.01  · Σ_rows Σ_a p_stored·(log p_stored − log π_θ)     (KLDivLoss, sum)
//!               + 0.005 · Σ_rows (V_θ − V_stored)²                         (replayed only)
//! ```
//! CORA clones each replayed observation x_j towards the outputs its buffer keeps at index
//! j, which torchbeast's actors computed from x_{j−1} (index 0: the previous unroll's last
//! step), over all T + 1 observations: [`CloningTargets::Cora`]. The unrolls carry those
//! outputs as their `logits` and `lead_*` fields. CORA computes the cloning terms from a
//! second forward and backward pass over the replayed half; here they are taken from the
//! step's own pass, which holds the same outputs, and their gradients join its backward.
//!
//! Only the new frames count towards a task's frames, and only the new unrolls make the
//! training curve. The replayed columns train on the new batch's task index: CLEAR's
//! network is the plain one, which has no per-task part.

use std::collections::BTreeMap;

use ndarray::{Array1, Array2, ArrayView2};
use rand::SeedableRng;
use rand_pcg::Pcg64;

use transport::Unroll;

use crate::bytes::json_file;
use crate::config::{ClearConfig, CloningTargets, RunConfig};
use crate::losses::OutputGrads;
use crate::method::{Method, Outputs};
use crate::replay::{RingPlan, Rings};
use crate::trainer::TrainablePolicy;
use crate::{Error, ErrorKind};

/// The cloning losses of a replayed batch.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct CloningLoss {
    /// `policy_cloning_cost · Σ KL(π_stored ‖ π_θ)`.
    pub policy: f32,
    /// `value_cloning_cost · Σ (V_θ − V_stored)²`.
    pub value: f32,
}

/// What each cloned observation row is cloned towards.
struct Targets {
    /// The observation rows that take part.
    rows: Vec<usize>,
    /// Their stored logits `[rows][A]` and values.
    logits: Array2<f32>,
    values: Array1<f32>,
}

/// The cloning targets of `replay`'s observation rows (see [`CloningTargets`]).
fn targets(replay: &Unroll, how: CloningTargets) -> Result<Targets, Error> {
    let (t_len, n, a) = (replay.unroll_len, replay.n_envs, replay.logit_width());
    if a == 0 {
        return Err(ErrorKind::Network(
            "CLEAR needs the behaviour logits of every step: the unrolls carry none (an actor \
             of another version?)"
                .into(),
        )
        .into());
    }
    // Observation row j·n + b is cloned towards step s's outputs (s = None: the lead).
    let pairs: Vec<(usize, Option<usize>)> = match how {
        CloningTargets::Cora => (0..=t_len)
            .flat_map(|j| (0..n).map(move |b| (j * n + b, j.checked_sub(1).map(|s| s * n + b))))
            .collect(),
        CloningTargets::Aligned => (0..t_len * n).map(|i| (i, Some(i))).collect(),
    };
    let mut logits = Array2::zeros((pairs.len(), a));
    let mut values = Array1::zeros(pairs.len());
    for (k, &(row, step)) in pairs.iter().enumerate() {
        let (z, v) = match step {
            Some(i) => (&replay.logits[i * a..(i + 1) * a], replay.values[i]),
            None => {
                let b = row % n;
                (
                    &replay.lead_logits[b * a..(b + 1) * a],
                    replay.lead_values[b],
                )
            }
        };
        logits.row_mut(k).assign(&ndarray::ArrayView1::from(z));
        values[k] = v;
    }
    Ok(Targets {
        rows: pairs.into_iter().map(|p| p.0).collect(),
        logits,
        values,
    })
}

/// The cloning losses of `replay` on a forward pass's outputs, their gradients added to
/// `out.d_logits` / `out.d_values`: `replay`'s env column b is the pass's column
/// `offset + b` of `columns` (time-major rows; CLEAR's step puts the replayed half after the
/// new one).
pub fn cloning_loss(
    replay: &Unroll,
    cfg: &ClearConfig,
    out: Outputs<'_>,
    (offset, columns): (usize, usize),
) -> Result<CloningLoss, Error> {
    let Targets {
        rows,
        logits: stored_logits,
        values: stored_values,
    } = targets(replay, cfg.cloning_targets)?;
    let a = out.logits.ncols();
    if a != stored_logits.ncols() {
        return Err(ErrorKind::Network(format!(
            "the stored behaviour logits have {} actions, the network {a}",
            stored_logits.ncols()
        ))
        .into());
    }
    let n = replay.n_envs;
    let (mut kl, mut sq) = (0.0f64, 0.0f64);
    for (k, &r) in rows.iter().enumerate() {
        let row = (r / n) * columns + offset + r % n;
        let p = softmax(stored_logits.row(k).as_slice().expect("standard layout"));
        let z = out.logits.row(row);
        let log_q = log_softmax(&z.to_vec());
        let p_sum: f32 = p.iter().sum();
        for i in 0..a {
            // torch's xlogy(p, p) − p·log q: 0 where p is 0.
            if p[i] > 0.0 {
                kl += f64::from(p[i] * (p[i].ln() - log_q[i]));
            }
            out.d_logits[[row, i]] += cfg.policy_cloning_cost * (log_q[i].exp() * p_sum - p[i]);
        }
        let diff = out.values[row] - stored_values[k];
        sq += f64::from(diff * diff);
        out.d_values[row] += cfg.value_cloning_cost * 2.0 * diff;
    }
    Ok(CloningLoss {
        policy: cfg.policy_cloning_cost * kl as f32,
        value: cfg.value_cloning_cost * sq as f32,
    })
}

/// The cloning losses on `replay` alone at the trainer's θ, from a forward and a backward
/// pass of their own (as CORA's `custom_loss` runs them), their gradients left in the
/// trainer.
pub fn cloning_backward(
    trainer: &mut dyn TrainablePolicy,
    replay: &Unroll,
    cfg: &ClearConfig,
) -> Result<CloningLoss, Error> {
    let all = (replay.unroll_len + 1) * replay.n_envs;
    let obs = ArrayView2::from_shape((all, replay.obs_len), &replay.obs)
        .map_err(|e| ErrorKind::Network(format!("replayed unroll: {e}")))?;
    let (z, v) = trainer.forward_train(replay.task, obs)?;
    let mut d_logits = Array2::<f32>::zeros(z.raw_dim());
    let mut d_values = Array1::<f32>::zeros(all);
    let outputs = Outputs {
        logits: z.view(),
        values: v.view(),
        d_logits: &mut d_logits,
        d_values: &mut d_values,
    };
    let loss = cloning_loss(replay, cfg, outputs, (0, replay.n_envs))?;
    trainer.backward(&OutputGrads { d_logits, d_values })?;
    Ok(loss)
}

fn log_softmax(z: &[f32]) -> Vec<f32> {
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let lse = max + z.iter().map(|&x| (x - max).exp()).sum::<f32>().ln();
    z.iter().map(|&x| x - lse).collect()
}

fn softmax(z: &[f32]) -> Vec<f32> {
    let max = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = z.iter().map(|&x| (x - max).exp()).collect();
    let sum: f32 = e.iter().sum();
    e.into_iter().map(|x| x / sum).collect()
}

/// The lifelong method (see the module documentation).
pub struct Clear {
    cfg: ClearConfig,
    replayed: usize,
    replay: RingPlan,
    seed: u64,
    rings: Option<Rings>,
    /// The replayed half of the batch being trained, its first column there and the
    /// batch's columns: what the step's cloning terms read.
    pending: Option<(Unroll, usize, usize)>,
    /// Batches seen: each draws from its own stream.
    batches: u64,
}

impl Clear {
    pub fn new(cfg: &RunConfig) -> Self {
        let im = &cfg.impala;
        Self {
            cfg: cfg.clear.clone(),
            replayed: (im.batch_size as f64 * cfg.clear.batch_replay_ratio) as usize,
            replay: RingPlan::of(cfg, cfg.clear.replay_frames),
            seed: cfg.seed,
            rings: None,
            pending: None,
            batches: 0,
        }
    }

    /// The reservoir, once a batch has arrived.
    pub fn rings(&self) -> Option<&Rings> {
        self.rings.as_ref()
    }

    fn rings_for(&mut self, batch: &Unroll) -> Result<&mut Rings, Error> {
        if self.rings.is_none() {
            let rings = self
                .replay
                .rings(batch.obs_len)
                .map_err(|e| ErrorKind::Network(format!("clear.replay_frames: {e}")))?;
            self.rings = Some(rings);
        }
        Ok(self.rings.as_mut().expect("made above"))
    }
}

/// Seeds the reservoir keys and replay draws apart from every other stream ("CLR").
const CLEAR_STREAM: u64 = 0x0043_4c52;

const STATE_FILE: &str = "clear.json";
const REPLAY_FILE: &str = "clear_replay.bin";

impl Method for Clear {
    fn start_task(&mut self, trainer: &mut dyn TrainablePolicy, task: usize) -> Result<(), Error> {
        trainer.start_task(task)
    }

    fn batch(&mut self, batch: Unroll) -> Result<Unroll, Error> {
        let mut rng =
            Pcg64::seed_from_u64(envs::derive_seed(self.seed ^ CLEAR_STREAM, self.batches));
        self.batches += 1;
        let replayed = self.replayed;
        let rings = self.rings_for(&batch)?;
        let bad = |e: String| Error::from(ErrorKind::Network(format!("CLEAR replay: {e}")));
        // The actors' side in CORA: a finished unroll enters the reservoir before the
        // learner draws its batch.
        rings.push_reservoir(&batch, &mut rng).map_err(bad)?;
        let picks = rings.sample_distinct(replayed, &mut rng);
        if picks.is_empty() {
            return Ok(batch);
        }
        let mut replay = rings.batch(&picks).map_err(bad)?;
        replay.task = batch.task;
        replay.policy_version = batch.policy_version;
        let offset = batch.n_envs;
        let parts = [batch, replay];
        let combined = Unroll::concat_envs(&parts).map_err(bad)?;
        let [_, replay] = parts;
        self.pending = Some((replay, offset, combined.n_envs));
        Ok(combined)
    }

    fn output_loss(&mut self, outputs: Outputs<'_>) -> Result<f32, Error> {
        let Some((replay, offset, columns)) = self.pending.take() else {
            return Ok(0.0);
        };
        // The replayed columns' outputs are in the step's own forward pass: cloning them
        // there costs no pass of its own (CORA runs a second forward and backward, whose
        // gradients sum to the same).
        let loss = cloning_loss(&replay, &self.cfg, outputs, (offset, columns))?;
        Ok(loss.policy + loss.value)
    }

    fn end_task(&mut self, trainer: &mut dyn TrainablePolicy) -> Result<(), Error> {
        trainer.end_task()
    }

    fn state(&self) -> BTreeMap<String, Vec<u8>> {
        let mut files = BTreeMap::new();
        let json = serde_json::json!({ "batches": self.batches });
        files.insert(STATE_FILE.into(), json.to_string().into_bytes());
        files
    }

    fn restore(&mut self, files: &BTreeMap<String, Vec<u8>>) -> Result<(), Error> {
        let bad =
            |what: String| Error::from(ErrorKind::Network(format!("CLEAR checkpoint: {what}")));
        let state = json_file(files, STATE_FILE).map_err(bad)?;
        self.batches = state["batches"]
            .as_u64()
            .ok_or_else(|| bad(format!("{STATE_FILE}: no `batches`")))?;
        self.pending = None;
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
