//! Run configuration (TOML). Every field is documented with its SPEC source;
//! defaults are the paper's values for the CT-graph curricula (appendix Table 14).

use serde::{Deserialize, Serialize};

/// Which continual-learning method the learner runs (SPEC §1, §5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The PPO baseline: a plain network with the task label as input, no
    /// preservation mechanism (SPEC §5.1).
    Ppo,
    /// MASK RI: every task starts from random scores (SPEC §1.5).
    MaskRi,
    /// MASK LC: new tasks start from a learned linear combination of earlier masks (SPEC §1.6).
    MaskLc,
    /// MASK BLC: LC with β biased towards the new task's own scores (SPEC §1.6).
    MaskBlc,
    /// EWC, single head: the PPO baseline network with the penalty λ·ΣF⊙(θ−θ*)² after the
    /// first task (SPEC §5.2; `[ewc]`).
    EwcSh,
    /// EWC, multi-head: as EWC_SH with one actor and one critic head per task.
    EwcMh,
    /// Online EWC for IMPALA (SPEC §5.3; CORA `ewc_monobeast.py`): the plain IMPALA network
    /// with the penalty λ·½·ΣF⊙(θ−θ*)², the Fisher taken from a replay at every task change
    /// and merged online (`[online_ewc]`).
    OnlineEwc,
    /// CLEAR for IMPALA (SPEC §5.5; CORA `clear_monobeast.py`): the plain IMPALA network
    /// trained on every batch plus as many replayed unrolls from a reservoir, with policy-
    /// and value-cloning losses on the replayed ones (`[clear]`).
    Clear,
    /// Progress & Compress for IMPALA (SPEC §5.4; CORA `progress_and_compress`): an active
    /// column with lateral adaptors from a knowledge base learns each task (progress), then
    /// the knowledge base distils it under online EWC (compress) and is what is evaluated
    /// (`[pnc]`).
    #[serde(rename = "pnc", alias = "progress-compress")]
    Pnc,
}

impl Method {
    /// The plain network's head sets: one per task for EWC_MH, else one (mask methods have
    /// none of their own).
    pub fn heads(self, n_tasks: usize) -> usize {
        match self {
            Method::EwcMh => n_tasks,
            _ => 1,
        }
    }
}

/// The learning algorithm (SPEC §3 PPO, §4 IMPALA).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// Synchronous PPO (CT-graph, Minigrid, Continual World in the paper).
    #[default]
    Ppo,
    /// Asynchronous actors and a V-trace learner (ProcGen in the paper).
    Impala,
}

/// Binary masks (`S >= 0`) or continuous masks (`(S >= 0)·S`) (SPEC §1.3).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MaskKindConfig {
    #[default]
    Binary,
    Continuous,
}

/// What a new MASK LC/BLC task's scores are combined with (SPEC §1.6, §1.11).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum MaskCombine {
    /// Every earlier task's consolidated scores, one β coefficient each (the paper).
    #[default]
    AllMasks,
    /// Appendix G1: the mean of the earlier tasks' consolidated scores.
    RunningAverage,
    /// Appendix G1: the means of at most `mask_templates` clusters of earlier tasks, a task
    /// joining the cluster whose average mask is nearest in L2.
    Templates,
}

/// The optimiser (SPEC §3.4).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum OptimizerKind {
    #[default]
    Rmsprop,
    Adam,
}

/// A lifelong-learning run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// A built-in curriculum name (`ct8`, `ct12`, `ct8md`, `mg10`) or a curriculum TOML path.
    pub curriculum: String,
    /// The method; the CLI's `--method` overrides it.
    pub method: Method,
    /// PPO (the paper's CT/MG/CW runs) or IMPALA (its ProcGen runs).
    #[serde(default)]
    pub algorithm: Algorithm,
    /// Mask binarisation (mask methods only).
    #[serde(default)]
    pub mask_kind: MaskKindConfig,
    /// What a new MASK LC/BLC task's scores are combined with: `all-masks` (the paper, one β
    /// coefficient per earlier task), `running-average` (appendix G1, SPEC §1.11: the mean
    /// of the earlier tasks' consolidated scores, two coefficients per layer) or `templates`
    /// (appendix G1: the means of at most `mask_templates` clusters of tasks, one coefficient
    /// each). Default off.
    #[serde(default)]
    pub mask_combine: MaskCombine,
    /// The most templates under `mask_combine = "templates"` (ignored otherwise): the first
    /// `mask_templates` tasks each start one, every later task joins the nearest.
    #[serde(default = "defaults::mask_templates")]
    pub mask_templates: usize,
    /// Run seed; seeds the network, the workers' environments and minibatch shuffles
    /// (86 for the listed CT/MG runs, SPEC §3.8).
    #[serde(default = "defaults::seed")]
    pub seed: u64,
    /// Training steps per task, summed over the workers (SPEC §3.8: 102,400 for the CT-graph
    /// curricula, 256,000 for MG10). A task trains for ⌈scale · steps_per_task / (T·N)⌉
    /// iterations.
    #[serde(default = "defaults::steps_per_task")]
    pub steps_per_task: u64,
    /// Multiplies the steps per task (and so the run length) — for smoke runs.
    #[serde(default = "defaults::one")]
    pub scale: f64,
    /// Passes over the trained tasks (ProcGen: 5); revisits train the consolidated masks
    /// (SPEC §1.8).
    #[serde(default = "defaults::cycles")]
    pub cycles: u32,
    /// The curriculum tasks that are trained, in order, each cycle (default: all). The others
    /// are only evaluated (ProcGen's test tasks).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_tasks: Option<Vec<usize>>,
    /// The mask slot of each curriculum task (default: its own). ProcGen's train and test
    /// variant of a game share one: `[0, 0, 1, 1, …]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mask_slots: Option<Vec<usize>>,
    /// Train only this task, from scratch (the single-task reference of forward transfer,
    /// SPEC §8.4); all tasks are still evaluated. The CLI's `--single-task` sets it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub single_task: Option<usize>,
    /// Directory the run's folder (`<curriculum>-<method>-s<seed>`) is created in; the CLI's
    /// `--out` overrides it.
    #[serde(default = "defaults::out_dir")]
    pub out_dir: String,
    /// Treat subnormal floats (|x| < 1.2e-38) as zero on the learner thread (x86 FTZ/DAZ,
    /// `nn::fpenv`): its updates and, in an embedded run, its rollouts; not the evaluator.
    /// PyTorch keeps them, hence `false`. A converged CT-graph policy makes many (squared
    /// gradients of near-certain actions), and x86 computes with them through a slow path: in
    /// one half-length CT8 MASK LC run the last task's update went from 99 to 71 ms per
    /// iteration with this on. Results can differ only where such a value would have moved a
    /// normal one; on CT8 (seed 86) the final checkpoint came out bit-identical either way.
    #[serde(default)]
    pub flush_denormals: bool,
    #[serde(default)]
    pub ppo: PpoConfig,
    #[serde(default)]
    pub impala: ImpalaRunConfig,
    #[serde(default)]
    pub eval: EvalConfig,
    /// The EWC methods' consolidation (ignored by the others).
    #[serde(default)]
    pub ewc: EwcConfig,
    /// Online EWC's replay, Fisher and penalty (method `online-ewc` only).
    #[serde(default)]
    pub online_ewc: OnlineEwcConfig,
    /// CLEAR's replay and cloning losses (method `clear` only).
    #[serde(default)]
    pub clear: ClearConfig,
    /// Progress & Compress's phases, replay and knowledge-base consolidation (method `pnc`
    /// only).
    #[serde(default)]
    pub pnc: PncConfig,
}

/// Progress & Compress for IMPALA (SPEC §5.4; CORA `pnc_procgen.json` and
/// `ProgressAndCompressPolicyConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PncConfig {
    /// The progress phase lasts while the learner steps since the task's first are at most
    /// this many (`num_train_steps_of_progress`: 3906, so 3907 steps, about half of a 5M-frame
    /// task); the rest of the task compresses. Scaled by the run's `scale` like its frames
    /// (⌈scale · 3906⌉).
    pub progress_steps: u64,
    /// λ of the knowledge base's online EWC penalty λ·½·ΣF⊙(θ−θ*)²: 3000.
    pub lambda: f32,
    /// γ of the online merge F ← γ·F_old + F_new: 0.99.
    pub gamma: f32,
    /// Batches of `impala.batch_size` replayed unrolls the knowledge base's Fisher averages
    /// g² over: 100.
    pub fisher_samples: usize,
    /// How the merged Fisher is normalised: "full" (F/‖F‖ per tensor, CORA's class default,
    /// which the P&C config keeps), "row" or "none".
    pub normalise: FisherNorm,
    /// Frames of the one FIFO replay (split into a ring per env column) that feeds both the
    /// distillation and the Fisher: 1e5.
    pub replay_frames: u64,
    /// Weight of the distillation Σ KL(π_AC ‖ π_KB) over the replayed unrolls: 1.0.
    pub kl_scale: f32,
    /// Whether a task change also re-initialises the adaptors. CORA's `reset` says it does,
    /// but the adaptors sit in a plain dict that `Module.apply` never reaches, so the code
    /// resets only the active column's 12 tensors: false.
    pub reset_adaptors: bool,
    /// Whether the knowledge base's tensors are in the optimiser's list twice, as CORA's
    /// overridden `parameters()` puts them (the active column holds the KB, and the KB is
    /// added again): counted twice in the clipping norm, scaled twice by its factor, and
    /// stepped twice by RMSprop each step: true.
    pub kb_listed_twice: bool,
}

impl Default for PncConfig {
    fn default() -> Self {
        Self {
            progress_steps: 3906,
            lambda: 3000.0,
            gamma: 0.99,
            fisher_samples: 100,
            normalise: FisherNorm::Full,
            replay_frames: 100_000,
            kl_scale: 1.0,
            reset_adaptors: false,
            kb_listed_twice: true,
        }
    }
}

/// CLEAR for IMPALA (SPEC §5.5; CORA `clear_procgen.json` and `ClearPolicyConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ClearConfig {
    /// Frames the reservoir holds, split evenly into one ring per env column of the run:
    /// 5e6 (about 61 GB of ProcGen frames as bytes at full size: shorten it to the machine).
    pub replay_frames: u64,
    /// Replayed unrolls per batch, as a fraction of `impala.batch_size`: 1.0.
    pub batch_replay_ratio: f64,
    /// Weight of Σ KL(π_stored ‖ π_θ) over the replayed unrolls: 0.01.
    pub policy_cloning_cost: f32,
    /// Weight of Σ (V_θ − V_stored)² over the replayed unrolls: 0.005.
    pub value_cloning_cost: f32,
    /// Which stored outputs each replayed observation is cloned towards: "cora" (CORA's
    /// code: the outputs kept at the observation's buffer index, those of the step before,
    /// over all T + 1 observations) or "aligned" (the observation's own, over the T steps).
    pub cloning_targets: CloningTargets,
}

impl Default for ClearConfig {
    fn default() -> Self {
        Self {
            replay_frames: 5_000_000,
            batch_replay_ratio: 1.0,
            policy_cloning_cost: 0.01,
            value_cloning_cost: 0.005,
            cloning_targets: CloningTargets::Cora,
        }
    }
}

/// See [`ClearConfig::cloning_targets`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum CloningTargets {
    #[default]
    Cora,
    Aligned,
}

/// Online EWC for IMPALA (SPEC §5.3; CORA `online_ewc_procgen.json` and
/// `OnlineEWCPolicyConfig`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OnlineEwcConfig {
    /// λ of the penalty λ·½·ΣF⊙(θ−θ*)²: 175.
    pub lambda: f32,
    /// γ of the online merge F ← γ·F_old + F_new (Progress & Compress eq. 9): 0.99.
    pub gamma: f32,
    /// Batches of `impala.batch_size` replayed unrolls the Fisher averages g² over: 100.
    pub fisher_samples: usize,
    /// Frames the replay holds, split evenly into one ring per env column of the run
    /// (`impala.n_actors × envs_per_actor`): 1e6. ProcGen frames are stored as bytes, so
    /// a full replay takes about 12.3 kB a frame (12.3 GB at 1e6).
    pub replay_frames: u64,
    /// How the merged Fisher is normalised before it is stored: "row" (the ProcGen config),
    /// "full" (F/‖F‖), or "none".
    pub normalise: FisherNorm,
    /// The dimension "row" normalises along, for tensors of two or more dimensions: 0, as
    /// CORA's code does (it takes the dimension from its last loop variable, the 1-D
    /// `baseline.bias`, so every column of a weight is normalised over the outputs); 1 is
    /// what its comment intends. Biases are always normalised as a whole.
    pub fisher_row_dim: usize,
}

impl Default for OnlineEwcConfig {
    fn default() -> Self {
        Self {
            lambda: 175.0,
            gamma: 0.99,
            fisher_samples: 100,
            replay_frames: 1_000_000,
            normalise: FisherNorm::Row,
            fisher_row_dim: 0,
        }
    }
}

/// The normalisation of online EWC's Fisher (CORA `normalize_fisher_method`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum FisherNorm {
    /// `torch.nn.functional.normalize(F, dim = d)`: F / max(‖F‖₂ along d, 1e-12).
    #[default]
    Row,
    /// F / ‖F‖₂ over the whole tensor.
    Full,
    /// Stored as merged.
    None,
}

/// EWC's consolidation (SPEC §5.2; mask-lrl `train_*_ewc.py`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EwcConfig {
    /// α of the moving-average merge F ← α·F + (1−α)·F_new: 0.5 (CT, MG), 0.75 (CW).
    pub alpha: f32,
    /// λ of the penalty λ·ΣF⊙(θ−θ*)²: 1e2 (CT), 1e5 (MG10, as the code has it; the appendix
    /// says 1e2), 1e4 (CW).
    pub lambda: f32,
}

impl Default for EwcConfig {
    fn default() -> Self {
        EwcConfig {
            alpha: 0.5,
            lambda: 100.0,
        }
    }
}

/// PPO hyper-parameters (SPEC §3.8, appendix Table 14; CT/MG values as defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PpoConfig {
    /// Learning rate: 1.5e-4 (CT, MG), 5e-4 (CW).
    pub lr: f32,
    /// RMSprop (CT, MG) or Adam (CW).
    pub optimizer: OptimizerKind,
    /// RMSprop α (PyTorch default 0.99).
    pub rmsprop_alpha: f32,
    /// Optimiser ε, outside the square root (PyTorch default 1e-8).
    pub eps: f32,
    /// Discount γ.
    pub gamma: f32,
    /// GAE τ (`gae_tau`): 0.99 (CT, MG), 0.97 (CW).
    pub gae_tau: f32,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
    /// Entropy weight c_ent: 0.1 (CT, MG), 0.005 (CW).
    pub entropy_weight: f32,
    /// PPO ratio clip ε: 0.1 (CT, MG), 0.2 (CW).
    pub ratio_clip: f32,
    /// Rollout length T per worker and iteration.
    pub rollout_len: usize,
    /// Number of workers N (environments stepped in lock-step).
    pub n_workers: usize,
    /// Optimisation epochs per iteration (Table 14: 8 CT/MG, 16 CW); see
    /// `batcher_resets_each_epoch` for how many of them the original actually runs.
    pub epochs: usize,
    /// Number of minibatches per epoch (Table 14's "mini batch" is this count, SPEC §11 #1).
    pub n_minibatches: usize,
    /// Whether every epoch walks the reshuffled rollout from its start. mask-lrl's DeepRL
    /// `Batcher.shuffle` reshuffles without resetting the batch cursor, so from the second
    /// epoch on `end()` is already true and the epoch takes no step: the paper's runs made
    /// `n_minibatches` gradient steps per iteration (64 CT/MG, 160 CW), not
    /// `epochs × n_minibatches` (512, 2560). false (default) is the original's behaviour;
    /// true runs every epoch, as Table 14 reads (configs/cw10.toml: CW10 does not learn
    /// without it).
    pub batcher_resets_each_epoch: bool,
    /// Write a checkpoint every this many iterations within a task as well as at its end
    /// (scaled by `--scale` like the task length), at the first iteration after which every
    /// eval point so far is stored; 0 = at task ends only. Not a paper setting: it bounds
    /// what a crash loses. Embedded runs only (`maskrl run`): with PPO actor processes the
    /// environments live there, and checkpoints stay at task ends.
    pub checkpoint_interval_iterations: u64,
}

/// IMPALA hyper-parameters (SPEC §4, appendix Table 15; used when `algorithm = "impala"`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImpalaRunConfig {
    /// Actor threads.
    pub n_actors: usize,
    /// Environments each actor steps in lock-step (one unroll holds all of them).
    pub envs_per_actor: usize,
    /// Unroll length T (T+1 observations, the last one bootstraps).
    pub unroll_len: usize,
    /// Environment columns per learner step, B (a multiple of `envs_per_actor`).
    pub batch_size: usize,
    /// Learning rate at the start of every task visit, decayed linearly to 0 over the visit.
    pub lr: f32,
    /// RMSprop α.
    pub rmsprop_alpha: f32,
    /// RMSprop ε, outside the square root.
    pub eps: f32,
    pub discount: f32,
    pub baseline_cost: f32,
    pub entropy_cost: f32,
    /// Global gradient-norm clip.
    pub grad_clip: f32,
    /// Rewards clipped to ±this for the loss (`abs_one`); 0 disables clipping.
    pub reward_clip: f32,
    /// Evaluate whenever this many more frames were consumed (scaled by `scale`).
    pub eval_interval_steps: u64,
    /// Write a learner checkpoint every this many frames within a task as well as at its end
    /// (scaled by `--scale` like the task length), at the first learner step after which
    /// every eval point so far is stored; 0 = at task ends only. Not a paper setting: it
    /// bounds what a crash loses (a ProcGen task is 5M frames).
    pub checkpoint_interval_steps: u64,
    /// Drop (and count as stale) unrolls whose policy is more than this many learner steps
    /// behind; unset = keep them all, as torchbeast. Not a paper setting: it bounds the
    /// off-policyness when comparing with a CORA run whose periodic queue flush keeps its
    /// lag low. Only learned frames count toward a task's budget either way.
    pub max_policy_lag: Option<u64>,
}

impl Default for ImpalaRunConfig {
    fn default() -> Self {
        ImpalaRunConfig {
            n_actors: 4,
            envs_per_actor: 8,
            unroll_len: 20,
            batch_size: 32,
            lr: 4e-4,
            rmsprop_alpha: 0.99,
            eps: 0.01,
            discount: 0.99,
            baseline_cost: 0.5,
            entropy_cost: 0.01,
            grad_clip: 40.0,
            reward_clip: 1.0,
            eval_interval_steps: 250_000,
            checkpoint_interval_steps: 1_000_000,
            max_policy_lag: None,
        }
    }
}

/// Continual evaluation (SPEC §8.1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalConfig {
    /// Evaluate after every `interval_iterations`-th global iteration (10 CT, 20 MG).
    pub interval_iterations: u64,
    /// Episodes per task and eval point.
    pub episodes: usize,
    /// An eval episode is cut after this many steps. CT-graph and Minigrid episodes end on
    /// their own (Minigrid within 4·S² steps) and ProcGen's within its time limit, so the
    /// default only guards against a broken environment; smoke runs lower it.
    pub max_episode_steps: usize,
    /// What an eval episode is worth: its return (CT, MG, ProcGen) or, for Continual World,
    /// `"success"`: 1 if any step succeeded (SPEC §8.1).
    pub metric: EvalMetric,
    /// Task inference at every eval point (off by default; `maskrl evaluator
    /// --task-inference` turns it on for that evaluator).
    pub task_inference: TaskInferenceConfig,
}

/// Task inference without an oracle at every eval point: each task seen so far is also
/// evaluated with its identity hidden among the seen ones (the training is unchanged).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TaskInferenceConfig {
    /// Whether the evaluator runs it (beside, not instead of, the oracle's episodes).
    pub enabled: bool,
    /// What a mask is scored by: `"entropy"` (its policy's; the most confident wins, as
    /// SupSup) or `"value"` (its value estimate; the most hopeful wins).
    pub score: InferenceScore,
    /// Steps at the start of each episode over which every candidate mask is scored.
    pub scoring_steps: usize,
    /// Score each candidate on the observation with its own task label (false: with none).
    pub score_with_own_label: bool,
    /// Across one task's episodes of a point, drop a candidate whose episode was worth less
    /// than this (absent: never).
    pub eliminate_below: Option<f64>,
}

impl Default for TaskInferenceConfig {
    fn default() -> Self {
        TaskInferenceConfig {
            enabled: false,
            score: InferenceScore::Entropy,
            scoring_steps: 3,
            score_with_own_label: true,
            eliminate_below: None,
        }
    }
}

/// What task inference scores a candidate mask by.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum InferenceScore {
    #[default]
    Entropy,
    Value,
}

/// The value of one evaluation episode (SPEC §8.1).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EvalMetric {
    #[default]
    Return,
    Success,
}

mod defaults {
    pub fn seed() -> u64 {
        86
    }
    pub fn mask_templates() -> usize {
        3
    }
    pub fn one() -> f64 {
        1.0
    }
    pub fn cycles() -> u32 {
        1
    }
    pub fn steps_per_task() -> u64 {
        102_400
    }
    pub fn out_dir() -> String {
        "runs".into()
    }
}

impl Default for PpoConfig {
    fn default() -> Self {
        PpoConfig {
            lr: 1.5e-4,
            optimizer: OptimizerKind::Rmsprop,
            rmsprop_alpha: 0.99,
            eps: 1e-8,
            gamma: 0.99,
            gae_tau: 0.99,
            grad_clip: 5.0,
            entropy_weight: 0.1,
            ratio_clip: 0.1,
            rollout_len: 128,
            n_workers: 4,
            epochs: 8,
            n_minibatches: 64,
            batcher_resets_each_epoch: false,
            checkpoint_interval_iterations: 50,
        }
    }
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            interval_iterations: 10,
            episodes: 10,
            max_episode_steps: 10_000,
            metric: EvalMetric::Return,
            task_inference: TaskInferenceConfig::default(),
        }
    }
}

/// Sets `KEY=VALUE` (`KEY` a dotted path of tables) in `table`.
fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<(), String> {
    let bad = |why: &str| format!("--set {assignment}: {why}");
    let (key, raw) = assignment
        .split_once('=')
        .ok_or_else(|| bad("expected KEY=VALUE, e.g. ppo.lr=3e-4"))?;
    let path: Vec<&str> = key.trim().split('.').map(str::trim).collect();
    if path.iter().any(|p| p.is_empty()) {
        return Err(bad("the key has an empty part"));
    }
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("parsed a `v` key"),
        Err(_) => toml::Value::String(raw.to_owned()),
    };
    let (last, parents) = path.split_last().expect("split gives one part");
    let mut at = table;
    for (i, part) in parents.iter().enumerate() {
        let entry = at
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        at = entry
            .as_table_mut()
            .ok_or_else(|| bad(&format!("`{}` is not a table", path[..=i].join("."))))?;
    }
    at.insert(last.to_string(), value);
    Ok(())
}

/// A config field with a value it may not take.
#[derive(Debug, thiserror::Error)]
#[error("invalid config field `{field}` = {value}: {reason}")]
pub struct ConfigError {
    pub field: &'static str,
    pub value: String,
    pub reason: &'static str,
}

impl RunConfig {
    /// The mask kind the paper's runs of this curriculum use: continuous on CW10 (RI_C, LC,
    /// BLC; `GaussianActorCriticNet_SS`), binary elsewhere.
    /// The mask bank's combination of a new LC/BLC task (`mask_combine`, `mask_templates`).
    pub fn combine(&self) -> nn::maskbank::Combine {
        use nn::maskbank::Combine;
        match self.mask_combine {
            MaskCombine::AllMasks => Combine::AllMasks,
            MaskCombine::RunningAverage => Combine::RunningAverage,
            MaskCombine::Templates => Combine::Templates {
                max: self.mask_templates,
            },
        }
    }

    pub fn paper_mask_kind(&self) -> MaskKindConfig {
        if self.curriculum == "cw10" {
            MaskKindConfig::Continuous
        } else {
            MaskKindConfig::Binary
        }
    }

    /// Parses TOML text and validates it.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        Self::from_toml_with(text, &[])
    }

    /// Parses TOML text with `overrides` applied first — `ppo.lr=3e-4`, `eval.episodes=20`,
    /// `method="mask-ri"` (a value that is not TOML is taken as a string) — then parses it as
    /// strictly as a file: an unknown key or a value of the wrong type is an error naming it.
    pub fn from_toml_with(text: &str, overrides: &[String]) -> Result<Self, String> {
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| e.to_string())?;
        for o in overrides {
            apply_override(&mut table, o)?;
        }
        let c: RunConfig = table.try_into().map_err(|e: toml::de::Error| {
            if overrides.is_empty() {
                e.to_string()
            } else {
                format!("{e} (with --set {})", overrides.join(" --set "))
            }
        })?;
        c.validate().map_err(|e| e.to_string())?;
        Ok(c)
    }

    /// Checks every field that has a rule.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.ppo;
        let bad = |field, value: &dyn std::fmt::Display, reason| ConfigError {
            field,
            value: value.to_string(),
            reason,
        };
        if self.cycles == 0 {
            return Err(bad("cycles", &self.cycles, "must be at least 1"));
        }
        let ti = &self.eval.task_inference;
        if ti.enabled && ti.scoring_steps == 0 {
            return Err(bad(
                "eval.task_inference.scoring_steps",
                &ti.scoring_steps,
                "must be at least 1: the masks are scored on observations",
            ));
        }
        if let Some(t) = ti.eliminate_below
            && !t.is_finite()
        {
            return Err(bad(
                "eval.task_inference.eliminate_below",
                &t,
                "must be a finite episode value",
            ));
        }
        if self.mask_combine == MaskCombine::Templates && self.mask_templates == 0 {
            return Err(bad(
                "mask_templates",
                &self.mask_templates,
                "must be at least 1 under mask_combine = \"templates\"",
            ));
        }
        if self.steps_per_task == 0 {
            return Err(bad(
                "steps_per_task",
                &self.steps_per_task,
                "must be positive",
            ));
        }
        if !(self.scale > 0.0 && self.scale.is_finite()) {
            return Err(bad("scale", &self.scale, "must be a positive number"));
        }
        if p.lr.is_nan() || p.lr <= 0.0 {
            return Err(bad("ppo.lr", &p.lr, "must be positive"));
        }
        if !(0.0..=1.0).contains(&p.gamma) {
            return Err(bad("ppo.gamma", &p.gamma, "must lie in [0, 1]"));
        }
        if !(0.0..=1.0).contains(&p.gae_tau) {
            return Err(bad("ppo.gae_tau", &p.gae_tau, "must lie in [0, 1]"));
        }
        if p.rollout_len == 0 || p.n_workers == 0 || p.epochs == 0 {
            return Err(bad(
                "ppo.rollout_len / n_workers / epochs",
                &format!("{} / {} / {}", p.rollout_len, p.n_workers, p.epochs),
                "must all be positive",
            ));
        }
        let batch = p.rollout_len * p.n_workers;
        if p.n_minibatches == 0 || p.n_minibatches > batch {
            return Err(bad(
                "ppo.n_minibatches",
                &p.n_minibatches,
                "must be between 1 and rollout_len × n_workers",
            ));
        }
        let im = &self.impala;
        if im.n_actors == 0
            || im.envs_per_actor == 0
            || im.unroll_len == 0
            || im.batch_size == 0
            || !im.batch_size.is_multiple_of(im.envs_per_actor)
        {
            return Err(bad(
                "impala.n_actors / envs_per_actor / unroll_len / batch_size",
                &format!(
                    "{} / {} / {} / {}",
                    im.n_actors, im.envs_per_actor, im.unroll_len, im.batch_size
                ),
                "must be positive, with batch_size a multiple of envs_per_actor",
            ));
        }
        if im.lr.is_nan() || im.lr <= 0.0 || im.eval_interval_steps == 0 {
            return Err(bad(
                "impala.lr / eval_interval_steps",
                &format!("{} / {}", im.lr, im.eval_interval_steps),
                "must be positive",
            ));
        }
        if self.eval.interval_iterations == 0
            || self.eval.episodes == 0
            || self.eval.max_episode_steps == 0
        {
            return Err(bad(
                "eval.interval_iterations / episodes / max_episode_steps",
                &format!(
                    "{} / {} / {}",
                    self.eval.interval_iterations, self.eval.episodes, self.eval.max_episode_steps
                ),
                "must be positive",
            ));
        }
        let ewc = &self.ewc;
        if !((0.0..=1.0).contains(&ewc.alpha) && ewc.lambda >= 0.0 && ewc.lambda.is_finite()) {
            return Err(bad(
                "ewc.alpha / ewc.lambda",
                &format!("{} / {}", ewc.alpha, ewc.lambda),
                "alpha must be in [0, 1] and lambda finite and >= 0",
            ));
        }
        self.validate_online_ewc()?;
        if matches!(self.method, Method::EwcSh | Method::EwcMh) && self.algorithm != Algorithm::Ppo
        {
            return Err(bad(
                "method",
                &"ewc-sh / ewc-mh",
                "EWC is built for the PPO curricula; ProcGen's online EWC is another method",
            ));
        }
        Ok(())
    }

    fn validate_online_ewc(&self) -> Result<(), ConfigError> {
        let bad = |field, value: &dyn std::fmt::Display, reason| ConfigError {
            field,
            value: value.to_string(),
            reason,
        };
        let o = &self.online_ewc;
        if !(o.lambda >= 0.0 && o.lambda.is_finite() && (0.0..=1.0).contains(&o.gamma)) {
            return Err(bad(
                "online_ewc.lambda / online_ewc.gamma",
                &format!("{} / {}", o.lambda, o.gamma),
                "lambda must be finite and >= 0, gamma in [0, 1]",
            ));
        }
        if o.fisher_samples == 0 || o.fisher_row_dim > 3 {
            return Err(bad(
                "online_ewc.fisher_samples / fisher_row_dim",
                &format!("{} / {}", o.fisher_samples, o.fisher_row_dim),
                "needs at least one Fisher sample and a row dimension of 0..=3",
            ));
        }
        if self.method == Method::Clear {
            return self.validate_clear();
        }
        if self.method == Method::Pnc {
            return self.validate_pnc();
        }
        if self.method != Method::OnlineEwc {
            return Ok(());
        }
        if self.algorithm != Algorithm::Impala {
            return Err(bad(
                "method",
                &"online-ewc",
                "online EWC is built for the IMPALA learner (algorithm = \"impala\"); the PPO \
                 curricula have ewc-sh / ewc-mh",
            ));
        }
        self.check_replay_frames("online_ewc.replay_frames", o.replay_frames)
    }

    fn validate_clear(&self) -> Result<(), ConfigError> {
        let bad = |field, value: &dyn std::fmt::Display, reason| ConfigError {
            field,
            value: value.to_string(),
            reason,
        };
        if self.algorithm != Algorithm::Impala {
            return Err(bad(
                "method",
                &"clear",
                "CLEAR is built for the IMPALA learner (algorithm = \"impala\")",
            ));
        }
        let (c, im) = (&self.clear, &self.impala);
        let rings = im.n_actors * im.envs_per_actor;
        let replayed = (im.batch_size as f64 * c.batch_replay_ratio) as usize;
        if c.batch_replay_ratio.is_nan() || replayed == 0 || replayed > rings {
            return Err(bad(
                "clear.batch_replay_ratio",
                &c.batch_replay_ratio,
                "must replay at least one unroll a batch, and no more than the run has env \
                 columns (impala.n_actors × envs_per_actor): each comes from another one",
            ));
        }
        self.check_replay_frames("clear.replay_frames", c.replay_frames)?;
        let costs = [c.policy_cloning_cost, c.value_cloning_cost];
        if costs.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return Err(bad(
                "clear.policy_cloning_cost / value_cloning_cost",
                &format!("{} / {}", costs[0], costs[1]),
                "must be finite and >= 0",
            ));
        }
        Ok(())
    }

    fn validate_pnc(&self) -> Result<(), ConfigError> {
        let bad = |field, value: &dyn std::fmt::Display, reason| ConfigError {
            field,
            value: value.to_string(),
            reason,
        };
        if self.algorithm != Algorithm::Impala || self.curriculum != "procgen" {
            return Err(bad(
                "method",
                &"pnc",
                "Progress & Compress is built for the IMPALA learner on the procgen curriculum",
            ));
        }
        let p = &self.pnc;
        if !(p.lambda >= 0.0 && p.lambda.is_finite() && (0.0..=1.0).contains(&p.gamma)) {
            return Err(bad(
                "pnc.lambda / pnc.gamma",
                &format!("{} / {}", p.lambda, p.gamma),
                "lambda must be finite and >= 0, gamma in [0, 1]",
            ));
        }
        if p.fisher_samples == 0 || !(p.kl_scale.is_finite() && p.kl_scale >= 0.0) {
            return Err(bad(
                "pnc.fisher_samples / pnc.kl_scale",
                &format!("{} / {}", p.fisher_samples, p.kl_scale),
                "needs at least one Fisher sample and a finite kl_scale >= 0",
            ));
        }
        self.check_replay_frames("pnc.replay_frames", p.replay_frames)
    }

    /// An IMPALA method's replay `field` of `frames` holds at least one unroll per env column.
    fn check_replay_frames(&self, field: &'static str, frames: u64) -> Result<(), ConfigError> {
        let im = &self.impala;
        if frames < (im.unroll_len * im.n_actors * im.envs_per_actor) as u64 {
            return Err(ConfigError {
                field,
                value: frames.to_string(),
                reason: "must hold at least one unroll (impala.unroll_len frames) for each of \
                         the run's env columns (impala.n_actors × envs_per_actor)",
            });
        }
        Ok(())
    }

    /// P&C's progress phase in learner steps after scaling: ⌈scale · pnc.progress_steps⌉.
    pub fn pnc_progress_steps(&self) -> u64 {
        (self.scale * self.pnc.progress_steps as f64).ceil() as u64
    }

    /// Iterations per task: ⌈scale · steps_per_task / (T·N)⌉, at least one (200 for CT8).
    pub fn iterations_per_task(&self) -> u64 {
        let per_iteration = (self.ppo.rollout_len * self.ppo.n_workers) as f64;
        ((self.scale * self.steps_per_task as f64 / per_iteration).ceil() as u64).max(1)
    }

    /// Samples per minibatch: N·T / n_minibatches (8 for CT/MG, SPEC §3.3).
    pub fn minibatch_size(&self) -> usize {
        self.ppo.rollout_len * self.ppo.n_workers / self.ppo.n_minibatches
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_table_14_for_ct() {
        let c = RunConfig::from_toml("curriculum = 'ct8'\nmethod = 'mask-lc'").unwrap();
        assert_eq!(c.minibatch_size(), 8);
        assert_eq!(c.ppo.epochs * c.ppo.n_minibatches, 512);
        assert_eq!(c.seed, 86);
        assert_eq!(c.iterations_per_task(), 200);
        assert!(!c.flush_denormals, "IEEE subnormals, as PyTorch");
        let fast =
            RunConfig::from_toml("curriculum = 'ct8'\nmethod = 'mask-lc'\nflush_denormals = true")
                .unwrap();
        assert!(fast.flush_denormals);
    }

    #[test]
    fn bad_fields_are_named() {
        let e = RunConfig::from_toml("curriculum = 'ct8'\nmethod = 'mask-lc'\n[ppo]\ngamma = 1.5")
            .unwrap_err();
        assert!(e.contains("ppo.gamma") && e.contains("1.5"), "{e}");
        let e = RunConfig::from_toml("curriculum = 'ct8'\nmethod = 'mask-xx'").unwrap_err();
        assert!(e.contains("mask-xx"), "{e}");
        let e = RunConfig::from_toml("curriculum = 'ct8'\nmethod = 'ppo'\nbogus = 1").unwrap_err();
        assert!(e.contains("bogus"), "{e}");
    }

    #[test]
    fn overrides_apply_before_strict_parsing() {
        let base = "curriculum = 'ct8'\nmethod = 'mask-lc'\n[ppo]\nlr = 0.00025\n";
        let sets = [
            "ppo.lr=3e-4".to_owned(),
            "eval.episodes = 20".to_owned(),
            "method=mask-ri".to_owned(),
            "train_tasks=[0, 2]".to_owned(),
        ];
        let c = RunConfig::from_toml_with(base, &sets).unwrap();
        assert_eq!(c.ppo.lr, 3e-4);
        assert_eq!(c.eval.episodes, 20);
        assert_eq!(c.method, Method::MaskRi);
        assert_eq!(c.train_tasks, Some(vec![0, 2]));
        // The resolved config round-trips with the overrides in it.
        let again = RunConfig::from_toml(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(again, c);

        let err = |set: &str| RunConfig::from_toml_with(base, &[set.to_owned()]).unwrap_err();
        let e = err("ppo.lrr=1");
        assert!(e.contains("lrr"), "{e}");
        let e = err("ppo.lr=fast");
        assert!(e.contains("lr") && e.contains("fast"), "{e}");
        let e = err("ppo.gamma=1.5");
        assert!(e.contains("ppo.gamma") && e.contains("1.5"), "{e}");
        let e = err("ppo.lr.x=1");
        assert!(e.contains("`ppo.lr` is not a table"), "{e}");
        let e = err("seed.x=1");
        assert!(e.contains("seed") && e.contains("--set seed.x=1"), "{e}");
        assert!(err("ppo.lr").contains("KEY=VALUE"));
        assert!(err("ppo..lr=1").contains("empty part"));
    }
}
