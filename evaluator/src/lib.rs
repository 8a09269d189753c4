//! The maskrl evaluator: continual evaluation on pinned snapshots and the results store it
//! writes to.
//!
//! # Brief overview
//! - [`continual`]: every curriculum task, greedy episodes, on an immutable
//!   [`nn::Policy`] snapshot; [`follow`], the pull → evaluate → store → ack loop, beside an
//!   in-process learner as a thread (`follow::spawn_thread`) or as the evaluator process.
//! - [`store::Store`]: one SQLite file holding runs ([`store::RunInfo`]),
//!   eval points ([`store::EvalPoint`]) with per-task raw episode values
//!   ([`store::EvalRecord`]), the training curve ([`store::TrainPoint`]) and task boundaries
//!   ([`store::TaskBoundary`]). Each write is one transaction, so a killed run leaves a
//!   readable database; see the [`store`] module for the durability and resume rules.
//! - [`store::StoreError`]: every failure, naming the database file.
//!
//! The crate is synchronous: the caller owns the thread the store runs on.
//!
//! ```
//! use evaluator::store::{EvalPoint, EvalRecord, RunInfo, Store};
//!
//! let dir = tempfile::tempdir()?;
//! let mut store = Store::open(dir.path().join("results.sqlite"))?;
//! store.create_run(&RunInfo {
//!     run_id: "ct8-lc-s1".into(),
//!     benchmark: "CT8".into(),
//!     method: "mask_lc".into(),
//!     seed: 1,
//!     config_toml: "[ppo]\nlr = 0.00025\n".into(),
//!     started_at: "2026-01-01T00:00:00Z".into(),
//!     maskrl_version: "0.0.0".into(),
//! })?;
//! let point = EvalPoint {
//!     run_id: "ct8-lc-s1".into(),
//!     eval_index: 0,
//!     global_step: 5120,
//!     learner_step: 10,
//!     train_task_k: 0,
//!     cycle: 0,
//!     policy_version: 10,
//!     wall_time_s: 3.5,
//! };
//! let records = [EvalRecord::new(0, 0, vec![1.0; 10]), EvalRecord::new(0, 1, vec![0.0; 10])];
//! store.insert_eval_point(&point, &records)?;
//!
//! let matrix = store.eval_matrix("ct8-lc-s1")?;
//! let tpot: f64 = matrix.means.iter().flatten().sum(); // SPEC §8.3
//! assert_eq!(tpot, 1.0);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod continual;
pub mod follow;
pub mod inference;
pub mod service;
pub mod store;
