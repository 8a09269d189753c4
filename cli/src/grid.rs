//! `maskrl grid FILE`: an experiment grid — run configs × methods × seeds, plus the
//! single-task-expert (STE) references that forward transfer is measured against — run as
//! parallel `maskrl run` processes within the machine's cores. A completed run is skipped, a
//! run killed part-way resumes from its checkpoint, progress shows with an ETA, and the grid
//! ends by printing the appendix tables of its runs (`maskrl report tables`, `significance`
//! and, beside the appendix's values, `paper`).
//!
//! ```toml
//! out_dir = "runs/grid-ct8"
//! configs = ["ct8"]                  # shipped names or TOML paths
//! methods = ["ppo", "mask-ri", "mask-lc", "mask-blc"]
//! seeds = [86, 87, 88]
//! references = true                  # STE: the PPO baseline on each trained task alone
//! set = ["eval.episodes=10"]         # `--set` for every run
//! ```

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser;
use indicatif::{HumanDuration, ProgressBar, ProgressStyle};
use serde::Deserialize;

use evaluator::store::{RunStatus, Store};

use crate::run::RunArgs;
use crate::service::interrupted;

#[derive(clap::Args)]
pub struct GridArgs {
    /// The grid file (TOML; the shipped ones are in configs/grids/).
    file: PathBuf,
    /// Runs at once (default: one per core the process may use, see `--threads`); each run
    /// computes on its share of the cores.
    #[arg(long)]
    jobs: Option<usize>,
    /// List every run of the grid and what would be done with it; run nothing.
    #[arg(long)]
    dry_run: bool,
}

/// A grid file. Every field but `set`, `scale` and `references` is required.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct GridFile {
    /// The folder the run folders are created in.
    out_dir: String,
    /// Run configs: shipped names (`ct8`, `ct12`, `ct8md`, `mg10`, `procgen`) or TOML paths
    /// (relative to the grid file).
    configs: Vec<String>,
    /// Methods as `maskrl run --method` takes them, optionally with `:options`: a mask kind
    /// (`mask-ri:binary`, CW10's RI_D, runs `--method mask-ri --set mask_kind=binary`) or an
    /// LC/BLC combination (`mask-lc:running-average`, `mask-lc:templates=3`, appendix G1).
    methods: Vec<String>,
    seeds: Vec<u64>,
    /// Also run the STE references: the PPO baseline on each trained task alone, per seed.
    #[serde(default = "yes")]
    references: bool,
    /// `--scale` for every run (default the configs' own).
    #[serde(default)]
    scale: Option<f64>,
    /// `--set KEY=VALUE` overrides for every run.
    #[serde(default)]
    set: Vec<String>,
}

fn yes() -> bool {
    true
}

/// One run of the grid.
struct Job {
    /// `maskrl run` arguments of a fresh run.
    args: Vec<String>,
    dir: PathBuf,
    /// Task visits it trains: the progress bar's weight.
    visits: u64,
    state: State,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Fresh,
    /// A folder whose run did not finish: resumed from its checkpoint.
    Resume,
    Done,
}

pub fn run(args: GridArgs) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(&args.file)
        .with_context(|| format!("reading grid file {}", args.file.display()))?;
    let grid: GridFile =
        toml::from_str(&text).map_err(|e| anyhow::anyhow!("grid {}: {e}", args.file.display()))?;
    let base = args.file.parent().unwrap_or(Path::new("."));
    let jobs = expand(&grid, base)?;
    let cores = nn::Threads::all_cores().count();
    let parallel = args.jobs.unwrap_or(cores).clamp(1, jobs.len().max(1));
    let threads = (cores / parallel).max(1);
    println!(
        "grid {}: {} runs ({} done), {parallel} at a time on {threads} thread(s) each",
        args.file.display(),
        jobs.len(),
        jobs.iter().filter(|j| j.state == State::Done).count()
    );
    if args.dry_run {
        for j in &jobs {
            println!("  {:?}\t{}", j.state, j.dir.display());
        }
        return Ok(());
    }
    let failed = run_all(&jobs, parallel, threads)?;
    if failed > 0 {
        bail!("{failed} run(s) of the grid failed; see their logs in OUT_DIR/logs");
    }
    let dirs: Vec<String> = jobs.iter().map(|j| j.dir.display().to_string()).collect();
    let lc_and_others = grid.methods.len() > 1 && grid.methods.iter().any(|m| m == "mask-lc");
    report(&dirs, lc_and_others)
}

/// Every run of `grid`, with what is to be done with it.
fn expand(grid: &GridFile, base: &Path) -> anyhow::Result<Vec<Job>> {
    if grid.configs.is_empty() || grid.methods.is_empty() || grid.seeds.is_empty() {
        bail!("a grid needs at least one entry in each of `configs`, `methods` and `seeds`");
    }
    let mut jobs = Vec::new();
    for config in &grid.configs {
        let path = base.join(config);
        let config = if path.is_file() {
            path.display().to_string()
        } else {
            config.clone()
        };
        let mut trained = Vec::new();
        for &seed in &grid.seeds {
            for method in &grid.methods {
                let (j, tasks) = job(grid, &config, seed, method, None)?;
                jobs.push(j);
                trained = tasks;
            }
            if grid.references {
                for &k in &trained {
                    jobs.push(job(grid, &config, seed, "ppo", Some(k))?.0);
                }
            }
        }
    }
    Ok(jobs)
}

/// The run of `config` with `method` and `seed` (task `single` alone, for a reference), and
/// the curriculum tasks it trains, each once.
fn job(
    grid: &GridFile,
    config: &str,
    seed: u64,
    method: &str,
    single: Option<usize>,
) -> anyhow::Result<(Job, Vec<usize>)> {
    let mut args: Vec<String> = vec!["run".into(), config.into()];
    // `mask-ri:binary`: the method on that mask kind (CW10's RI_D beside RI_C);
    // `mask-lc:running-average`, `mask-lc:templates=3`: LC/BLC with appendix G1's combinations.
    let mut parts = method.split(':');
    let method = parts.next().unwrap_or_default();
    args.extend(["--method".into(), method.into()]);
    for option in parts {
        args.extend(
            method_option(option)?
                .into_iter()
                .flat_map(|s| ["--set".into(), s]),
        );
    }
    args.extend(["--seed".into(), seed.to_string()]);
    args.extend(["--out".into(), grid.out_dir.clone()]);
    if let Some(scale) = grid.scale {
        args.extend(["--scale".into(), scale.to_string()]);
    }
    if let Some(k) = single {
        args.extend(["--single-task".into(), k.to_string()]);
    }
    for set in &grid.set {
        args.extend(["--set".into(), set.clone()]);
    }
    let run = parse_run(&args)?;
    let dir = run.run_dir()?;
    let cfg = crate::run::resolve_config(&run)?;
    let plan = learner::lifelong::RunPlan::new(cfg, String::new(), dir.clone())?;
    let mut trained = plan.tasks.clone();
    trained.sort_unstable();
    trained.dedup();
    let job = Job {
        state: state_of(&dir),
        args,
        dir,
        visits: plan.tasks.len() as u64,
    };
    Ok((job, trained))
}

/// The `--set` overrides of one `:option` of a grid method.
fn method_option(option: &str) -> anyhow::Result<Vec<String>> {
    Ok(match option.split_once('=') {
        None if matches!(option, "binary" | "continuous") => vec![format!("mask_kind={option}")],
        None if matches!(option, "all-masks" | "running-average" | "templates") => {
            vec![format!("mask_combine={option}")]
        }
        Some(("templates", n)) if n.parse::<usize>().is_ok_and(|n| n > 0) => vec![
            "mask_combine=templates".into(),
            format!("mask_templates={n}"),
        ],
        _ => bail!(
            "methods: option `:{option}`: expected a mask kind (binary, continuous) or a \
             combination (all-masks, running-average, templates, templates=N with N ≥ 1)"
        ),
    })
}

/// `maskrl run ARGS` as the command line would parse it.
fn parse_run(args: &[String]) -> anyhow::Result<RunArgs> {
    #[derive(Parser)]
    struct One {
        #[command(flatten)]
        run: RunArgs,
    }
    let one = One::try_parse_from(args.iter()).map_err(|e| anyhow::anyhow!("{e}"))?;
    Ok(one.run)
}

fn state_of(dir: &Path) -> State {
    let Ok(store) = Store::open_read_only(dir.join("results.sqlite")) else {
        return State::Fresh;
    };
    let run_id = dir.file_name().and_then(|n| n.to_str()).unwrap_or_default();
    match store.run(run_id) {
        Ok(r) if r.status == RunStatus::Completed => State::Done,
        Ok(_) => State::Resume,
        Err(_) => State::Fresh,
    }
}

/// Runs the jobs not done yet, `parallel` at a time; how many failed.
fn run_all(jobs: &[Job], parallel: usize, threads: usize) -> anyhow::Result<usize> {
    let stop = interrupted();
    let total: u64 = jobs.iter().map(|j| j.visits).sum();
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} task visits ({msg}, eta {eta})",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let done: u64 = jobs
        .iter()
        .filter(|j| j.state == State::Done)
        .map(|j| j.visits)
        .sum();
    bar.set_position(done);
    let mut waiting: Vec<&Job> = jobs.iter().filter(|j| j.state != State::Done).collect();
    waiting.reverse();
    let (mut running, mut failed, mut finished) = (Vec::<(Child, &Job, Instant)>::new(), 0, 0);
    let started = Instant::now();
    while !waiting.is_empty() || !running.is_empty() {
        if stop.load(Ordering::Relaxed) {
            for (mut child, _, _) in running {
                let _ = child.kill();
                let _ = child.wait();
            }
            bail!("interrupted: run `maskrl grid` again to resume the unfinished runs");
        }
        while running.len() < parallel
            && let Some(job) = waiting.pop()
        {
            running.push((spawn(job, threads)?, job, Instant::now()));
        }
        let mut i = 0;
        while i < running.len() {
            let Some(status) = running[i].0.try_wait()? else {
                i += 1;
                continue;
            };
            let (_, job, t0) = running.swap_remove(i);
            finished += 1;
            bar.inc(job.visits);
            let progress = progress_line(bar.position() - done, total - bar.position(), started);
            let name = job.dir.file_name().unwrap_or_default().to_string_lossy();
            if status.success() {
                say(
                    &bar,
                    format!("done   {name} in {:.0?}", t0.elapsed()),
                    &progress,
                );
            } else {
                failed += 1;
                let log = log_of(job);
                say(
                    &bar,
                    format!("FAILED {name} ({status}); see {}", log.display()),
                    &progress,
                );
            }
            bar.set_message(format!("{finished} runs finished, {failed} failed"));
        }
        std::thread::sleep(Duration::from_millis(200));
    }
    bar.finish();
    tracing::info!(
        runs = finished,
        failed,
        wall_s = started.elapsed().as_secs(),
        "grid finished"
    );
    Ok(failed)
}

/// A line above the bar, or on stderr with the bar's `progress` when there is no bar (not a
/// terminal: a grid under nohup or a batch scheduler).
fn say(bar: &ProgressBar, line: String, progress: &str) {
    if bar.is_hidden() {
        eprintln!("{line} [{progress}]");
    } else {
        bar.println(line);
    }
}

/// Progress for a line without a bar: the task visits this invocation trained (`done`) of
/// all it has to, their rate since `started` and an ETA from it (visits of runs finished
/// before, which took no time here, stay out of both).
fn progress_line(done: u64, left: u64, started: Instant) -> String {
    let hours = started.elapsed().as_secs_f64() / 3600.0;
    let rate = done as f64 / hours.max(1e-9);
    let eta = if left == 0 {
        "0s".to_string()
    } else if done == 0 {
        "?".to_string()
    } else {
        format!(
            "{:#}",
            HumanDuration(Duration::from_secs_f64(left as f64 / rate * 3600.0))
        )
    };
    format!(
        "{done} of {} task visits this time, {rate:.1}/h, eta {eta}",
        done + left
    )
}

/// `OUT_DIR/logs/<run>.log`: beside the run folders, not among them (`runs/*` globs stay
/// run folders).
fn log_of(job: &Job) -> PathBuf {
    let mut name = job.dir.file_name().unwrap_or_default().to_os_string();
    name.push(".log");
    let out = job.dir.parent().unwrap_or(Path::new("."));
    out.join("logs").join(name)
}

/// Starts `job` as a `maskrl run` process on `threads` cores, its output to its log file.
fn spawn(job: &Job, threads: usize) -> anyhow::Result<Child> {
    let exe = std::env::current_exe().context("finding the maskrl binary")?;
    if let Some(logs) = log_of(job).parent() {
        std::fs::create_dir_all(logs).with_context(|| format!("creating {}", logs.display()))?;
    }
    let log = std::fs::File::create(log_of(job))
        .with_context(|| format!("creating {}", log_of(job).display()))?;
    let mut cmd = Command::new(exe);
    cmd.args(["--threads", &threads.to_string()]);
    match job.state {
        State::Resume => cmd.args(["run", "--resume"]).arg(&job.dir),
        _ if job.dir.exists() => cmd.args(&job.args).arg("--force"),
        _ => cmd.args(&job.args),
    };
    cmd.stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log);
    crate::service::launch::die_with_launcher(&mut cmd);
    cmd.spawn()
        .with_context(|| format!("starting the run {}", job.dir.display()))
}

/// Prints the appendix tables of the grid's runs.
fn report(dirs: &[String], lc_baseline: bool) -> anyhow::Result<()> {
    let exe = std::env::current_exe().context("finding the maskrl binary")?;
    let mut reports = vec![vec!["report".to_owned(), "tables".to_owned()]];
    if lc_baseline {
        reports.push(vec!["report".to_owned(), "significance".to_owned()]);
        reports.push(vec!["report".to_owned(), "paper".to_owned()]);
    }
    for mut r in reports {
        r.extend(dirs.iter().cloned());
        let status = Command::new(&exe).args(&r).status()?;
        if !status.success() {
            bail!("`maskrl {}` failed ({status})", r[..2].join(" "));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::method_option;

    #[test]
    fn method_options_are_mask_kinds_or_combinations() {
        assert_eq!(method_option("binary").unwrap(), ["mask_kind=binary"]);
        assert_eq!(
            method_option("running-average").unwrap(),
            ["mask_combine=running-average"]
        );
        assert_eq!(
            method_option("templates=4").unwrap(),
            ["mask_combine=templates", "mask_templates=4"]
        );
        for bad in ["templates=0", "templates=x", "supsup", "binary=1"] {
            let err = method_option(bad).unwrap_err().to_string();
            assert!(err.contains(&format!(":{bad}")), "{err}");
        }
    }
}
