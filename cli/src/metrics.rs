//! `maskrl metrics RUN_DIR...`: the paper's metrics of finished (or running) runs, read from
//! their results stores (SPEC §8.3–8.5).
//!
//! Runs made with `--single-task K` are single-task-expert references: forward transfer of
//! task K in every lifelong run of the same curriculum is measured against them (the mean of
//! their AUCs where several seeds of one reference are given). The computation lives in
//! [`crate::report::runs`], shared with `maskrl report`.

use std::path::PathBuf;

use anyhow::bail;

use stats::TepRule;

use crate::report::cora::{self, CoraGroup};
use crate::report::runs::{self, LoadedRun, RunMetrics};
use crate::report::table::Format;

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
    /// The curve forward transfer's AUCs come from: `eval` (continual evaluation) or `train`.
    #[arg(long, value_enum, default_value_t)]
    ft_curve: runs::FtCurve,
    /// CORA's zero-shot transfer and forgetting matrices for every curriculum, not only those
    /// with untrained test tasks (ProcGen), where they are always given.
    #[arg(long)]
    cora: bool,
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
        .map(|d| runs::load(d))
        .collect::<anyhow::Result<_>>()?;
    let mut all = runs::metrics_of_all(&loaded, rule, args.threshold, args.ft_curve)?;
    let groups = cora_groups(&loaded, &mut all, args.cora)?;
    if args.json {
        for m in &all {
            println!("{}", serde_json::to_string(m)?);
        }
    } else {
        for m in &all {
            print_table(m, args.threshold);
        }
        for g in &groups {
            for table in g.tables() {
                println!("\n{}", table.render(Format::Text).trim_end());
            }
        }
    }
    Ok(())
}

/// CORA's matrices per curriculum and method (the normalisation is over a method's runs),
/// each run's cells attached to its metrics. Curricula without test tasks only when `all`.
fn cora_groups(
    loaded: &[LoadedRun],
    metrics: &mut [RunMetrics],
    all: bool,
) -> anyhow::Result<Vec<CoraGroup>> {
    let mut members: Vec<((String, String), Vec<usize>)> = Vec::new();
    for (i, r) in loaded.iter().enumerate() {
        let key = (r.config.curriculum.clone(), runs::method_label(&r.config));
        match members.iter_mut().find(|(k, _)| *k == key) {
            Some((_, v)) => v.push(i),
            None => members.push((key, vec![i])),
        }
    }
    let mut groups = Vec::new();
    for (_, indices) in members {
        // Single-task runs are references, not part of a method's lifelong runs.
        let lifelong: Vec<usize> = indices
            .into_iter()
            .filter(|&i| loaded[i].config.single_task.is_none())
            .collect();
        let Some(&first) = lifelong.first() else {
            continue;
        };
        let names: Vec<String> = metrics[first]
            .tasks
            .iter()
            .map(|t| t.name.clone())
            .collect();
        let wanted = cora::Layout::of(&loaded[first].config, names.len())
            .is_some_and(|l| all || l.has_test_tasks());
        if !wanted {
            continue;
        }
        let runs: Vec<&LoadedRun> = lifelong.iter().map(|&i| &loaded[i]).collect();
        let Some(group) = cora::of_runs(&runs, &names)? else {
            continue;
        };
        for (k, &i) in lifelong.iter().enumerate() {
            metrics[i].cora = Some(group.run(k));
        }
        groups.push(group);
    }
    Ok(groups)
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
            "  {:<4} {:<40} {:>7} {:>7.3} {:>12} {:>7} {:>8}",
            t.task,
            t.name,
            opt(t.optimal, 3),
            t.final_eval,
            match (t.optimal, t.time_to_target) {
                (None, _) => "-".to_owned(),
                (Some(_), None) => "Fail".to_owned(),
                (Some(_), Some(s)) => s.to_string(),
            },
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
