//! Curricula: ordered task lists over one or more environments.
//!
//! A curriculum is read from TOML (the paper's four are embedded, see
//! [`Curriculum::builtin`]). It names the environments it draws from and lists
//! its tasks in curriculum order; the position of a task in the list is its
//! internal index k (SPEC §7). [`CurriculumEnv`] turns a curriculum into one
//! [`Env`] whose observation is `concat(obs, one-hot label)`, as every PPO
//! network of the paper takes it (SPEC §1.9).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::ctgraph::{CtGraph, CtGraphConfig};
use crate::minigrid::{Crossing, CrossingTask};
use crate::render::Image;
use crate::{Action, ActionSpec, Env, EnvError, ObsSpec, Step};

/// The curricula shipped with maskrl, by name, as TOML text.
pub const BUILTIN: &[(&str, &str)] = &[
    ("ct8", include_str!("../../configs/curricula/ct8.toml")),
    ("ct12", include_str!("../../configs/curricula/ct12.toml")),
    ("ct8md", include_str!("../../configs/curricula/ct8md.toml")),
    ("mg10", include_str!("../../configs/curricula/mg10.toml")),
];

/// A curriculum as written in TOML.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Curriculum {
    /// Short name, e.g. `ct8`.
    pub name: String,
    /// One line for `maskrl envs list`.
    #[serde(default)]
    pub description: String,
    /// Environment steps trained per task (all workers together); SPEC §7.
    pub steps_per_task: u64,
    /// Length of the one-hot task label appended to observations; SPEC §1.9.
    pub label_dim: usize,
    /// The environments tasks are drawn from, by a name local to this file.
    pub envs: BTreeMap<String, EnvSource>,
    /// The tasks in curriculum order.
    pub tasks: Vec<TaskEntry>,
}

/// An environment a curriculum draws tasks from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum EnvSource {
    /// A CT-graph with mask-lrl's `ctgraph_d{depth}_imgseed1_pomdp_wait.json`
    /// config; its tasks are the leaves 0..B^D.
    Ctgraph { depth: usize },
    /// One Minigrid crossing layout (`gym_id`, reseeded with `seed` before every
    /// reset); it has a single task, 0.
    Minigrid { gym_id: String, seed: u64 },
}

/// One task of a curriculum.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TaskEntry {
    /// Display name, e.g. `d3t5` or `S9N1-860`.
    pub name: String,
    /// Key into [`Curriculum::envs`].
    pub env: String,
    /// Task index inside that environment.
    #[serde(default)]
    pub task: usize,
    /// Hot index of the one-hot label (defaults to the curriculum position).
    pub label: Option<usize>,
}

impl Curriculum {
    /// Parses and validates TOML text; `origin` names the source in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self, EnvError> {
        let c: Curriculum = toml::from_str(text).map_err(|e| EnvError::ConfigParse {
            path: origin.to_owned(),
            message: e.to_string(),
        })?;
        c.validate()?;
        Ok(c)
    }

    /// Reads a curriculum file.
    pub fn load(path: &Path) -> Result<Self, EnvError> {
        let text = std::fs::read_to_string(path).map_err(|source| EnvError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// One of the [`BUILTIN`] curricula.
    pub fn builtin(name: &str) -> Option<Self> {
        BUILTIN.iter().find(|(n, _)| *n == name).map(|(n, text)| {
            Self::from_toml(text, &format!("builtin curriculum {n}"))
                .expect("builtin curricula are valid (tested)")
        })
    }

    /// The hot index of task `k`'s label.
    pub fn label_of(&self, k: usize) -> usize {
        self.tasks[k].label.unwrap_or(k)
    }

    /// Writes task `k`'s one-hot label into the last `label_dim` values of `obs`, an
    /// observation of this curriculum (what a task-inference hypothesis "task k" sees).
    pub fn write_label(&self, obs: &mut [f32], k: usize) {
        self.clear_label(obs);
        let at = obs.len() - self.label_dim;
        obs[at + self.label_of(k)] = 1.0;
    }

    /// Zeroes the label of `obs`, an observation of this curriculum: no task named.
    pub fn clear_label(&self, obs: &mut [f32]) {
        let at = obs.len() - self.label_dim;
        obs[at..].fill(0.0);
    }

    /// The curriculum a run config's `curriculum` names: a built-in one or a curriculum file;
    /// `None` for environments without a label (ProcGen, Continual World's own).
    pub fn of_env_name(name: &str) -> Result<Option<Self>, EnvError> {
        if let Some(c) = Self::builtin(name) {
            return Ok(Some(c));
        }
        if name.ends_with(".toml") {
            return Self::load(Path::new(name)).map(Some);
        }
        Ok(None)
    }

    fn validate(&self) -> Result<(), EnvError> {
        if self.tasks.is_empty() {
            return Err(EnvError::invalid(
                "tasks",
                "[]",
                "a curriculum needs at least one task",
            ));
        }
        if self.steps_per_task == 0 {
            return Err(EnvError::invalid("steps_per_task", 0, "must be positive"));
        }
        for (k, t) in self.tasks.iter().enumerate() {
            if !self.envs.contains_key(&t.env) {
                return Err(EnvError::invalid(
                    &format!("tasks[{k}].env"),
                    format!("{:?}", t.env),
                    format!(
                        "no such entry in [envs]; defined: {}",
                        self.envs.keys().cloned().collect::<Vec<_>>().join(", ")
                    ),
                ));
            }
            let label = self.label_of(k);
            if label >= self.label_dim {
                return Err(EnvError::invalid(
                    &format!("tasks[{k}].label"),
                    label,
                    format!("must be below label_dim = {}", self.label_dim),
                ));
            }
        }
        Ok(())
    }
}

impl EnvSource {
    /// The agent-side observation rescaling of SPEC §3.6 that the environment
    /// itself does not apply: Minigrid's `RescaleNormalizer(1/10)` (the CT-graph
    /// port already returns `ImageNormalizer`-scaled images). Applied before the
    /// label is appended, as in mask-lrl.
    pub fn obs_coef(&self) -> Option<f64> {
        match self {
            EnvSource::Ctgraph { .. } => None,
            EnvSource::Minigrid { .. } => Some(1.0 / 10.0),
        }
    }

    /// Builds the environment this source describes.
    pub fn build(&self) -> Result<Box<dyn Env>, EnvError> {
        Ok(match self {
            EnvSource::Ctgraph { depth } => Box::new(CtGraph::new(CtGraphConfig::paper(*depth)?)?),
            EnvSource::Minigrid { gym_id, seed } => {
                Box::new(Crossing::new(vec![CrossingTask::from_gym_id(
                    gym_id, *seed,
                )?])?)
            }
        })
    }
}

/// A curriculum as one environment: task k runs task `tasks[k].task` of its
/// environment, and the one-hot label of k is appended to every observation.
pub struct CurriculumEnv {
    curriculum: Curriculum,
    /// Built environments, in the order of `curriculum.envs`' keys.
    members: Vec<Box<dyn Env>>,
    /// Per member, the rescaling of its observations ([`EnvSource::obs_coef`]).
    coefs: Vec<Option<f64>>,
    /// For each curriculum task: (member index, task inside the member).
    routes: Vec<(usize, usize)>,
    current: usize,
    inner_len: usize,
    obs_spec: ObsSpec,
    action_spec: ActionSpec,
}

impl CurriculumEnv {
    pub fn new(curriculum: Curriculum) -> Result<Self, EnvError> {
        let keys: Vec<&String> = curriculum.envs.keys().collect();
        let members = curriculum
            .envs
            .values()
            .map(EnvSource::build)
            .collect::<Result<Vec<_>, _>>()?;
        let coefs: Vec<Option<f64>> = curriculum.envs.values().map(EnvSource::obs_coef).collect();
        let first = &members[0];
        let inner_len = first.obs_spec().len();
        let action_spec = first.action_spec().clone();
        for (key, m) in keys.iter().zip(&members) {
            if m.obs_spec().len() != inner_len || *m.action_spec() != action_spec {
                return Err(EnvError::invalid(
                    &format!("envs.{key}"),
                    format!("{:?} / {:?}", m.obs_spec().shape, m.action_spec()),
                    "all environments of a curriculum must share observation size and action space",
                ));
            }
        }
        let mut routes = Vec::with_capacity(curriculum.tasks.len());
        for (k, t) in curriculum.tasks.iter().enumerate() {
            let m = keys
                .iter()
                .position(|key| **key == t.env)
                .expect("validated");
            if t.task >= members[m].num_tasks() {
                return Err(EnvError::invalid(
                    &format!("tasks[{k}].task"),
                    t.task,
                    format!("`{}` has {} tasks", t.env, members[m].num_tasks()),
                ));
            }
            routes.push((m, t.task));
        }
        let (mut low, mut high) = (0.0f32, 1.0f32);
        for (m, coef) in members.iter().zip(&coefs) {
            let c = coef.unwrap_or(1.0) as f32;
            low = low.min(m.obs_spec().low * c);
            high = high.max(m.obs_spec().high * c);
        }
        let obs_spec = ObsSpec {
            shape: vec![inner_len + curriculum.label_dim],
            low,
            high,
        };
        let mut env = CurriculumEnv {
            curriculum,
            members,
            coefs,
            routes,
            current: 0,
            inner_len,
            obs_spec,
            action_spec,
        };
        env.set_task(0)?;
        Ok(env)
    }

    pub fn curriculum(&self) -> &Curriculum {
        &self.curriculum
    }

    fn member(&self) -> &dyn Env {
        self.members[self.routes[self.current].0].as_ref()
    }

    /// Rescales the member's observation and appends the one-hot label.
    fn finish_obs(&self, obs: &mut [f32]) {
        if let Some(coef) = self.coefs[self.routes[self.current].0] {
            // f64 product then f32, as numpy's `coef * x` followed by torch's float32.
            for x in &mut obs[..self.inner_len] {
                *x = (coef * f64::from(*x)) as f32;
            }
        }
        self.curriculum.write_label(obs, self.current);
    }
}

impl Env for CurriculumEnv {
    fn obs_spec(&self) -> &ObsSpec {
        &self.obs_spec
    }

    fn action_spec(&self) -> &ActionSpec {
        &self.action_spec
    }

    fn num_tasks(&self) -> usize {
        self.routes.len()
    }

    fn task_name(&self, task: usize) -> String {
        self.curriculum.tasks[task].name.clone()
    }

    fn set_task(&mut self, task: usize) -> Result<(), EnvError> {
        let &(m, inner) = self
            .routes
            .get(task)
            .ok_or_else(|| EnvError::TaskOutOfRange {
                env: self.curriculum.name.clone(),
                task,
                num_tasks: self.routes.len(),
            })?;
        self.members[m].set_task(inner)?;
        self.current = task;
        Ok(())
    }

    fn task(&self) -> usize {
        self.current
    }

    fn seed(&mut self, seed: u64) {
        for m in &mut self.members {
            m.seed(seed);
        }
    }

    fn reset(&mut self, obs: &mut [f32]) {
        let m = self.routes[self.current].0;
        self.members[m].reset(&mut obs[..self.inner_len]);
        self.finish_obs(obs);
    }

    fn step(&mut self, action: Action<'_>, obs: &mut [f32]) -> Step {
        let m = self.routes[self.current].0;
        let s = self.members[m].step(action, &mut obs[..self.inner_len]);
        self.finish_obs(obs);
        s
    }

    fn expert_action(&self) -> Option<usize> {
        self.member().expert_action()
    }

    fn render_ascii(&self) -> String {
        format!(
            "{} task {} ({}), label {}\n{}",
            self.curriculum.name,
            self.current,
            self.task_name(self.current),
            self.curriculum.label_of(self.current),
            self.member().render_ascii()
        )
    }

    fn render_rgb(&self) -> Image {
        self.member().render_rgb()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_curricula_parse_and_match_spec_sizes() {
        // SPEC §7 (K, label dim) and §2.1 (input widths 152, 156, 204, 157).
        let expected = [
            ("ct8", 8, 8, 152),
            ("ct12", 12, 12, 156),
            ("ct8md", 8, 60, 204),
            ("mg10", 10, 10, 157),
        ];
        for (name, k, label_dim, width) in expected {
            let c = Curriculum::builtin(name).unwrap();
            assert_eq!(c.tasks.len(), k, "{name}");
            assert_eq!(c.label_dim, label_dim, "{name}");
            let env = CurriculumEnv::new(c).unwrap();
            assert_eq!(env.obs_spec().len(), width, "{name}");
        }
    }

    #[test]
    fn minigrid_observations_are_rescaled_by_a_tenth_before_the_label() {
        let mut env = CurriculumEnv::new(Curriculum::builtin("mg10").unwrap()).unwrap();
        let mut obs = vec![0.0; env.obs_spec().len()];
        env.set_task(3).unwrap();
        env.reset(&mut obs);
        // The cell under the agent's view origin holds the wall encoding (2, 5, 0)
        // somewhere; every value is a multiple of 0.1 within [0, 1].
        assert!(obs[..147].iter().all(|&x| (0.0..=1.0).contains(&x)));
        assert!(obs[..147].contains(&((0.1f64 * 2.0) as f32)));
        assert_eq!(obs[147 + 3], 1.0);
        assert_eq!(env.obs_spec().high, 1.0);
    }

    #[test]
    fn ct8md_labels_are_built_before_filtering() {
        let c = Curriculum::builtin("ct8md").unwrap();
        let labels: Vec<usize> = (0..8).map(|k| c.label_of(k)).collect();
        assert_eq!(labels, [0, 1, 4, 5, 12, 13, 28, 29]);
    }

    #[test]
    fn label_is_appended_and_follows_the_task() {
        let mut env = CurriculumEnv::new(Curriculum::builtin("ct12").unwrap()).unwrap();
        let mut obs = vec![0.0; env.obs_spec().len()];
        for k in [0, 1, 7, 11] {
            env.set_task(k).unwrap();
            env.reset(&mut obs);
            let label = &obs[144..];
            assert_eq!(label.iter().sum::<f32>(), 1.0);
            assert_eq!(label[k], 1.0);
            env.step(Action::Discrete(0), &mut obs);
            assert_eq!(obs[144 + k], 1.0);
        }
    }

    #[test]
    fn bad_curricula_name_the_field() {
        let base = Curriculum::builtin("ct8").unwrap();
        let mut c = base.clone();
        c.tasks[3].env = "nope".into();
        let err = c.validate().unwrap_err().to_string();
        assert!(
            err.contains("tasks[3].env") && err.contains("nope"),
            "{err}"
        );

        let mut c = base.clone();
        c.tasks[2].label = Some(8);
        let err = c.validate().unwrap_err().to_string();
        assert!(err.contains("tasks[2].label") && err.contains('8'), "{err}");

        let mut c = base;
        c.tasks[0].task = 8;
        let err = CurriculumEnv::new(c).err().unwrap().to_string();
        assert!(err.contains("tasks[0].task"), "{err}");

        let err = Curriculum::from_toml("name = 'x'\nbogus = 1", "inline")
            .unwrap_err()
            .to_string();
        assert!(err.contains("bogus"), "{err}");
    }
}
