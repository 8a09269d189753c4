//! `maskrl metrics RUN_DIR...`: the paper's metrics of finished (or running) runs, read from
//! their results stores (SPEC §8.3–8.5).
//!
//! Runs made with `--single-task K` are single-task-expert references: forward transfer of
//! task K in every lifelong run of the same curriculum is measured against them.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use ndarray::Array2;
use serde::Serialize;

use envs::{Action, Env, registry};
use evaluator::store::{BoundaryKind, EvalMatrix, Store, StoredRun, TaskBoundary, TrainPoint};
use learner::config::RunConfig;
use stats::{CurvePoint, TepRule, Threshold};

#[derive(clap::Args)]
pub struct MetricsArgs {
    /// Run folders (each holds `results.sqlite`); single-task runs among them are references.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// One JSON object per run instead of tables.
    #[arg(long)]
    json: bool,
    /// How TPOT adds up the eval points: `sum` (mask-lrl's code) or `trapz`.
    #[arg(long, default_value = "sum", value_parser = ["sum", "trapz"])]
    tep: String,
    /// The X of time-to-X% of optimal, as a fraction (0.75 for CT-graph and Minigrid).
    #[arg(long, default_value_t = 0.75)]
    threshold: f64,
}

/// One task's metrics in one run.
#[derive(Debug, Serialize)]
struct TaskMetrics {
    task: usize,
    name: String,
    /// The optimal return (the expert policy's), the 100% of time-to-X%.
    optimal: f64,
    /// The task's eval mean at the last eval point.
    #[serde(rename = "final")]
    final_eval: f64,
    /// Steps from the task's start until its training curve reaches X% of optimal (nearest
    /// 10³), or `null` ("Fail").
    time_to_target: Option<u64>,
    /// Mean eval value during the task's own training window (SPEC §8.4 AUC_i).
    auc: Option<f64>,
    /// FT against the single-task reference run, when there is one.
    forward_transfer: Option<f64>,
}

/// One run's metrics.
#[derive(Debug, Serialize)]
struct RunMetrics {
    run: String,
    dir: PathBuf,
    curriculum: String,
    method: String,
    seed: u64,
    status: String,
    /// The task trained by a `--single-task` run.
    single_task: Option<usize>,
    eval_points: usize,
    tpot: Option<f64>,
    tasks: Vec<TaskMetrics>,
    forward_transfer_mean: Option<f64>,
}

/// What is read from one run folder.
struct LoadedRun {
    dir: PathBuf,
    stored: StoredRun,
    curriculum: String,
    matrix: EvalMatrix,
    train: Vec<TrainPoint>,
    windows: BTreeMap<usize, (u64, u64)>,
}

pub fn run(args: MetricsArgs) -> anyhow::Result<()> {
    if !(args.threshold > 0.0 && args.threshold <= 1.0) {
        bail!(
            "--threshold {}: expected a fraction of optimal in (0, 1]",
            args.threshold
        );
    }
    let rule = if args.tep == "trapz" {
        TepRule::Trapz
    } else {
        TepRule::Sum
    };
    let loaded: Vec<LoadedRun> = args
        .runs
        .iter()
        .map(|d| load(d))
        .collect::<anyhow::Result<_>>()?;
    // References: (curriculum, task) → AUC of that task in its single-task run.
    let mut references: BTreeMap<(String, usize), f64> = BTreeMap::new();
    for r in loaded.iter().filter(|r| r.windows.len() == 1) {
        let (&k, &window) = r.windows.iter().next().expect("one window");
        if let Some(auc) = window_auc(&r.matrix, k, window) {
            references.insert((r.curriculum.clone(), k), auc);
        }
    }
    let mut optimal_cache: BTreeMap<String, Vec<(String, f64)>> = BTreeMap::new();
    let mut all = Vec::new();
    for r in &loaded {
        if !optimal_cache.contains_key(&r.curriculum) {
            optimal_cache.insert(r.curriculum.clone(), optimal_returns(&r.curriculum)?);
        }
        let tasks = &optimal_cache[&r.curriculum];
        all.push(metrics_of(r, tasks, &references, rule, args.threshold)?);
    }
    if args.json {
        for m in &all {
            println!("{}", serde_json::to_string(m)?);
        }
    } else {
        for m in &all {
            print_table(m, args.threshold);
        }
    }
    Ok(())
}

fn load(dir: &Path) -> anyhow::Result<LoadedRun> {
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
    let cfg = RunConfig::from_toml(&stored.info.config_toml)
        .map_err(|e| anyhow::anyhow!("{}: the stored config does not parse: {e}", db.display()))?;
    let run_id = stored.info.run_id.clone();
    let matrix = store.eval_matrix(&run_id)?;
    let train = store.train_points(&run_id)?;
    let windows = task_windows(&store.task_boundaries(&run_id)?);
    Ok(LoadedRun {
        dir: dir.to_path_buf(),
        stored,
        curriculum: cfg.curriculum,
        matrix,
        train,
        windows,
    })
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

/// Each task's name and optimal return: one episode of the environment's expert policy.
fn optimal_returns(curriculum: &str) -> anyhow::Result<Vec<(String, f64)>> {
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

fn expert_return(env: &mut dyn Env, obs: &mut [f32]) -> anyhow::Result<f64> {
    env.reset(obs);
    let mut ret = 0.0f64;
    for _ in 0..100_000 {
        let Some(a) = env.expert_action() else {
            bail!("the environment has no expert policy, so its optimal return is unknown");
        };
        let s = env.step(Action::Discrete(a), obs);
        ret += f64::from(s.reward);
        if s.done {
            return Ok(ret);
        }
    }
    bail!("the expert episode did not end")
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
    tasks: &[(String, f64)],
    references: &BTreeMap<(String, usize), f64>,
    rule: TepRule,
    fraction: f64,
) -> anyhow::Result<RunMetrics> {
    let m = &r.matrix;
    let single_task = (r.windows.len() == 1).then(|| *r.windows.keys().next().expect("one"));
    let eval = (!m.means.is_empty())
        .then(|| Array2::from_shape_fn((m.means.len(), m.means[0].len()), |(e, k)| m.means[e][k]));
    let tpot = eval
        .as_ref()
        .map(|e| stats::total_eval_performance(e.view(), rule))
        .transpose()?;
    let mut out = Vec::new();
    for (k, (name, optimal)) in tasks.iter().enumerate() {
        let final_eval = m
            .means
            .last()
            .and_then(|row| row.get(k))
            .copied()
            .unwrap_or(0.0);
        let window = r.windows.get(&k).copied();
        let time_to_target = match window {
            Some((start, end)) => {
                let curve: Vec<CurvePoint> = r
                    .train
                    .iter()
                    .filter(|p| p.task_k as usize == k)
                    .map(|p| CurvePoint {
                        step: p.global_step,
                        value: p.episode_return_mean.unwrap_or(0.0),
                    })
                    .collect();
                let reached = stats::time_to_threshold(
                    &curve,
                    start..=end,
                    Threshold {
                        fraction,
                        optimal: *optimal,
                    },
                )?;
                reached.map(|s| stats::round_steps(s, 1000)).transpose()?
            }
            None => None,
        };
        let auc = window.and_then(|w| window_auc(m, k, w));
        let forward_transfer = match (single_task, auc, references.get(&(r.curriculum.clone(), k)))
        {
            (None, Some(auc), Some(&auc_ref)) => stats::forward_transfer(auc, auc_ref).ok(),
            _ => None,
        };
        out.push(TaskMetrics {
            task: k,
            name: name.clone(),
            optimal: *optimal,
            final_eval,
            time_to_target,
            auc,
            forward_transfer,
        });
    }
    let fts: Vec<f64> = out.iter().filter_map(|t| t.forward_transfer).collect();
    let info = &r.stored.info;
    Ok(RunMetrics {
        run: info.run_id.clone(),
        dir: r.dir.clone(),
        curriculum: r.curriculum.clone(),
        method: info.method.clone(),
        seed: info.seed,
        status: r.stored.status.as_str().into(),
        single_task,
        eval_points: m.means.len(),
        tpot,
        forward_transfer_mean: (!fts.is_empty())
            .then(|| fts.iter().sum::<f64>() / fts.len() as f64),
        tasks: out,
    })
}

fn print_table(m: &RunMetrics, fraction: f64) {
    let opt = |v: Option<f64>, p: usize| v.map_or("-".to_owned(), |v| format!("{v:.p$}"));
    println!(
        "{} ({}, {}, seed {}, {}{}): {} eval points, TPOT {}",
        m.run,
        m.curriculum,
        m.method,
        m.seed,
        m.status,
        m.single_task
            .map_or(String::new(), |k| format!(", single task {k}")),
        m.eval_points,
        opt(m.tpot, 2)
    );
    let pct = (fraction * 100.0).round();
    println!(
        "  {:<4} {:<40} {:>7} {:>7} {:>12} {:>7} {:>8}",
        "task",
        "name",
        "optimal",
        "final",
        format!("to {pct}%"),
        "AUC",
        "FT"
    );
    for t in &m.tasks {
        println!(
            "  {:<4} {:<40} {:>7.3} {:>7.3} {:>12} {:>7} {:>8}",
            t.task,
            t.name,
            t.optimal,
            t.final_eval,
            t.time_to_target
                .map_or("Fail".to_owned(), |s| s.to_string()),
            opt(t.auc, 3),
            opt(t.forward_transfer, 3)
        );
    }
    let mean_final =
        m.tasks.iter().map(|t| t.final_eval).sum::<f64>() / m.tasks.len().max(1) as f64;
    println!(
        "  mean final {mean_final:.3}, mean FT {}",
        opt(m.forward_transfer_mean, 3)
    );
}
