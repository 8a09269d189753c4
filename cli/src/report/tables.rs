//! `maskrl report tables`: per curriculum, the appendix's per-task tables over seeds: forward
//! transfer (Tables 19–23), time to X% of optimal (Tables 25–29), final performance, and
//! TPOT mean ± std; for ProcGen, CORA's zero-shot transfer and forgetting matrices per method
//! (appendix Table 24).

use anyhow::bail;

use super::table::{Cell, Format, Table, mean_and_std, mean_std};
use super::{CurriculumRuns, MethodRuns, RunsArgs};
use crate::report::runs::TaskMetrics;
use evaluator::store::Phase;

#[derive(clap::Args)]
pub struct TablesArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// Markdown tables instead of aligned text.
    #[arg(long)]
    markdown: bool,
    /// The X of time-to-X% of optimal, as a fraction (0.75 for CT-graph and Minigrid).
    #[arg(long, default_value_t = 0.75)]
    threshold: f64,
    /// How TPOT adds up the eval points: `sum` (mask-lrl's code) or `trapz`.
    #[arg(long, default_value = "sum", value_parser = ["sum", "trapz"])]
    tep: String,
}

pub(super) fn run(args: TablesArgs) -> anyhow::Result<usize> {
    if !(args.threshold > 0.0 && args.threshold <= 1.0) {
        bail!(
            "--threshold {}: expected a fraction of optimal in (0, 1]",
            args.threshold
        );
    }
    let collection = super::collect(&args.runs, super::tep_rule(&args.tep), args.threshold)?;
    if collection.curricula.is_empty() {
        bail!("only single-task reference runs were given: there is no method to tabulate");
    }
    let format = if args.markdown {
        Format::Markdown
    } else {
        Format::Text
    };
    let mut out = String::new();
    for (i, c) in collection.curricula.iter().enumerate() {
        if i > 0 {
            out.push('\n');
        }
        out.push_str(&format!(
            "{}\n{}\n",
            c.summary(),
            super::task_legend(&c.task_names)
        ));
        // Without an expert (ProcGen) there is no optimal return to reach a fraction of.
        let has_optimal = c
            .methods
            .iter()
            .flat_map(|m| &m.runs)
            .all(|r| r.metrics.tasks.iter().all(|t| t.optimal.is_some()));
        for table in [
            Some(tpot(c)),
            wall_time(c),
            Some(final_performance(c)),
            has_optimal.then(|| time_to_target(c, args.threshold)),
        ]
        .into_iter()
        .flatten()
        {
            out.push('\n');
            out.push_str(&table.render(format));
        }
        out.push('\n');
        match forward_transfer(c) {
            Some(table) => out.push_str(&table.render(format)),
            None => out.push_str(&super::no_forward_transfer(c.n_references)),
        }
        for table in cora_tables(c)? {
            out.push('\n');
            out.push_str(&table.render(format));
        }
    }
    print!("{out}");
    Ok(collection.n_skipped)
}

/// CORA's matrices of each method, where the curriculum has test tasks (ProcGen).
fn cora_tables(c: &CurriculumRuns) -> anyhow::Result<Vec<Table>> {
    let mut tables = Vec::new();
    for m in &c.methods {
        let first = &m.runs[0].loaded;
        let has_test_tasks = crate::report::cora::Layout::of(&first.config, c.task_names.len())
            .is_some_and(|l| l.has_test_tasks());
        if !has_test_tasks {
            continue;
        }
        let runs: Vec<_> = m.runs.iter().map(|r| &r.loaded).collect();
        if let Some(group) = crate::report::cora::of_runs(&runs, &c.task_names)? {
            tables.extend(group.tables());
        }
    }
    Ok(tables)
}

/// Columns `method`, `1`..`K`, `Avg`.
fn task_header(c: &CurriculumRuns) -> Vec<String> {
    let mut header = vec!["method".to_owned()];
    header.extend((1..=c.task_names.len()).map(|k| k.to_string()));
    header.push("Avg".to_owned());
    header
}

/// For each task, the values of the runs that have one.
fn per_task(
    m: &MethodRuns,
    n_tasks: usize,
    f: impl Fn(&TaskMetrics) -> Option<f64>,
) -> Vec<Vec<f64>> {
    (0..n_tasks)
        .map(|k| {
            m.runs
                .iter()
                .filter_map(|r| r.metrics.tasks.get(k).and_then(&f))
                .collect()
        })
        .collect()
}

fn tpot(c: &CurriculumRuns) -> Table {
    let header = vec!["method".to_owned(), "n".to_owned(), "TPOT".to_owned()];
    let mut table = Table::new(
        "Total evaluation performance (TPOT, SPEC §8.3), mean ± std over seeds",
        header,
    );
    for m in &c.methods {
        let values: Vec<f64> = m.runs.iter().filter_map(|r| r.metrics.tpot).collect();
        table.rows.push(vec![
            Cell::plain(m.method.clone()),
            Cell::plain(values.len().to_string()),
            Cell::plain(mean_std(&values, 2)),
        ]);
    }
    one_seed_note(c, &mut table);
    table
}

/// Where the runs' time went: the learner's wall time split by phase, and the evaluator's
/// busy time beside it; `None` when no run recorded its phases (stores before version 2).
fn wall_time(c: &CurriculumRuns) -> Option<Table> {
    let learner = [
        Phase::Rollout,
        Phase::Update,
        Phase::EvalWait,
        Phase::Bookkeeping,
    ];
    let mut header = vec!["method".to_owned(), "n".to_owned(), "learner s".to_owned()];
    header.extend(learner.iter().map(|p| format!("{} %", p.as_str())));
    header.push("evaluator s".to_owned());
    let mut table = Table::new(
        "Wall time per run: the learner's phases (% of its time) and the evaluator's busy \
         time, mean over seeds",
        header,
    );
    for m in &c.methods {
        let runs: Vec<&[(Phase, f64)]> = m
            .runs
            .iter()
            .map(|r| r.loaded.phases.as_slice())
            .filter(|p| !p.is_empty())
            .collect();
        if runs.is_empty() {
            continue;
        }
        let of = |phases: &[(Phase, f64)], p: Phase| {
            phases
                .iter()
                .find(|(q, _)| *q == p)
                .map_or(0.0, |(_, s)| *s)
        };
        let totals: Vec<f64> = runs
            .iter()
            .map(|r| learner.iter().map(|&p| of(r, p)).sum())
            .collect();
        let all: f64 = totals.iter().sum();
        let mut row = vec![
            Cell::plain(m.method.clone()),
            Cell::plain(runs.len().to_string()),
            Cell::plain(mean_std(&totals, 1)),
        ];
        for &p in &learner {
            let share = runs.iter().map(|r| of(r, p)).sum::<f64>() / all.max(f64::MIN_POSITIVE);
            row.push(Cell::plain(format!("{:.1}", 100.0 * share)));
        }
        let eval: Vec<f64> = runs.iter().map(|r| of(r, Phase::Eval)).collect();
        row.push(Cell::plain(mean_std(&eval, 1)));
        table.rows.push(row);
    }
    table.notes.push(
        "rollout: waiting for the actors; update: batches, gradient steps and task-end work \
         (EWC's Fisher pass); eval wait: a task end waiting for its eval points; bookkeeping: \
         the rest (publishing, snapshots, records, checkpoints). The evaluator runs beside \
         the learner, so its time overlaps the learner's"
            .into(),
    );
    (!table.rows.is_empty()).then_some(table)
}

fn final_performance(c: &CurriculumRuns) -> Table {
    let n_tasks = c.task_names.len();
    let mut table = Table::new(
        "Final performance (each task's eval value at the last eval point), mean ± std over seeds",
        task_header(c),
    );
    for m in &c.methods {
        let mut row = vec![Cell::plain(m.method.clone())];
        for values in per_task(m, n_tasks, |t| Some(t.final_eval)) {
            row.push(Cell::plain(mean_std(&values, 2)));
        }
        // Avg: each run's mean over tasks, then mean ± std over runs.
        let avgs: Vec<f64> = m
            .runs
            .iter()
            .map(|r| {
                let t = &r.metrics.tasks;
                t.iter().map(|t| t.final_eval).sum::<f64>() / t.len().max(1) as f64
            })
            .collect();
        row.push(Cell::plain(mean_std(&avgs, 2)));
        table.rows.push(row);
    }
    one_seed_note(c, &mut table);
    table
}

fn time_to_target(c: &CurriculumRuns, fraction: f64) -> Table {
    let n_tasks = c.task_names.len();
    let pct = (fraction * 100.0).round();
    let mut table = Table::new(
        format!(
            "Training steps to reach {pct}% of optimal (SPEC §8.5), ×10³ steps from the task's \
             start, mean over seeds"
        ),
        task_header(c),
    );
    for m in &c.methods {
        let mut row = vec![Cell::plain(m.method.clone())];
        // Per task: the seeds' mean, or Fail if any seed never reached the level.
        let means: Vec<Option<f64>> = (0..n_tasks)
            .map(|k| {
                let times: Option<Vec<f64>> = m
                    .runs
                    .iter()
                    .map(|r| {
                        r.metrics
                            .tasks
                            .get(k)
                            .and_then(|t| t.time_to_target_steps)
                            .map(|s| s as f64)
                    })
                    .collect();
                times.map(|t| t.iter().sum::<f64>() / t.len() as f64)
            })
            .collect();
        row.extend(means.iter().map(|&t| Cell::plain(kilo_steps(t))));
        let avg: Option<Vec<f64>> = means.iter().copied().collect();
        let avg = avg.map(|t| t.iter().sum::<f64>() / t.len().max(1) as f64);
        row.push(Cell::plain(kilo_steps(avg)));
        table.rows.push(row);
    }
    table.notes.push(
        "Fail: some seed's training curve never reached the level within the task; Avg is \
         the mean over tasks, Fail if any task fails; rounded to the nearest 10³ steps"
            .to_owned(),
    );
    table
}

fn forward_transfer(c: &CurriculumRuns) -> Option<Table> {
    let n_tasks = c.task_names.len();
    let mut table = Table::new(
        "Forward transfer per task (SPEC §8.4), mean over seeds",
        task_header(c),
    );
    let mut any = false;
    for m in &c.methods {
        let mut row = vec![Cell::plain(m.method.clone())];
        let task_means: Vec<Option<f64>> = per_task(m, n_tasks, |t| t.forward_transfer)
            .iter()
            .map(|v| mean_and_std(v).map(|(mean, _)| mean))
            .collect();
        row.extend(
            task_means
                .iter()
                .map(|t| Cell::plain(t.map_or("-".to_owned(), |v| format!("{v:.2}")))),
        );
        let known: Vec<f64> = task_means.iter().flatten().copied().collect();
        any |= !known.is_empty();
        let avg = mean_and_std(&known).map(|(mean, _)| mean);
        row.push(Cell::plain(
            avg.map_or("-".to_owned(), |v| format!("{v:.2}")),
        ));
        table.rows.push(row);
    }
    table.notes.push(format!(
        "FT_i = (AUC_i − AUC_i^ref) / (1 − AUC_i^ref) against {} single-task reference run(s); \
         -: no reference for that task, or FT undefined (reference AUC 1); Avg: the mean over \
         the tasks with a value",
        c.n_references
    ));
    any.then_some(table)
}

/// `12000.4` steps → `12`; `None` → `Fail`.
fn kilo_steps(steps: Option<f64>) -> String {
    steps.map_or("Fail".to_owned(), |s| format!("{}", (s / 1000.0).round()))
}

fn one_seed_note(c: &CurriculumRuns, table: &mut Table) {
    if c.methods.iter().any(|m| m.runs.len() == 1) {
        let note = "a method with one seed shows its value alone (no std)";
        table.notes.push(note.to_owned());
    }
}

#[cfg(test)]
mod tests {
    use super::super::fixture::{collection, run};
    use super::*;

    #[test]
    fn seeds_average_and_fail_propagates() {
        let c = collection(
            vec![
                run("ct8", "mask-lc", 1, 700.0, &[Some(0.5), None], Some(8000)),
                run("ct8", "mask-lc", 2, 712.0, &[Some(0.7), None], Some(9000)),
                run("ct8", "ppo", 1, 150.0, &[Some(0.1), None], None),
            ],
            1,
        );
        let c = &c.curricula[0];
        let got: String = [
            tpot(c),
            final_performance(c),
            time_to_target(c, 0.75),
            forward_transfer(c).expect("mask-lc and ppo have FT for task 1"),
        ]
        .iter()
        .map(|t| t.render(Format::Text))
        .collect();
        let want = r#"Total evaluation performance (TPOT, SPEC §8.3), mean ± std over seeds
method   n           TPOT
ppo      1         150.00
mask-lc  2  706.00 ± 8.49
  a method with one seed shows its value alone (no std)
Final performance (each task's eval value at the last eval point), mean ± std over seeds
method             1            2          Avg
ppo             1.00         1.00         1.00
mask-lc  1.00 ± 0.00  1.00 ± 0.00  1.00 ± 0.00
  a method with one seed shows its value alone (no std)
Training steps to reach 75% of optimal (SPEC §8.5), ×10³ steps from the task's start, mean over seeds
method      1     2   Avg
ppo      Fail  Fail  Fail
mask-lc     9     9     9
  Fail: some seed's training curve never reached the level within the task; Avg is the mean over tasks, Fail if any task fails; rounded to the nearest 10³ steps
Forward transfer per task (SPEC §8.4), mean over seeds
method      1  2   Avg
ppo      0.10  -  0.10
mask-lc  0.60  -  0.60
  FT_i = (AUC_i − AUC_i^ref) / (1 − AUC_i^ref) against 1 single-task reference run(s); -: no reference for that task, or FT undefined (reference AUC 1); Avg: the mean over the tasks with a value
"#;
        assert_eq!(got, want, "\n{got}");
    }
}
