//! Latency of the hand-written networks of `nn`: the masked CT8 MLP (SPEC §2.1) and the
//! ProcGen Nature CNN (SPEC §2.3), each trained one step and run for inference, and the
//! effective-weight recompute `W ⊙ M` (what a snapshot for the evaluator costs per task).
//!
//! Every figure is the median wall time of one call over repeated calls for `--seconds`,
//! followed by the GFLOP/s of that call's matrix products (`2·m·n·k` each, forward and
//! backward; the element-wise passes over the mask bank are in the time but not counted).
//! A train step is what the learner does per minibatch (`learner::trainer::Masked`):
//!
//! ```text
//! split (W ⊙ M, left by the last step) → forward → categorical head backward + value
//! gradient → network backward → MaskedPolicy::rmsprop_step (mask grads, clip, RMSprop and the
//! next W ⊙ M in two passes per layer, on the given threads)
//! ```
//!
//! Reference numbers of the hand-written prototype (STACK.md, Zen 5 EPYC; one thread unless
//! said): MLP train step batch 64 393 µs, MLP inference batch 1 6–8 µs, conv net train step
//! batch 640 69 ms on two threads (93 ms on one; burn 230 ms, candle 800 ms), conv net
//! inference batch 64 2.8 ms. They are not figures of the Python original, so they are not
//! given as anchors.

use std::path::Path;
use std::time::Instant;

use anyhow::Context;

use ndarray::{Array1, Array2, Array4, ArrayD};
use nn::arch::{MlpActorCritic, MlpConfig, NatureCnn, NatureCnnConfig, Network, views};
use nn::heads::Categorical;
use nn::maskbank::{MaskBank, MaskBankConfig, MaskKind, MaskMethod, UnseenTaskPolicy};
use nn::optim::{Rmsprop, RmspropConfig};
use nn::policy::{MaskedPolicy, ZeroGrad};
use nn::{MlpSnapshot, Policy, Threads};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::{BenchOpts, Figure, Target};

const SEED: u64 = 1;

/// CT8: 144 observation values plus an 8-task label (SPEC §2.1).
const CT8_INPUT_DIM: usize = 152;

/// Tasks learned before the measured MASK LC task, so that its mask combines 5 score sets.
const LC_LEARNED: usize = 4;

/// Tasks in the LC effective-weight cases: the last one combines all of them.
const LC_RECOMPUTE_TASKS: usize = 8;

/// CT8's tasks: at the last one a MASK LC step combines eight score sets.
const CT8_TASKS: usize = 8;

/// PPO's global gradient-norm clip (SPEC §3.4).
const MAX_GRAD_NORM: f32 = 5.0;

/// IMPALA's global gradient-norm clip (SPEC §4.6).
const IMPALA_MAX_GRAD_NORM: f32 = 40.0;

/// The IMPALA learner batch: T = 20 steps × B = 32 unrolls (SPEC §4.6).
const CNN_TRAIN_BATCH: usize = 20 * 32;

/// Threads of the conv learner step (STACK.md: two threads beat one there, and only there).
const CNN_TRAIN_THREADS: usize = 2;

/// At least this many timed calls per case, however long each takes.
const MIN_SAMPLES: usize = 5;

pub fn run(opts: BenchOpts, torch_python: Option<&Path>) -> anyhow::Result<Vec<Figure>> {
    let mut out = Figures::default();

    let mlp = MlpConfig::ctgraph_minigrid(CT8_INPUT_DIM);
    let cnn = NatureCnnConfig::procgen();
    // The targets are for one thread; the learner's step (all cores for the bank's passes)
    // is shown beside them, and at CT8's last task, whose mask combines all eight.
    let learner = Threads::all_cores();
    for (name, method, learned, batch, threads, target_us) in [
        (
            "LC",
            MaskMethod::Lc,
            LC_LEARNED,
            64,
            Threads::single(),
            Some(450.0),
        ),
        (
            "LC",
            MaskMethod::Lc,
            LC_LEARNED,
            8,
            Threads::single(),
            Some(80.0),
        ),
        ("RI", MaskMethod::Ri, 0, 64, Threads::single(), Some(450.0)),
        ("RI", MaskMethod::Ri, 0, 8, Threads::single(), Some(80.0)),
        (
            "LC",
            MaskMethod::Lc,
            LC_LEARNED,
            512,
            Threads::single(),
            None,
        ),
        ("RI", MaskMethod::Ri, 0, 512, Threads::single(), None),
        ("RI", MaskMethod::Ri, 0, 8, learner, None),
        ("LC", MaskMethod::Lc, LC_LEARNED, 8, learner, None),
        (
            "LC",
            MaskMethod::Lc,
            CT8_TASKS - 1,
            8,
            Threads::single(),
            None,
        ),
        ("LC", MaskMethod::Lc, CT8_TASKS - 1, 8, learner, None),
    ] {
        let mut step = MlpTrainStep::new(method, learned, batch, threads)?;
        let secs = median_secs(opts.seconds, || step.run())?;
        let tasks = if learned > 0 {
            format!(" ({} tasks)", learned + 1)
        } else {
            String::new()
        };
        let case = format!(
            "mlp train b{batch} {name}{tasks}, {}",
            threads_label(threads)
        );
        out.push(
            case.clone(),
            secs * 1e6,
            "µs",
            target_us.map(Target::AtMost),
        );
        out.push(
            format!("{case}: products"),
            gflops(mlp.product_flops(batch).train_step(), secs),
            "GFLOP/s",
            None,
        );
    }

    for (batch, target_us) in [(1, Some(10.0)), (4, None), (16, None)] {
        let (snapshot, task, obs) = mlp_inference(batch)?;
        let secs = median_secs(opts.seconds, || {
            snapshot.infer(task, obs.view())?;
            Ok(())
        })?;
        let case = format!("mlp infer b{batch} LC snapshot, 1 thread");
        out.push(
            case.clone(),
            secs * 1e6,
            "µs",
            target_us.map(Target::AtMost),
        );
        out.push(
            format!("{case}: products"),
            gflops(mlp.product_flops(batch).forward, secs),
            "GFLOP/s",
            None,
        );
    }

    // The target is for the learner's two threads; one thread is shown for comparison.
    for (n_threads, target_ms) in [(CNN_TRAIN_THREADS, Some(80.0)), (1, None)] {
        let threads = Threads::new(n_threads);
        let mut step = CnnTrainStep::new(CNN_TRAIN_BATCH, threads)?;
        let case = format!(
            "cnn train b{CNN_TRAIN_BATCH} (T20xB32) RI, {}",
            threads_label(threads)
        );
        let (secs, torch) = match torch_python {
            Some(python) if n_threads == CNN_TRAIN_THREADS => {
                let (ours, torch) = in_turns(opts.seconds, &mut step, python)?;
                (ours, Some(torch))
            }
            _ => (median_secs(opts.seconds, || step.run())?, None),
        };
        out.push_anchored(
            case.clone(),
            secs * 1e3,
            "ms",
            target_ms.map(Target::AtMost),
            torch.as_ref().map(|t| t.median_ms),
        );
        out.push(
            format!("{case}: products"),
            gflops(cnn.product_flops(CNN_TRAIN_BATCH)?.train_step(), secs),
            "GFLOP/s",
            None,
        );
        if let Some(torch) = torch {
            tracing::info!(torch = %torch.version, "PyTorch anchor");
            out.push(
                format!(
                    "torch cnn train b{CNN_TRAIN_BATCH} plain, {}",
                    threads_label(threads)
                ),
                torch.median_ms,
                "ms",
                None,
            );
            out.push(
                format!("{case} ÷ torch's plain step"),
                secs * 1e3 / torch.median_ms,
                "x",
                Some(Target::AtMost(TORCH_RATIO_TARGET)),
            );
        }
    }

    for (batch, target_ms) in [(64, Some(3.0)), (1, None)] {
        let mut infer = CnnInference::new(batch)?;
        let secs = median_secs(opts.seconds, || infer.run())?;
        let case = format!("cnn infer b{batch} RI, 1 thread");
        out.push(
            case.clone(),
            secs * 1e3,
            "ms",
            target_ms.map(Target::AtMost),
        );
        out.push(
            format!("{case}: products"),
            gflops(cnn.product_flops(batch)?.forward, secs),
            "GFLOP/s",
            None,
        );
    }

    let mlp_shapes = mlp.masked_shapes();
    let cnn_shapes = cnn.masked_shapes();
    for (net, shapes, method, n_tasks) in [
        ("mlp", &mlp_shapes, MaskMethod::Lc, LC_RECOMPUTE_TASKS),
        ("mlp", &mlp_shapes, MaskMethod::Ri, 1),
        ("cnn", &cnn_shapes, MaskMethod::Lc, LC_RECOMPUTE_TASKS),
        ("cnn", &cnn_shapes, MaskMethod::Ri, 1),
    ] {
        let config = binary(method, UnseenTaskPolicy::MaskZero);
        let (bank, task) = bank_at_task(config, shapes, n_tasks - 1)?;
        let secs = median_secs(opts.seconds, || {
            bank.compute_effective_weights(task)?;
            Ok(())
        })?;
        let name = match method {
            MaskMethod::Lc => format!("LC ({n_tasks} tasks)"),
            _ => "RI".to_owned(),
        };
        out.push(
            format!("W*M recompute {net} {name}"),
            secs * 1e6,
            "µs",
            None,
        );
    }
    Ok(out.0)
}

/// The figures of this bench, in order.
#[derive(Default)]
struct Figures(Vec<Figure>);

impl Figures {
    fn push(&mut self, case: String, value: f64, unit: &'static str, target: Option<Target>) {
        self.push_anchored(case, value, unit, target, None);
    }

    fn push_anchored(
        &mut self,
        case: String,
        value: f64,
        unit: &'static str,
        target: Option<Target>,
        anchor: Option<f64>,
    ) {
        self.0.push(Figure {
            bench: "nn",
            case,
            value,
            unit,
            target,
            anchor,
        });
    }
}

/// The issue's target for the masked conv train step: at most this share of PyTorch's plain
/// step, timed side by side.
const TORCH_RATIO_TARGET: f64 = 0.7;

/// Turns of ours and PyTorch's step: the host's speed drifts over tens of seconds, so each
/// side is timed three times, alternately, and keeps the median of its medians.
const TORCH_TURNS: usize = 3;

/// The PyTorch anchor, run by the given Python.
const TORCH_SCRIPT: &str = include_str!("torch_cnn_step.py");

/// PyTorch's plain step, as [`TORCH_SCRIPT`] printed it.
#[derive(Debug, serde::Deserialize)]
struct TorchStep {
    median_ms: f64,
    #[serde(rename = "torch")]
    version: String,
}

/// Our masked step and PyTorch's plain step at the same batch and thread count, in turns:
/// our median seconds and PyTorch's figure (each the median over [`TORCH_TURNS`] turns).
fn in_turns(
    seconds: f64,
    step: &mut CnnTrainStep,
    python: &Path,
) -> anyhow::Result<(f64, TorchStep)> {
    let mut ours = Vec::new();
    let mut theirs = Vec::new();
    for _ in 0..TORCH_TURNS {
        ours.push(median_secs(seconds, || step.run())?);
        theirs.push(torch_step(python, seconds)?);
    }
    ours.sort_by(f64::total_cmp);
    theirs.sort_by(|a, b| a.median_ms.total_cmp(&b.median_ms));
    let mid = TORCH_TURNS / 2;
    Ok((ours[mid], theirs.swap_remove(mid)))
}

fn torch_step(python: &Path, seconds: f64) -> anyhow::Result<TorchStep> {
    let output = std::process::Command::new(python)
        .arg("-c")
        .arg(TORCH_SCRIPT)
        .args([
            CNN_TRAIN_BATCH.to_string(),
            CNN_TRAIN_THREADS.to_string(),
            seconds.to_string(),
        ])
        .output()
        .with_context(|| format!("--torch-python `{}`: could not run it", python.display()))?;
    if !output.status.success() {
        anyhow::bail!(
            "--torch-python `{}`: the PyTorch step failed ({}): {}",
            python.display(),
            output.status,
            String::from_utf8_lossy(&output.stderr).trim()
        );
    }
    let stdout = String::from_utf8_lossy(&output.stdout);
    let line = stdout.lines().last().unwrap_or_default();
    serde_json::from_str(line).with_context(|| {
        format!(
            "--torch-python `{}`: unexpected output {line:?}",
            python.display()
        )
    })
}

/// The rate of the matrix products of a call that took `secs`
/// ([`nn::arch::ProductFlops`]: element-wise work is in the time, not in the count).
fn gflops(flops: f64, secs: f64) -> f64 {
    flops / secs / 1e9
}

fn threads_label(threads: Threads) -> String {
    match threads.count() {
        1 => "1 thread".to_owned(),
        n => format!("{n} threads"),
    }
}

/// Median wall time of one call of `f`, in seconds: calls for a tenth of `seconds` (at least
/// one) to warm caches and buffers, then timed calls for `seconds` (at least [`MIN_SAMPLES`]).
fn median_secs(seconds: f64, mut f: impl FnMut() -> anyhow::Result<()>) -> anyhow::Result<f64> {
    let warmup = Instant::now();
    loop {
        f()?;
        if warmup.elapsed().as_secs_f64() >= seconds / 10.0 {
            break;
        }
    }
    let mut samples = Vec::new();
    let start = Instant::now();
    while samples.len() < MIN_SAMPLES || start.elapsed().as_secs_f64() < seconds {
        let call = Instant::now();
        f()?;
        samples.push(call.elapsed().as_secs_f64());
    }
    samples.sort_by(f64::total_cmp);
    Ok(samples[samples.len() / 2])
}

/// Binary masks, as on CT-graph, Minigrid and ProcGen.
fn binary(method: MaskMethod, unseen_task_policy: UnseenTaskPolicy) -> MaskBankConfig {
    MaskBankConfig {
        method,
        kind: MaskKind::Binary,
        seed: SEED,
        unseen_task_policy,
        init_beta_on_new_task: true,
        combine: Default::default(),
    }
}

/// A bank whose tasks `0..task` have been visited and ended (consolidated), with `task`
/// started: under LC/BLC its mask combines `task + 1` score sets.
fn bank_at_task(
    config: MaskBankConfig,
    shapes: &[Vec<usize>],
    task: usize,
) -> anyhow::Result<(MaskBank, usize)> {
    let mut bank = MaskBank::new(config, shapes)?;
    learn_tasks(&mut bank, task)?;
    Ok((bank, task))
}

/// Visits and ends tasks `0..task`, then starts `task`.
fn learn_tasks(bank: &mut MaskBank, task: usize) -> anyhow::Result<()> {
    for t in 0..task {
        bank.start_task(t)?;
        bank.task_train_end()?;
    }
    bank.start_task(task)?;
    Ok(())
}

/// A PPO-like minibatch: observations, actions, and the loss weights of the categorical head.
struct Minibatch {
    actions: Vec<usize>,
    /// `∂L/∂log π(a)` per row: −advantage / B.
    d_log_prob: Array1<f32>,
    /// `∂L/∂H` per row: −c_ent / B.
    d_entropy: Array1<f32>,
    /// Value targets; `∂L/∂V = (V − R) / B`.
    returns: Array1<f32>,
    /// Filled by the head's backward.
    d_logits: Array2<f32>,
}

impl Minibatch {
    fn new(batch: usize, n_actions: usize, rng: &mut impl Rng) -> Self {
        let scale = 1.0 / batch as f32;
        Self {
            actions: (0..batch).map(|_| rng.random_range(0..n_actions)).collect(),
            d_log_prob: Array1::from_shape_fn(batch, |_| -rng.random_range(-1.0..1.0) * scale),
            d_entropy: Array1::from_elem(batch, -0.01 * scale),
            returns: Array1::from_shape_fn(batch, |_| rng.random_range(-1.0..1.0)),
            d_logits: Array2::zeros((batch, n_actions)),
        }
    }

    /// `∂L/∂logits` (in `self.d_logits`) and `∂L/∂V` for the network's outputs.
    fn output_grads(
        &mut self,
        logits: ndarray::ArrayView2<'_, f32>,
        value: ndarray::ArrayView1<'_, f32>,
    ) -> anyhow::Result<Array1<f32>> {
        let scale = 1.0 / self.returns.len() as f32;
        let d_value = (&value - &self.returns) * scale;
        Categorical::from_logits(logits)?.backward(
            &self.actions,
            self.d_log_prob.view(),
            self.d_entropy.view(),
            self.d_logits.view_mut(),
        )?;
        Ok(d_value)
    }
}

/// One masked CT8 MLP train step on a fixed minibatch.
struct MlpTrainStep {
    policy: MaskedPolicy<MlpActorCritic>,
    optimiser: Rmsprop,
    task: usize,
    obs: Array2<f32>,
    minibatch: Minibatch,
}

impl MlpTrainStep {
    fn new(
        method: MaskMethod,
        learned: usize,
        batch: usize,
        threads: Threads,
    ) -> anyhow::Result<Self> {
        let config = MlpConfig::ctgraph_minigrid(CT8_INPUT_DIM);
        let mut net = MlpActorCritic::masked(config.clone())?;
        net.set_threads(Threads::single());
        let mut policy = MaskedPolicy::new(net, binary(method, UnseenTaskPolicy::MaskZero))?;
        policy.set_step_threads(threads);
        learn_tasks(policy.bank_mut(), learned)?;
        let mut rng = Pcg64Mcg::seed_from_u64(SEED);
        Ok(Self {
            policy,
            optimiser: Rmsprop::new(RmspropConfig::ppo())?,
            task: learned,
            obs: Array2::from_shape_fn((batch, config.input_dim), |_| rng.random()),
            minibatch: Minibatch::new(batch, config.n_actions, &mut rng),
        })
    }

    fn run(&mut self) -> anyhow::Result<()> {
        let (effective, net) = self.policy.split(self.task)?;
        let out = net.forward(&effective, self.obs.view())?;
        let d_value = self.minibatch.output_grads(out.logits, out.value)?;
        net.backward(&effective, self.minibatch.d_logits.view(), d_value.view())?;
        self.policy.rmsprop_step(
            self.task,
            &mut self.optimiser,
            MAX_GRAD_NORM,
            ZeroGrad::SetToNone,
        )?;
        Ok(())
    }
}

/// A pinned snapshot of the CT8 MLP under MASK LC (task `LC_LEARNED` combining the earlier
/// ones), the task to query and a batch of observations.
fn mlp_inference(batch: usize) -> anyhow::Result<(MlpSnapshot, usize, Array2<f32>)> {
    let config = MlpConfig::ctgraph_minigrid(CT8_INPUT_DIM);
    let net = MlpActorCritic::masked(config.clone())?;
    let (bank, task) = bank_at_task(
        binary(MaskMethod::Lc, UnseenTaskPolicy::MaskZero),
        &config.masked_shapes(),
        LC_LEARNED,
    )?;
    let snapshot = MlpSnapshot::masked(&bank, &net, task + 1)?;
    let mut rng = Pcg64Mcg::seed_from_u64(SEED);
    let obs = Array2::from_shape_fn((batch, config.input_dim), |_| rng.random());
    Ok((snapshot, task, obs))
}

/// ProcGen inputs: frames (already divided by 255), clipped previous rewards and actions.
struct Frames {
    /// Stored `[B, H, W, C]`.
    frames: Array4<f32>,
    prev_reward: Array1<f32>,
    prev_action: Vec<usize>,
}

impl Frames {
    fn new(batch: usize, config: &NatureCnnConfig, rng: &mut impl Rng) -> Self {
        let side = config.image_size;
        Self {
            // HWC frames, as `RowNet::forward_rows` hands them to the conv layers.
            frames: Array4::from_shape_fn((batch, side, side, config.in_channels), |_| {
                f32::from(rng.random::<u8>()) / 255.0
            }),
            prev_reward: Array1::from_shape_fn(batch, |_| rng.random_range(-1.0..1.0)),
            prev_action: (0..batch)
                .map(|_| rng.random_range(0..config.n_actions))
                .collect(),
        }
    }
}

/// ProcGen's bank: binary MASK RI, unseen tasks on their own slot, β rows never initialised
/// (SPEC §4.8).
fn procgen_bank() -> MaskBankConfig {
    MaskBankConfig {
        init_beta_on_new_task: false,
        combine: Default::default(),
        ..binary(MaskMethod::Ri, UnseenTaskPolicy::OwnSlot)
    }
}

/// One masked Nature CNN learner step (task 0) on a fixed batch.
struct CnnTrainStep {
    policy: MaskedPolicy<NatureCnn>,
    optimiser: Rmsprop,
    inputs: Frames,
    minibatch: Minibatch,
}

impl CnnTrainStep {
    fn new(batch: usize, threads: Threads) -> anyhow::Result<Self> {
        let config = NatureCnnConfig::procgen();
        let mut net = NatureCnn::masked(config.clone())?;
        net.set_threads(threads);
        let mut policy = MaskedPolicy::new(net, procgen_bank())?;
        policy.set_step_threads(threads);
        policy.bank_mut().start_task(0)?;
        let mut rng = Pcg64Mcg::seed_from_u64(SEED);
        Ok(Self {
            policy,
            optimiser: Rmsprop::new(RmspropConfig::impala())?,
            inputs: Frames::new(batch, &config, &mut rng),
            minibatch: Minibatch::new(batch, config.n_actions, &mut rng),
        })
    }

    fn run(&mut self) -> anyhow::Result<()> {
        let (effective, net) = self.policy.split(0)?;
        let x = &self.inputs;
        let out = net.forward(
            &effective,
            x.frames.view().permuted_axes([0, 3, 1, 2]),
            x.prev_reward.view(),
            &x.prev_action,
        )?;
        let d_value = self.minibatch.output_grads(out.logits, out.value)?;
        net.backward(&effective, self.minibatch.d_logits.view(), d_value.view())?;
        self.policy.rmsprop_step(
            0,
            &mut self.optimiser,
            IMPALA_MAX_GRAD_NORM,
            ZeroGrad::SetToNone,
        )?;
        Ok(())
    }
}

/// The Nature CNN forward on one thread with pinned effective weights, as an actor runs it.
struct CnnInference {
    net: NatureCnn,
    effective: Vec<ArrayD<f32>>,
    inputs: Frames,
}

impl CnnInference {
    fn new(batch: usize) -> anyhow::Result<Self> {
        let config = NatureCnnConfig::procgen();
        let mut net = NatureCnn::masked(config.clone())?;
        net.set_threads(Threads::single());
        // As `NetSnapshot` sets it up for actors and the evaluator.
        net.set_inference_only(true);
        net.set_pinned_weights(true);
        let (bank, task) = bank_at_task(procgen_bank(), &net.masked_shapes(), 0)?;
        let effective = bank.compute_effective_weights(task)?;
        let mut rng = Pcg64Mcg::seed_from_u64(SEED);
        Ok(Self {
            net,
            effective,
            inputs: Frames::new(batch, &config, &mut rng),
        })
    }

    fn run(&mut self) -> anyhow::Result<()> {
        let x = &self.inputs;
        self.net.forward(
            &views(&self.effective),
            x.frames.view().permuted_axes([0, 3, 1, 2]),
            x.prev_reward.view(),
            &x.prev_action,
        )?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::os::unix::fs::PermissionsExt;

    use super::*;

    /// An executable that stands in for Python: prints `line`, exits with `code`.
    fn fake_python(dir: &Path, line: &str, code: i32) -> std::path::PathBuf {
        let path = dir.join(format!("python-{code}"));
        std::fs::write(&path, format!("#!/bin/sh\necho '{line}'\nexit {code}\n")).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o755)).unwrap();
        path
    }

    #[test]
    fn the_torch_anchor_is_read_and_its_failures_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let ok = fake_python(dir.path(), r#"{"median_ms": 12.5, "torch": "2.x"}"#, 0);
        let step = torch_step(&ok, 0.1).unwrap();
        assert_eq!((step.median_ms, step.version.as_str()), (12.5, "2.x"));

        let failed = fake_python(dir.path(), "no torch here", 1);
        let err = torch_step(&failed, 0.1).unwrap_err().to_string();
        assert!(err.contains("the PyTorch step failed"), "{err}");
        let missing = dir.path().join("no-such-python");
        let err = format!("{:#}", torch_step(&missing, 0.1).unwrap_err());
        assert!(
            err.contains("could not run it") && err.contains("no-such-python"),
            "{err}"
        );
    }
}
