//! The acting side of maskrl: a policy snapshot plus environments make
//! [`transport::Unroll`]s. An actor holds no learning state; it can be restarted
//! from (snapshot, environments, seed) at any time.
//!
//! - [`collect_unroll`] is the lock-step rollout (SPEC §3.1): T steps of N environments with
//!   actions sampled from the snapshot's policy (categorical, or CW10's Gaussian), and
//!   [`Inputs`], the observations as the policy takes them (CW10's running normalisers).
//! - [`act::run`] is the actor loop of the asynchronous learners: it follows the learner's
//!   head through a [`transport::link::PolicySource`] and sends unrolls to a
//!   [`transport::link::UnrollSink`], in-process or over the network alike.

pub mod act;
mod rollout;

pub use rollout::{Inputs, collect_unroll};
