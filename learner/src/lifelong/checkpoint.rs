//! A run's checkpoint: the trainer's state ([`crate::checkpoint`]), the method's files, the
//! loop's [`Position`], and — within a PPO task — the shuffling stream and every actor
//! shard's tape, so that a resume continues exactly as the uninterrupted run does.
//!
//! | file | content |
//! |---|---|
//! | `run_state.json` | the [`Position`] |
//! | `ppo_task.json` | within a PPO task: format version, position, shards, the shuffling stream |
//! | `tape_shard{s}.bin` | within a PPO task: shard s's [`TaskTape`] |
//! | `method.{name}` | the method's [`Method::state`] files |
//!
//! A checkpoint of format 1 (one tape of every worker in `ppo_actions.bin`, written by
//! `maskrl run` before the tape moved to the actors) is read as one shard's tape.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use ndarray::ArrayD;
use nn::Policy;
use nn::wire::PolicyWeights;
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use transport::tape::TaskTape;

use super::{Position, RunError, RunPlan, Start};
use crate::checkpoint::{self as trainer_checkpoint};
use crate::config::{Algorithm, RunConfig};
use crate::method::Method;
use crate::replay::Rings;
use crate::trainer::TrainablePolicy;

/// The checkpoint directory inside a run folder.
pub const CHECKPOINT_DIR: &str = "checkpoint";
const RUN_STATE_FILE: &str = "run_state.json";
const PPO_TASK_FILE: &str = "ppo_task.json";
const FORMAT_1_TAPE_FILE: &str = "ppo_actions.bin";
const METHOD_PREFIX: &str = "method.";
const FORMAT_VERSION: u32 = 2;

/// What a PPO checkpoint within a task holds beyond the learner's state.
#[derive(Clone, Debug)]
pub struct WithinTask {
    /// The minibatch shuffling stream.
    pub shuffle_rng: Pcg64,
    /// Every actor shard's tape of the visit, in shard order.
    pub tapes: Vec<TaskTape>,
}

#[derive(Debug, Serialize, Deserialize)]
struct Header {
    format_version: u32,
    /// Index into the run's task list of the task the tapes belong to.
    position: usize,
    #[serde(default)]
    shards: usize,
    shuffle_rng: Pcg64,
    // Format 1 only: one tape of every worker.
    #[serde(default)]
    n_workers: usize,
    #[serde(default)]
    actions: usize,
    #[serde(default)]
    tape_checksum: u64,
    #[serde(default)]
    obs_fingerprint: u64,
}

/// The newest complete checkpoint of the run folder `run_dir`, if any.
pub fn latest(run_dir: &Path) -> Option<PathBuf> {
    trainer_checkpoint::latest(&run_dir.join(CHECKPOINT_DIR))
}

/// Writes the checkpoint of the run folder `run_dir`.
pub fn save(
    run_dir: &Path,
    trainer: &dyn TrainablePolicy,
    method: &dyn Method,
    at: &Position,
    within: Option<&WithinTask>,
) -> Result<(), RunError> {
    let mut files: BTreeMap<String, Vec<u8>> = method
        .state()
        .into_iter()
        .map(|(name, bytes)| (format!("{METHOD_PREFIX}{name}"), bytes))
        .collect();
    files.insert(RUN_STATE_FILE.into(), to_json(at));
    if let Some(w) = within {
        let header = Header {
            format_version: FORMAT_VERSION,
            position: at.next_task,
            shards: w.tapes.len(),
            shuffle_rng: w.shuffle_rng.clone(),
            n_workers: 0,
            actions: 0,
            tape_checksum: 0,
            obs_fingerprint: 0,
        };
        files.insert(PPO_TASK_FILE.into(), to_json(&header));
        for tape in &w.tapes {
            files.insert(tape_file(tape.shard), tape.to_bytes());
        }
    }
    let replay: Vec<(String, &dyn trainer_checkpoint::Streamed)> =
        match (replay_file(method), method.replay()) {
            (Some(name), Some(rings)) => vec![(name, rings as _)],
            _ => Vec::new(),
        };
    trainer_checkpoint::save(
        &run_dir.join(CHECKPOINT_DIR),
        &trainer.state(),
        &files,
        &replay,
    )?;
    Ok(())
}

/// The policy the evaluator evaluates `tasks` with (Progress & Compress: its knowledge base)
/// as of the newest checkpoint of `plan`'s run, and where that checkpoint stands: a trainer
/// and method of the plan, restored. For watching or analysing a run; the run is untouched.
pub fn evaluated_policy(
    plan: &RunPlan,
    tasks: &[usize],
) -> Result<(Arc<dyn Policy>, Start), RunError> {
    let (trainer, start) = restored_trainer(plan)?;
    let policy = match trainer.eval_snapshot(plan.n_tasks, tasks)? {
        Some(p) => p,
        None => trainer.snapshot(plan.n_tasks, tasks)?,
    };
    Ok((policy, start))
}

/// A trainer of `plan` restored from its run's newest checkpoint (an error without one).
fn restored_trainer(plan: &RunPlan) -> Result<(Box<dyn TrainablePolicy + Send>, Start), RunError> {
    if latest(&plan.dir).is_none() {
        return Err(RunError::Invalid(format!(
            "{}: no checkpoint yet",
            plan.dir.display()
        )));
    }
    let mut trainer = plan.build_trainer()?;
    let mut method = super::method_for(&plan.cfg);
    let start = restore(&plan.dir, &plan.cfg, trainer.as_mut(), method.as_mut())?;
    Ok((trainer, start))
}

/// One task's tensors as the evaluated policy applies them, named by the network.
#[derive(Clone, Debug, PartialEq)]
pub struct TaskWeights {
    pub task: usize,
    pub tensors: Vec<(String, ArrayD<f32>)>,
}

/// The evaluated policy's weights of some tasks, for analysis outside maskrl (`maskrl export`).
#[derive(Clone, Debug)]
pub struct EvaluatedWeights {
    /// `true`: the masked layers' effective weights `W ⊙ M` (no biases); `false`: a plain
    /// network's parameters (the same for every task; multi-head nets name each task's heads).
    pub masked: bool,
    pub tasks: Vec<TaskWeights>,
    /// The observation statistics inputs are standardised with (CW10), if the run keeps them.
    pub normaliser: Option<nn::normalise::Normaliser>,
    pub start: Start,
}

/// The `format` metadata value of [`EvaluatedWeights::to_safetensors`].
pub const STATE_DICTS_FORMAT: &str = "maskrl.state_dicts";

impl EvaluatedWeights {
    /// The network's tensor names, in order (those of every task).
    pub fn names(&self) -> Vec<&str> {
        self.tasks
            .first()
            .map(|t| t.tensors.iter().map(|(n, _)| n.as_str()).collect())
            .unwrap_or_default()
    }

    /// One safetensors file of every task's tensors, `task{k}.{name}` (F32), for PyTorch or
    /// numpy (`maskrl_envs.load_state_dicts`). `__metadata__`: `format` =
    /// [`STATE_DICTS_FORMAT`], `format_version` = `1`, `run_id`, `method`, `curriculum`, `form`
    /// (`effective` / `plain`), `tasks` and `names` (JSON lists), the checkpoint's
    /// `global_step`, and `normaliser` (its JSON) where inputs are standardised.
    pub fn to_safetensors(&self, plan: &RunPlan) -> Result<Vec<u8>, RunError> {
        let tensors: BTreeMap<String, ArrayD<f32>> = self
            .tasks
            .iter()
            .flat_map(|t| {
                t.tensors
                    .iter()
                    .map(move |(name, value)| (format!("task{}.{name}", t.task), value.clone()))
            })
            .collect();
        let tasks: Vec<usize> = self.tasks.iter().map(|t| t.task).collect();
        let method = serde_json::to_value(plan.cfg.method).expect("a method always serialises");
        let mut metadata = BTreeMap::from([
            ("format".to_owned(), STATE_DICTS_FORMAT.to_owned()),
            ("format_version".to_owned(), "1".to_owned()),
            ("run_id".to_owned(), plan.run_id.clone()),
            (
                "method".to_owned(),
                method.as_str().unwrap_or_default().to_owned(),
            ),
            ("curriculum".to_owned(), plan.cfg.curriculum.clone()),
            (
                "form".to_owned(),
                if self.masked { "effective" } else { "plain" }.to_owned(),
            ),
            ("tasks".to_owned(), compact_json(&tasks)),
            ("names".to_owned(), compact_json(&self.names())),
            (
                "global_step".to_owned(),
                self.start.position.global_step.to_string(),
            ),
        ]);
        if let Some(n) = &self.normaliser {
            metadata.insert(
                "normaliser".to_owned(),
                String::from_utf8(n.to_json()).expect("JSON is UTF-8"),
            );
        }
        nn::snapshot::tensors_to_bytes(&tensors, &metadata)
            .map_err(|e| RunError::Invalid(format!("the state dicts: {e}")))
    }
}

/// The weights [`evaluated_policy`] evaluates `tasks` with, as of the newest checkpoint of
/// `plan`'s run, per task and by name. Binary masks are unpacked to `±c · m`.
pub fn evaluated_weights(plan: &RunPlan, tasks: &[usize]) -> Result<EvaluatedWeights, RunError> {
    let (trainer, start) = restored_trainer(plan)?;
    let weights = match trainer.publish_eval(tasks)? {
        Some(w) => w,
        None => trainer.publish(tasks)?,
    };
    let names = trainer.evaluated_weight_names();
    let (weights, normaliser) = weights.split_normaliser();
    let (masked, per_task): (bool, Vec<Vec<ArrayD<f32>>>) = match weights {
        PolicyWeights::Bits { slots, bits, .. } => (
            true,
            slots
                .iter()
                .map(|&slot| bits.effective_weights(slot))
                .collect::<Result<_, _>>()
                .map_err(|e| RunError::Invalid(format!("unpacking the masks: {e}")))?,
        ),
        PolicyWeights::Effective { weights, .. } => (true, weights),
        PolicyWeights::Plain { params } => (false, vec![params; tasks.len()]),
        PolicyWeights::Normalised { .. } => {
            return Err(RunError::Invalid(
                "the published weights hold a normaliser inside a normaliser".into(),
            ));
        }
    };
    let tasks = tasks
        .iter()
        .zip(per_task)
        .map(|(&task, tensors)| {
            if tensors.len() != names.len() {
                return Err(RunError::Invalid(format!(
                    "task {task}: {} tensors for the network's {} names",
                    tensors.len(),
                    names.len()
                )));
            }
            Ok(TaskWeights {
                task,
                tensors: names.iter().cloned().zip(tensors).collect(),
            })
        })
        .collect::<Result<_, _>>()?;
    Ok(EvaluatedWeights {
        masked,
        tasks,
        normaliser,
        start,
    })
}

/// Loads the newest checkpoint of `run_dir` into `trainer` and `method`. Without one (killed
/// during the first task), the run starts over. Everything is read and checked before the
/// trainer changes.
pub fn restore(
    run_dir: &Path,
    cfg: &RunConfig,
    trainer: &mut dyn TrainablePolicy,
    method: &mut dyn Method,
) -> Result<Start, RunError> {
    let Some(ckpt) = latest(run_dir) else {
        tracing::warn!(dir = %run_dir.display(), "no checkpoint yet; the run starts over");
        return Ok(Start::default());
    };
    let state = trainer_checkpoint::load(&ckpt)?;
    let replay_name = replay_file(method);
    let streamed: Vec<&str> = replay_name.as_deref().into_iter().collect();
    let files = trainer_checkpoint::caller_files(&ckpt, &streamed)?;
    let corrupt = |name: &str, e: &dyn std::fmt::Display| {
        RunError::Invalid(format!(
            "checkpoint {}: {name} is corrupt: {e}",
            ckpt.display()
        ))
    };
    let run_state = files
        .get(RUN_STATE_FILE)
        .ok_or_else(|| corrupt(RUN_STATE_FILE, &"missing"))?;
    let position: Position =
        serde_json::from_slice(run_state).map_err(|e| corrupt(RUN_STATE_FILE, &e))?;
    let within_task = (cfg.algorithm == Algorithm::Ppo && position.task_frames > 0)
        .then(|| read_within_task(&ckpt, &files, position.next_task))
        .transpose()?;
    // Moved, not copied.
    let method_files: BTreeMap<String, Vec<u8>> = files
        .into_iter()
        .filter_map(|(name, bytes)| Some((name.strip_prefix(METHOD_PREFIX)?.to_owned(), bytes)))
        .collect();
    let replay = replay_name
        .map(|name| read_replay(&ckpt.join(&name)).map_err(|e| corrupt(&name, &e)))
        .transpose()?
        .flatten();
    trainer.restore(state)?;
    method.restore(&method_files)?;
    method.restore_replay(replay);
    Ok(Start {
        position,
        within_task,
    })
}

/// The checkpoint file of `method`'s replay, if it keeps one.
fn replay_file(method: &dyn Method) -> Option<String> {
    Some(format!("{METHOD_PREFIX}{}", method.replay_file()?))
}

/// A method's replay file, read in pieces (`None`: the checkpoint has none).
fn read_replay(path: &Path) -> Result<Option<Rings>, String> {
    let file = match std::fs::File::open(path) {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.to_string()),
    };
    let len = file.metadata().map_err(|e| e.to_string())?.len();
    Rings::read_from(std::io::BufReader::with_capacity(1 << 20, file), len).map(Some)
}

fn read_within_task(
    ckpt: &Path,
    files: &BTreeMap<String, Vec<u8>>,
    position: usize,
) -> Result<WithinTask, RunError> {
    let bad = |what: String| RunError::Invalid(format!("checkpoint {}: {what}", ckpt.display()));
    let file = |name: &str| {
        files
            .get(name)
            .cloned()
            .ok_or_else(|| bad(format!("within a task, but {name} is missing")))
    };
    let header: Header = serde_json::from_slice(&file(PPO_TASK_FILE)?)
        .map_err(|e| bad(format!("{PPO_TASK_FILE} is corrupt: {e}")))?;
    if header.position != position {
        return Err(bad(format!(
            "{PPO_TASK_FILE}: position {} (the run state says {position})",
            header.position
        )));
    }
    let tapes = match header.format_version {
        1 => {
            let actions = file(FORMAT_1_TAPE_FILE)?;
            if actions.len() != header.actions {
                return Err(bad(format!(
                    "{FORMAT_1_TAPE_FILE} is corrupt: {} bytes, {} recorded",
                    actions.len(),
                    header.actions
                )));
            }
            let tape = TaskTape::from_parts(
                position as u32,
                0,
                header.n_workers as u32,
                actions,
                header.obs_fingerprint,
                header.tape_checksum,
            )
            .map_err(|e| bad(format!("{FORMAT_1_TAPE_FILE}: {e}")))?;
            vec![tape]
        }
        FORMAT_VERSION => (0..header.shards as u32)
            .map(|s| {
                let tape = TaskTape::from_bytes(&file(&tape_file(s))?)
                    .map_err(|e| bad(format!("{}: {e}", tape_file(s))))?;
                if tape.shard != s || tape.position != position as u32 {
                    return Err(bad(format!(
                        "{}: shard {} of position {}",
                        tape_file(s),
                        tape.shard,
                        tape.position
                    )));
                }
                Ok(tape)
            })
            .collect::<Result<_, _>>()?,
        other => {
            return Err(bad(format!(
                "{PPO_TASK_FILE}: format_version {other} (this build reads 1 and {FORMAT_VERSION})"
            )));
        }
    };
    Ok(WithinTask {
        shuffle_rng: header.shuffle_rng,
        tapes,
    })
}

fn tape_file(shard: u32) -> String {
    format!("tape_shard{shard}.bin")
}

fn compact_json<T: Serialize + ?Sized>(value: &T) -> String {
    serde_json::to_string(value).expect("plain data serialises")
}

fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    serde_json::to_vec_pretty(value).expect("plain data serialises")
}
