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

const MAGIC: &[u8; 8] = b"MRLTAPE1";
const HEADER_LEN: usize = 8 + 4 + 4 + 4 + 8 + 8 + 8;

/// One shard's actions in one task visit, one byte each, `[step][env]`.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct TaskTape {
    /// The visit's place in the curriculum.
    pub position: u32,
    pub shard: u32,
    /// Environments of the shard.
    pub n_envs: u32,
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
        };
        tape.check(checksum)?;
        Ok(tape)
    }

    /// The actions against their recorded `checksum`, and whole steps of `n_envs`.
    fn check(&self, checksum: u64) -> Result<(), TransportError> {
        if fnv1a(self.actions.iter().copied()) != checksum {
            return Err(invalid(
                "tape",
                format!("{} actions", self.actions.len()),
                "the tape is corrupt (its checksum differs)".into(),
            ));
        }
        if self.n_envs == 0 || !self.actions.len().is_multiple_of(self.n_envs as usize) {
            return Err(invalid(
                "tape.n_envs",
                self.n_envs,
                format!("{} actions are not whole steps", self.actions.len()),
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
        for &a in &unroll.actions {
            let byte = u8::try_from(a)
                .map_err(|_| invalid("action", a, "a task tape holds actions below 256".into()))?;
            self.actions.push(byte);
        }
        let width = unroll.n_envs * unroll.obs_len;
        let last_obs = &unroll.obs[unroll.obs.len() - width..];
        let last_dones = &unroll.dones[unroll.dones.len().saturating_sub(unroll.n_envs)..];
        self.obs_fingerprint = fingerprint(last_obs, last_dones);
        Ok(())
    }

    /// The recorded actions, `[step][env]`.
    pub fn actions(&self) -> &[u8] {
        &self.actions
    }

    /// Steps of each environment on the tape.
    pub fn steps(&self) -> u64 {
        self.actions
            .len()
            .checked_div(self.n_envs as usize)
            .unwrap_or(0) as u64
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
        out.extend_from_slice(&(self.actions.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.obs_fingerprint.to_le_bytes());
        out.extend_from_slice(&fnv1a(self.actions.iter().copied()).to_le_bytes());
        out.extend_from_slice(&self.actions);
        out
    }

    /// Reads [`Self::to_bytes`]; a damaged or truncated tape is an error saying what is wrong.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, TransportError> {
        if bytes.len() < HEADER_LEN || &bytes[..8] != MAGIC {
            return Err(invalid(
                "tape",
                format!("{} bytes", bytes.len()),
                "not a task tape (bad magic or truncated header)".into(),
            ));
        }
        let u32_at = |i: usize| u32::from_le_bytes(bytes[i..i + 4].try_into().expect("4 bytes"));
        let u64_at = |i: usize| u64::from_le_bytes(bytes[i..i + 8].try_into().expect("8 bytes"));
        let (position, shard, n_envs) = (u32_at(8), u32_at(12), u32_at(16));
        let (len, obs_fingerprint, checksum) = (u64_at(20), u64_at(28), u64_at(36));
        let actions = bytes[HEADER_LEN..].to_vec();
        if actions.len() as u64 != len {
            return Err(invalid(
                "tape",
                format!("{} actions, {len} recorded", actions.len()),
                "the tape is corrupt (its length differs)".into(),
            ));
        }
        Self::from_parts(position, shard, n_envs, actions, obs_fingerprint, checksum)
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
}
