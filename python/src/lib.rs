//! `maskrl_envs._core`: maskrl's environments ([`envs`]) for Python, the same code the Rust
//! side runs. Observations cross as little-endian f32 bytes (`numpy.frombuffer` on the Python
//! side, no copy through lists); the Gymnasium classes live in `maskrl_envs/__init__.py`.

use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyBytes;

use envs::{Action, ActionSpec, EnvError};

fn value_error(e: EnvError) -> PyErr {
    match e {
        EnvError::TaskOutOfRange { .. } => PyIndexError::new_err(e.to_string()),
        e => PyValueError::new_err(e.to_string()),
    }
}

fn f32_bytes<'py>(py: Python<'py>, values: &[f32]) -> Bound<'py, PyBytes> {
    PyBytes::new(py, bytemuck::cast_slice(values))
}

/// `("discrete", n)` or `("continuous", dim, low, high)`.
fn action_tuple(spec: &ActionSpec) -> (String, usize, f32, f32) {
    match *spec {
        ActionSpec::Discrete(n) => ("discrete".into(), n, 0.0, 0.0),
        ActionSpec::Continuous { dim, low, high } => ("continuous".into(), dim, low, high),
    }
}

/// The width of one continuous action, or an error naming `what`.
fn check_continuous(spec: &ActionSpec, action: &[f32], what: &str) -> PyResult<()> {
    match *spec {
        ActionSpec::Continuous { dim, .. } if action.len() == dim => Ok(()),
        ActionSpec::Continuous { dim, .. } => Err(PyValueError::new_err(format!(
            "{what}: {} values, the action space has {dim}",
            action.len()
        ))),
        ActionSpec::Discrete(n) => Err(PyValueError::new_err(format!(
            "{what}: a continuous action for a discrete space of {n} actions"
        ))),
    }
}

fn check_discrete(spec: &ActionSpec, action: usize, what: &str) -> PyResult<()> {
    match *spec {
        ActionSpec::Discrete(n) if action < n => Ok(()),
        ActionSpec::Discrete(n) => Err(PyValueError::new_err(format!(
            "{what} = {action}: the action space is 0..{n}"
        ))),
        ActionSpec::Continuous { dim, .. } => Err(PyValueError::new_err(format!(
            "{what}: a discrete action for a continuous space of {dim} values"
        ))),
    }
}

/// One environment by its maskrl name (`maskrl envs list`).
#[pyclass(unsendable, module = "maskrl_envs._core")]
struct Env {
    inner: Box<dyn envs::Env>,
    obs: Vec<f32>,
}

#[pymethods]
impl Env {
    #[new]
    fn new(name: &str) -> PyResult<Self> {
        let inner = envs::registry::make(name).map_err(value_error)?;
        let obs = vec![0.0; inner.obs_spec().len()];
        Ok(Env { inner, obs })
    }

    /// A raw CT-graph from its JSON configuration (the original's config files, the golden
    /// vectors' `config`).
    #[staticmethod]
    fn ctgraph(config_json: &str) -> PyResult<Self> {
        let config: envs::ctgraph::CtGraphConfig = serde_json::from_str(config_json)
            .map_err(|e| PyValueError::new_err(format!("CT-graph config: {e}")))?;
        let inner: Box<dyn envs::Env> =
            Box::new(envs::ctgraph::CtGraph::new(config).map_err(value_error)?);
        let obs = vec![0.0; inner.obs_spec().len()];
        Ok(Env { inner, obs })
    }

    #[getter]
    fn obs_shape(&self) -> Vec<usize> {
        self.inner.obs_spec().shape.clone()
    }

    #[getter]
    fn obs_bounds(&self) -> (f32, f32) {
        let s = self.inner.obs_spec();
        (s.low, s.high)
    }

    #[getter]
    fn action(&self) -> (String, usize, f32, f32) {
        action_tuple(self.inner.action_spec())
    }

    #[getter]
    fn num_tasks(&self) -> usize {
        self.inner.num_tasks()
    }

    #[getter]
    fn task(&self) -> usize {
        self.inner.task()
    }

    fn task_name(&self, task: usize) -> String {
        self.inner.task_name(task)
    }

    /// Takes effect at the next `reset`.
    fn set_task(&mut self, task: usize) -> PyResult<()> {
        self.inner.set_task(task).map_err(value_error)
    }

    /// Reseeds the environment's streams, as the original's `seed(seed)`.
    fn seed(&mut self, seed: u64) {
        self.inner.seed(seed);
    }

    fn reset<'py>(&mut self, py: Python<'py>) -> Bound<'py, PyBytes> {
        self.inner.reset(&mut self.obs);
        f32_bytes(py, &self.obs)
    }

    /// `(obs, reward, done, truncated, success)`.
    fn step_discrete<'py>(
        &mut self,
        py: Python<'py>,
        action: usize,
    ) -> PyResult<(Bound<'py, PyBytes>, f32, bool, bool, bool)> {
        check_discrete(self.inner.action_spec(), action, "action")?;
        Ok(self.step_out(py, Action::Discrete(action)))
    }

    /// As `step_discrete`, for a continuous action.
    fn step_continuous<'py>(
        &mut self,
        py: Python<'py>,
        action: Vec<f32>,
    ) -> PyResult<(Bound<'py, PyBytes>, f32, bool, bool, bool)> {
        check_continuous(self.inner.action_spec(), &action, "action")?;
        Ok(self.step_out(py, Action::Continuous(&action)))
    }

    /// The optimal action where the environment knows one (CT-graph, Minigrid).
    fn expert_action(&self) -> Option<usize> {
        self.inner.expert_action()
    }

    fn render_ascii(&self) -> String {
        self.inner.render_ascii()
    }

    /// `(height, width, rgb bytes)`, row-major.
    fn render_rgb<'py>(&self, py: Python<'py>) -> (usize, usize, Bound<'py, PyBytes>) {
        let image = self.inner.render_rgb();
        (image.height, image.width, PyBytes::new(py, &image.rgb))
    }
}

impl Env {
    /// Steps with a checked `action`: `(obs, reward, done, truncated, success)`.
    fn step_out<'py>(
        &mut self,
        py: Python<'py>,
        action: Action<'_>,
    ) -> (Bound<'py, PyBytes>, f32, bool, bool, bool) {
        let s = self.inner.step(action, &mut self.obs);
        (
            f32_bytes(py, &self.obs),
            s.reward,
            s.done,
            s.truncated,
            s.success,
        )
    }
}

/// N environments of one name stepped together with automatic reset, seeded as maskrl's
/// actors seed theirs: environment i with `seed + i`, then switched to `task`.
#[pyclass(unsendable, module = "maskrl_envs._core")]
struct VecEnv {
    inner: envs::VecEnv,
    action: ActionSpec,
}

#[pymethods]
impl VecEnv {
    #[new]
    fn new(name: &str, num_envs: usize, seed: u64, task: usize) -> PyResult<Self> {
        if num_envs == 0 {
            return Err(PyValueError::new_err(
                "num_envs = 0: at least one environment",
            ));
        }
        let envs = (0..num_envs)
            .map(|_| envs::registry::make(name))
            .collect::<Result<Vec<_>, _>>()
            .map_err(value_error)?;
        let action = envs[0].action_spec().clone();
        let mut inner = envs::VecEnv::new(envs, seed).keep_final_obs();
        inner.set_task(task).map_err(value_error)?;
        Ok(VecEnv { inner, action })
    }

    #[getter]
    fn num_envs(&self) -> usize {
        self.inner.len()
    }

    #[getter]
    fn obs_shape(&self) -> Vec<usize> {
        self.inner.envs()[0].obs_spec().shape.clone()
    }

    #[getter]
    fn obs_bounds(&self) -> (f32, f32) {
        let s = self.inner.envs()[0].obs_spec();
        (s.low, s.high)
    }

    #[getter]
    fn action(&self) -> (String, usize, f32, f32) {
        action_tuple(&self.action)
    }

    #[getter]
    fn num_tasks(&self) -> usize {
        self.inner.envs()[0].num_tasks()
    }

    fn obs<'py>(&self, py: Python<'py>) -> Bound<'py, PyBytes> {
        f32_bytes(py, self.inner.obs())
    }

    /// Switches every environment to `task` and starts new episodes.
    fn set_task(&mut self, task: usize) -> PyResult<()> {
        self.inner.set_task(task).map_err(value_error)
    }

    /// `(obs, rewards, dones, truncateds, final_obs, episode_returns, episode_lengths,
    /// episode_successes)`; the last three are `None` where no episode ended.
    #[allow(clippy::type_complexity)]
    fn step_discrete<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<usize>,
    ) -> PyResult<StepOut<'py>> {
        if actions.len() != self.inner.len() {
            return Err(PyValueError::new_err(format!(
                "actions: {} for {} environments",
                actions.len(),
                self.inner.len()
            )));
        }
        for (i, &a) in actions.iter().enumerate() {
            check_discrete(&self.action, a, &format!("actions[{i}]"))?;
        }
        self.inner.step_discrete(&actions);
        Ok(self.step_out(py))
    }

    /// As `step_discrete`, with `[n][dim]` actions flattened row-major.
    fn step_continuous<'py>(
        &mut self,
        py: Python<'py>,
        actions: Vec<f32>,
    ) -> PyResult<StepOut<'py>> {
        let n = self.inner.len();
        let dim = actions.len() / n;
        if dim * n != actions.len() {
            return Err(PyValueError::new_err(format!(
                "actions: {} values do not split into {n} environments",
                actions.len()
            )));
        }
        check_continuous(&self.action, &actions[..dim], "actions[0]")?;
        self.inner.step_continuous(&actions);
        Ok(self.step_out(py))
    }
}

type StepOut<'py> = (
    Bound<'py, PyBytes>,
    Vec<f32>,
    Vec<bool>,
    Vec<bool>,
    Bound<'py, PyBytes>,
    Vec<Option<f32>>,
    Vec<Option<u32>>,
    Vec<Option<bool>>,
);

impl VecEnv {
    fn step_out<'py>(&self, py: Python<'py>) -> StepOut<'py> {
        let steps = self.inner.last_steps();
        (
            f32_bytes(py, self.inner.obs()),
            steps.iter().map(|s| s.reward).collect(),
            steps.iter().map(|s| s.done).collect(),
            steps.iter().map(|s| s.truncated).collect(),
            f32_bytes(py, self.inner.final_obs().expect("kept at construction")),
            steps.iter().map(|s| s.episode_return).collect(),
            steps.iter().map(|s| s.episode_len).collect(),
            steps.iter().map(|s| s.episode_success).collect(),
        )
    }
}

/// The environment names `make` accepts, with descriptions.
#[pyfunction]
fn names() -> Vec<(String, String)> {
    envs::registry::list()
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<Env>()?;
    m.add_class::<VecEnv>()?;
    m.add_function(wrap_pyfunction!(names, m)?)?;
    Ok(())
}
