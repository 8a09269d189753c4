//! CORA's isolated zero-shot forward transfer and isolated forgetting matrices of lifelong
//! runs (SPEC §8.6), for `maskrl metrics` and `maskrl report tables`.
//!
//! The rows are the tasks the curves come from: a trained task's untrained twin where the
//! curriculum has one (ProcGen's test task of each game: the task of the same mask slot that
//! is not trained), else the trained task itself. The columns are the trained tasks, in
//! training order; the runs' stints, read from their task boundaries, are the regions. The
//! numbers come from [`stats::cora`].

use anyhow::bail;
use serde::Serialize;

use learner::config::RunConfig;
use stats::CurvePoint;
use stats::cora::{CoraConfig, CoraMatrix, CoraRun, CoraTables, MeanSem};

use crate::report::runs::LoadedRun;
use crate::report::table::{Cell, Table};

/// Which curriculum tasks are CORA's columns and rows.
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Layout {
    /// The trained tasks in training order (the impactors).
    pub(crate) trained: Vec<usize>,
    /// Per trained task, the task whose eval curve is its row.
    pub(crate) affected: Vec<usize>,
}

impl Layout {
    /// The layout of a lifelong run of `n_tasks` curriculum tasks; `None` for a single-task
    /// run or fewer than two trained tasks (no impactor besides the task itself).
    pub(crate) fn of(config: &RunConfig, n_tasks: usize) -> Option<Self> {
        if config.single_task.is_some() {
            return None;
        }
        let trained: Vec<usize> = config
            .train_tasks
            .clone()
            .unwrap_or_else(|| (0..n_tasks).collect());
        if trained.len() < 2 {
            return None;
        }
        let slot = |t: usize| config.mask_slots.as_ref().map_or(t, |s| s[t]);
        let affected = trained
            .iter()
            .map(|&t| {
                (0..n_tasks)
                    .find(|&o| o != t && !trained.contains(&o) && slot(o) == slot(t))
                    .unwrap_or(t)
            })
            .collect();
        Some(Self { trained, affected })
    }

    /// Whether the rows are untrained twins (ProcGen's test tasks), where CORA's metrics are
    /// the paper's; elsewhere they are only printed on request.
    pub(crate) fn has_test_tasks(&self) -> bool {
        self.affected != self.trained
    }
}

/// One method's CORA matrices on one curriculum.
pub(crate) struct CoraGroup {
    /// The benchmark as the runs stored it.
    pub(crate) label: String,
    pub(crate) method: String,
    /// Run ids, in the order given.
    pub(crate) runs: Vec<String>,
    /// Short names of the affected tasks (rows) and the trained tasks (columns).
    pub(crate) rows: Vec<String>,
    pub(crate) columns: Vec<String>,
    pub(crate) tables: CoraTables,
}

/// One run's cells, for `maskrl metrics --json` (the group's normalisation, × 10).
#[derive(Debug, Serialize)]
pub(crate) struct RunCora {
    /// Names of the affected tasks, the rows.
    pub(crate) rows: Vec<String>,
    /// Names of the trained tasks, the columns.
    pub(crate) columns: Vec<String>,
    /// `[row][column]` Z(i←j), `null` where undefined (j ≥ i) or not reached yet.
    pub(crate) zero_shot_transfer: Vec<Vec<Option<f64>>>,
    /// `[row][column]` F(i←j) in cycle 1, `null` where undefined (j ≤ i) or not reached yet.
    pub(crate) forgetting: Vec<Vec<Option<f64>>>,
}

impl CoraGroup {
    /// Run `index`'s cells.
    pub(crate) fn run(&self, index: usize) -> RunCora {
        RunCora {
            rows: self.rows.clone(),
            columns: self.columns.clone(),
            zero_shot_transfer: self.tables.transfer.per_run[index].clone(),
            forgetting: self.tables.forgetting.per_run[index].clone(),
        }
    }

    /// The two matrices as tables (the original's Table 24 layout).
    pub(crate) fn tables(&self) -> [Table; 2] {
        let n = self.runs.len();
        let over = format!(
            "{} {}, × 10, mean ± SEM over {n} run{}",
            self.label,
            self.method,
            if n == 1 { "" } else { "s" }
        );
        let table = |title: &str, m: &CoraMatrix, positive: &str| {
            let mut t = matrix_table(format!("{title} ({over})"), &self.rows, &self.columns, m);
            t.notes.push(format!(
                "rows: the affected task's curve; columns: the impactor's training stint; \
                 positive = {positive}; `--` undefined or not reached"
            ));
            if n == 1 {
                t.notes.push("one run: no SEM".to_owned());
            }
            t
        };
        [
            table(
                "CORA isolated zero-shot forward transfer",
                &self.tables.transfer,
                "transfer",
            ),
            table(
                "CORA isolated forgetting, cycle 1",
                &self.tables.forgetting,
                "forgetting",
            ),
        ]
    }
}

/// CORA's matrices of `runs`, one method's lifelong runs of one curriculum; `names` are the
/// curriculum's task names. `None` where the curriculum has no CORA layout.
pub(crate) fn of_runs(runs: &[&LoadedRun], names: &[String]) -> anyhow::Result<Option<CoraGroup>> {
    let Some(first) = runs.first() else {
        return Ok(None);
    };
    let Some(layout) = Layout::of(&first.config, names.len()) else {
        return Ok(None);
    };
    let n = layout.trained.len();
    let inputs = runs
        .iter()
        .map(|r| cora_run(r, &layout))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let tables = stats::cora::cora(&inputs, &CoraConfig::default())?;
    let short = |t: usize| {
        let name = &names[t];
        name.split(" (").next().unwrap_or(name).to_owned()
    };
    let info = &first.stored.info;
    Ok(Some(CoraGroup {
        label: info.benchmark.clone(),
        method: crate::report::runs::method_label(&first.config),
        runs: runs.iter().map(|r| r.stored.info.run_id.clone()).collect(),
        rows: layout.affected.iter().map(|&t| short(t)).collect(),
        columns: (0..n).map(|j| short(layout.trained[j])).collect(),
        tables,
    }))
}

/// One run's curves (the affected tasks' eval means) and stints.
fn cora_run(r: &LoadedRun, layout: &Layout) -> anyhow::Result<CoraRun> {
    let n = layout.trained.len();
    for (k, &(task, start, _)) in r.stints.iter().enumerate() {
        let expected = layout.trained[k % n];
        if task != expected {
            bail!(
                "{}: training stint {k} (from step {start}) trained task {task}, but the \
                 config's order trains task {expected} there",
                r.dir.display()
            );
        }
    }
    let m = &r.matrix;
    let curves = layout
        .affected
        .iter()
        .map(|&t| {
            m.global_steps
                .iter()
                .zip(&m.means)
                .map(|(&step, row)| CurvePoint {
                    step,
                    value: row[t],
                })
                .collect()
        })
        .collect();
    Ok(CoraRun {
        curves,
        stints: r.stints.iter().map(|&(_, s, e)| (s, e)).collect(),
    })
}

fn matrix_table(title: String, rows: &[String], columns: &[String], m: &CoraMatrix) -> Table {
    let n = columns.len();
    let cycles = m.column_means.len() / n;
    let mut header = vec!["affected \\ impactor".to_owned()];
    for c in 0..cycles {
        header.extend(columns.iter().map(|name| match cycles {
            1 => name.clone(),
            _ => format!("{name} (C{})", c + 1),
        }));
    }
    header.push("Avg".to_owned());
    let mut table = Table::new(title, header);
    for (i, name) in rows.iter().enumerate() {
        let mut row = vec![Cell::plain(name.clone())];
        row.extend(m.cells[i].iter().map(cell));
        row.push(cell(&m.row_means[i]));
        table.rows.push(row);
    }
    let mut avg = vec![Cell::plain("Avg")];
    avg.extend(m.column_means.iter().map(cell));
    avg.push(cell(&m.grand_mean));
    table.rows.push(avg);
    table
}

/// `mean ± sem` to one decimal as the original prints it; the mean alone for one run.
fn cell(v: &Option<MeanSem>) -> Cell {
    Cell::plain(match v {
        None => "--".to_owned(),
        Some(MeanSem {
            mean,
            sem: Some(sem),
            ..
        }) => format!("{mean:.1} ± {sem:.1}"),
        Some(MeanSem {
            mean, sem: None, ..
        }) => format!("{mean:.1}"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(toml: &str) -> RunConfig {
        RunConfig::from_toml(&format!("method = \"mask-lc\"\n{toml}")).unwrap()
    }

    #[test]
    fn procgen_rows_are_the_test_twins() {
        let c = config(
            "curriculum = \"procgen\"\nalgorithm = \"impala\"\ntrain_tasks = [0, 2, 4]\n\
             mask_slots = [0, 0, 1, 1, 2, 2]\n",
        );
        let l = Layout::of(&c, 6).unwrap();
        assert_eq!(l.trained, vec![0, 2, 4]);
        assert_eq!(l.affected, vec![1, 3, 5]);
        assert!(l.has_test_tasks());
    }

    #[test]
    fn other_curricula_use_the_trained_tasks_and_single_tasks_have_none() {
        let l = Layout::of(&config("curriculum = \"ct8\"\n"), 8).unwrap();
        assert_eq!(l.affected, (0..8).collect::<Vec<_>>());
        assert!(!l.has_test_tasks());
        assert_eq!(
            Layout::of(&config("curriculum = \"ct8\"\nsingle_task = 3\n"), 8),
            None
        );
    }
}
