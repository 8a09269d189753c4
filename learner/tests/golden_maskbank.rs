//! Golden test: the MASK LC / BLC training path against the original (dlpbc/mask-lrl `main`
//! and `maskblc`), every `maskbank_*.json`: the PPO minibatch step of
//! `PPOContinualLearnerAgent.iteration` over fixed minibatches, across task switches, on the
//! original's own backbone and initial scores (`MaskBank::from_tensors`).
//!
//! Term by term: the β row each new task starts from, the combination weights and the combined
//! scores S~, logits and values (so the binarised masks), the loss terms, the global gradient
//! norm, the clipped gradients of S_k (b_k·G) and of β (through the softmax Jacobian),
//! RMSprop's parameters and square averages, the zero-gradient decay of an old slot's
//! square average (PyTorch 1.12, SPEC §3.5), the consolidation S_k ← S~, the unseen-task
//! eval on slot 0 and the final evaluation of every learned task.
//!
//! Format: `vectors/README.md` (`maskbank_<method>_<name>.json`). Tolerances: the README's
//! scale-relative rule at 2e-5 for every forward value, loss term and gradient (measured:
//! ≤ 3e-7). RMSprop's first step divides by √v ≈ 0.1|g|, so a parameter entry whose gradient
//! is a cancellation at rounding level (0 < |g| ≤ 1e-6 of its layer's largest in some step so
//! far) moves by ±10·lr at the sign the summation order gives it: such entries (≤ 5% of a
//! layer, 22 of 1,600 at most in these files) are left out of the parameter and S~
//! comparisons, never out of the gradients'.

mod common;

use std::path::Path;

use common::{compare, finish, load};
use learner::config::OptimizerKind;
use learner::losses::{PpoCoefficients, ppo_categorical};
use learner::trainer::{Masked, Optimiser, OptimiserSpec, TrainablePolicy};
use ndarray::{Array1, Array2, ArrayD, IxDyn};
use nn::arch::{MlpActorCritic, MlpConfig};
use nn::maskbank::{MaskBank, MaskBankConfig, MaskKind, MaskMethod, ParamKey, UnseenTaskPolicy};

const REL: f64 = 2e-5;

#[derive(serde::Deserialize)]
struct Vector {
    method: String,
    obs_dim: usize,
    label_dim: usize,
    hidden: Vec<usize>,
    n_actions: usize,
    n_tasks: usize,
    rmsprop: Rms,
    grad_clip: f32,
    ratio_clip: f32,
    entropy_weight: f32,
    shapes: Vec<Vec<usize>>,
    backbone: Vec<Vec<f32>>,
    initial_scores: Vec<Vec<Vec<f32>>>,
    tasks: Vec<Task>,
    final_eval: FinalEval,
}

#[derive(serde::Deserialize)]
struct Rms {
    lr: f32,
    alpha: f32,
    eps: f32,
}

#[derive(serde::Deserialize)]
struct Task {
    task: usize,
    unseen_eval: Option<Eval>,
    beta_rows_at_start: Vec<Vec<f32>>,
    steps: Vec<Step>,
    scores_after_task_end: Vec<Vec<f32>>,
}

#[derive(serde::Deserialize)]
struct Eval {
    obs: Vec<Vec<f32>>,
    logits: Vec<Vec<f32>>,
    values: Vec<f32>,
}

#[derive(serde::Deserialize)]
struct FinalEval {
    obs: Vec<Vec<f32>>,
    tasks: Vec<TaskEval>,
}

#[derive(serde::Deserialize)]
struct TaskEval {
    task: usize,
    logits: Vec<Vec<f32>>,
    values: Vec<f32>,
}

#[derive(serde::Deserialize)]
struct Step {
    obs: Vec<Vec<f32>>,
    actions: Vec<usize>,
    old_log_probs: Vec<f32>,
    advantages: Vec<f32>,
    returns: Vec<f32>,
    expected: Expected,
}

#[derive(serde::Deserialize)]
struct Expected {
    combination_weights: Option<Vec<Vec<f32>>>,
    combined_scores: Option<Vec<Vec<f32>>>,
    logits: Vec<Vec<f32>>,
    values: Vec<f32>,
    policy_loss: f32,
    value_loss: f32,
    entropy: f32,
    grad_norm: f32,
    score_grads: Vec<Vec<f32>>,
    beta_grads: Option<Vec<Vec<f32>>>,
    beta_rows_after: Vec<Vec<f32>>,
    scores_after: Option<Vec<Vec<f32>>>,
    square_avg_scores: Option<Vec<Vec<f32>>>,
    square_avg_beta_rows: Option<Vec<Vec<f32>>>,
    square_avg_slot0_layer0: Option<Vec<f32>>,
}

/// One file's checks, collecting every mismatch.
struct Checker<'a> {
    file: &'a str,
    failures: &'a mut Vec<String>,
}

impl Checker<'_> {
    fn flat(&mut self, field: &str, actual: &[f32], expected: &[f32]) {
        self.flat_rel(field, actual, expected, REL);
    }

    fn flat_rel(&mut self, field: &str, actual: &[f32], expected: &[f32], rel: f64) {
        // An all-zero field has no scale: it must be zero here too.
        if expected.iter().all(|&e| e == 0.0) && actual.len() == expected.len() {
            if let Some(i) = actual.iter().position(|&a| a != 0.0) {
                self.failures.push(format!(
                    "{}: {field}[{i}] = {:e}, expected 0 (every entry is 0 in the original)",
                    self.file, actual[i]
                ));
            }
            return;
        }
        let row = |v: &[f32]| Array2::from_shape_fn((1, v.len()), |(_, i)| f64::from(v[i]));
        if let Err(e) = compare(self.file, field, &row(actual), &row(expected), rel) {
            self.failures.push(e);
        }
    }

    fn rows(&mut self, field: &str, actual: &Array2<f32>, expected: &[Vec<f32>]) {
        let flat: Vec<f32> = expected.iter().flatten().copied().collect();
        if actual.len() != flat.len() {
            self.failures.push(format!(
                "{}: {field} has {} entries, expected {}",
                self.file,
                actual.len(),
                flat.len()
            ));
            return;
        }
        self.flat(field, actual.as_slice().expect("standard layout"), &flat);
    }

    fn scalar(&mut self, field: &str, actual: f32, expected: f32) {
        self.flat(field, &[actual], &[expected]);
    }

    /// Parameters after RMSprop steps: entries whose gradient was at rounding level may
    /// differ (see the module doc); every other entry within the tolerance.
    /// `grads` are the original's gradients of every step so far (exact zeros are exact).
    fn params(&mut self, field: &str, actual: &[f32], expected: &[f32], grads: &[&[f32]]) {
        let mut noisy = vec![false; expected.len()];
        for grad in grads {
            let g_max = grad.iter().fold(0.0f32, |m, g| m.max(g.abs()));
            for (n, g) in noisy.iter_mut().zip(grad.iter()) {
                *n |= *g != 0.0 && g.abs() <= 1e-6 * g_max;
            }
        }
        let n_noisy = noisy.iter().filter(|&&n| n).count();
        let grad = &noisy;
        let keep = |v: &[f32]| -> Vec<f32> {
            v.iter()
                .zip(&noisy)
                .filter(|&(_, &n)| !n)
                .map(|(&x, _)| x)
                .collect()
        };
        if n_noisy * 20 > grad.len() {
            self.failures.push(format!(
                "{}: {field}: {n_noisy} of {} gradient entries at rounding level; the vector \
                 cannot tell the parameters apart",
                self.file,
                grad.len()
            ));
        }
        self.flat(field, &keep(actual), &keep(expected));
    }
}

fn obs_with_label(obs: &[Vec<f32>], label_dim: usize, task: usize) -> Array2<f32> {
    let d = obs[0].len() + label_dim;
    // The original's FCBody_SS: `cat([obs, task_label])`, observation first.
    Array2::from_shape_fn((obs.len(), d), |(r, c)| match c.checked_sub(obs[r].len()) {
        None => obs[r][c],
        Some(j) => f32::from(u8::from(j == task)),
    })
}

fn tensor(shape: &[usize], values: &[f32]) -> ArrayD<f32> {
    ArrayD::from_shape_vec(IxDyn(shape), values.to_vec()).expect("a vector tensor's shape")
}

fn check_file(path: &Path, revisits: bool, failures: &mut Vec<String>) {
    let name = path.file_name().unwrap().to_string_lossy().into_owned();
    let file = format!("{name} (revisits = {revisits})");
    let v: Vector = load(path);
    let mut c = Checker {
        file: &file,
        failures,
    };
    let method = match v.method.as_str() {
        "lc" => MaskMethod::Lc,
        "blc" => MaskMethod::Blc,
        other => panic!("{name}: unknown method {other:?}"),
    };
    let config = MaskBankConfig {
        method,
        kind: MaskKind::Binary,
        seed: 0,
        unseen_task_policy: UnseenTaskPolicy::MaskZero,
        init_beta_on_new_task: true,
        combine: Default::default(),
    };
    let n_layers = v.shapes.len();
    let backbone = (0..n_layers)
        .map(|l| tensor(&v.shapes[l], &v.backbone[l]))
        .collect();
    let scores = (0..n_layers)
        .map(|l| {
            (v.initial_scores[l].iter())
                .map(|s| tensor(&v.shapes[l], s))
                .collect()
        })
        .collect();
    let bank = MaskBank::from_tensors(config, backbone, scores).expect("the vector's bank");
    let net = MlpActorCritic::masked(MlpConfig {
        input_dim: v.obs_dim + v.label_dim,
        hidden: v.hidden.clone(),
        n_actions: v.n_actions,
    })
    .expect("the vector's network");
    let optimiser = Optimiser::new(OptimiserSpec {
        kind: OptimizerKind::Rmsprop,
        lr: v.rmsprop.lr,
        rmsprop_alpha: v.rmsprop.alpha,
        eps: v.rmsprop.eps,
        revisits,
    })
    .unwrap();
    let mut trainer = Masked::from_bank(net, bank, optimiser, Vec::new()).unwrap();
    let coef = PpoCoefficients {
        ratio_clip: v.ratio_clip,
        entropy_weight: v.entropy_weight,
    };
    let square_avg = |trainer: &Masked<MlpActorCritic>, key: ParamKey| -> Vec<f32> {
        let learner::checkpoint::OptimiserState::Rmsprop(state) = trainer.state().optimiser else {
            unreachable!("an RMSprop trainer")
        };
        state
            .get(key.id(n_layers))
            .and_then(Option::as_ref)
            .map_or_else(Vec::new, |s| s.iter().copied().collect())
    };

    for task in &v.tasks {
        let k = task.task;
        if let Some(eval) = &task.unseen_eval {
            let snap = trainer.snapshot(v.n_tasks, &[k]).unwrap();
            let (logits, values) = snap
                .infer(k, obs_with_label(&eval.obs, v.label_dim, k).view())
                .unwrap();
            c.rows(
                &format!("task {k} unseen eval logits"),
                &logits,
                &eval.logits,
            );
            c.flat(
                &format!("task {k} unseen eval values"),
                values.as_slice().unwrap(),
                &eval.values,
            );
        }
        trainer.start_task(k).unwrap();
        for (l, want) in task.beta_rows_at_start.iter().enumerate() {
            let bank = trainer.policy().bank();
            c.flat(
                &format!("task {k} layer {l} β row at start"),
                bank.beta_row(l, k).unwrap(),
                want,
            );
        }
        for (s, step) in task.steps.iter().enumerate() {
            let at = format!("task {k} step {s}");
            let e = &step.expected;
            let bank = trainer.policy().bank();
            if let (Some(b), Some(combined)) = (&e.combination_weights, &e.combined_scores) {
                for l in 0..n_layers {
                    let got = bank
                        .combination_weights(l, k)
                        .unwrap()
                        .expect("a combined slot");
                    c.flat(&format!("{at} layer {l} combination weights"), &got, &b[l]);
                    // S_k has taken this task's earlier steps: the same excuse as its values.
                    let grads: Vec<&[f32]> = task.steps[..s]
                        .iter()
                        .map(|st| st.expected.score_grads[l].as_slice())
                        .collect();
                    let got = bank.combined_scores(l, k).unwrap();
                    c.params(
                        &format!("{at} layer {l} combined scores S~"),
                        got.as_slice().unwrap(),
                        &combined[l],
                        &grads,
                    );
                }
            }
            let obs = obs_with_label(&step.obs, v.label_dim, k);
            let (logits, values) = trainer.forward_train(k, obs.view()).unwrap();
            c.rows(&format!("{at} logits"), &logits, &e.logits);
            c.flat(
                &format!("{at} values"),
                values.as_slice().unwrap(),
                &e.values,
            );
            let (loss, grads) = ppo_categorical(
                logits.view(),
                values.view(),
                &step.actions,
                Array1::from_vec(step.old_log_probs.clone()).view(),
                Array1::from_vec(step.advantages.clone()).view(),
                Array1::from_vec(step.returns.clone()).view(),
                coef,
            );
            c.scalar(
                &format!("{at} policy loss (with the entropy term)"),
                loss.pg - v.entropy_weight * loss.entropy,
                e.policy_loss,
            );
            c.scalar(&format!("{at} value loss"), loss.value, e.value_loss);
            c.scalar(&format!("{at} entropy"), loss.entropy, e.entropy);
            trainer.backward(&grads).unwrap();
            // The gradients the step will use, clipped as `clip_grad_norm_` leaves them.
            let mask_grads = trainer.policy().mask_grads(k).unwrap();
            let norm = mask_grads.squared_norm().sqrt() as f32;
            let clip = if norm > v.grad_clip {
                v.grad_clip / (norm + 1e-6)
            } else {
                1.0
            };
            c.scalar(&format!("{at} grad norm"), norm, e.grad_norm);
            for l in 0..n_layers {
                let g: Vec<f32> = mask_grads.scores[l].iter().map(|g| g * clip).collect();
                c.flat(
                    &format!("{at} layer {l} score gradient b_k·G"),
                    &g,
                    &e.score_grads[l],
                );
            }
            match (&mask_grads.beta, &e.beta_grads) {
                (Some(beta), Some(want)) => {
                    for (l, want) in want.iter().enumerate() {
                        let offset = k * (k + 1) / 2;
                        let g: Vec<f32> = beta[l][offset..=offset + k]
                            .iter()
                            .map(|g| g * clip)
                            .collect();
                        c.flat(&format!("{at} layer {l} β gradient"), &g, want);
                    }
                }
                (None, None) => {}
                (got, want) => c.failures.push(format!(
                    "{file}: {at}: β gradient present here {}, in the original {}",
                    got.is_some(),
                    want.is_some()
                )),
            }
            let norm_ours = trainer.step(v.grad_clip).unwrap();
            c.scalar(&format!("{at} step's grad norm"), norm_ours, e.grad_norm);
            let bank = trainer.policy().bank();
            for (l, want) in e.beta_rows_after.iter().enumerate() {
                c.flat(
                    &format!("{at} layer {l} β row after the step"),
                    bank.beta_row(l, k).unwrap(),
                    want,
                );
            }
            if let (Some(scores), Some(sq)) = (&e.scores_after, &e.square_avg_scores) {
                for l in 0..n_layers {
                    let grads: Vec<&[f32]> = task.steps[..=s]
                        .iter()
                        .map(|st| st.expected.score_grads[l].as_slice())
                        .collect();
                    c.params(
                        &format!("{at} layer {l} scores after the step"),
                        bank.scores(l, k).unwrap().as_slice().unwrap(),
                        &scores[l],
                        &grads,
                    );
                    let got = square_avg(&trainer, ParamKey::Scores { layer: l, slot: k });
                    c.flat(&format!("{at} layer {l} RMSprop square avg"), &got, &sq[l]);
                }
            }
            if let Some(rows) = &e.square_avg_beta_rows {
                for (l, want) in rows.iter().enumerate() {
                    let got = square_avg(&trainer, ParamKey::Beta { layer: l });
                    let offset = k * (k + 1) / 2;
                    c.flat(
                        &format!("{at} layer {l} β square avg"),
                        &got[offset..=offset + k],
                        want,
                    );
                }
            }
            // Without revisits the trainer skips the zero-gradient steps (the parameters are
            // the same); with them it keeps PyTorch 1.12's decay of every old square average.
            if let (Some(want), true) = (&e.square_avg_slot0_layer0, revisits) {
                let got = square_avg(&trainer, ParamKey::Scores { layer: 0, slot: 0 });
                c.flat(
                    &format!("{at} slot 0 layer 0 square avg (zero-grad decay)"),
                    &got[..want.len()],
                    want,
                );
            }
        }
        trainer.end_task().unwrap();
        let bank = trainer.policy().bank();
        for (l, want) in task.scores_after_task_end.iter().enumerate() {
            let grads: Vec<&[f32]> = (task.steps.iter())
                .map(|st| st.expected.score_grads[l].as_slice())
                .collect();
            c.params(
                &format!("task {k} layer {l} scores after task end (consolidated)"),
                bank.scores(l, k).unwrap().as_slice().unwrap(),
                want,
                &grads,
            );
        }
    }
    let snap = trainer
        .snapshot(v.n_tasks, &(0..v.n_tasks).collect::<Vec<_>>())
        .unwrap();
    for t in &v.final_eval.tasks {
        let obs = obs_with_label(&v.final_eval.obs, v.label_dim, t.task);
        let (logits, values) = snap.infer(t.task, obs.view()).unwrap();
        c.rows(
            &format!("final eval task {} logits", t.task),
            &logits,
            &t.logits,
        );
        c.flat(
            &format!("final eval task {} values", t.task),
            values.as_slice().unwrap(),
            &t.values,
        );
    }
}

#[test]
fn lc_and_blc_training_steps_match_the_original_term_by_term() {
    let files = testkit::family_files("maskbank_");
    let mut failures = Vec::new();
    for path in &files {
        for revisits in [false, true] {
            check_file(path, revisits, &mut failures);
        }
    }
    finish("maskbank_", files.len(), failures);
}

#[test]
fn the_vectors_cover_lc_and_blc() {
    let methods: Vec<String> = testkit::family_files("maskbank_")
        .iter()
        .map(|p| {
            load::<serde_json::Value>(p)["method"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    for m in ["lc", "blc"] {
        assert!(
            methods.iter().any(|x| x == m),
            "no `{m}` vector in {methods:?}"
        );
    }
}
