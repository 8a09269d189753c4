//! `maskrl report`: the appendix's tables and figures from many run folders.
//!
//! Every subcommand first collects its runs ([`collect`]): it reads each folder
//! ([`crate::report::runs::load`]), leaves out those it cannot use (unreadable, empty, still running;
//! each named on stderr, and the command then exits non-zero), refuses the same curriculum,
//! method and seed twice and runs of one curriculum trained on different schedules, and groups
//! the rest by curriculum, then method ([`Collection`]). Single-task runs are the references of
//! forward transfer, not a method.
//!
//! - [`significance`]: Welch p-value and bootstrap CI of μ_baseline − μ_method (SPEC §9,
//!   appendix Tables 7–13).
//! - [`tables`]: per-task forward transfer, time to X% of optimal, final performance and TPOT
//!   (appendix Tables 19–23, 25–29).
//! - [`plots`]: continual-evaluation curves per task and the lifelong training curve (SVG, PNG),
//!   and from each mask run's trained bank the β coefficients and mask distances per layer
//!   ([`masks`], appendix Figures 7, 15–17).
//! - [`tensorboard`]: each run's eval, training-return, frames/s and loss curves as a
//!   TensorBoard event file.
//! - [`csv`]: each run's store as one CSV file per table.
//! - [`original`]: training curves beside the original code's logs, frame for frame.
//!
//! Underneath: [`runs`] reads run folders into the paper's per-run metrics (shared with
//! `maskrl metrics`), [`cora`] lays out CORA's matrices for the ProcGen tables.

pub(crate) mod cora;
mod csv;
mod masks;
mod original;
mod paper;
pub(crate) mod plots;
pub(crate) mod runs;
mod significance;
pub(crate) mod table;
mod tables;
pub(crate) mod tensorboard;

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, bail};

use evaluator::store::RunStatus;
use learner::config::{Algorithm, RunConfig};
use stats::TepRule;

use runs::{LoadedRun, RunMetrics, method_label};

#[derive(clap::Subcommand)]
pub enum ReportCommand {
    /// Significance of each method's difference from a baseline: Welch p-value and bootstrap
    /// CI of μ_baseline − μ_method for TPOT and (where single-task references are given)
    /// forward transfer, one column pair per curriculum (appendix Tables 7–13).
    Significance(significance::SignificanceArgs),
    /// Per-task tables over seeds: forward transfer, time to X% of optimal ("Fail" where a
    /// seed never got there), final performance, and TPOT mean ± std.
    Tables(tables::TablesArgs),
    /// Figures (SVG and PNG): continual-evaluation curves per task with task boundaries and
    /// seed bands, the lifelong training curve, and per mask run the β coefficients and the
    /// pairwise mask distances of every layer (appendix Figures 7, 15–17).
    Plots(plots::PlotsArgs),
    /// TensorBoard event files, one folder per run: eval/<task> per eval point,
    /// train/episode_return, train/fps and the recorded losses per iteration.
    Tensorboard(tensorboard::TensorboardArgs),
    /// Each run's results store as CSV, one folder per run and one file per table.
    Csv(csv::CsvArgs),
    /// Every appendix comparison the runs can fill (TPOT and forward-transfer significance
    /// against MASK LC, average forward transfer) beside the paper's values, with whether
    /// direction and significance agree. Markdown, or CSV.
    Paper(paper::PaperArgs),
    /// Training curves beside the original code's, frame for frame: maskrl runs (seeds as
    /// mean ± sd) and CORA/TorchBeast monobeast logs (`impala_logs.log`) in the same frame
    /// bins, each bin the mean return of the episodes that ended in it; a table per method,
    /// with `--out` a CSV and a figure.
    Original(original::OriginalArgs),
}

pub fn run(command: ReportCommand) -> anyhow::Result<()> {
    let skipped = match command {
        ReportCommand::Significance(args) => significance::run(args)?,
        ReportCommand::Tables(args) => tables::run(args)?,
        ReportCommand::Plots(args) => plots::run(args)?,
        ReportCommand::Tensorboard(args) => tensorboard::run(args)?,
        ReportCommand::Csv(args) => csv::run(args)?,
        ReportCommand::Paper(args) => paper::run(args)?,
        ReportCommand::Original(args) => original::run(args)?,
    };
    if skipped > 0 {
        bail!("{skipped} run folder(s) left out of the report (see the lines above)");
    }
    Ok(())
}

/// The run folders every report reads.
#[derive(clap::Args)]
struct RunsArgs {
    /// Run folders (each holds `results.sqlite`), or folders of run folders (a grid's
    /// `out_dir`). Lifelong runs are grouped by curriculum and method; `--single-task` runs
    /// among them are the forward-transfer references.
    #[arg(required = true)]
    runs: Vec<PathBuf>,
    /// The curve forward transfer's AUCs come from: `eval` (continual evaluation) or `train`.
    #[arg(long, value_enum, default_value_t)]
    ft_curve: runs::FtCurve,
}

/// One run: what was read and its metrics.
struct Run {
    loaded: LoadedRun,
    metrics: RunMetrics,
}

/// The lifelong runs of one method on one curriculum, by seed.
struct MethodRuns {
    /// `ppo`, `mask-ri`, `mask-lc`, `mask-blc`, with `-continuous` for continuous masks.
    method: String,
    runs: Vec<Run>,
}

/// The runs of one curriculum.
struct CurriculumRuns {
    /// The curriculum as configured (a built-in name or a TOML path).
    curriculum: String,
    /// The benchmark name the runs stored (`CT8`).
    label: String,
    task_names: Vec<String>,
    /// Methods in the order ppo, mask-ri, mask-lc, mask-blc, then any other by name.
    methods: Vec<MethodRuns>,
    /// Single-task reference runs given for this curriculum.
    n_references: usize,
}

/// Every usable run given, by curriculum (in the order first given).
struct Collection {
    curricula: Vec<CurriculumRuns>,
    /// Folders left out, each already reported on stderr.
    n_skipped: usize,
}

impl MethodRuns {
    fn seeds(&self) -> String {
        let seeds: Vec<String> = self
            .runs
            .iter()
            .map(|r| r.metrics.seed.to_string())
            .collect();
        format!(
            "{} ({} seed{}: {})",
            self.method,
            seeds.len(),
            if seeds.len() == 1 { "" } else { "s" },
            seeds.join(", ")
        )
    }
}

impl CurriculumRuns {
    /// One line naming the curriculum, its methods with their seeds and the references.
    fn summary(&self) -> String {
        let methods: Vec<String> = self.methods.iter().map(MethodRuns::seeds).collect();
        let eval_points = self.methods[0].runs[0].metrics.eval_points;
        format!(
            "{}: {eval_points} eval points per run; {}; {} single-task reference run(s)",
            self.label,
            methods.join("; "),
            self.n_references
        )
    }

    fn method(&self, method: &str) -> Option<&MethodRuns> {
        self.methods.iter().find(|m| m.method == method)
    }
}

/// `mask_lc`, `MASK_LC` and `mask-lc` name the same method.
fn normalise_method(name: &str) -> String {
    name.trim().to_lowercase().replace('_', "-")
}

/// Sort key of a method: the paper's order, then by name.
fn method_rank(method: &str) -> (usize, String) {
    let order = [
        "ppo",
        "ewc-sh",
        "ewc-mh",
        "online-ewc",
        "clear",
        "mask-ri",
        "mask-lc",
        "mask-blc",
    ];
    let base = method.strip_suffix("-continuous").unwrap_or(method);
    let rank = order.iter().position(|&m| m == base).unwrap_or(order.len());
    (rank, method.to_owned())
}

/// What makes the eval points and TPOT of two runs of one curriculum comparable: the steps per
/// task and cycles, the iteration (PPO) or batch (IMPALA) size and the eval cadence.
fn schedule(config: &RunConfig) -> String {
    let steps = format!(
        "steps_per_task {} × scale {}, {} cycle(s)",
        config.steps_per_task, config.scale, config.cycles
    );
    match config.algorithm {
        Algorithm::Ppo => format!(
            "{steps}, {} workers × rollout {}, eval every {} iterations × {} episodes",
            config.ppo.n_workers,
            config.ppo.rollout_len,
            config.eval.interval_iterations,
            config.eval.episodes
        ),
        Algorithm::Impala => {
            let im = &config.impala;
            format!(
                "{steps}, IMPALA batch {} × unroll {}, eval every {} frames × {} episodes",
                im.batch_size, im.unroll_len, im.eval_interval_steps, config.eval.episodes
            )
        }
    }
}

/// Reads, filters, checks and groups the run folders (see the module doc).
fn collect(runs_args: &RunsArgs, rule: TepRule, fraction: f64) -> anyhow::Result<Collection> {
    let dirs = run_folders(&runs_args.runs)?;
    let mut loaded = Vec::new();
    let mut n_skipped = 0;
    for dir in &dirs {
        let why = match runs::load(dir) {
            Err(e) => format!("{e:#}"),
            Ok(r) if r.stored.status != RunStatus::Completed => format!(
                "the run is {} ({} eval points so far); only completed runs are reported",
                r.stored.status.as_str(),
                r.matrix.means.len()
            ),
            Ok(r) if r.matrix.means.is_empty() => "the run has no eval points".to_owned(),
            Ok(r) => {
                loaded.push(r);
                continue;
            }
        };
        eprintln!("maskrl report: left out {}: {why}", dir.display());
        n_skipped += 1;
    }
    if loaded.is_empty() {
        bail!(
            "none of the {} run folder(s) given holds a completed run with eval points",
            dirs.len()
        );
    }
    check_duplicates(&loaded)?;
    check_schedules(&loaded)?;
    let metrics = runs::metrics_of_all(&loaded, rule, fraction, runs_args.ft_curve)?;
    Ok(Collection {
        curricula: group(loaded, metrics),
        n_skipped,
    })
}

/// The run folders given, a folder that holds run folders (a grid's `out_dir`) standing for
/// each of them, in name order.
fn run_folders(given: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for dir in given {
        if dir.join("results.sqlite").is_file() || !dir.is_dir() {
            out.push(dir.clone());
            continue;
        }
        let mut inner: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("results.sqlite").is_file())
            .collect();
        if inner.is_empty() {
            out.push(dir.clone());
        }
        inner.sort();
        out.extend(inner);
    }
    Ok(out)
}

/// The same run given twice (or one seed of a method from two folders) would be counted as two
/// samples.
fn check_duplicates(loaded: &[LoadedRun]) -> anyhow::Result<()> {
    let mut seen: BTreeMap<(String, String, u64, Option<usize>), &LoadedRun> = BTreeMap::new();
    for r in loaded {
        let c = &r.config;
        let key = (c.curriculum.clone(), method_label(c), c.seed, c.single_task);
        if let Some(first) = seen.insert(key, r) {
            bail!(
                "{} and {} are both {} {} seed {}{}: give one folder per seed",
                first.dir.display(),
                r.dir.display(),
                r.stored.info.benchmark,
                method_label(c),
                c.seed,
                c.single_task
                    .map_or(String::new(), |k| format!(" (single task {k})"))
            );
        }
    }
    Ok(())
}

/// Runs of one curriculum must share their schedule, or their TPOTs are not comparable.
fn check_schedules(loaded: &[LoadedRun]) -> anyhow::Result<()> {
    let mut by_curriculum: BTreeMap<&str, BTreeMap<String, Vec<String>>> = BTreeMap::new();
    for r in loaded {
        by_curriculum
            .entry(&r.config.curriculum)
            .or_default()
            .entry(schedule(&r.config))
            .or_default()
            .push(r.dir.display().to_string());
    }
    for (curriculum, schedules) in by_curriculum {
        if schedules.len() > 1 {
            let lines: Vec<String> = schedules
                .iter()
                .map(|(s, dirs)| format!("  {s}: {}", dirs.join(", ")))
                .collect();
            bail!(
                "the {curriculum} runs were trained on different schedules, so their metrics \
                 are not comparable; report one schedule at a time:\n{}",
                lines.join("\n")
            );
        }
    }
    Ok(())
}

fn group(loaded: Vec<LoadedRun>, metrics: Vec<RunMetrics>) -> Vec<CurriculumRuns> {
    let mut curricula: Vec<CurriculumRuns> = Vec::new();
    for (loaded, metrics) in loaded.into_iter().zip(metrics) {
        let curriculum = loaded.config.curriculum.clone();
        let idx = match curricula.iter().position(|c| c.curriculum == curriculum) {
            Some(idx) => idx,
            None => {
                curricula.push(CurriculumRuns {
                    curriculum,
                    label: loaded.stored.info.benchmark.clone(),
                    task_names: metrics.tasks.iter().map(|t| t.name.clone()).collect(),
                    methods: Vec::new(),
                    n_references: 0,
                });
                curricula.len() - 1
            }
        };
        let c = &mut curricula[idx];
        if loaded.config.single_task.is_some() {
            c.n_references += 1;
            continue;
        }
        let method = method_label(&loaded.config);
        let run = Run { loaded, metrics };
        match c.methods.iter_mut().find(|m| m.method == method) {
            Some(m) => m.runs.push(run),
            None => c.methods.push(MethodRuns {
                method,
                runs: vec![run],
            }),
        }
    }
    for c in &mut curricula {
        c.methods.sort_by_key(|m| method_rank(&m.method));
        for m in &mut c.methods {
            m.runs.sort_by_key(|r| r.metrics.seed);
        }
    }
    // A curriculum given only through single-task references has nothing to report.
    curricula.retain(|c| !c.methods.is_empty());
    curricula
}

/// "tasks: 1 = d3t0, 2 = d3t1, …": the table columns are 1-based, as in the appendix.
fn task_legend(names: &[String]) -> String {
    let names: Vec<String> = names
        .iter()
        .enumerate()
        .map(|(k, n)| format!("{} = {n}", k + 1))
        .collect();
    format!("tasks: {}", names.join(", "))
}

/// Why there is no forward-transfer table.
fn no_forward_transfer(n_references: usize) -> String {
    if n_references == 0 {
        "No forward transfer: no single-task reference runs (`maskrl run --single-task K`) \
         were given.\n"
            .to_owned()
    } else {
        format!(
            "No forward transfer: FT is undefined for every task of the {n_references} \
             single-task reference run(s) given (a reference AUC of 1, or no eval point in the \
             task's window).\n"
        )
    }
}

fn tep_rule(name: &str) -> TepRule {
    if name == "trapz" {
        TepRule::Trapz
    } else {
        TepRule::Sum
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_sort_in_the_papers_order() {
        let mut m = vec!["mask-blc", "zeta", "ppo", "mask-lc-continuous", "mask-lc"];
        m.sort_by_key(|m| method_rank(m));
        assert_eq!(
            m,
            ["ppo", "mask-lc", "mask-lc-continuous", "mask-blc", "zeta"]
        );
        assert_eq!(normalise_method(" MASK_LC"), "mask-lc");
    }

    #[test]
    fn runs_on_different_schedules_are_refused() {
        let run = |curriculum, method| fixture::run(curriculum, method, 1, 0.0, &[None], None);
        let lc = run("ct8", "mask-lc").loaded;
        let mut ppo = run("ct8", "ppo").loaded;
        ppo.config.scale = 0.5;
        let err = check_schedules(&[lc, ppo]).unwrap_err().to_string();
        assert!(
            err.contains("the ct8 runs were trained on different schedules")
                && err.contains("scale 0.5")
                && err.contains("/runs/ct8-ppo-s1"),
            "{err}"
        );
        // Another curriculum is another column, not a mismatch.
        let mut ct12 = run("ct12", "ppo").loaded;
        ct12.config.scale = 0.5;
        check_schedules(&[run("ct8", "mask-lc").loaded, ct12]).unwrap();
        // IMPALA runs are told apart by their own cadence, not by the unused PPO fields.
        let impala = |interval| {
            let mut r = run("procgen", "mask-lc").loaded;
            r.config.algorithm = Algorithm::Impala;
            r.config.impala.eval_interval_steps = interval;
            r
        };
        check_schedules(&[impala(250_000), impala(250_000)]).unwrap();
        let err = check_schedules(&[impala(250_000), impala(500_000)])
            .unwrap_err()
            .to_string();
        assert!(err.contains("eval every 500000 frames"), "{err}");
    }

    #[test]
    fn one_seed_twice_is_refused() {
        let run = |seed| fixture::run("ct8", "mask-lc", seed, 0.0, &[None], None).loaded;
        check_duplicates(&[run(1), run(2)]).unwrap();
        let err = check_duplicates(&[run(1), run(1)]).unwrap_err().to_string();
        assert!(err.contains("are both CT8 mask-lc seed 1"), "{err}");
    }
}

/// Runs made up in memory, for the report's unit tests.
#[cfg(test)]
pub(super) mod fixture {
    use evaluator::store::{EvalMatrix, RunInfo, StoredRun};

    use super::*;
    use crate::report::runs::TaskMetrics;

    /// A completed CT8-like run of `method` with the given TPOT and per-task FT (`None`: no
    /// reference for that task); every task's final value is 1 and its time to target `time`.
    pub(super) fn run(
        curriculum: &str,
        method: &str,
        seed: u64,
        tpot: f64,
        fts: &[Option<f64>],
        time: Option<u64>,
    ) -> Run {
        // ProcGen runs on the IMPALA learner.
        let algorithm = if curriculum == "procgen" {
            "impala"
        } else {
            "ppo"
        };
        let config = RunConfig::from_toml(&format!(
            "curriculum = '{curriculum}'\nmethod = '{method}'\nseed = {seed}\n\
             algorithm = '{algorithm}'"
        ))
        .expect("a valid config");
        let run_id = format!("{curriculum}-{method}-s{seed}");
        let dir = PathBuf::from(format!("/runs/{run_id}"));
        let tasks = fts
            .iter()
            .enumerate()
            .map(|(k, &ft)| TaskMetrics {
                task: k,
                name: format!("t{k}"),
                optimal: Some(1.0),
                final_eval: 1.0,
                time_to_target: time,
                time_to_target_steps: time,
                auc: None,
                forward_transfer: ft,
            })
            .collect();
        let loaded = LoadedRun {
            dir: dir.clone(),
            stored: StoredRun {
                info: RunInfo {
                    run_id: run_id.clone(),
                    benchmark: curriculum.to_uppercase(),
                    method: method.replace('-', "_"),
                    seed,
                    config_toml: String::new(),
                    started_at: String::new(),
                    maskrl_version: String::new(),
                },
                status: RunStatus::Completed,
                finished_at: None,
            },
            config,
            matrix: EvalMatrix {
                eval_indices: vec![0],
                global_steps: vec![512],
                means: vec![vec![1.0; fts.len()]],
            },
            train: Vec::new(),
            windows: BTreeMap::new(),
            stints: Vec::new(),
            phases: Vec::new(),
        };
        let metrics = RunMetrics {
            run: run_id,
            dir,
            curriculum: curriculum.to_owned(),
            method: method.to_owned(),
            seed,
            status: "completed".to_owned(),
            single_task: None,
            eval_points: 1,
            tpot: Some(tpot),
            tpot_train_test: None,
            tasks,
            forward_transfer_mean: None,
            cora: None,
        };
        Run { loaded, metrics }
    }

    /// Groups `runs` as `collect` would (curricula in order of appearance).
    pub(super) fn collection(runs: Vec<Run>, n_references: usize) -> Collection {
        let (loaded, metrics) = runs.into_iter().map(|r| (r.loaded, r.metrics)).unzip();
        let mut curricula = group(loaded, metrics);
        for c in &mut curricula {
            c.n_references = n_references;
        }
        Collection {
            curricula,
            n_skipped: 0,
        }
    }
}
