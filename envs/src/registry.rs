//! Environments by name, for the CLI and for run configs.
//!
//! Names are the built-in curricula (`ct8`, `ct12`, `ct8md`, `mg10`), the raw
//! CT-graphs of the paper (`ctgraph-d2` … `ctgraph-d5`, tasks = leaves), any
//! Minigrid crossing by gym id with an optional seed
//! (`MiniGrid-LavaCrossingS9N2-v0@861`), a ProcGen game's paper train task
//! (`procgen:starpilot`, needs `libenv.so`, see `scripts/fetch-procgen.sh`), Continual World
//! (`cw10`, needs `scripts/setup-metaworld.sh`), or a path to a curriculum TOML file.

use std::path::Path;

use crate::ctgraph::{CtGraph, CtGraphConfig};
use crate::curriculum::{BUILTIN, Curriculum, CurriculumEnv};
use crate::minigrid::{Crossing, CrossingTask};
use crate::procgen::Procgen;
use crate::{Env, EnvError};

/// Names `make` accepts besides gym ids and file paths, with a description.
pub fn list() -> Vec<(String, String)> {
    let mut out: Vec<(String, String)> = BUILTIN
        .iter()
        .map(|(name, _)| {
            let c = Curriculum::builtin(name).expect("builtin curricula are valid");
            (name.to_string(), c.description)
        })
        .collect();
    for depth in 2..=5 {
        out.push((
            format!("ctgraph-d{depth}"),
            format!(
                "raw CT-graph, depth {depth}, branching 2, POMDP wait, image seed 1; tasks = its {} leaves",
                1 << depth
            ),
        ));
    }
    out.push((
        "MiniGrid-<Simple|Lava>CrossingS<size>N<n>-v0[@seed]".into(),
        "one Minigrid crossing layout (seed defaults to 0), e.g. MiniGrid-SimpleCrossingS9N1-v0@860".into(),
    ));
    out.push((
        "procgen".into(),
        "the paper's ProcGen curriculum: 6 games, train task 2i and test task 2i+1, observations with the previous reward and action appended; needs libenv.so".into(),
    ));
    out.push((
        "procgen:<game>".into(),
        "a ProcGen game's train task (easy, 200 levels from 0), e.g. procgen:starpilot; needs libenv.so (scripts/fetch-procgen.sh)".into(),
    ));
    out.push((
        "cw10".into(),
        "Continual World's ten Meta-World v3 robot tasks (hammer ... peg-unplug-side), 500-step episodes, 39 observations + the one-hot task label, 4 actions in [-1, 1]; needs scripts/setup-metaworld.sh".into(),
    ));
    out.push((
        "<file>.toml".into(),
        "a curriculum file (see configs/curricula/)".into(),
    ));
    out
}

/// What an environment looks like to a network, without stepping it.
#[derive(Clone, Debug, PartialEq)]
pub struct Shape {
    pub obs_len: usize,
    pub action: crate::ActionSpec,
    pub num_tasks: usize,
    /// [`Env::running_stats_features`].
    pub running_stats_features: Option<usize>,
}

/// The shape of `name`'s environments. For `cw10` it is known without starting a Meta-World
/// worker (seconds each); the others are built and asked.
pub fn shape(name: &str) -> Result<Shape, EnvError> {
    if name == "cw10" {
        use crate::metaworld::{ACT_DIM, OBS_DIM, TASKS};
        return Ok(Shape {
            obs_len: OBS_DIM + TASKS.len(),
            action: crate::ActionSpec::Continuous {
                dim: ACT_DIM,
                low: -1.0,
                high: 1.0,
            },
            num_tasks: TASKS.len(),
            running_stats_features: Some(OBS_DIM),
        });
    }
    let env = make(name)?;
    Ok(Shape {
        obs_len: env.obs_spec().len(),
        action: env.action_spec().clone(),
        num_tasks: env.num_tasks(),
        running_stats_features: env.running_stats_features(),
    })
}

/// Builds the environment called `name`.
pub fn make(name: &str) -> Result<Box<dyn Env>, EnvError> {
    if let Some(c) = Curriculum::builtin(name) {
        return Ok(Box::new(CurriculumEnv::new(c)?));
    }
    if let Some(depth) = name.strip_prefix("ctgraph-d").and_then(|d| d.parse().ok()) {
        return Ok(Box::new(CtGraph::new(CtGraphConfig::paper(depth)?)?));
    }
    if name.starts_with("MiniGrid-") {
        let (id, seed) = match name.split_once('@') {
            Some((id, seed)) => {
                let seed = seed.parse().map_err(|_| {
                    EnvError::invalid("seed", seed, "expected an unsigned integer after `@`")
                })?;
                (id, seed)
            }
            None => (name, 0),
        };
        return Ok(Box::new(Crossing::new(vec![CrossingTask::from_gym_id(
            id, seed,
        )?])?));
    }
    if name == "procgen" {
        return Ok(Box::new(crate::procgen::curriculum::paper_curriculum()?));
    }
    if let Some(game) = name.strip_prefix("procgen:") {
        return Ok(Box::new(Procgen::from_name(game)?));
    }
    if name == "cw10" {
        return Ok(Box::new(crate::metaworld::MetaWorld::cw10()?));
    }
    if name.ends_with(".toml") {
        return Ok(Box::new(CurriculumEnv::new(Curriculum::load(Path::new(
            name,
        ))?)?));
    }
    Err(EnvError::UnknownEnv {
        name: name.to_owned(),
        known: list()
            .into_iter()
            .map(|(n, _)| n)
            .collect::<Vec<_>>()
            .join(", "),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_listed_concrete_name_builds() {
        for (name, _) in list() {
            if name.contains('<') {
                continue;
            }
            let env = make(&name).unwrap_or_else(|e| panic!("{name}: {e}"));
            assert!(env.num_tasks() > 0);
        }
        assert_eq!(
            make("MiniGrid-LavaCrossingS9N2-v0@861")
                .unwrap()
                .num_tasks(),
            1
        );
        assert_eq!(make("ctgraph-d4").unwrap().num_tasks(), 16);
    }

    #[test]
    fn unknown_names_list_the_known_ones() {
        let err = make("ct9").err().unwrap().to_string();
        assert!(
            err.contains("ct9") && err.contains("ct8") && err.contains("mg10"),
            "{err}"
        );
        let err = make("MiniGrid-SimpleCrossingS9N1-v0@x")
            .err()
            .unwrap()
            .to_string();
        assert!(err.contains("seed") && err.contains('x'), "{err}");
    }
}
