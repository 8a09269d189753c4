//! The acting side of maskrl: a policy snapshot plus environments make
//! [`envs::Unroll`]s. An actor holds no learning state; it can be restarted
//! from (snapshot, environments, seed) at any time.
//!
//! [`collect_unroll`] is the lock-step PPO rollout (SPEC §3.1): T steps of N
//! environments with actions sampled from the snapshot's categorical policy.

mod rollout;

pub use rollout::collect_unroll;
