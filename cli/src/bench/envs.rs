//! Environment throughput.

use std::time::Instant;

use envs::{ActionSpec, Env, VecEnv, registry};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

use super::{BenchOpts, Figure, Target};

/// Cases: (environment name, single-core target in steps/s from the issue,
/// the Python original's steps/s on this machine kind from STACK.md).
const CASES: &[(&str, Option<f64>, Option<f64>)] = &[
    ("ctgraph-d3", Some(2_000_000.0), Some(12_000.0)),
    ("ct8", Some(2_000_000.0), Some(12_000.0)),
    ("ctgraph-d5", None, None),
    (
        "MiniGrid-SimpleCrossingS9N1-v0@860",
        Some(500_000.0),
        Some(10_600.0),
    ),
    (
        "MiniGrid-LavaCrossingS9N2-v0@861",
        Some(500_000.0),
        Some(10_600.0),
    ),
    ("mg10", Some(500_000.0), Some(10_600.0)),
];

/// The paper's six ProcGen games (SPEC.md §6.3), measured when `libenv.so` is found.
const PROCGEN_GAMES: &[&str] = &[
    "climber",
    "dodgeball",
    "ninja",
    "starpilot",
    "bigfish",
    "fruitbot",
];

/// ProcGen's per-core target from the ProcGen issue.
const PROCGEN_TARGET: f64 = 30_000.0;

fn cases() -> Vec<(String, Option<f64>, Option<f64>)> {
    let mut cases: Vec<_> = CASES
        .iter()
        .map(|&(name, target, anchor)| (name.to_owned(), target, anchor))
        .collect();
    match envs::procgen::library_path() {
        Ok(_) => cases.extend(
            PROCGEN_GAMES
                .iter()
                .map(|g| (format!("procgen:{g}"), Some(PROCGEN_TARGET), None)),
        ),
        Err(e) => tracing::warn!("ProcGen cases skipped: {e}"),
    }
    cases
}

/// Environments per core in the vectorised case (the paper's PPO uses 4 workers).
const ENVS_PER_CORE: usize = 16;

/// One Meta-World env's steps/s in the Python original (SPEC §6.4: 1.5k–6.0k, mean 2.35k).
const CW_PYTHON_STEPS_PER_S: f64 = 2_350.0;

pub fn run(opts: BenchOpts) -> anyhow::Result<Vec<Figure>> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut figures = Vec::new();
    match envs::metaworld::WorkerCommand::from_setup() {
        Ok(_) => {
            for n in [1, cores] {
                figures.push(Figure {
                    bench: "envs",
                    case: format!("cw10 {n} worker(s) in one VecEnv, stepped at once"),
                    value: measure_cw(n, opts.seconds)?,
                    unit: "steps/s",
                    target: None,
                    anchor: Some(CW_PYTHON_STEPS_PER_S * n as f64),
                });
            }
        }
        Err(e) => tracing::warn!("CW10 cases skipped: {e}"),
    }
    for (name, target, anchor) in cases() {
        let name = name.as_str();
        // Build once up front so a bad name fails before any measuring.
        let probe = registry::make(name)?;
        let ActionSpec::Discrete(n_actions) = *probe.action_spec() else {
            anyhow::bail!("`{name}`: only discrete action spaces are benchmarked");
        };
        let tasks = probe.num_tasks();
        drop(probe);

        let single = measure_vec(name, 1, n_actions, tasks, opts.seconds, 0)?;
        figures.push(Figure {
            bench: "envs",
            case: format!("{name} single env, 1 core"),
            value: single,
            unit: "steps/s",
            target: target.map(Target::AtLeast),
            anchor,
        });

        let per_core: Vec<f64> = std::thread::scope(|s| {
            let handles: Vec<_> = (0..cores)
                .map(|c| {
                    s.spawn(move || {
                        measure_vec(
                            name,
                            ENVS_PER_CORE,
                            n_actions,
                            tasks,
                            opts.seconds,
                            c as u64,
                        )
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("bench thread panicked"))
                .collect::<anyhow::Result<_>>()
        })?;
        figures.push(Figure {
            bench: "envs",
            case: format!("{name} {ENVS_PER_CORE}x{cores} envs, {cores} cores"),
            value: per_core.iter().sum(),
            unit: "steps/s",
            target: None,
            anchor: None,
        });
    }
    Ok(figures)
}

/// Steps `n` CW10 envs (a worker process each) in one [`VecEnv`] with random actions for
/// about `seconds`, cycling through the tasks, and returns steps per second; the workers'
/// start-up is not counted.
fn measure_cw(n: usize, seconds: f64) -> anyhow::Result<f64> {
    let envs: Vec<Box<dyn Env>> = (0..n)
        .map(|_| registry::make("cw10"))
        .collect::<Result<_, _>>()?;
    let mut venv = VecEnv::new(envs, 0);
    let mut rng = Pcg64Mcg::seed_from_u64(0);
    let actions: Vec<f32> = (0..4 * 500 * n)
        .map(|_| rng.random_range(-1.0..=1.0))
        .collect();
    let (mut steps, mut task) = (0u64, 0);
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        venv.set_task(task % 10)?;
        task += 1;
        for t in 0..500 {
            venv.step_continuous(&actions[t * 4 * n..(t + 1) * 4 * n]);
        }
        steps += 500 * n as u64;
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}

/// Steps `n` environments of `name` with random actions for about `seconds`,
/// cycling through its tasks, and returns steps per second.
fn measure_vec(
    name: &str,
    n: usize,
    n_actions: usize,
    tasks: usize,
    seconds: f64,
    seed: u64,
) -> anyhow::Result<f64> {
    let envs: Vec<Box<dyn Env>> = (0..n)
        .map(|_| registry::make(name))
        .collect::<Result<_, _>>()?;
    let mut venv = VecEnv::new(envs, seed * 1000);
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    // Pre-draw actions so the figure measures the environment, not the RNG.
    let actions: Vec<usize> = (0..4096 * n)
        .map(|_| rng.random_range(0..n_actions))
        .collect();
    let chunk = 1024;
    let mut steps = 0u64;
    let mut task = 0;
    let start = Instant::now();
    while start.elapsed().as_secs_f64() < seconds {
        if tasks > 1 {
            venv.set_task(task % tasks)?;
            task += 1;
        }
        for i in 0..chunk {
            let at = (i % 4096) * n;
            venv.step_discrete(&actions[at..at + n]);
        }
        steps += (chunk * n) as u64;
    }
    Ok(steps as f64 / start.elapsed().as_secs_f64())
}
