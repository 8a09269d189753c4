//! maskrl statistics: significance tests and the paper's metrics, numbers (and log text)
//! in, numbers out (no IO).
//!
//! - [`welch`]: [`welch_t_test`], as `scipy.stats.ttest_ind(a, b, equal_var=False)`;
//!   degenerate samples give a named [`WelchOutcome`], never NaN.
//! - [`bootstrap`]: [`bootstrap_mean_diff_ci`], the seeded percentile or
//!   pivotal bootstrap CI of μ_a − μ_b ([`BootstrapConfig`], [`CiMethod`]).
//! - [`metrics`]: total evaluation performance ([`total_eval_performance`],
//!   [`TepRule`]), forward transfer ([`window_auc`], [`forward_transfer`]),
//!   time to X % of optimal ([`time_to_threshold`]) and [`final_performance`].
//! - [`cora`]: CORA's isolated zero-shot forward transfer and forgetting matrices for
//!   ProcGen ([`cora::cora`], SPEC §8.6).
//! - [`masks`]: what a trained mask bank shows (appendix E): the combination weights of a β
//!   row ([`masks::softmax`]) and pairwise mask distances ([`masks::pairwise_l2`]).
//! - [`curves`]: training curves side by side: the episodes that ended summed into frame
//!   bins ([`curves::episode_weighted_bins`]), so runs that log at different moments compare.
//! - [`monobeast`]: the original IMPALA's training log as CORA writes it (`impala_logs.log`),
//!   read into windows of frames and ended episodes ([`monobeast::parse_log`]).
//! - [`tensorboard`]: TensorBoard event files as bytes (scalars; tfrecord framing with
//!   masked CRC-32C) and their reader, for exporting runs to TensorBoard.
//!
//! Bad input (too few values, NaN, unsorted curves, bad parameters) gives an
//! [`Error`] naming the field and the value.
//!
//! ```
//! use stats::{BootstrapConfig, CiMethod, WelchOutcome, bootstrap_mean_diff_ci, welch_t_test};
//!
//! let lc = [1201.0, 1187.5, 1210.25];
//! let ppo = [650.0, 671.5, 640.0];
//! let test = welch_t_test(&lc, &ppo)?;
//! let WelchOutcome::Finite { p_value, .. } = test.outcome else { unreachable!() };
//! assert!(p_value < 0.05);
//! let ci = bootstrap_mean_diff_ci(&lc, &ppo, &BootstrapConfig::new(CiMethod::Pivotal, 1))?;
//! assert!(ci.excludes_zero() && ci.low > 0.0);
//! # Ok::<(), stats::Error>(())
//! ```

pub mod bootstrap;
pub mod cora;
pub mod curves;
pub mod masks;
pub mod metrics;
pub mod monobeast;
pub mod tensorboard;
pub mod welch;

mod error;
mod moments;

pub use bootstrap::{BootstrapCi, BootstrapConfig, CiMethod, bootstrap_mean_diff_ci};
pub use error::{Error, ErrorKind};
pub use metrics::{
    CurvePoint, TepRule, Threshold, final_performance, forward_transfer, instant_cumulative_return,
    mean_time_to_threshold, round_steps, time_to_threshold, total_eval_performance, window_auc,
};
pub use welch::{WelchOutcome, WelchTest, welch_t_test};
