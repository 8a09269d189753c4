//! The tape of a PPO task visit: every action one shard's environments took since the visit
//! began, so that its environments can be rebuilt exactly where they were — by an actor
//! that joins (or re-joins) mid-task, and by every actor after a learner resumes from a
//! checkpoint taken within a task.
//!
//! Environments are not serialised. The actor rebuilds them from the visit's seed and steps
//! them through the tape: CT-graph and Minigrid are deterministic given both, and so is any
//! environment kind, without each needing a save format. Its sampling stream takes one
//! uniform draw per action (`nn::heads::Categorical::sample`), so replaying advances it
//! alike. A fingerprint of the observations after the last recorded step checks that the
//! replay landed where the run was; a checksum finds a damaged tape before it is used.

use crate::{TransportError, Unroll};

/// Format 1: discrete actions from the visit's start.
const MAGIC_1: &[u8; 8] = b"MRLTAPE1";
const HEADER_LEN_1: usize = 8 + 4 + 4 + 4 + 8 + 8 + 8;
/// Format 2 adds the action width and the step the recorded actions start at.
const MAGIC: &[u8; 8] = b"MRLTAPE2";
const HEADER_LEN: usize = 8 + 4 + 4 + 4 + 4 + 8 + 8 + 8 + 8;

/// One shard's actions in one task visit, `[step][env]`: one byte per discrete action, or
/// `4·D` bytes (f32 LE) per continuous action of D values.
///
/// A continuous-action tape keeps only the steps since every environment last started an
/// episode together: maskrl's continuous-action environments (Meta-World, fixed goals) reset
/// to the same state whatever came before (checked bit for bit over 100 steps after a
/// 500-step episode, for hammer, push-wall and stick-pull), so the steps before such a moment
/// are not needed to rebuild them, and a 10M-step CW10 task replays in at most one episode.
/// Their actors draw each step's noise from a stream of its own ([`crate::Unroll`] steps are
/// numbered within the visit), so no sampling stream needs replaying either.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TaskTape {
    /// The visit's place in the curriculum.
    pub position: u32,
    pub shard: u32,
    /// Environments of the shard.
    pub n_envs: u32,
    /// 0: discrete actions; D: continuous actions of D values (set by the first rollout).
    action_dim: u32,
    /// The visit step the recorded actions start at (0 for discrete actions).
    start_step: u64,
    actions: Vec<u8>,
    /// [`fingerprint`] of the environments after the last recorded step.
    obs_fingerprint: u64,
}

impl TaskTape {
    pub fn new(position: u32, shard: u32, n_envs: u32) -> Self {
        Self {
            position,
            shard,
            n_envs,
            ..Self::default()
        }
    }

    /// A tape from its parts (an older checkpoint format), checked against `checksum`
    /// (FNV-1a over the actions).
    pub fn from_parts(
        position: u32,
        shard: u32,
        n_envs: u32,
        actions: Vec<u8>,
        obs_fingerprint: u64,
        checksum: u64,
    ) -> Result<Self, TransportError> {
        let tape = Self {
            position,
            shard,
            n_envs,
            actions,
            obs_fingerprint,
            ..Self::default()
        };
        tape.check(checksum)?;
        Ok(tape)
    }

    /// Bytes per recorded step of one environment.
    fn action_bytes(&self) -> usize {
        if self.action_dim == 0 {
            1
        } else {
            4 * self.action_dim as usize
        }
    }

    /// The actions against their recorded `checksum`, and whole steps of `n_envs`.
    fn check(&self, checksum: u64) -> Result<(), TransportError> {
        if fnv1a(self.actions.iter().copied()) != checksum {
            return Err(invalid(
                "tape",
                format!("{} action bytes", self.actions.len()),
                "the tape is corrupt (its checksum differs)".into(),
            ));
        }
        let step = self.n_envs as usize * self.action_bytes();
        if self.n_envs == 0 || !self.actions.len().is_multiple_of(step) {
            return Err(invalid(
                "tape.n_envs",
                self.n_envs,
                format!(
                    "{} action bytes are not whole steps of {step}",
                    self.actions.len()
                ),
            ));
        }
        if self.action_dim == 0 && self.start_step != 0 {
            return Err(invalid(
                "tape.start_step",
                self.start_step,
                "a discrete-action tape starts at the visit's first step".into(),
            ));
        }
        Ok(())
    }

    /// Appends one rollout of the shard: its actions, and where it left the environments.
    pub fn record(&mut self, unroll: &Unroll) -> Result<(), TransportError> {
        if unroll.n_envs != self.n_envs as usize {
            return Err(invalid(
                "n_envs",
                unroll.n_envs,
                format!("the shard's tape has {} environments", self.n_envs),
            ));
        }
        if self.steps() == 0 {
            self.action_dim = unroll.action_dim as u32;
        } else if unroll.action_dim != self.action_dim as usize {
            return Err(invalid(
                "action_dim",
                unroll.action_dim,
                format!("the shard's tape holds actions of {}", self.action_dim),
            ));
        }
        if unroll.action_dim == 0 {
            for &a in &unroll.actions {
                let byte = u8::try_from(a).map_err(|_| {
                    invalid("action", a, "a task tape holds actions below 256".into())
                })?;
                self.actions.push(byte);
            }
        } else {
            let (n, d) = (unroll.n_envs, unroll.action_dim);
            for t in 0..unroll.unroll_len {
                for x in &unroll.continuous_actions[t * n * d..(t + 1) * n * d] {
                    self.actions.extend_from_slice(&x.to_le_bytes());
                }
                if unroll.dones[t * n..(t + 1) * n].iter().all(|&done| done) {
                    // Every environment starts afresh here: nothing before is needed.
                    self.start_step += self.recorded_steps();
                    self.actions.clear();
                }
            }
        }
        let width = unroll.n_envs * unroll.obs_len;
        let last_obs = &unroll.obs[unroll.obs.len() - width..];
        let last_dones = &unroll.dones[unroll.dones.len().saturating_sub(unroll.n_envs)..];
        self.obs_fingerprint = fingerprint(last_obs, last_dones);
        Ok(())
    }

    /// The recorded discrete actions, `[step][env]` (empty for continuous actions).
    pub fn actions(&self) -> &[u8] {
        if self.action_dim == 0 {
            &self.actions
        } else {
            &[]
        }
    }

    /// The recorded continuous actions, `[step][env][D]`, and D (empty for discrete ones).
    pub fn continuous_actions(&self) -> (Vec<f32>, usize) {
        if self.action_dim == 0 {
            return (Vec::new(), 0);
        }
        let values = self
            .actions
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect();
        (values, self.action_dim as usize)
    }

    /// Steps of each environment in the visit so far (recorded or cut).
    pub fn steps(&self) -> u64 {
        self.start_step + self.recorded_steps()
    }

    /// The visit step the recorded actions start at: the environments are rebuilt fresh
    /// there, then stepped through the recorded actions.
    pub fn start_step(&self) -> u64 {
        self.start_step
    }

    /// Steps of each environment on the tape.
    pub fn recorded_steps(&self) -> u64 {
        let step = self.n_envs as usize * self.action_bytes();
        self.actions.len().checked_div(step).unwrap_or(0) as u64
    }

    pub fn obs_fingerprint(&self) -> u64 {
        self.obs_fingerprint
    }

    /// The tape as bytes (a checkpoint file, a `GetTape` reply).
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + self.actions.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&self.position.to_le_bytes());
        out.extend_from_slice(&self.shard.to_le_bytes());
        out.extend_from_slice(&self.n_envs.to_le_bytes());
        out.extend_from_slice(&self.action_dim.to_le_bytes());
        out.extend_from_slice(&self.start_step.to_le_bytes());
        out.extend_from_slice(&(self.actions.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.obs_fingerprint.to_le_bytes());
        out.extend_from_slice(&fnv1a(self.actions.iter().copied()).to_le_bytes());
        out.extend_from_slice(&self.actions);
        out
    }

    /// Reads [`Self::to_bytes`] (and format 1); a damaged or truncated tape is an error
    /// saying what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, TransportError> {
        let format_1 = bytes.len() >= HEADER_LEN_1 && &bytes[..8] == MAGIC_1;
        let format_2 = bytes.len() >= HEADER_LEN && &bytes[..8] == MAGIC;
        if !format_1 && !format_2 {
            return Err(invalid(
                "tape",
                format!("{} bytes", bytes.len()),
                "not a task tape (bad magic or truncated header)".into(),
            ));
        }
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
        let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
        let (position, shard, n_envs) = (u32_at(8), u32_at(12), u32_at(16));
        let (action_dim, start_step, at) = if format_2 {
            (u32_at(20), u64_at(24), 32)
        } else {
            (0, 0, 20)
        };
        let (len, obs_fingerprint, checksum) = (u64_at(at), u64_at(at + 8), u64_at(at + 16));
        let actions = bytes[at + 24..].to_vec();
        if actions.len() as u64 != len {
            return Err(invalid(
                "tape",
                format!("{} action bytes, {len} recorded", actions.len()),
                "the tape is corrupt (its length differs)".into(),
            ));
        }
        let tape = Self {
            position,
            shard,
            n_envs,
            action_dim,
            start_step,
            actions,
            obs_fingerprint,
        };
        tape.check(checksum)?;
        Ok(tape)
    }
}

/// FNV-1a over the bits of the observations `[N][obs_len]` and the episode-start flags the
/// environments show: the check a replayed tape must pass.
pub fn fingerprint(obs: &[f32], first: &[bool]) -> u64 {
    let bits = obs.iter().flat_map(|x| x.to_bits().to_le_bytes());
    fnv1a(bits.chain(first.iter().map(|&f| u8::from(f))))
}

fn fnv1a(bytes: impl Iterator<Item = u8>) -> u64 {
    bytes.fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3)
    })
}

fn invalid(field: &'static str, value: impl std::fmt::Display, reason: String) -> TransportError {
    TransportError::Invalid {
        field,
        value: value.to_string(),
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unroll(actions: Vec<usize>, last_obs: f32) -> Unroll {
        let mut u = Unroll::with_capacity(0, 0, 2, 2, 1);
        u.obs = vec![0.0, 0.0, 1.0, 1.0, last_obs, last_obs];
        u.actions = actions;
        u.dones = vec![false, false, true, false];
        u
    }

    #[test]
    fn a_tape_round_trips_and_refuses_damage() {
        let mut tape = TaskTape::new(3, 1, 2);
        tape.record(&unroll(vec![0, 1, 2, 0], 5.0)).unwrap();
        tape.record(&unroll(vec![1, 1, 0, 2], 6.0)).unwrap();
        assert_eq!(tape.steps(), 4);
        assert_eq!(
            tape.obs_fingerprint(),
            fingerprint(&[6.0, 6.0], &[true, false])
        );
        let bytes = tape.to_bytes();
        assert_eq!(TaskTape::from_bytes(&bytes).unwrap(), tape);
        let mut bad = bytes.clone();
        *bad.last_mut().unwrap() ^= 1;
        let err = TaskTape::from_bytes(&bad).unwrap_err().to_string();
        assert!(err.contains("corrupt"), "{err}");
        assert!(TaskTape::from_bytes(&bytes[..10]).is_err());
        assert!(tape.record(&unroll(vec![300, 0, 0, 0], 0.0)).is_err());
        let mut wide = unroll(vec![0; 6], 0.0);
        wide.n_envs = 3;
        assert!(tape.record(&wide).is_err());
    }

    #[test]
    fn a_continuous_tape_keeps_the_steps_since_every_environment_started_afresh() {
        // Two envs, three steps of 2-value actions; both envs end an episode at step 1.
        let mut u = Unroll::with_capacity(0, 0, 3, 2, 1).with_action_dim(2);
        u.obs = vec![0.0; 8];
        u.continuous_actions = (0..12).map(|i| i as f32 * 0.25).collect();
        u.dones = vec![false, true, true, true, false, false];
        let mut tape = TaskTape::new(1, 0, 2);
        tape.record(&u).unwrap();
        assert_eq!(
            (tape.steps(), tape.start_step(), tape.recorded_steps()),
            (3, 2, 1)
        );
        let (values, d) = tape.continuous_actions();
        assert_eq!((values, d), (vec![2.0, 2.25, 2.5, 2.75], 2));
        assert!(tape.actions().is_empty());
        let back = TaskTape::from_bytes(&tape.to_bytes()).unwrap();
        assert_eq!(back, tape);
        // A discrete rollout does not go on a continuous tape.
        assert!(tape.record(&unroll(vec![0, 1, 2, 0], 5.0)).is_err());
        // A format-1 tape still reads, as discrete actions from the start.
        let mut old = Vec::new();
        old.extend_from_slice(MAGIC_1);
        for v in [3u32, 1, 2] {
            old.extend_from_slice(&v.to_le_bytes());
        }
        let actions = [0u8, 1, 2, 0];
        for v in [4u64, 77, fnv1a(actions.iter().copied())] {
            old.extend_from_slice(&v.to_le_bytes());
        }
        old.extend_from_slice(&actions);
        let read = TaskTape::from_bytes(&old).unwrap();
        assert_eq!(
            (read.steps(), read.actions(), read.obs_fingerprint()),
            (2, &actions[..], 77)
        );
    }
}
