//! Trainer checkpoints: everything a [`crate::trainer::TrainablePolicy`] needs to continue
//! exactly where it stopped (mask bank, plain network parameters, optimiser state).
//!
//! A checkpoint is a directory `dir`. [`save`] writes the new one as `dir.tmp`, marks it
//! complete (`COMPLETE`, written and flushed last), moves the previous one aside to `dir.old`,
//! renames `dir.tmp` to `dir` and only then deletes `dir.old`. At every instant one complete
//! checkpoint exists, and [`latest`] finds the newest: a complete `dir.tmp` (a swap cut short),
//! else `dir`, else `dir.old`. The next [`save`] first finishes a swap that was cut short.
//!
//! | file | content |
//! |---|---|
//! | `bank.safetensors` | the mask bank ([`nn::snapshot`], loadable from PyTorch); mask methods only |
//! | `trainer.safetensors` | `net.{i}` plain parameters, `opt.{id}.square_avg` (RMSprop) or `opt.{id}.exp_avg` / `opt.{id}.exp_avg_sq` (Adam); metadata `format`, `format_version`, `optimiser`, `adam_steps`, `ever_had_grad` |
//! | whatever the caller adds | e.g. the run loop's position (`run_state.json`) |

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};

use ndarray::ArrayD;

use nn::maskbank::{MaskBank, ParamKey};
use nn::optim::AdamState;

/// `format` metadata of `trainer.safetensors`.
pub const FORMAT: &str = "maskrl.trainer";
/// The `format_version` this code writes and reads.
pub const FORMAT_VERSION: u32 = 1;

const BANK_FILE: &str = "bank.safetensors";
const TRAINER_FILE: &str = "trainer.safetensors";
/// Written last into a new checkpoint: its presence means every other file is on disk.
const COMPLETE_FILE: &str = "COMPLETE";

/// The learning state of a trainer.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainerState {
    /// The mask bank (mask methods), else `None`.
    pub bank: Option<MaskBank>,
    /// The plain network's parameters, in [`nn::arch::Network::params`] order (empty in mask
    /// form).
    pub net_params: Vec<ArrayD<f32>>,
    pub optimiser: OptimiserState,
    /// The mask-bank parameters that have had a gradient (PyTorch 1.12 zero-grad semantics).
    pub ever_had_grad: Vec<ParamKey>,
    /// The observation and reward statistics of a normalised run (CW10), in the metadata.
    pub normaliser: Option<nn::Normaliser>,
}

/// Per-parameter optimiser state, indexed by parameter id.
#[derive(Debug, Clone, PartialEq)]
pub enum OptimiserState {
    Rmsprop(Vec<Option<ArrayD<f32>>>),
    Adam(Vec<Option<AdamState>>),
}

/// A checkpoint that could not be written or read.
#[derive(Debug, thiserror::Error)]
#[error("checkpoint {}: {reason}", path.display())]
pub struct CheckpointError {
    /// The file or directory concerned.
    pub path: PathBuf,
    pub reason: String,
}

fn error(path: &Path, reason: impl std::fmt::Display) -> CheckpointError {
    CheckpointError {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// A caller's checkpoint file written in pieces from where its contents live, not copied
/// into one buffer first (a method's replay is gigabytes).
pub trait Streamed {
    fn write_to(&self, out: &mut dyn std::io::Write) -> std::io::Result<()>;
}

/// A checkpoint's streamed files: name → writer.
pub type StreamedFiles<'a> = [(String, &'a dyn Streamed)];

/// Writes `state` (and the caller's files: `extra`, name → bytes, and `streamed`, name →
/// writer) as the checkpoint directory `dir`, replacing the one there without a moment in
/// which no complete checkpoint exists (see the module documentation).
pub fn save(
    dir: &Path,
    state: &TrainerState,
    extra: &BTreeMap<String, Vec<u8>>,
    streamed: &StreamedFiles<'_>,
) -> Result<(), CheckpointError> {
    save_until(dir, state, extra, streamed, None)
}

/// The steps of [`save`], in order; a test stops after any of them to play a crash there.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum SaveStep {
    /// `dir.tmp` holds the files, not yet the marker.
    Written,
    /// `dir.tmp` is complete.
    Marked,
    /// The previous checkpoint is `dir.old`.
    MovedAside,
    /// The new checkpoint is `dir` (then `dir.old` is deleted).
    Renamed,
}

fn staging(dir: &Path) -> PathBuf {
    dir.with_extension("tmp")
}

fn previous(dir: &Path) -> PathBuf {
    dir.with_extension("old")
}

fn is_complete(dir: &Path) -> bool {
    dir.join(COMPLETE_FILE).is_file()
}

/// The directory that holds the newest complete checkpoint at `dir`, if any: `dir.tmp` when a
/// swap was cut short after it was complete, else `dir`, else `dir.old`. A `dir` written
/// before checkpoints carried the marker counts as complete: it was renamed into place whole.
pub fn latest(dir: &Path) -> Option<PathBuf> {
    let (tmp, old) = (staging(dir), previous(dir));
    if is_complete(&tmp) {
        Some(tmp)
    } else if is_complete(dir) || dir.join(TRAINER_FILE).is_file() {
        Some(dir.to_path_buf())
    } else if is_complete(&old) {
        Some(old)
    } else {
        None
    }
}

fn save_until(
    dir: &Path,
    state: &TrainerState,
    extra: &BTreeMap<String, Vec<u8>>,
    streamed: &StreamedFiles<'_>,
    stop_after: Option<SaveStep>,
) -> Result<(), CheckpointError> {
    settle(dir)?;
    let (tmp, old) = (staging(dir), previous(dir));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| error(&tmp, e))?;
    }
    std::fs::create_dir_all(&tmp).map_err(|e| error(&tmp, e))?;
    // The caller's files are written from where they are, not copied first.
    for (name, bytes) in extra {
        write_synced(&tmp.join(name), bytes)?;
    }
    for (name, body) in streamed {
        write_streamed(&tmp.join(name), *body)?;
    }
    if let Some(bank) = &state.bank {
        let bytes = nn::snapshot::to_bytes(bank, &BTreeMap::new(), &BTreeMap::new())
            .map_err(|e| error(&tmp.join(BANK_FILE), e))?;
        write_synced(&tmp.join(BANK_FILE), &bytes)?;
    }
    write_synced(&tmp.join(TRAINER_FILE), &trainer_bytes(state, &tmp)?)?;
    sync_dir(&tmp)?;
    let stop = |step: SaveStep| stop_after == Some(step);
    if stop(SaveStep::Written) {
        return Ok(());
    }
    write_synced(&tmp.join(COMPLETE_FILE), b"")?;
    sync_dir(&tmp)?;
    if stop(SaveStep::Marked) {
        return Ok(());
    }
    swap_in(dir, &tmp, &old, stop)
}

/// `tmp` (complete) becomes `dir`: the previous `dir` moves to `old` first and is deleted last.
fn swap_in(
    dir: &Path,
    tmp: &Path,
    old: &Path,
    stop: impl Fn(SaveStep) -> bool,
) -> Result<(), CheckpointError> {
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty());
    if dir.exists() {
        if old.exists() {
            std::fs::remove_dir_all(old).map_err(|e| error(old, e))?;
        }
        std::fs::rename(dir, old).map_err(|e| error(dir, e))?;
        if let Some(parent) = parent {
            sync_dir(parent)?;
        }
    }
    if stop(SaveStep::MovedAside) {
        return Ok(());
    }
    std::fs::rename(tmp, dir).map_err(|e| error(dir, e))?;
    if let Some(parent) = parent {
        sync_dir(parent)?;
    }
    if stop(SaveStep::Renamed) {
        return Ok(());
    }
    if old.exists() {
        std::fs::remove_dir_all(old).map_err(|e| error(old, e))?;
    }
    Ok(())
}

/// Finishes a swap that a crash cut short, so that `dir` is the newest complete checkpoint.
fn settle(dir: &Path) -> Result<(), CheckpointError> {
    let (tmp, old) = (staging(dir), previous(dir));
    if is_complete(&tmp) {
        return swap_in(dir, &tmp, &old, |_| false);
    }
    if !dir.exists() && is_complete(&old) {
        std::fs::rename(&old, dir).map_err(|e| error(&old, e))?;
    }
    Ok(())
}

/// Every file of checkpoint `dir` that its caller added to [`save`], by name, but those
/// named in `except` (the streamed ones it reads in pieces itself).
pub fn caller_files(
    dir: &Path,
    except: &[&str],
) -> Result<BTreeMap<String, Vec<u8>>, CheckpointError> {
    let mut files = BTreeMap::new();
    for entry in std::fs::read_dir(dir).map_err(|e| error(dir, e))? {
        let path = entry.map_err(|e| error(dir, e))?.path();
        let Some(name) = path.file_name().and_then(|n| n.to_str()) else {
            continue;
        };
        if [BANK_FILE, TRAINER_FILE, COMPLETE_FILE].contains(&name)
            || except.contains(&name)
            || !path.is_file()
        {
            continue;
        }
        let bytes = std::fs::read(&path).map_err(|e| error(&path, e))?;
        files.insert(name.to_owned(), bytes);
    }
    Ok(files)
}

/// Reads the trainer's state from a checkpoint directory written by [`save`] (the one
/// [`latest`] names); [`caller_files`] returns the rest.
pub fn load(dir: &Path) -> Result<TrainerState, CheckpointError> {
    let bank_path = dir.join(BANK_FILE);
    let bank = if bank_path.is_file() {
        Some(
            nn::snapshot::load(&bank_path)
                .map_err(|e| error(&bank_path, e))?
                .bank,
        )
    } else {
        None
    };
    let trainer_path = dir.join(TRAINER_FILE);
    let bytes = std::fs::read(&trainer_path).map_err(|e| error(&trainer_path, e))?;
    parse_trainer(&bytes, &trainer_path, bank)
}

fn trainer_bytes(state: &TrainerState, dir: &Path) -> Result<Vec<u8>, CheckpointError> {
    let mut tensors = BTreeMap::new();
    for (i, p) in state.net_params.iter().enumerate() {
        tensors.insert(format!("net.{i:04}"), p.clone());
    }
    let mut meta = BTreeMap::from([
        ("format".to_owned(), FORMAT.to_owned()),
        ("format_version".to_owned(), FORMAT_VERSION.to_string()),
    ]);
    match &state.optimiser {
        OptimiserState::Rmsprop(avgs) => {
            meta.insert("optimiser".into(), "rmsprop".into());
            for (id, v) in avgs.iter().enumerate() {
                if let Some(v) = v {
                    tensors.insert(format!("opt.{id}.square_avg"), v.clone());
                }
            }
        }
        OptimiserState::Adam(states) => {
            meta.insert("optimiser".into(), "adam".into());
            let mut steps = BTreeMap::new();
            for (id, s) in states.iter().enumerate() {
                if let Some(s) = s {
                    tensors.insert(format!("opt.{id}.exp_avg"), s.exp_avg.clone());
                    tensors.insert(format!("opt.{id}.exp_avg_sq"), s.exp_avg_sq.clone());
                    steps.insert(id, s.step);
                }
            }
            meta.insert("adam_steps".into(), json(&steps));
        }
    }
    let keys: Vec<(usize, Option<usize>)> = state.ever_had_grad.iter().map(key_pair).collect();
    meta.insert("ever_had_grad".into(), json(&keys));
    if let Some(n) = &state.normaliser {
        meta.insert(
            "normaliser".into(),
            String::from_utf8(n.to_json()).expect("JSON is UTF-8"),
        );
    }
    nn::snapshot::tensors_to_bytes(&tensors, &meta).map_err(|e| error(&dir.join(TRAINER_FILE), e))
}

fn parse_trainer(
    bytes: &[u8],
    path: &Path,
    bank: Option<MaskBank>,
) -> Result<TrainerState, CheckpointError> {
    let (mut tensors, meta) =
        nn::snapshot::tensors_from_bytes(bytes, path).map_err(|e| error(path, e))?;
    let get = |key: &str| {
        meta.get(key)
            .ok_or_else(|| error(path, format!("metadata entry `{key}` is missing")))
    };
    if get("format")? != FORMAT {
        return Err(error(
            path,
            format!("format {:?} is not {FORMAT:?}", get("format")?),
        ));
    }
    if get("format_version")? != &FORMAT_VERSION.to_string() {
        return Err(error(
            path,
            format!(
                "format_version {} is not {FORMAT_VERSION}, the one this build reads",
                get("format_version")?
            ),
        ));
    }
    let mut net_params = Vec::new();
    while let Some(p) = tensors.remove(&format!("net.{:04}", net_params.len())) {
        net_params.push(p);
    }
    let names: Vec<String> = tensors.keys().cloned().collect();
    let mut take = |name: String| {
        tensors
            .remove(&name)
            .ok_or_else(|| error(path, format!("tensor `{name}` is missing")))
    };
    let optimiser = match get("optimiser")?.as_str() {
        "rmsprop" => {
            let ids = ids_with_suffix(&names, ".square_avg");
            let mut avgs = vec![None; ids.last().map_or(0, |&i| i + 1)];
            for id in ids {
                avgs[id] = Some(take(format!("opt.{id}.square_avg"))?);
            }
            OptimiserState::Rmsprop(avgs)
        }
        "adam" => {
            let steps: BTreeMap<usize, u64> = parse_json(get("adam_steps")?, "adam_steps", path)?;
            let mut states = vec![None; steps.keys().last().map_or(0, |&i| i + 1)];
            for (&id, &step) in &steps {
                states[id] = Some(AdamState {
                    step,
                    exp_avg: take(format!("opt.{id}.exp_avg"))?,
                    exp_avg_sq: take(format!("opt.{id}.exp_avg_sq"))?,
                });
            }
            OptimiserState::Adam(states)
        }
        other => {
            return Err(error(
                path,
                format!("optimiser {other:?} is not rmsprop or adam"),
            ));
        }
    };
    if let Some(name) = tensors.keys().next() {
        return Err(error(
            path,
            format!("tensor `{name}` is not part of the format"),
        ));
    }
    let pairs: Vec<(usize, Option<usize>)> =
        parse_json(get("ever_had_grad")?, "ever_had_grad", path)?;
    let ever_had_grad = pairs
        .into_iter()
        .map(|(layer, slot)| match slot {
            Some(slot) => ParamKey::Scores { layer, slot },
            None => ParamKey::Beta { layer },
        })
        .collect();
    let normaliser = meta
        .get("normaliser")
        .map(|j| nn::Normaliser::from_json(j.as_bytes()))
        .transpose()
        .map_err(|e| error(path, format!("metadata entry `normaliser`: {e}")))?;
    Ok(TrainerState {
        bank,
        net_params,
        optimiser,
        ever_had_grad,
        normaliser,
    })
}

/// Ids `id` of tensor names `opt.{id}{suffix}`, ascending.
fn ids_with_suffix(names: &[String], suffix: &str) -> Vec<usize> {
    let mut ids: Vec<usize> = names
        .iter()
        .filter_map(|n| n.strip_prefix("opt.")?.strip_suffix(suffix)?.parse().ok())
        .collect();
    ids.sort_unstable();
    ids
}

fn key_pair(key: &ParamKey) -> (usize, Option<usize>) {
    match *key {
        ParamKey::Scores { layer, slot } => (layer, Some(slot)),
        ParamKey::Beta { layer } => (layer, None),
    }
}

fn json<T: serde::Serialize>(value: &T) -> String {
    serde_json::to_string(value).expect("plain data serialises")
}

fn parse_json<T: serde::de::DeserializeOwned>(
    text: &str,
    key: &str,
    path: &Path,
) -> Result<T, CheckpointError> {
    serde_json::from_str(text)
        .map_err(|e| error(path, format!("metadata entry `{key}` = {text:?}: {e}")))
}

fn write_synced(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    use std::io::Write;
    let mut f = File::create(path).map_err(|e| error(path, e))?;
    f.write_all(bytes).map_err(|e| error(path, e))?;
    f.sync_all().map_err(|e| error(path, e))
}

fn write_streamed(path: &Path, body: &dyn Streamed) -> Result<(), CheckpointError> {
    let file = File::create(path).map_err(|e| error(path, e))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    body.write_to(&mut out).map_err(|e| error(path, e))?;
    let file = out.into_inner().map_err(|e| error(path, e.error()))?;
    file.sync_all().map_err(|e| error(path, e))
}

fn sync_dir(dir: &Path) -> Result<(), CheckpointError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(|e| error(dir, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(v: f32) -> TrainerState {
        TrainerState {
            bank: None,
            net_params: vec![ArrayD::from_elem(ndarray::IxDyn(&[3]), v)],
            optimiser: OptimiserState::Rmsprop(Vec::new()),
            ever_had_grad: Vec::new(),
            normaliser: None,
        }
    }

    fn extra(tag: &str) -> BTreeMap<String, Vec<u8>> {
        BTreeMap::from([("run_state.json".to_string(), tag.as_bytes().to_vec())])
    }

    fn read(dir: &Path) -> (TrainerState, String) {
        let at = latest(dir).expect("a complete checkpoint exists");
        let (s, files) = (load(&at).unwrap(), caller_files(&at, &[]).unwrap());
        (
            s,
            String::from_utf8(files["run_state.json"].clone()).unwrap(),
        )
    }

    /// A crash after any step of a save leaves a complete checkpoint, the old one until the
    /// new one is complete and the new one from then on; the next save finishes the swap.
    #[test]
    fn a_crash_at_any_step_of_a_save_leaves_a_complete_checkpoint() {
        let steps = [
            SaveStep::Written,
            SaveStep::Marked,
            SaveStep::MovedAside,
            SaveStep::Renamed,
        ];
        for step in steps {
            let root =
                std::env::temp_dir().join(format!("maskrl-ckpt-{}-{step:?}", std::process::id()));
            let _ = std::fs::remove_dir_all(&root);
            std::fs::create_dir_all(&root).unwrap();
            let dir = root.join("checkpoint");
            save(&dir, &state(1.0), &extra("a"), &[]).unwrap();
            save_until(&dir, &state(2.0), &extra("b"), &[], Some(step)).unwrap();
            let (s, tag) = read(&dir);
            let want = if step >= SaveStep::Marked {
                ("b", 2.0)
            } else {
                ("a", 1.0)
            };
            assert_eq!(tag, want.0, "crash after {step:?}");
            assert_eq!(s, state(want.1), "crash after {step:?}");
            save(&dir, &state(3.0), &extra("c"), &[]).unwrap();
            assert_eq!(latest(&dir).as_deref(), Some(dir.as_path()), "{step:?}");
            assert_eq!(read(&dir), (state(3.0), "c".to_string()), "{step:?}");
            assert!(
                !staging(&dir).exists() && !previous(&dir).exists(),
                "{step:?}"
            );
            std::fs::remove_dir_all(&root).unwrap();
        }
    }

    #[test]
    fn no_checkpoint_and_a_half_written_first_one_are_none() {
        let root = std::env::temp_dir().join(format!("maskrl-ckpt-none-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let dir = root.join("checkpoint");
        assert_eq!(latest(&dir), None);
        save_until(&dir, &state(1.0), &extra("a"), &[], Some(SaveStep::Written)).unwrap();
        assert_eq!(
            latest(&dir),
            None,
            "a checkpoint without its marker is not complete"
        );
        std::fs::remove_dir_all(&root).unwrap();
    }
}
