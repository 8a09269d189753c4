//! Run folders as the analysis commands see them: what is read from a folder's results store
//! ([`LoadedRun`]) and the paper's per-run metrics computed from it ([`RunMetrics`], SPEC
//! §8.3–8.5). Shared by `maskrl metrics` and `maskrl report`.
//!
//! Runs made with `--single-task K` are single-task-expert references: forward transfer of
//! task K in every lifelong run of the same curriculum is measured against them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ndarray::Array2;
use serde::Serialize;

use envs::{Action, Env, registry};
use evaluator::store::{
    BoundaryKind, EvalMatrix, Phase, Store, StoredRun, TaskBoundary, TrainPoint,
};
use learner::config::{MaskKindConfig, Method, RunConfig};
use stats::{CurvePoint, TepRule, Threshold};

/// One task's metrics in one run.
#[derive(Debug, Serialize)]
pub(crate) struct TaskMetrics {
    pub(crate) task: usize,
    pub(crate) name: String,
    /// The optimal return (the expert policy's), the 100% of time-to-X%; `None` where the
    /// environment has no expert (ProcGen), and then there is no time-to-X% either.
    pub(crate) optimal: Option<f64>,
    /// The task's eval mean at the last eval point.
    #[serde(rename = "final")]
    pub(crate) final_eval: f64,
    /// Steps from the task's start until its training curve reaches X% of optimal (nearest
    /// 10³), or `null` ("Fail").
    pub(crate) time_to_target: Option<u64>,
    /// `time_to_target` before rounding (the report averages seeds, then rounds).
    #[serde(skip)]
    pub(crate) time_to_target_steps: Option<u64>,
    /// Mean eval value during the task's own training window (SPEC §8.4 AUC_i).
    pub(crate) auc: Option<f64>,
    /// FT against the single-task reference run, when there is one.
    pub(crate) forward_transfer: Option<f64>,
}

/// One run's metrics.
#[derive(Debug, Serialize)]
pub(crate) struct RunMetrics {
    pub(crate) run: String,
    pub(crate) dir: PathBuf,
    pub(crate) curriculum: String,
    pub(crate) method: String,
    pub(crate) seed: u64,
    pub(crate) status: String,
    /// The task trained by a `--single-task` run.
    pub(crate) single_task: Option<usize>,
    pub(crate) eval_points: usize,
    pub(crate) tpot: Option<f64>,
    /// ProcGen: TPOT over the train tasks and over the test tasks apart, as appendix Table 10
    /// reports it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) tpot_train_test: Option<[f64; 2]>,
    pub(crate) tasks: Vec<TaskMetrics>,
    pub(crate) forward_transfer_mean: Option<f64>,
    /// This run's CORA cells (SPEC §8.6), normalised over the runs of its method given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub(crate) cora: Option<crate::report::cora::RunCora>,
}

/// What is read from one run folder.
pub(crate) struct LoadedRun {
    pub(crate) dir: PathBuf,
    pub(crate) stored: StoredRun,
    pub(crate) config: RunConfig,
    pub(crate) matrix: EvalMatrix,
    pub(crate) train: Vec<TrainPoint>,
    /// Task k → its training window `(start, end]` in global steps.
    pub(crate) windows: BTreeMap<usize, (u64, u64)>,
    /// Every training stint in the order trained: `(task, start, end)` in global steps, a
    /// stint still going ending at `u64::MAX` (revisits in later cycles are stints of their
    /// own, unlike `windows`).
    pub(crate) stints: Vec<(usize, u64, u64)>,
    /// Seconds of wall time per phase (learner and evaluator), empty for older stores.
    pub(crate) phases: Vec<(Phase, f64)>,
}

/// (curriculum, task) → the reference AUC of that task: the mean over the single-task runs of
/// it (one per seed).
pub(crate) type References = BTreeMap<(String, usize), f64>;

/// Reads one run folder (`DIR/results.sqlite`, one run per store).
pub(crate) fn load(dir: &Path) -> anyhow::Result<LoadedRun> {
    let db = dir.join("results.sqlite");
    if !db.is_file() {
        bail!("{}: no results.sqlite (is it a run folder?)", dir.display());
    }
    let store = Store::open_read_only(&db)?;
    let runs = store.runs()?;
    let stored = match runs.as_slice() {
        [one] => one.clone(),
        [] => bail!("{}: the store holds no run", db.display()),
        many => bail!(
            "{}: the store holds {} runs; expected one per run folder",
            db.display(),
            many.len()
        ),
    };
    let config = RunConfig::from_toml(&stored.info.config_toml)
        .map_err(|e| anyhow::anyhow!("{}: the stored config does not parse: {e}", db.display()))?;
    let run_id = stored.info.run_id.clone();
    let matrix = store.eval_matrix(&run_id)?;
    let train = store.train_points(&run_id)?;
    let boundaries = store.task_boundaries(&run_id)?;
    let phases = store.phase_seconds(&run_id)?;
    Ok(LoadedRun {
        dir: dir.to_path_buf(),
        stored,
        config,
        matrix,
        train,
        windows: task_windows(&boundaries),
        stints: stints(&boundaries),
        phases,
    })
}

/// A method as `--method` spells it, with its mask kind where that is not the paper's for the
/// curriculum (`-continuous` on CT/MG/ProcGen, `-binary` on CW10: its MASK RI_D).
pub(crate) fn method_label(config: &RunConfig) -> String {
    let name = match config.method {
        Method::Ppo => "ppo",
        Method::MaskRi => "mask-ri",
        Method::MaskLc => "mask-lc",
        Method::MaskBlc => "mask-blc",
        Method::EwcSh => "ewc-sh",
        Method::EwcMh => "ewc-mh",
        Method::OnlineEwc => "online-ewc",
        Method::Clear => "clear",
        Method::Pnc => "pnc",
    };
    let label = match (config.method, config.mask_kind) {
        (
            Method::Ppo
            | Method::EwcSh
            | Method::EwcMh
            | Method::OnlineEwc
            | Method::Clear
            | Method::Pnc,
            _,
        ) => name.to_owned(),
        (_, kind) if kind == config.paper_mask_kind() => name.to_owned(),
        (_, MaskKindConfig::Continuous) => format!("{name}-continuous"),
        (_, MaskKindConfig::Binary) => format!("{name}-binary"),
    };
    // Appendix G1 is a variant of LC/BLC, told apart from the paper's in names and tables.
    match (config.method, config.combine()) {
        (Method::MaskLc | Method::MaskBlc, nn::maskbank::Combine::RunningAverage) => {
            format!("{label}-ravg")
        }
        (Method::MaskLc | Method::MaskBlc, nn::maskbank::Combine::Templates { max }) => {
            format!("{label}-tpl{max}")
        }
        _ => label,
    }
}

/// The curve forward transfer takes its AUCs from (SPEC §8.4 leaves it unconfirmed).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, clap::ValueEnum)]
pub(crate) enum FtCurve {
    /// The continual-evaluation curve (greedy episodes on pinned snapshots).
    #[default]
    Eval,
    /// The training curve (mean return of the episodes that ended in each iteration).
    Train,
}

/// The metrics of every run, forward transfer measured against the single-task runs among
/// them on `ft_curve`. `fraction` is the X of time-to-X% of optimal.
pub(crate) fn metrics_of_all(
    loaded: &[LoadedRun],
    rule: TepRule,
    fraction: f64,
    ft_curve: FtCurve,
) -> anyhow::Result<Vec<RunMetrics>> {
    let references = references(loaded, ft_curve);
    let mut optimal_cache: BTreeMap<String, Vec<(String, Option<f64>)>> = BTreeMap::new();
    let mut all = Vec::new();
    for r in loaded {
        let curriculum = &r.config.curriculum;
        if !optimal_cache.contains_key(curriculum) {
            optimal_cache.insert(curriculum.clone(), optimal_returns(curriculum)?);
        }
        let tasks = &optimal_cache[curriculum];
        all.push(metrics_of(r, tasks, &references, rule, fraction, ft_curve)?);
    }
    Ok(all)
}

/// The reference AUCs of the single-task runs among `loaded`.
pub(crate) fn references(loaded: &[LoadedRun], ft_curve: FtCurve) -> References {
    let mut aucs: BTreeMap<(String, usize), Vec<f64>> = BTreeMap::new();
    for r in loaded {
        let Some(k) = r.config.single_task else {
            continue;
        };
        let auc = r.windows.get(&k).and_then(|&w| task_auc(r, k, w, ft_curve));
        if let Some(auc) = auc {
            let key = (r.config.curriculum.clone(), k);
            aucs.entry(key).or_default().push(auc);
        }
    }
    aucs.into_iter()
        .map(|(key, v)| (key, v.iter().sum::<f64>() / v.len() as f64))
        .collect()
}

/// Task k's training window `(start, end]` in global steps; a task still training ends at
/// `u64::MAX`.
fn task_windows(boundaries: &[TaskBoundary]) -> BTreeMap<usize, (u64, u64)> {
    let mut windows = BTreeMap::new();
    for b in boundaries {
        let entry = windows.entry(b.task_k as usize).or_insert((0, u64::MAX));
        match b.kind {
            BoundaryKind::Start => entry.0 = b.global_step,
            BoundaryKind::End => entry.1 = b.global_step,
        }
    }
    windows
}

/// The stints of `boundaries` (sorted by step, an end before a start at the same step).
fn stints(boundaries: &[TaskBoundary]) -> Vec<(usize, u64, u64)> {
    let mut stints: Vec<(usize, u64, u64)> = Vec::new();
    for b in boundaries {
        let task = b.task_k as usize;
        match b.kind {
            BoundaryKind::Start => stints.push((task, b.global_step, u64::MAX)),
            BoundaryKind::End => {
                if let Some(open) = stints
                    .iter_mut()
                    .rev()
                    .find(|s| s.0 == task && s.2 == u64::MAX)
                {
                    open.2 = b.global_step;
                }
            }
        }
    }
    stints
}

/// Each task's name and optimal return: one episode of the environment's expert policy
/// (`None` without one).
fn optimal_returns(curriculum: &str) -> anyhow::Result<Vec<(String, Option<f64>)>> {
    let mut env =
        registry::make(curriculum).with_context(|| format!("curriculum `{curriculum}`"))?;
    let mut obs = vec![0.0f32; env.obs_spec().len()];
    (0..env.num_tasks())
        .map(|k| {
            env.set_task(k)?;
            Ok((env.task_name(k), expert_return(env.as_mut(), &mut obs)?))
        })
        .collect()
}

fn expert_return(env: &mut dyn Env, obs: &mut [f32]) -> anyhow::Result<Option<f64>> {
    env.reset(obs);
    let mut ret = 0.0f64;
    for _ in 0..100_000 {
        let Some(a) = env.expert_action() else {
            return Ok(None);
        };
        let s = env.step(Action::Discrete(a), obs);
        ret += f64::from(s.reward);
        if s.done {
            return Ok(Some(ret));
        }
    }
    bail!("the expert episode did not end")
}

/// Task k's AUC over its window on `curve`.
fn task_auc(r: &LoadedRun, task: usize, window: (u64, u64), curve: FtCurve) -> Option<f64> {
    match curve {
        FtCurve::Eval => window_auc(&r.matrix, task, window),
        FtCurve::Train => {
            let points: Vec<CurvePoint> = r
                .train
                .iter()
                .filter(|p| p.task_k as usize == task)
                .filter_map(|p| {
                    p.episode_return_mean.map(|value| CurvePoint {
                        step: p.global_step,
                        value,
                    })
                })
                .collect();
            stats::window_auc(&points, window.0.saturating_add(1)..=window.1).ok()
        }
    }
}

/// Mean of task k's eval values over the eval points inside its window `(start, end]`.
fn window_auc(matrix: &EvalMatrix, task: usize, (start, end): (u64, u64)) -> Option<f64> {
    let curve: Vec<CurvePoint> = matrix
        .global_steps
        .iter()
        .zip(&matrix.means)
        .filter_map(|(&step, row)| row.get(task).map(|&value| CurvePoint { step, value }))
        .collect();
    stats::window_auc(&curve, start.saturating_add(1)..=end).ok()
}

fn metrics_of(
    r: &LoadedRun,
    tasks: &[(String, Option<f64>)],
    references: &References,
    rule: TepRule,
    fraction: f64,
    ft_curve: FtCurve,
) -> anyhow::Result<RunMetrics> {
    let m = &r.matrix;
    let single_task = r.config.single_task;
    let eval = (!m.means.is_empty())
        .then(|| Array2::from_shape_fn((m.means.len(), m.means[0].len()), |(e, k)| m.means[e][k]));
    let tpot = eval
        .as_ref()
        .map(|e| stats::total_eval_performance(e.view(), rule))
        .transpose()?;
    let tpot_train_test = match (&eval, r.config.curriculum.as_str(), single_task) {
        (Some(e), "procgen", None) => {
            let of = |train: bool| {
                let columns: Vec<usize> = (0..e.ncols())
                    .filter(|&k| envs::procgen::curriculum::is_train_task(k) == train)
                    .collect();
                stats::total_eval_performance(e.select(ndarray::Axis(1), &columns).view(), rule)
            };
            Some([of(true)?, of(false)?])
        }
        _ => None,
    };
    let mut out = Vec::new();
    for (k, (name, optimal)) in tasks.iter().enumerate() {
        let final_eval = m
            .means
            .last()
            .and_then(|row| row.get(k))
            .copied()
            .unwrap_or(0.0);
        let window = r.windows.get(&k).copied();
        let time_to_target_steps = match (window, *optimal) {
            (Some((start, end)), Some(optimal)) => {
                let curve: Vec<CurvePoint> = r
                    .train
                    .iter()
                    .filter(|p| p.task_k as usize == k)
                    .map(|p| CurvePoint {
                        step: p.global_step,
                        value: p.episode_return_mean.unwrap_or(0.0),
                    })
                    .collect();
                stats::time_to_threshold(&curve, start..=end, Threshold { fraction, optimal })?
            }
            _ => None,
        };
        let time_to_target = time_to_target_steps
            .map(|s| stats::round_steps(s, 1000))
            .transpose()?;
        let auc = window.and_then(|w| task_auc(r, k, w, ft_curve));
        let reference = references.get(&(r.config.curriculum.clone(), k));
        let forward_transfer = match (single_task, auc, reference) {
            (None, Some(auc), Some(&auc_ref)) => stats::forward_transfer(auc, auc_ref).ok(),
            _ => None,
        };
        out.push(TaskMetrics {
            task: k,
            name: name.clone(),
            optimal: *optimal,
            final_eval,
            time_to_target,
            time_to_target_steps,
            auc,
            forward_transfer,
        });
    }
    let fts: Vec<f64> = out.iter().filter_map(|t| t.forward_transfer).collect();
    let info = &r.stored.info;
    Ok(RunMetrics {
        run: info.run_id.clone(),
        dir: r.dir.clone(),
        curriculum: r.config.curriculum.clone(),
        method: info.method.clone(),
        seed: info.seed,
        status: r.stored.status.as_str().into(),
        single_task,
        eval_points: m.means.len(),
        tpot,
        tpot_train_test,
        forward_transfer_mean: (!fts.is_empty())
            .then(|| fts.iter().sum::<f64>() / fts.len() as f64),
        tasks: out,
        cora: None,
    })
}
