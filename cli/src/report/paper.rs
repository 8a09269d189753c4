//! `maskrl report paper RUNS…`: every appendix comparison the runs can fill, beside the
//! paper's values (SPEC §10, `cli/assets/paper_values.toml`), with whether the direction and
//! the significance agree — what a reproduction is judged on:
//! - μ_LC − μ_method of TPOT (Tables 7–10) and of forward transfer (Tables 11–13): Welch p
//!   and the 95% bootstrap interval, ours and the paper's;
//! - each method's forward transfer per task and its average (Tables 19–23);
//! - ProcGen: TPOT over the train tasks and over the test tasks apart (Table 10), and the
//!   grand mean of CORA's isolated zero-shot transfer matrix (Table 24).
//!
//! A comparison reads `+` (LC significantly higher: p < 0.05 and the interval above 0), `−`
//! (significantly lower) or `~` (not significant); "agrees" means both readings are the same.

use anyhow::Context;
use serde::Deserialize;

use stats::{BootstrapConfig, CiMethod, TepRule};

use super::significance::{Comparison, Metric, Report};
use super::table::{Cell, Format, Table};
use super::{Collection, RunsArgs};

const PAPER: &str = include_str!("../../assets/paper_values.toml");
const BASELINE: &str = "mask-lc";

#[derive(clap::Args)]
pub struct PaperArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// CSV instead of Markdown.
    #[arg(long)]
    csv: bool,
    /// Seed of the bootstrap's resampling (10,000 resamples, 95%, pivotal as SPEC §9).
    #[arg(long, default_value_t = 1)]
    bootstrap_seed: u64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PaperValues {
    tpot: Vec<Test>,
    forward_transfer: Vec<Test>,
    forward_transfer_tasks: Vec<TaskFt>,
    zero_shot: Vec<ZeroShot>,
}

/// The tasks a ProcGen TPOT is taken over (Table 10).
#[derive(Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
enum TaskSet {
    Train,
    Test,
}

/// A method's grand mean of CORA's isolated zero-shot transfer, × 10 (Table 24).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ZeroShot {
    curriculum: String,
    method: String,
    grand_mean: f64,
}

/// One of the paper's μ_LC − μ_method tests.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Test {
    curriculum: String,
    /// ProcGen's train or test tasks alone; all tasks where absent.
    #[serde(default)]
    tasks: Option<TaskSet>,
    method: String,
    p: f64,
    ci: [f64; 2],
}

/// A row of Tables 19–23: a method's forward transfer per task (mean over seeds), and the
/// average over tasks.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TaskFt {
    curriculum: String,
    method: String,
    tasks: Vec<f64>,
    avg: f64,
}

pub(super) fn run(args: PaperArgs) -> anyhow::Result<usize> {
    let paper: PaperValues = toml::from_str(PAPER).context("the embedded paper values")?;
    let collection = super::collect(&args.runs, TepRule::Sum, 0.75)?;
    let report = Report {
        collection: &collection,
        baseline: BASELINE,
        config: BootstrapConfig::new(CiMethod::Pivotal, args.bootstrap_seed),
    };
    let format = if args.csv {
        Format::Csv
    } else {
        Format::Markdown
    };
    let mut tables = vec![
        tests_table(&report, Metric::Tpot, &paper.tpot)?,
        tests_table(&report, Metric::ForwardTransfer, &paper.forward_transfer)?,
        averages_table(&collection, &paper.forward_transfer_tasks),
    ];
    if let Some(t) = zero_shot_table(&collection, &paper.zero_shot)? {
        tables.push(t);
    }
    tables.extend(per_task_tables(&collection, &paper.forward_transfer_tasks));
    for c in &collection.curricula {
        println!("{}", c.summary());
    }
    for t in tables {
        println!();
        print!("{}", t.render(format));
    }
    Ok(collection.n_skipped)
}

/// `+`, `−` or `~` for a test of μ_LC − μ_method.
fn reading(p: f64, low: f64, high: f64) -> &'static str {
    if p < 0.05 && low > 0.0 {
        "+"
    } else if p < 0.05 && high < 0.0 {
        "−"
    } else {
        "~"
    }
}

fn tests_table(report: &Report<'_>, metric: Metric, paper: &[Test]) -> anyhow::Result<Table> {
    let title = format!(
        "{}: μ_LC − μ_method, ours beside the paper's",
        metric.title()
    );
    let header = [
        "curriculum",
        "method",
        "n (LC, method)",
        "p",
        "95% BCI",
        "paper p",
        "paper BCI",
        "ours",
        "paper",
        "agrees",
    ];
    let mut table = Table::new(title, header.map(String::from).to_vec());
    let (mut agree, mut compared) = (0, 0);
    for c in &report.collection.curricula {
        for t in paper.iter().filter(|t| t.curriculum == c.label) {
            let theirs = reading(t.p, t.ci[0], t.ci[1]);
            let paper_cells = [
                Cell::plain(format!("{:.2e}", t.p)),
                Cell::plain(format!("[{:.2}, {:.2}]", t.ci[0], t.ci[1])),
            ];
            let metric = match (metric, t.tasks) {
                (Metric::Tpot, Some(TaskSet::Train)) => Metric::TpotTrain,
                (Metric::Tpot, Some(TaskSet::Test)) => Metric::TpotTest,
                (m, _) => m,
            };
            let (ours, cells) = match report.compare(c, &t.method, metric)? {
                Comparison::Tested { n1, n2, welch, ci } => {
                    let p = welch.p_value().unwrap_or(1.0);
                    let r = reading(p, ci.low, ci.high);
                    let cells = [
                        Cell::plain(format!("{n1}, {n2}")),
                        Cell::marked(format!("{p:.2e}"), p < 0.05),
                        Cell::plain(format!("[{:.2}, {:.2}]", ci.low, ci.high)),
                    ];
                    (Some(r), cells)
                }
                // One seed a side: the difference alone, where the interval would go.
                too_few @ Comparison::TooFew {
                    diff: Some(diff), ..
                } => {
                    let cells = [
                        Cell::plain(untested(&too_few)),
                        "".into(),
                        Cell::plain(format!("Δ {diff:.2} (untested)")),
                    ];
                    (None, cells)
                }
                other => (None, [Cell::plain(untested(&other)), "".into(), "".into()]),
            };
            let verdict = match ours {
                Some(r) => {
                    compared += 1;
                    agree += usize::from(r == theirs);
                    if r == theirs { "yes" } else { "no" }
                }
                None => "-",
            };
            let label = match t.tasks {
                Some(TaskSet::Train) => format!("{} (train tasks)", c.label),
                Some(TaskSet::Test) => format!("{} (test tasks)", c.label),
                None => c.label.clone(),
            };
            let mut row = vec![Cell::plain(label), Cell::plain(t.method.clone())];
            row.extend(cells);
            row.extend(paper_cells);
            row.push(Cell::plain(ours.unwrap_or("-")));
            row.push(Cell::plain(theirs));
            row.push(Cell::plain(verdict));
            table.rows.push(row);
        }
    }
    table.notes.push(format!(
        "{agree} of {compared} tested comparisons agree with the paper in direction and significance; \
         + / − : LC significantly higher / lower (p < 0.05, interval excluding 0), ~ : not significant"
    ));
    table
        .notes
        .push(format!("samples: {}", metric.samples_note()));
    Ok(table)
}

fn untested(c: &Comparison) -> String {
    match c {
        Comparison::Absent => "not run".into(),
        Comparison::NoBaseline => "no mask-lc runs".into(),
        Comparison::TooFew { n1, n2, .. } => format!("too few samples ({n1}, {n2})"),
        Comparison::Tested { .. } => unreachable!("a tested comparison has cells"),
    }
}

/// Each method's forward transfer averaged over tasks, then seeds, beside the paper's Avg.
fn averages_table(collection: &Collection, paper: &[TaskFt]) -> Table {
    let title =
        "Forward transfer, the average over tasks (mean over seeds), ours beside the paper's";
    let header = [
        "curriculum",
        "method",
        "seeds",
        "ours",
        "paper",
        "same sign",
    ];
    let mut table = Table::new(title, header.map(String::from).to_vec());
    for c in &collection.curricula {
        for a in paper.iter().filter(|a| a.curriculum == c.label) {
            let per_seed: Vec<f64> = c
                .method(&a.method)
                .map(|m| {
                    m.runs
                        .iter()
                        .filter_map(|r| r.metrics.forward_transfer_mean)
                        .collect()
                })
                .unwrap_or_default();
            let ours = (!per_seed.is_empty())
                .then(|| per_seed.iter().sum::<f64>() / per_seed.len() as f64);
            table.rows.push(vec![
                Cell::plain(c.label.clone()),
                Cell::plain(a.method.clone()),
                Cell::plain(per_seed.len().to_string()),
                Cell::plain(ours.map_or("-".into(), |v| format!("{v:.2}"))),
                Cell::plain(format!("{:.2}", a.avg)),
                Cell::plain(ours.map_or("-", |v| {
                    if (v >= 0.0) == (a.avg >= 0.0) {
                        "yes"
                    } else {
                        "no"
                    }
                })),
            ]);
        }
    }
    table.notes.push(
        "FT_i = (AUC_i − AUC_i^ref) / (1 − AUC_i^ref) against the single-task references".into(),
    );
    table
}

/// Table 24's grand means beside ours, where a curriculum of the runs has them (ProcGen).
fn zero_shot_table(collection: &Collection, paper: &[ZeroShot]) -> anyhow::Result<Option<Table>> {
    let title = "CORA isolated zero-shot forward transfer × 10, the matrix's grand mean, ours \
                 beside the paper's (Table 24)";
    let header = ["curriculum", "method", "runs", "ours", "paper", "same sign"];
    let mut table = Table::new(title, header.map(String::from).to_vec());
    for c in &collection.curricula {
        for z in paper.iter().filter(|z| z.curriculum == c.label) {
            let group = match c.method(&z.method) {
                Some(m) => {
                    let runs: Vec<_> = m.runs.iter().map(|r| &r.loaded).collect();
                    super::cora::of_runs(&runs, &c.task_names)?
                }
                None => None,
            };
            let ours = group.as_ref().and_then(|g| g.tables.transfer.grand_mean);
            let cell = |m: &stats::cora::MeanSem| match m.sem {
                Some(sem) => format!("{:.1} ± {sem:.1}", m.mean),
                None => format!("{:.1}", m.mean),
            };
            table.rows.push(vec![
                Cell::plain(c.label.clone()),
                Cell::plain(z.method.clone()),
                Cell::plain(group.as_ref().map_or(0, |g| g.runs.len()).to_string()),
                Cell::plain(ours.as_ref().map_or("-".into(), cell)),
                Cell::plain(format!("{:.1}", z.grand_mean)),
                Cell::plain(ours.map_or("-", |m| {
                    if (m.mean >= 0.0) == (z.grand_mean >= 0.0) {
                        "yes"
                    } else {
                        "no"
                    }
                })),
            ]);
        }
    }
    if table.rows.is_empty() {
        return Ok(None);
    }
    table.notes.push(
        "the paper's MASK LC and CLEAR tables may be swapped (SPEC §10.4); ppo = plain IMPALA"
            .into(),
    );
    Ok(Some(table))
}

/// Tables 19–23 cell by cell, one table per curriculum: each task's forward transfer (mean
/// over seeds), ours beside the paper's, how many tasks agree in sign, and the correlation of
/// the two over every method and task.
fn per_task_tables(collection: &Collection, paper: &[TaskFt]) -> Vec<Table> {
    let mut tables = Vec::new();
    for c in &collection.curricula {
        let rows: Vec<&TaskFt> = paper.iter().filter(|p| p.curriculum == c.label).collect();
        let Some(n_tasks) = rows.first().map(|r| r.tasks.len()) else {
            continue;
        };
        let title = format!(
            "{}: forward transfer per task (mean over seeds), ours (paper's)",
            c.label
        );
        let mut header = vec!["method".to_owned()];
        header.extend((1..=n_tasks).map(|k| k.to_string()));
        header.push("same sign".to_owned());
        let mut table = Table::new(&title, header);
        let mut pairs = Vec::new();
        for row in rows {
            let Some(m) = c.method(&row.method) else {
                continue;
            };
            let ours = task_means(m, n_tasks);
            let mut cells = vec![Cell::plain(row.method.clone())];
            let mut same = (0, 0);
            for (o, &p) in ours.iter().zip(&row.tasks) {
                cells.push(Cell::plain(match o {
                    Some(o) => {
                        pairs.push((*o, p));
                        same.1 += 1;
                        same.0 += usize::from((*o >= 0.0) == (p >= 0.0));
                        format!("{o:.2} ({p:.2})")
                    }
                    None => format!("- ({p:.2})"),
                }));
            }
            cells.push(Cell::plain(format!("{} of {}", same.0, same.1)));
            table.rows.push(cells);
        }
        if let Some(r) = pearson(&pairs) {
            table.notes.push(format!(
                "correlation of ours with the paper's over the {} method × task cells: r = {r:.2}",
                pairs.len()
            ));
        }
        table
            .notes
            .push("-: no single-task reference for that task, or FT undefined".into());
        tables.push(table);
    }
    tables
}

/// Each task's forward transfer, the mean over the seeds that have it.
fn task_means(m: &super::MethodRuns, n_tasks: usize) -> Vec<Option<f64>> {
    (0..n_tasks)
        .map(|k| {
            let v: Vec<f64> = m
                .runs
                .iter()
                .filter_map(|r| r.metrics.tasks.get(k).and_then(|t| t.forward_transfer))
                .collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        })
        .collect()
}

/// Pearson's r of the pairs; `None` for fewer than three or a constant side.
fn pearson(pairs: &[(f64, f64)]) -> Option<f64> {
    if pairs.len() < 3 {
        return None;
    }
    let n = pairs.len() as f64;
    let (mx, my) = pairs
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (x, y) in pairs {
        sxy += (x - mx) * (y - my);
        sxx += (x - mx).powi(2);
        syy += (y - my).powi(2);
    }
    (sxx > 0.0 && syy > 0.0).then(|| sxy / (sxx * syy).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_embedded_paper_values_parse_and_cover_the_five_ppo_curricula() {
        let paper: PaperValues = toml::from_str(PAPER).unwrap();
        for c in ["CT8", "CT12", "CT8MD", "MG10", "CW10"] {
            // CW10 compares RI_D and RI_C.
            let methods = if c == "CW10" { 5 } else { 4 };
            assert_eq!(
                paper.tpot.iter().filter(|t| t.curriculum == c).count(),
                methods,
                "{c}"
            );
            let ft = paper.forward_transfer.iter().filter(|t| t.curriculum == c);
            assert_eq!(ft.count(), 3, "{c}");
            let k = match c.strip_prefix("CT") {
                Some(n) => n.trim_end_matches("MD").parse().unwrap(),
                None => 10,
            };
            let rows: Vec<_> = paper
                .forward_transfer_tasks
                .iter()
                .filter(|t| t.curriculum == c)
                .collect();
            assert_eq!(rows.len(), 4, "{c}");
            for r in rows {
                assert_eq!(r.tasks.len(), k, "{c} {}", r.method);
                // The appendix's Avg is the mean of its row, to its rounding.
                let mean = r.tasks.iter().sum::<f64>() / k as f64;
                assert!(
                    (mean - r.avg).abs() <= 0.011,
                    "{c} {}: {mean} vs {}",
                    r.method,
                    r.avg
                );
            }
        }
        assert!(paper.tpot.iter().all(|t| t.ci[0] <= t.ci[1] && t.p > 0.0));
        // ProcGen: six methods on the train tasks and six on the test tasks.
        for set in [TaskSet::Train, TaskSet::Test] {
            let rows = paper
                .tpot
                .iter()
                .filter(|t| t.curriculum == "PROCGEN" && t.tasks == Some(set));
            assert_eq!(rows.count(), 6);
        }
        assert_eq!(paper.zero_shot.len(), 5);
    }

    /// ProcGen's rows test the train-task and test-task TPOTs apart: LC ≫ IMPALA on both
    /// here, LC ≈ CLEAR on the train tasks and LC > CLEAR on the test tasks, as the paper.
    #[test]
    fn procgen_rows_compare_the_train_and_test_tasks_apart() {
        use crate::report::fixture::{collection, run};
        let procgen = |method: &str, seed: u64, train: f64, test: f64| {
            let mut r = run("procgen", method, seed, train + test, &[None; 12], None);
            r.metrics.tpot_train_test = Some([train, test]);
            r
        };
        let c = collection(
            vec![
                procgen("mask-lc", 1, 9000.0, 8000.0),
                procgen("mask-lc", 2, 9100.0, 8100.0),
                procgen("mask-lc", 3, 8950.0, 8050.0),
                procgen("ppo", 1, 1000.0, 100.0),
                procgen("ppo", 2, 1100.0, 120.0),
                procgen("ppo", 3, 900.0, 90.0),
                procgen("clear", 1, 9050.0, 4000.0),
                procgen("clear", 2, 8900.0, 4100.0),
                procgen("clear", 3, 9100.0, 3900.0),
            ],
            0,
        );
        let report = Report {
            collection: &c,
            baseline: BASELINE,
            config: BootstrapConfig::new(CiMethod::Pivotal, 1),
        };
        let paper: PaperValues = toml::from_str(PAPER).unwrap();
        let table = tests_table(&report, Metric::Tpot, &paper.tpot).unwrap();
        let text = table.render(Format::Csv);
        let row = |label: &str, method: &str| {
            text.lines()
                .find(|l| l.starts_with(&format!("{label},{method},")))
                .unwrap_or_else(|| panic!("no {label} {method} row in\n{text}"))
                .to_owned()
        };
        for label in ["PROCGEN (train tasks)", "PROCGEN (test tasks)"] {
            assert!(
                row(label, "ppo").ends_with(",+,+,yes"),
                "{}",
                row(label, "ppo")
            );
        }
        assert!(row("PROCGEN (train tasks)", "clear").ends_with(",~,~,yes"));
        assert!(row("PROCGEN (test tasks)", "clear").ends_with(",+,+,yes"));
        // One seed a side: no test, the difference of the two alone.
        let c = collection(
            vec![
                procgen("mask-lc", 1, 9000.0, 8000.0),
                procgen("ppo", 1, 1000.0, 100.0),
            ],
            0,
        );
        let one = Report {
            collection: &c,
            ..report
        };
        let single = tests_table(&one, Metric::Tpot, &paper.tpot)
            .unwrap()
            .render(Format::Csv);
        let ppo_test = single
            .lines()
            .find(|l| l.starts_with("PROCGEN (test tasks),ppo,"))
            .unwrap();
        assert!(ppo_test.contains("Δ 7900.00 (untested)"), "{ppo_test}");
        assert!(ppo_test.ends_with(",-,+,-"), "{ppo_test}");
        // Methods without runs are listed, untested.
        assert!(
            row("PROCGEN (test tasks)", "pnc").contains("not run"),
            "{text}"
        );
    }

    #[test]
    fn pearson_is_one_for_a_line_and_none_when_undefined() {
        let line = [(1.0, 3.0), (2.0, 5.0), (4.0, 9.0)];
        assert!((pearson(&line).unwrap() - 1.0).abs() < 1e-12);
        let anti = [(1.0, 3.0), (2.0, 1.0), (3.0, -1.0)];
        assert!((pearson(&anti).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(pearson(&line[..2]), None);
        assert_eq!(pearson(&[(1.0, 2.0), (1.0, 3.0), (1.0, 4.0)]), None);
    }

    #[test]
    fn readings_follow_significance_and_sign() {
        assert_eq!(reading(1e-3, 1.0, 2.0), "+");
        assert_eq!(reading(1e-3, -2.0, -1.0), "−");
        assert_eq!(reading(0.2, 1.0, 2.0), "~");
        assert_eq!(reading(1e-3, -1.0, 2.0), "~");
    }
}
