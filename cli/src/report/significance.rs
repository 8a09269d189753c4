//! `maskrl report significance`: μ_baseline − μ_method per curriculum, as appendix Tables
//! 7–13 lay it out (SPEC §9): a Welch p-value and a bootstrap CI per method and curriculum,
//! significant cells marked.
//!
//! Samples (SPEC §9): TPOT has one value per seed run; forward transfer pools the seed × task
//! values. A test needs two samples per side; below that the cells say `n/a`.

use anyhow::bail;

use stats::{BootstrapCi, BootstrapConfig, CiMethod, WelchOutcome, WelchTest};

use super::table::{Cell, Format, Table, p_value};
use super::{Collection, CurriculumRuns, MethodRuns, RunsArgs};

#[derive(clap::Args)]
pub struct SignificanceArgs {
    #[command(flatten)]
    runs: RunsArgs,
    /// The method every other one is compared with: μ1 in μ1 − μ2 (`mask-lc`, `mask_lc` and
    /// `MASK_LC` are the same).
    #[arg(long, default_value = "mask-lc")]
    baseline: String,
    /// CSV instead of aligned text: one row per curriculum, metric and method, with the means,
    /// p-value, interval and significance as separate columns.
    #[arg(long, conflicts_with = "markdown")]
    csv: bool,
    /// Markdown tables (significant cells bold) instead of aligned text.
    #[arg(long)]
    markdown: bool,
    /// The bootstrap interval: `pivotal` (`bootstrapped.bootstrap_ab`, SPEC §9's default) or
    /// `percentile`.
    #[arg(long, default_value = "pivotal", value_parser = ["pivotal", "percentile"])]
    ci: String,
    /// Seed of the bootstrap's resampling (10,000 resamples, 95%).
    #[arg(long, default_value_t = 1)]
    bootstrap_seed: u64,
    /// How TPOT adds up the eval points: `sum` (mask-lrl's code) or `trapz`.
    #[arg(long, default_value = "sum", value_parser = ["sum", "trapz"])]
    tep: String,
}

/// The metrics the appendix tests.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum Metric {
    Tpot,
    /// ProcGen's TPOT over its train tasks, and over its test tasks (Table 10).
    TpotTrain,
    TpotTest,
    ForwardTransfer,
}

impl Metric {
    pub(super) fn title(self) -> &'static str {
        match self {
            Metric::Tpot => "Total evaluation performance (TPOT, SPEC §8.3)",
            Metric::TpotTrain => "TPOT over the train tasks (SPEC §8.3, Table 10)",
            Metric::TpotTest => "TPOT over the test tasks (SPEC §8.3, Table 10)",
            Metric::ForwardTransfer => "Forward transfer (SPEC §8.4)",
        }
    }

    fn csv_name(self) -> &'static str {
        match self {
            Metric::Tpot => "tpot",
            Metric::TpotTrain => "tpot_train",
            Metric::TpotTest => "tpot_test",
            Metric::ForwardTransfer => "forward_transfer",
        }
    }

    pub(super) fn samples_note(self) -> &'static str {
        match self {
            Metric::Tpot | Metric::TpotTrain | Metric::TpotTest => "one value per seed run",
            Metric::ForwardTransfer => "seed × task values pooled",
        }
    }

    /// The samples of one method: TPOT per run, or every task's FT of every run.
    fn samples(self, m: &MethodRuns) -> Vec<f64> {
        match self {
            Metric::Tpot => m.runs.iter().filter_map(|r| r.metrics.tpot).collect(),
            Metric::TpotTrain | Metric::TpotTest => {
                let half = usize::from(self == Metric::TpotTest);
                m.runs
                    .iter()
                    .filter_map(|r| r.metrics.tpot_train_test.map(|s| s[half]))
                    .collect()
            }
            Metric::ForwardTransfer => m
                .runs
                .iter()
                .flat_map(|r| r.metrics.tasks.iter().filter_map(|t| t.forward_transfer))
                .collect(),
        }
    }
}

/// One cell pair of the table: baseline against one method on one curriculum.
pub(super) enum Comparison {
    /// The method has no run on this curriculum.
    Absent,
    /// The baseline has no run on this curriculum.
    NoBaseline,
    /// A side has fewer than two samples (one seed; no FT without references): no test;
    /// `diff` is μ_baseline − μ_method where both sides have a sample.
    TooFew {
        n1: usize,
        n2: usize,
        diff: Option<f64>,
    },
    Tested {
        n1: usize,
        n2: usize,
        welch: WelchTest,
        ci: BootstrapCi,
    },
}

pub(super) fn run(args: SignificanceArgs) -> anyhow::Result<usize> {
    let baseline = super::normalise_method(&args.baseline);
    let collection = super::collect(&args.runs, super::tep_rule(&args.tep), 0.75)?;
    if collection.curricula.is_empty() {
        bail!("only single-task reference runs were given: there is no method to compare");
    }
    if !collection
        .curricula
        .iter()
        .any(|c| c.method(&baseline).is_some())
    {
        let mut methods: Vec<&str> = collection
            .curricula
            .iter()
            .flat_map(|c| c.methods.iter().map(|m| m.method.as_str()))
            .collect();
        methods.sort_by_key(|m| super::method_rank(m));
        methods.dedup();
        bail!(
            "--baseline {baseline}: no run of that method among the folders given (methods: {})",
            methods.join(", ")
        );
    }
    let method = if args.ci == "percentile" {
        CiMethod::Percentile
    } else {
        CiMethod::Pivotal
    };
    let config = BootstrapConfig::new(method, args.bootstrap_seed);
    let report = Report {
        collection: &collection,
        baseline: &baseline,
        config,
    };
    let format = if args.csv {
        Format::Csv
    } else if args.markdown {
        Format::Markdown
    } else {
        Format::Text
    };
    print!("{}", report.render(format)?);
    Ok(collection.n_skipped)
}

pub(super) struct Report<'a> {
    pub(super) collection: &'a Collection,
    pub(super) baseline: &'a str,
    pub(super) config: BootstrapConfig,
}

impl Report<'_> {
    /// The metrics with samples somewhere: TPOT always, FT where references were given.
    fn metrics(&self) -> Vec<Metric> {
        let has_ft = self.collection.curricula.iter().any(|c| {
            c.methods
                .iter()
                .any(|m| !Metric::ForwardTransfer.samples(m).is_empty())
        });
        let mut metrics = vec![Metric::Tpot];
        if has_ft {
            metrics.push(Metric::ForwardTransfer);
        }
        metrics
    }

    /// The compared methods: every method but the baseline, in the paper's order.
    fn rows(&self) -> Vec<String> {
        let mut methods: Vec<String> = self
            .collection
            .curricula
            .iter()
            .flat_map(|c| c.methods.iter().map(|m| m.method.clone()))
            .filter(|m| m != self.baseline)
            .collect();
        methods.sort_by_key(|m| super::method_rank(m));
        methods.dedup();
        methods
    }

    pub(super) fn compare(
        &self,
        c: &CurriculumRuns,
        method: &str,
        metric: Metric,
    ) -> anyhow::Result<Comparison> {
        let Some(other) = c.method(method) else {
            return Ok(Comparison::Absent);
        };
        let Some(baseline) = c.method(self.baseline) else {
            return Ok(Comparison::NoBaseline);
        };
        let x1 = metric.samples(baseline);
        let x2 = metric.samples(other);
        let (n1, n2) = (x1.len(), x2.len());
        if n1 < 2 || n2 < 2 {
            let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
            let diff = (n1 > 0 && n2 > 0).then(|| mean(&x1) - mean(&x2));
            return Ok(Comparison::TooFew { n1, n2, diff });
        }
        let welch = stats::welch_t_test(&x1, &x2)?;
        let ci = stats::bootstrap_mean_diff_ci(&x1, &x2, &self.config)?;
        Ok(Comparison::Tested { n1, n2, welch, ci })
    }

    fn render(&self, format: Format) -> anyhow::Result<String> {
        if format == Format::Csv {
            return Ok(self.csv()?.render(Format::Csv));
        }
        let mut out = String::new();
        for c in &self.collection.curricula {
            out.push_str(&format!("{}\n", c.summary()));
        }
        let rows = self.rows();
        if rows.is_empty() {
            out.push_str(&format!(
                "\nOnly {} runs were given: there is nothing to compare it with.\n",
                self.baseline
            ));
            return Ok(out);
        }
        for metric in self.metrics() {
            out.push('\n');
            out.push_str(&self.wide(metric, &rows)?.render(format));
        }
        if !self.metrics().contains(&Metric::ForwardTransfer) {
            let n_references: usize = self
                .collection
                .curricula
                .iter()
                .map(|c| c.n_references)
                .sum();
            out.push('\n');
            out.push_str(&super::no_forward_transfer(n_references));
        }
        Ok(out)
    }

    /// The appendix layout: one row per method, (n, p, BCI) per curriculum.
    fn wide(&self, metric: Metric, rows: &[String]) -> anyhow::Result<Table> {
        let mut header = vec!["method".to_owned()];
        for c in &self.collection.curricula {
            header.extend([
                format!("{} n", c.label),
                format!("{} p", c.label),
                format!("{} BCI", c.label),
            ]);
        }
        let title = format!(
            "{}: μ1 − μ2, μ1 = {}, μ2 = the row's method",
            metric.title(),
            self.baseline
        );
        let mut table = Table::new(title, header);
        let mut any_too_few = false;
        let mut degenerate: Vec<&'static str> = Vec::new();
        for method in rows {
            let mut row = vec![Cell::plain(method.clone())];
            for c in &self.collection.curricula {
                let cells = match self.compare(c, method, metric)? {
                    Comparison::Absent => ["-".into(), "-".into(), "-".into()],
                    Comparison::NoBaseline => [
                        "-".into(),
                        Cell::plain(format!("no {}", self.baseline)),
                        "-".into(),
                    ],
                    Comparison::TooFew { n1, n2, .. } => {
                        any_too_few = true;
                        [format!("{n1} vs {n2}").into(), "n/a".into(), "n/a".into()]
                    }
                    Comparison::Tested { n1, n2, welch, ci } => {
                        let note = welch_note(&welch);
                        if !note.is_empty() && !degenerate.contains(&note) {
                            degenerate.push(note);
                        }
                        [
                            format!("{n1} vs {n2}").into(),
                            p_cell(&welch),
                            Cell::marked(
                                format!("[{:.2}, {:.2}]", ci.low, ci.high),
                                ci.excludes_zero(),
                            ),
                        ]
                    }
                };
                row.extend(cells);
            }
            table.rows.push(row);
        }
        let ci_name = match self.config.method {
            CiMethod::Pivotal => "pivotal",
            CiMethod::Percentile => "percentile",
        };
        table.notes.push(format!(
            "n: samples of {} vs the row's method ({}); p: Welch's two-sided t-test; BCI: 95% \
             {ci_name} bootstrap CI of μ1 − μ2 ({} resamples, seed {})",
            self.baseline,
            metric.samples_note(),
            self.config.n_resamples,
            self.config.seed
        ));
        table
            .notes
            .push("* significant at 5%: p < 0.05, or a BCI that excludes 0".to_owned());
        if any_too_few {
            table.notes.push(
                "n/a: a side has fewer than 2 samples, so no variance: TPOT needs 2 seeds per \
                 method, forward transfer single-task references"
                    .to_owned(),
            );
        }
        table.notes.extend(degenerate.iter().map(|n| n.to_string()));
        Ok(table)
    }

    /// One row per (curriculum, metric, method), every number in its own column.
    fn csv(&self) -> anyhow::Result<Table> {
        let header = [
            "curriculum",
            "metric",
            "baseline",
            "method",
            "n_baseline",
            "n_method",
            "mean_baseline",
            "mean_method",
            "mean_diff",
            "p_value",
            "p_significant",
            "ci_method",
            "ci_low",
            "ci_high",
            "ci_significant",
            "note",
        ];
        let mut table = Table::new("", header.iter().map(|h| h.to_string()).collect());
        let ci_method = match self.config.method {
            CiMethod::Pivotal => "pivotal",
            CiMethod::Percentile => "percentile",
        };
        for metric in self.metrics() {
            for c in &self.collection.curricula {
                for method in self.rows() {
                    let n_of = |m: &str| c.method(m).map_or(0, |m| metric.samples(m).len());
                    let mut fields: Vec<String> = vec![
                        c.label.clone(),
                        metric.csv_name().into(),
                        self.baseline.into(),
                        method.clone(),
                        n_of(self.baseline).to_string(),
                        n_of(&method).to_string(),
                    ];
                    let rest: [String; 10] = match self.compare(c, &method, metric)? {
                        Comparison::Absent => continue,
                        Comparison::NoBaseline => blank_with(format!("no {} runs", self.baseline)),
                        Comparison::TooFew { .. } => {
                            blank_with("a side has fewer than 2 samples: no test".into())
                        }
                        Comparison::Tested { welch, ci, .. } => [
                            welch.mean_a.to_string(),
                            welch.mean_b.to_string(),
                            welch.mean_diff.to_string(),
                            welch.p_value().map_or(String::new(), |p| p.to_string()),
                            welch.p_value().is_some_and(|p| p < 0.05).to_string(),
                            ci_method.into(),
                            ci.low.to_string(),
                            ci.high.to_string(),
                            ci.excludes_zero().to_string(),
                            welch_note(&welch).into(),
                        ],
                    };
                    fields.extend(rest);
                    table
                        .rows
                        .push(fields.into_iter().map(Cell::plain).collect());
                }
            }
        }
        Ok(table)
    }
}

fn blank_with(note: String) -> [String; 10] {
    let mut fields: [String; 10] = Default::default();
    fields[9] = note;
    fields
}

fn p_cell(welch: &WelchTest) -> Cell {
    match welch.outcome {
        WelchOutcome::IdenticalConstants => Cell::plain("identical"),
        _ => {
            let p = welch.p_value().expect("defined unless identical constants");
            Cell::marked(p_value(p), p < 0.05)
        }
    }
}

fn welch_note(welch: &WelchTest) -> &'static str {
    match welch.outcome {
        WelchOutcome::Finite { .. } => "",
        WelchOutcome::Separated { .. } => "p = 0: both samples are constant and their means differ",
        WelchOutcome::IdenticalConstants => {
            "identical: both samples are constant and equal, so there is no p-value"
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::fixture::{collection, run};
    use super::*;

    fn render(c: &Collection, baseline: &str, format: Format) -> String {
        let config = BootstrapConfig::new(CiMethod::Pivotal, 1);
        let report = Report {
            collection: c,
            baseline,
            config,
        };
        report.render(format).unwrap()
    }

    /// CT8: LC ≫ PPO, LC ≈ RI, BLC with one seed; CT12: constant samples (PPO separated,
    /// RI identical) and no FT references.
    fn two_curricula() -> Collection {
        let ft = |a: f64, b: f64| [Some(a), Some(b)];
        let none = [None, None];
        collection(
            vec![
                run("ct8", "mask-lc", 1, 700.0, &ft(0.5, 0.7), Some(8000)),
                run("ct8", "mask-lc", 2, 712.0, &ft(0.6, 0.4), Some(8000)),
                run("ct8", "mask-lc", 3, 695.0, &ft(0.55, 0.65), Some(8000)),
                run("ct8", "ppo", 1, 150.0, &ft(0.1, -0.2), Some(8000)),
                run("ct8", "ppo", 2, 161.0, &ft(0.0, 0.3), Some(8000)),
                run("ct8", "ppo", 3, 149.0, &ft(0.2, -0.1), Some(8000)),
                run("ct8", "mask-ri", 1, 702.0, &ft(0.5, 0.6), Some(8000)),
                run("ct8", "mask-ri", 2, 690.0, &ft(0.7, 0.4), Some(8000)),
                run("ct8", "mask-ri", 3, 707.0, &ft(0.6, 0.5), Some(8000)),
                run("ct8", "mask-blc", 1, 720.0, &ft(0.8, 0.7), Some(8000)),
                run("ct12", "mask-lc", 1, 800.0, &none, Some(8000)),
                run("ct12", "mask-lc", 2, 800.0, &none, Some(8000)),
                run("ct12", "ppo", 1, 300.0, &none, Some(8000)),
                run("ct12", "ppo", 2, 300.0, &none, Some(8000)),
                run("ct12", "mask-ri", 1, 800.0, &none, Some(8000)),
                run("ct12", "mask-ri", 2, 800.0, &none, Some(8000)),
            ],
            2,
        )
    }

    #[test]
    fn text_has_the_appendix_layout() {
        let got = render(&two_curricula(), "mask-lc", Format::Text);
        let want = r#"CT8: 1 eval points per run; ppo (3 seeds: 1, 2, 3); mask-ri (3 seeds: 1, 2, 3); mask-lc (3 seeds: 1, 2, 3); mask-blc (1 seed: 1); 2 single-task reference run(s)
CT12: 1 eval points per run; ppo (2 seeds: 1, 2); mask-ri (2 seeds: 1, 2); mask-lc (2 seeds: 1, 2); 2 single-task reference run(s)

Total evaluation performance (TPOT, SPEC §8.3): μ1 − μ2, μ1 = mask-lc, μ2 = the row's method
method     CT8 n      CT8 p            CT8 BCI  CT12 n     CT12 p           CT12 BCI
ppo       3 vs 3  2.61e-07*  [539.33, 558.67]*  2 vs 2         0*  [500.00, 500.00]*
mask-ri   3 vs 3   7.28e-01     [-8.67, 14.00]  2 vs 2  identical       [0.00, 0.00]
mask-blc  3 vs 1        n/a                n/a       -          -                  -
  n: samples of mask-lc vs the row's method (one value per seed run); p: Welch's two-sided t-test; BCI: 95% pivotal bootstrap CI of μ1 − μ2 (10000 resamples, seed 1)
  * significant at 5%: p < 0.05, or a BCI that excludes 0
  n/a: a side has fewer than 2 samples, so no variance: TPOT needs 2 seeds per method, forward transfer single-task references
  p = 0: both samples are constant and their means differ
  identical: both samples are constant and equal, so there is no p-value

Forward transfer (SPEC §8.4): μ1 − μ2, μ1 = mask-lc, μ2 = the row's method
method     CT8 n      CT8 p          CT8 BCI  CT12 n  CT12 p  CT12 BCI
ppo       6 vs 6  3.79e-04*    [0.36, 0.67]*  0 vs 0     n/a       n/a
mask-ri   6 vs 6   7.92e-01    [-0.09, 0.12]  0 vs 0     n/a       n/a
mask-blc  6 vs 2   7.58e-02  [-0.28, -0.08]*       -       -         -
  n: samples of mask-lc vs the row's method (seed × task values pooled); p: Welch's two-sided t-test; BCI: 95% pivotal bootstrap CI of μ1 − μ2 (10000 resamples, seed 1)
  * significant at 5%: p < 0.05, or a BCI that excludes 0
  n/a: a side has fewer than 2 samples, so no variance: TPOT needs 2 seeds per method, forward transfer single-task references
"#;
        assert_eq!(got, want, "\n{got}");
    }

    #[test]
    fn csv_has_one_row_per_comparison() {
        let got = render(&two_curricula(), "mask-lc", Format::Csv);
        let want = r#"curriculum,metric,baseline,method,n_baseline,n_method,mean_baseline,mean_method,mean_diff,p_value,p_significant,ci_method,ci_low,ci_high,ci_significant,note
CT8,tpot,mask-lc,ppo,3,3,702.3333333333334,153.33333333333334,549,0.00000026078152226277254,true,pivotal,539.3333333333334,558.6666666666667,true,
CT8,tpot,mask-lc,mask-ri,3,3,702.3333333333334,699.6666666666666,2.6666666666667425,0.7275117348871125,false,pivotal,-8.666666666666515,14.000000000000114,false,
CT8,tpot,mask-lc,mask-blc,3,1,,,,,,,,,,a side has fewer than 2 samples: no test
CT12,tpot,mask-lc,ppo,2,2,800,300,500,0,true,pivotal,500,500,true,p = 0: both samples are constant and their means differ
CT12,tpot,mask-lc,mask-ri,2,2,800,800,0,,false,pivotal,0,0,false,"identical: both samples are constant and equal, so there is no p-value"
CT8,forward_transfer,mask-lc,ppo,6,6,0.5666666666666667,0.05000000000000001,0.5166666666666666,0.00037913102206042803,true,pivotal,0.3583333333333333,0.6749999999999999,true,
CT8,forward_transfer,mask-lc,mask-ri,6,6,0.5666666666666667,0.55,0.016666666666666607,0.7917854667823998,false,pivotal,-0.09166666666666684,0.125,false,
CT8,forward_transfer,mask-lc,mask-blc,6,2,0.5666666666666667,0.75,-0.18333333333333335,0.07581822152510719,false,pivotal,-0.28333333333333344,-0.07500000000000007,true,
CT12,forward_transfer,mask-lc,ppo,0,0,,,,,,,,,,a side has fewer than 2 samples: no test
CT12,forward_transfer,mask-lc,mask-ri,0,0,,,,,,,,,,a side has fewer than 2 samples: no test
"#;
        assert_eq!(got, want, "\n{got}");
    }

    #[test]
    fn markdown_bolds_significant_cells() {
        let got = render(&two_curricula(), "mask-lc", Format::Markdown);
        assert!(
            got.contains("| ppo | 3 vs 3 | **"),
            "the LC − PPO cells are significant:\n{got}"
        );
        assert!(!got.contains("NaN"), "{got}");
    }

    #[test]
    fn a_baseline_missing_from_a_curriculum_is_named() {
        let got = render(&two_curricula(), "mask-blc", Format::Text);
        assert!(got.contains("no mask-blc"), "{got}");
        assert!(got.contains("1 vs 3"), "{got}");
        assert!(!got.contains("NaN"), "{got}");
    }
}
