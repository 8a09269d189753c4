//! What a PPO checkpoint within a task holds beyond the learner's state, so that a resume
//! continues the task exactly as the uninterrupted run does: the acting and shuffling
//! random streams, and the tape of every action taken since the task began.
//!
//! The environments are not serialised. A resume rebuilds them from the task's seed and
//! steps them through the tape again: CT-graph and Minigrid are deterministic given both,
//! and so is any environment kind, without each needing a save format. A fingerprint of
//! the observations the replay ends on checks that it landed where the run was; a
//! checksum of the tape finds a damaged file before anything is changed.

use std::path::Path;

use anyhow::{Context, bail, ensure};
use rand_pcg::Pcg64;
use serde::{Deserialize, Serialize};

use envs::VecEnv;

pub(crate) const HEADER_FILE: &str = "ppo_task.json";
pub(crate) const TAPE_FILE: &str = "ppo_actions.bin";
const FORMAT_VERSION: u32 = 1;

/// The actions of the task being trained, one byte each, `[iteration][t][worker]`.
#[derive(Debug, Default)]
pub(crate) struct TaskTape {
    actions: Vec<u8>,
}

/// A tape as a checkpoint stores it, with the streams and checks that go with it.
#[derive(Debug, Serialize, Deserialize)]
struct Header {
    format_version: u32,
    /// Index into the run's task list of the task the tape belongs to.
    position: usize,
    iterations: u64,
    n_workers: usize,
    actions: usize,
    /// FNV-1a over the tape's bytes.
    tape_checksum: u64,
    /// FNV-1a over the bits of the observations the environments showed at the checkpoint.
    obs_fingerprint: u64,
    act_rng: Pcg64,
    shuffle_rng: Pcg64,
}

/// A tape read back from a checkpoint, not yet replayed.
#[derive(Debug)]
pub(crate) struct SavedTape {
    header: Header,
    tape: TaskTape,
}

/// The task's state again after a replay.
pub(crate) struct Replayed {
    pub(crate) tape: TaskTape,
    pub(crate) act_rng: Pcg64,
    pub(crate) shuffle_rng: Pcg64,
}

impl TaskTape {
    /// Appends one rollout's actions.
    pub(crate) fn record(&mut self, actions: &[usize]) -> anyhow::Result<()> {
        for &a in actions {
            let byte = u8::try_from(a)
                .map_err(|_| anyhow::anyhow!("action {a}: a task tape holds actions below 256"))?;
            self.actions.push(byte);
        }
        Ok(())
    }

    /// The checkpoint files of the tape after `iterations` iterations of task `position`.
    pub(crate) fn files(
        &self,
        position: usize,
        iterations: u64,
        venv: &VecEnv,
        act_rng: &Pcg64,
        shuffle_rng: &Pcg64,
    ) -> Vec<(String, Vec<u8>)> {
        let header = Header {
            format_version: FORMAT_VERSION,
            position,
            iterations,
            n_workers: venv.len(),
            actions: self.actions.len(),
            tape_checksum: fnv1a(self.actions.iter().copied()),
            obs_fingerprint: fingerprint(venv),
            act_rng: act_rng.clone(),
            shuffle_rng: shuffle_rng.clone(),
        };
        vec![
            (
                HEADER_FILE.to_owned(),
                serde_json::to_vec_pretty(&header).expect("plain data serialises"),
            ),
            (TAPE_FILE.to_owned(), self.actions.clone()),
        ]
    }
}

impl SavedTape {
    /// Reads and checks the tape of checkpoint `dir`, written within task `position`.
    pub(crate) fn load(dir: &Path, position: usize) -> anyhow::Result<Self> {
        let read = |name: &str| {
            let path = dir.join(name);
            std::fs::read(&path)
                .with_context(|| format!("checkpoint within a task: reading {}", path.display()))
        };
        let header: Header = serde_json::from_slice(&read(HEADER_FILE)?)
            .with_context(|| format!("checkpoint {}: {HEADER_FILE} is corrupt", dir.display()))?;
        let actions = read(TAPE_FILE)?;
        let bad = |what: String| anyhow::anyhow!("checkpoint {}: {what}", dir.display());
        if header.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "{HEADER_FILE}: format_version {} (this build reads {FORMAT_VERSION})",
                header.format_version
            )));
        }
        if header.position != position {
            return Err(bad(format!(
                "{HEADER_FILE}: position {} (the run state says {position})",
                header.position
            )));
        }
        let checksum_matches = fnv1a(actions.iter().copied()) == header.tape_checksum;
        if actions.len() != header.actions || !checksum_matches {
            return Err(bad(format!(
                "{TAPE_FILE} is corrupt: {} bytes, {} recorded, checksum {}",
                actions.len(),
                header.actions,
                if checksum_matches {
                    "matches"
                } else {
                    "differs"
                }
            )));
        }
        Ok(Self {
            header,
            tape: TaskTape { actions },
        })
    }

    /// The iterations of the task this tape covers.
    pub(crate) fn iterations(&self) -> u64 {
        self.header.iterations
    }

    /// The actions on the tape: one per environment step since the task began.
    pub(crate) fn steps(&self) -> u64 {
        self.tape.actions.len() as u64
    }

    /// Steps `venv` (fresh, seeded as the task's) through the tape.
    pub(crate) fn replay(self, venv: &mut VecEnv) -> anyhow::Result<Replayed> {
        let Self { header, tape } = self;
        let n = venv.len();
        ensure!(
            header.n_workers == n && tape.actions.len().is_multiple_of(n),
            "{HEADER_FILE}: {} actions of {} workers; the run steps {n}",
            tape.actions.len(),
            header.n_workers
        );
        let mut step = vec![0usize; n];
        for chunk in tape.actions.chunks_exact(n) {
            for (s, &a) in step.iter_mut().zip(chunk) {
                *s = usize::from(a);
            }
            venv.step_discrete(&step);
        }
        if fingerprint(venv) != header.obs_fingerprint {
            bail!(
                "replaying {} actions did not reach the checkpoint's environments (the \
                 environments are not deterministic, or this build steps them differently)",
                tape.actions.len()
            );
        }
        Ok(Replayed {
            tape,
            act_rng: header.act_rng,
            shuffle_rng: header.shuffle_rng,
        })
    }
}

fn fingerprint(venv: &VecEnv) -> u64 {
    let obs = venv.obs().iter().flat_map(|x| x.to_bits().to_le_bytes());
    let first = venv.first().iter().map(|&f| u8::from(f));
    fnv1a(obs.chain(first))
}

fn fnv1a(bytes: impl Iterator<Item = u8>) -> u64 {
    bytes.fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn venv(seed: u64) -> VecEnv {
        task_venv(seed, 2)
    }

    fn task_venv(seed: u64, task: usize) -> VecEnv {
        let envs: Vec<Box<dyn envs::Env>> = (0..3)
            .map(|_| envs::registry::make("mg10").unwrap())
            .collect();
        let mut v = VecEnv::new(envs, seed);
        v.set_task(task).unwrap();
        v
    }

    /// A run of `steps` random actions on `venv(11)`: its environments, tape and stream.
    fn recorded(steps: usize) -> (VecEnv, TaskTape, Pcg64) {
        let (mut run, mut tape) = (venv(11), TaskTape::default());
        let mut rng = Pcg64::seed_from_u64(3);
        act(&mut run, &mut tape, &mut rng, steps);
        (run, tape, rng)
    }

    fn write(dir: &Path, files: Vec<(String, Vec<u8>)>) {
        for (name, bytes) in files {
            std::fs::write(dir.join(name), bytes).unwrap();
        }
    }

    fn act(v: &mut VecEnv, tape: &mut TaskTape, rng: &mut Pcg64, steps: usize) {
        for _ in 0..steps {
            let a: Vec<usize> = (0..v.len()).map(|_| rng.random_range(0..3)).collect();
            tape.record(&a).unwrap();
            v.step_discrete(&a);
        }
    }

    #[test]
    fn a_replayed_tape_lands_where_the_run_was_and_continues_alike() {
        let dir = tempfile::tempdir().unwrap();
        let (mut run, mut tape, mut rng) = recorded(300);
        write(
            dir.path(),
            tape.files(4, 7, &run, &rng, &Pcg64::seed_from_u64(9)),
        );
        let saved = SavedTape::load(dir.path(), 4).unwrap();
        assert_eq!(saved.iterations(), 7);
        let mut resumed = venv(11);
        let back = saved.replay(&mut resumed).unwrap();
        assert_eq!(resumed.obs(), run.obs());
        let (mut rng_back, mut tape_back) = (back.act_rng, back.tape);
        assert_eq!(back.shuffle_rng, Pcg64::seed_from_u64(9));
        // Both go on as one.
        act(&mut run, &mut tape, &mut rng, 50);
        act(&mut resumed, &mut tape_back, &mut rng_back, 50);
        assert_eq!(resumed.obs(), run.obs());
        assert_eq!(tape_back.actions, tape.actions);
    }

    #[test]
    fn a_damaged_or_foreign_tape_is_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let (run, tape, rng) = recorded(40);
        write(dir.path(), tape.files(4, 2, &run, &rng, &rng));
        let err = SavedTape::load(dir.path(), 5).unwrap_err().to_string();
        assert!(err.contains("position 4"), "{err}");

        let tape_path = dir.path().join(TAPE_FILE);
        let mut bytes = std::fs::read(&tape_path).unwrap();
        bytes[17] ^= 1;
        std::fs::write(&tape_path, &bytes).unwrap();
        let err = SavedTape::load(dir.path(), 4).unwrap_err().to_string();
        assert!(err.contains(TAPE_FILE) && err.contains("differs"), "{err}");

        std::fs::write(dir.path().join(HEADER_FILE), b"{ not json").unwrap();
        let err = format!("{:#}", SavedTape::load(dir.path(), 4).unwrap_err());
        assert!(err.contains(HEADER_FILE), "{err}");

        // Another task's environments do not replay to the run's.
        write(dir.path(), tape.files(4, 2, &run, &rng, &rng));
        let err = SavedTape::load(dir.path(), 4)
            .unwrap()
            .replay(&mut task_venv(11, 3))
            .err()
            .unwrap();
        assert!(err.to_string().contains("did not reach"), "{err}");
        assert!(TaskTape::default().record(&[256]).is_err());
    }
}
