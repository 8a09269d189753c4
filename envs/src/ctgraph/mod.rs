//! CT-graph: an exact port of `soltoggio/CT-graph@dev` (f370c19) as mask-lrl uses it
//! (SPEC §6.1).
//!
//! - [`CtGraphConfig`]: the dev-branch JSON config; [`CtGraphConfig::paper`] gives the
//!   mask-lrl `ctgraph_d{2,3,4,5}_imgseed1_pomdp_wait.json` files.
//! - [`CtGraph`]: the environment, implementing [`crate::Env`]; the raw env is also
//!   reachable through [`CtGraph::reset_raw`] / [`CtGraph::step_raw`].
//! - [`image_dataset`]: the generated image table (numpy MT19937 + skimage `rotate`).
//! - [`Mt19937`]: numpy's legacy `RandomState` draws.
//! - [`vectors`]: replay of the `ctgraph_*.json` golden files.
//!
//! ```
//! use envs::Env;
//! use envs::ctgraph::{CtGraph, CtGraphConfig};
//!
//! let mut env = CtGraph::new(CtGraphConfig::paper(3)?)?;
//! env.set_task(5)?; // path 101
//! let mut obs = vec![0.0; env.obs_spec().len()];
//! env.reset(&mut obs);
//! let mut ret = 0.0;
//! for a in [0, 0, 2, 0, 1, 0, 2, 0, 0] {
//!     ret += env.step(envs::Action::Discrete(a), &mut obs).reward;
//! }
//! assert_eq!(ret, 1.0);
//! # Ok::<(), envs::EnvError>(())
//! ```

mod config;
mod env;
pub mod images;
mod mt19937;
mod render;
pub mod vectors;

pub use config::{
    CtGraphConfig, GraphShape, ImageDatasetConfig, Layout, ObservationConfig, RewardConfig,
    RewardDistribution, StateType,
};
pub use env::{CtGraph, RawStep};
pub use images::{image_dataset, rotate};
pub use mt19937::Mt19937;

#[cfg(test)]
mod tests;
