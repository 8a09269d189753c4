//! The dev-branch CT-graph JSON config and its validation.
//!
//! Key names are those of `soltoggio/CT-graph@dev` and of mask-lrl's
//! `env_configs/ctgraph_env_config/*.json` (VECTORS §1.2), so a vector file's `config`
//! object deserialises directly. [`CtGraphConfig::validate`] turns it into a
//! [`Layout`]; where the original silently clamps a bad value (depth < 1,
//! branching < 2, wait_prob outside [0, 1)) or fails later with an assert or a numpy
//! error, the port rejects it with [`EnvError::InvalidConfig`].

use serde::{Deserialize, Serialize};

use crate::EnvError;

/// A CT-graph configuration (`graph.json` format of the dev branch).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CtGraphConfig {
    /// Seed of the env stream after construction (`set_seed(general_seed)`).
    pub general_seed: i64,
    pub graph_shape: GraphShape,
    pub reward: RewardConfig,
    pub observations: ObservationConfig,
    pub image_dataset: ImageDatasetConfig,
}

/// `graph_shape`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphShape {
    /// D: number of sequential decision states.
    pub depth: i64,
    /// B: branches per decision state.
    pub branching_factor: i64,
    /// Probability of staying in a wait state on action 0.
    pub wait_prob: f64,
}

/// `reward`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    pub high_reward_value: f64,
    pub crash_reward_value: f64,
    /// Multiplicative Gaussian reward noise from numpy's *global*, unseeded stream in
    /// the original; not reproducible, so the port accepts only `false`.
    pub stochastic_sampling: bool,
    /// Used only with `stochastic_sampling`.
    pub reward_std: f64,
    /// Unused by the dev branch (no reward-location switching).
    pub min_static_reward_episodes: i64,
    /// Unused by the dev branch (no reward-location switching).
    pub max_static_reward_episodes: i64,
    pub reward_distribution: RewardDistribution,
}

/// `reward.reward_distribution`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardDistribution {
    /// `high · ⌊1 − mean(|hrp − path| / (B − 1))⌋`: `high` for the exact path only.
    NeedleInHaystack,
    /// `high · Σ_i (D − i)(1 − |hrp_i − path_i|) / Σ_i (D − i)`.
    Linear,
}

/// `observations`: image-index ranges per state type, inclusive `[lo, hi]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObservationConfig {
    /// Decision states show a per-node image (MDP) instead of a random one.
    #[serde(rename = "MDP_decision_s")]
    pub mdp_decision_s: bool,
    /// Wait states show a per-node image (MDP) instead of a random one.
    #[serde(rename = "MDP_wait_s")]
    pub mdp_wait_s: bool,
    pub wait_states: [i64; 2],
    pub decision_states: [i64; 2],
    pub graph_ends: [i64; 2],
}

/// `image_dataset`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageDatasetConfig {
    /// Seed of the image stream (and the first seed of the env stream).
    pub seed: i64,
    /// One-hot column observations instead of 12×12 images.
    #[serde(rename = "1D")]
    pub one_d: bool,
    pub nr_of_images: i64,
    /// Read-time noise `randint(0, noise + 1)` per pixel; also lowers the image
    /// intensity to `254 − noise`.
    pub noise_on_images_on_read: i64,
    /// Read-time rotation `randint(0, small_rotation_on_read)` degrees (1 → none).
    pub small_rotation_on_read: i64,
}

/// State types of the CT-graph (`stateType`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StateType {
    Home = 0,
    Wait = 1,
    Decision = 2,
    End = 3,
    Crash = 4,
}

impl StateType {
    /// The original's integer code (0 H, 1 W, 2 D, 3 E, 4 F).
    pub fn code(self) -> usize {
        self as usize
    }

    pub fn name(self) -> &'static str {
        match self {
            StateType::Home => "home",
            StateType::Wait => "wait",
            StateType::Decision => "decision",
            StateType::End => "end",
            StateType::Crash => "crash",
        }
    }
}

/// Quantities derived from a valid config (what the dev env computes in `init`).
#[derive(Clone, Debug, PartialEq)]
pub struct Layout {
    pub depth: usize,
    pub branch: usize,
    pub wait_prob: f64,
    pub image_seed: u32,
    pub general_seed: u32,
    pub nr_of_images: usize,
    pub one_d: bool,
    pub noise: i64,
    pub small_rotation: i64,
    /// `OBS`: `[lo, hi]` image range per state type, indexed by [`StateType::code`].
    pub obs_ranges: [[usize; 2]; 5],
    /// `setSizes`: `hi − lo + 1` per state type.
    pub set_sizes: [usize; 5],
    /// `computeMDPsize()`: (total states, wait states, decision states).
    pub mdp_size: [usize; 3],
    /// B^D, the number of leaves (= tasks).
    pub n_leaves: usize,
}

/// Largest number of leaves the port accepts: the original's index arithmetic is
/// exact (int64, then float64) only below 2^53.
const MAX_LEAVES: u128 = 1 << 52;
/// Largest dataset the port generates (the original has no limit; 2^20 images are
/// already 150 MB).
const MAX_IMAGES: i64 = 1 << 20;

impl CtGraphConfig {
    /// mask-lrl's `ctgraph_d{depth}_imgseed1_pomdp_wait.json` (SPEC §6.1 table) for
    /// depth 2..=5; other depths ≥ 1 follow the same pattern (B = 2, one wait image,
    /// 2^D − 1 decision images, 2^D leaf images, `2^(D+1) + 2` images in all).
    pub fn paper(depth: usize) -> Result<Self, EnvError> {
        if depth == 0 || depth > 19 {
            return Err(EnvError::invalid(
                "graph_shape.depth",
                depth,
                "the paper pattern is defined for depth 1..=19 (2^(D+1) + 2 images)",
            ));
        }
        let leaves = 1i64 << depth;
        let config = CtGraphConfig {
            general_seed: 3,
            graph_shape: GraphShape {
                depth: depth as i64,
                branching_factor: 2,
                wait_prob: 0.0,
            },
            reward: RewardConfig {
                high_reward_value: 1.0,
                crash_reward_value: 0.0,
                stochastic_sampling: false,
                reward_std: 0.1,
                min_static_reward_episodes: 0,
                max_static_reward_episodes: 0,
                reward_distribution: RewardDistribution::NeedleInHaystack,
            },
            observations: ObservationConfig {
                mdp_decision_s: true,
                mdp_wait_s: false,
                wait_states: [2, 2],
                decision_states: [3, leaves + 1],
                graph_ends: [leaves + 2, 2 * leaves + 1],
            },
            image_dataset: ImageDatasetConfig {
                seed: 1,
                one_d: false,
                nr_of_images: 2 * leaves + 2,
                noise_on_images_on_read: 0,
                small_rotation_on_read: 1,
            },
        };
        config.validate()?;
        Ok(config)
    }

    /// Checks every field and computes the [`Layout`].
    pub fn validate(&self) -> Result<Layout, EnvError> {
        let g = &self.graph_shape;
        if g.depth < 1 {
            return Err(EnvError::invalid("graph_shape.depth", g.depth, "must be >= 1"));
        }
        if g.branching_factor < 2 {
            return Err(EnvError::invalid(
                "graph_shape.branching_factor",
                g.branching_factor,
                "must be >= 2",
            ));
        }
        if !(0.0..1.0).contains(&g.wait_prob) {
            return Err(EnvError::invalid(
                "graph_shape.wait_prob",
                g.wait_prob,
                "must lie in [0, 1)",
            ));
        }
        let (depth, branch) = (g.depth as usize, g.branching_factor as usize);
        let n_leaves = (0..depth).try_fold(1u128, |acc, _| {
            Some(acc * branch as u128).filter(|&v| v <= MAX_LEAVES)
        });
        let Some(n_leaves) = n_leaves else {
            return Err(EnvError::invalid(
                "graph_shape.depth",
                g.depth,
                format!("branching_factor^depth must not exceed 2^52 (branching_factor = {branch})"),
            ));
        };
        self.validate_reward()?;
        let image_seed = seed_field("image_dataset.seed", self.image_dataset.seed)?;
        let general_seed = seed_field("general_seed", self.general_seed)?;
        let d = &self.image_dataset;
        if !(1..=MAX_IMAGES).contains(&d.nr_of_images) {
            return Err(EnvError::invalid(
                "image_dataset.nr_of_images",
                d.nr_of_images,
                format!("must lie in 1..={MAX_IMAGES}"),
            ));
        }
        if !(0..=254).contains(&d.noise_on_images_on_read) {
            return Err(EnvError::invalid(
                "image_dataset.noise_on_images_on_read",
                d.noise_on_images_on_read,
                "must lie in 0..=254 (images have intensity 254 − noise)",
            ));
        }
        if !(1..=1i64 << 32).contains(&d.small_rotation_on_read) {
            return Err(EnvError::invalid(
                "image_dataset.small_rotation_on_read",
                d.small_rotation_on_read,
                "must lie in 1..=2^32 (angles are randint(0, value); 1 means no rotation)",
            ));
        }
        let o = &self.observations;
        let ranges = [
            ("observations.wait_states", o.wait_states),
            ("observations.decision_states", o.decision_states),
            ("observations.graph_ends", o.graph_ends),
        ];
        for (field, [lo, hi]) in ranges {
            if lo < 2 || hi < lo {
                return Err(EnvError::invalid(
                    field,
                    format!("[{lo}, {hi}]"),
                    "must be [lo, hi] with 2 <= lo <= hi (images 0 and 1 are home and crash)",
                ));
            }
        }
        for pair in ranges.windows(2) {
            let ((_, [_, hi]), (field, [lo, _])) = (pair[0], pair[1]);
            if hi >= lo {
                return Err(EnvError::invalid(
                    field,
                    format!("{:?}", pair[1].1),
                    format!("overlaps {} (ranges must be increasing)", pair[0].0),
                ));
            }
        }
        if o.graph_ends[1] >= d.nr_of_images {
            return Err(EnvError::invalid(
                "observations.graph_ends",
                format!("{:?}", o.graph_ends),
                format!("needs more images than image_dataset.nr_of_images = {}", d.nr_of_images),
            ));
        }
        let as_range = |[lo, hi]: [i64; 2]| [lo as usize, hi as usize];
        let obs_ranges = [
            [0, 0],
            as_range(o.wait_states),
            as_range(o.decision_states),
            as_range(o.graph_ends),
            [1, 1],
        ];
        let set_sizes = obs_ranges.map(|[lo, hi]| hi - lo + 1);
        let mdp_size = mdp_size(depth, branch);
        if o.mdp_wait_s && mdp_size[1] > set_sizes[1] {
            return Err(EnvError::invalid(
                "observations.wait_states",
                format!("{:?}", o.wait_states),
                format!("MDP_wait_s needs {} wait images", mdp_size[1]),
            ));
        }
        if o.mdp_decision_s && mdp_size[2] > set_sizes[2] {
            return Err(EnvError::invalid(
                "observations.decision_states",
                format!("{:?}", o.decision_states),
                format!("MDP_decision_s needs {} decision images", mdp_size[2]),
            ));
        }
        Ok(Layout {
            depth,
            branch,
            wait_prob: g.wait_prob,
            image_seed,
            general_seed,
            nr_of_images: d.nr_of_images as usize,
            one_d: d.one_d,
            noise: d.noise_on_images_on_read,
            small_rotation: d.small_rotation_on_read,
            obs_ranges,
            set_sizes,
            mdp_size,
            n_leaves: n_leaves as usize,
        })
    }

    fn validate_reward(&self) -> Result<(), EnvError> {
        let r = &self.reward;
        if !r.high_reward_value.is_finite() || r.high_reward_value == 0.0 {
            return Err(EnvError::invalid(
                "reward.high_reward_value",
                r.high_reward_value,
                "must be finite and non-zero (the reward cue divides by it)",
            ));
        }
        if !r.crash_reward_value.is_finite() {
            return Err(EnvError::invalid(
                "reward.crash_reward_value",
                r.crash_reward_value,
                "must be finite",
            ));
        }
        if r.stochastic_sampling {
            return Err(EnvError::invalid(
                "reward.stochastic_sampling",
                true,
                "the original draws this noise from numpy's global unseeded stream, which \
                 cannot be reproduced; only false is supported",
            ));
        }
        Ok(())
    }
}

fn seed_field(field: &str, seed: i64) -> Result<u32, EnvError> {
    u32::try_from(seed)
        .map_err(|_| EnvError::invalid(field, seed, "numpy seeds must lie in 0..=2^32 − 1"))
}

/// `computeMDPsize`: `[2·Σ_{i≤D} B^i + 2, Σ_{i≤D} B^i, Σ_{i<D} B^i]`.
fn mdp_size(depth: usize, branch: usize) -> [usize; 3] {
    let geometric = |n: usize| (0..n).fold((0usize, 1usize), |(s, p), _| (s + p, p * branch)).0;
    let waits = geometric(depth + 1);
    [2 * waits + 2, waits, geometric(depth)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_configs_match_the_mask_lrl_files() {
        let expect = [
            (2, [3, 5], [6, 9], 10),
            (3, [3, 9], [10, 17], 18),
            (4, [3, 17], [18, 33], 34),
            (5, [3, 33], [34, 65], 66),
        ];
        for (depth, decisions, ends, n) in expect {
            let c = CtGraphConfig::paper(depth).expect("paper config is valid");
            assert_eq!(c.observations.wait_states, [2, 2]);
            assert_eq!(c.observations.decision_states, decisions);
            assert_eq!(c.observations.graph_ends, ends);
            assert_eq!(c.image_dataset.nr_of_images, n);
        }
        let layout = CtGraphConfig::paper(3).unwrap().validate().unwrap();
        assert_eq!(layout.set_sizes, [1, 1, 7, 8, 1]);
        assert_eq!(layout.mdp_size, [32, 15, 7]);
        assert_eq!(layout.obs_ranges, [[0, 0], [2, 2], [3, 9], [10, 17], [1, 1]]);
    }

    #[test]
    fn bad_values_name_field_and_value() {
        let base = CtGraphConfig::paper(3).unwrap();
        let cases: Vec<(Box<dyn Fn(&mut CtGraphConfig)>, &str, &str)> = vec![
            (Box::new(|c| c.graph_shape.depth = 0), "graph_shape.depth", "0"),
            (Box::new(|c| c.graph_shape.branching_factor = 1), "graph_shape.branching_factor", "1"),
            (Box::new(|c| c.graph_shape.wait_prob = 1.0), "graph_shape.wait_prob", "1"),
            (Box::new(|c| c.reward.high_reward_value = 0.0), "reward.high_reward_value", "0"),
            (Box::new(|c| c.reward.stochastic_sampling = true), "reward.stochastic_sampling", "true"),
            (Box::new(|c| c.image_dataset.seed = -1), "image_dataset.seed", "-1"),
            (Box::new(|c| c.image_dataset.nr_of_images = 17), "observations.graph_ends", "[10, 17]"),
            (Box::new(|c| c.image_dataset.small_rotation_on_read = 0), "image_dataset.small_rotation_on_read", "0"),
            (Box::new(|c| c.observations.wait_states = [1, 2]), "observations.wait_states", "[1, 2]"),
            (Box::new(|c| c.observations.decision_states = [2, 9]), "observations.decision_states", "[2, 9]"),
            (Box::new(|c| c.observations.decision_states = [3, 8]), "observations.decision_states", "[3, 8]"),
            (Box::new(|c| c.graph_shape.depth = 60), "graph_shape.depth", "60"),
        ];
        for (edit, field, value) in cases {
            let mut c = base.clone();
            edit(&mut c);
            match c.validate() {
                Err(EnvError::InvalidConfig { field: f, value: v, .. }) => {
                    assert_eq!((f.as_str(), v.as_str()), (field, value));
                }
                other => panic!("{field}: expected InvalidConfig, got {other:?}"),
            }
        }
        assert!(CtGraphConfig::paper(0).is_err());
    }

    #[test]
    fn round_trips_through_dev_json_keys() {
        let c = CtGraphConfig::paper(2).unwrap();
        let v = serde_json::to_value(&c).unwrap();
        assert_eq!(v["observations"]["MDP_decision_s"], true);
        assert_eq!(v["image_dataset"]["1D"], false);
        assert_eq!(v["reward"]["reward_distribution"], "needle_in_haystack");
        let back: CtGraphConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back, c);
    }
}
