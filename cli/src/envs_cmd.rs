//! `maskrl envs ...`

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::{Subcommand, ValueEnum};
use envs::{Action, ActionSpec, registry};
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;

#[derive(Subcommand)]
pub enum EnvsCommand {
    /// List the environment names `show` and `rollout` accept.
    List,
    /// Print the state after reset (and optional expert steps) as ASCII, or as a PNG.
    Show {
        name: String,
        /// Task index (curriculum position or leaf index).
        #[arg(long, default_value_t = 0)]
        task: usize,
        /// Expert steps to take before showing.
        #[arg(long, default_value_t = 0)]
        steps: usize,
        /// Also write the picture to this PNG file.
        #[arg(long)]
        png: Option<PathBuf>,
    },
    /// Run episodes and print their returns.
    Rollout {
        name: String,
        /// Task index; all tasks when omitted.
        #[arg(long)]
        task: Option<usize>,
        #[arg(long, default_value_t = 3)]
        episodes: usize,
        #[arg(long, value_enum, default_value_t = Policy::Expert)]
        policy: Policy,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write the episodes as an animated PNG (up to 2000 frames, 8 per second).
        #[arg(long)]
        animate: Option<PathBuf>,
        /// Also write every observation as JSON lines: `{"task", "episode", "t", "action",
        /// "reward", "done", "obs"}`, `t` 0 the reset (its action `null`).
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// Replay golden test-vector files; exits non-zero on any mismatch.
    Replay {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print at most this many mismatches per file.
        #[arg(long, default_value_t = 50)]
        max_mismatches: usize,
    },
}

#[derive(Clone, Copy, ValueEnum)]
pub enum Policy {
    /// Uniformly random actions.
    Random,
    /// The environment's own optimal action (CT-graph path, Minigrid shortest path).
    Expert,
}

pub fn run(command: EnvsCommand) -> anyhow::Result<()> {
    match command {
        EnvsCommand::List => {
            for (name, description) in registry::list() {
                println!("{name:<52} {description}");
            }
            Ok(())
        }
        EnvsCommand::Show {
            name,
            task,
            steps,
            png,
        } => show(&name, task, steps, png),
        EnvsCommand::Rollout {
            name,
            task,
            episodes,
            policy,
            seed,
            animate,
            trace,
        } => rollout(
            &name,
            task,
            episodes,
            policy,
            seed,
            animate,
            trace.as_deref(),
        ),
        EnvsCommand::Replay {
            files,
            max_mismatches,
        } => replay(&files, max_mismatches),
    }
}

fn show(name: &str, task: usize, steps: usize, png: Option<PathBuf>) -> anyhow::Result<()> {
    let mut env = registry::make(name)?;
    env.set_task(task)?;
    let mut obs = vec![0.0; env.obs_spec().len()];
    env.reset(&mut obs);
    for _ in 0..steps {
        let Some(a) = env.expert_action() else {
            bail!("`{name}` has no expert policy to take --steps with");
        };
        if env.step(Action::Discrete(a), &mut obs).done {
            break;
        }
    }
    println!("{}", env.render_ascii());
    if let Some(path) = png {
        let img = env.render_rgb();
        let factor = (256 / img.width.max(img.height)).max(1);
        img.upscale(factor).write_png(&path)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

fn rollout(
    name: &str,
    task: Option<usize>,
    episodes: usize,
    policy: Policy,
    seed: u64,
    animate: Option<PathBuf>,
    trace: Option<&Path>,
) -> anyhow::Result<()> {
    let mut trace = trace
        .map(|path| {
            std::fs::File::create(path)
                .map(std::io::BufWriter::new)
                .with_context(|| format!("--trace {}", path.display()))
        })
        .transpose()?;
    let mut traced = |line: serde_json::Value| -> anyhow::Result<()> {
        if let Some(w) = &mut trace {
            writeln!(w, "{line}").context("writing the trace")?;
        }
        Ok(())
    };
    let mut recorder = animate
        .as_ref()
        .map(|_| envs::render::Recorder::new(256, 2000));
    let mut record = |env: &dyn envs::Env| {
        if let Some(r) = &mut recorder {
            r.record(env);
        }
    };
    let mut env = registry::make(name)?;
    env.seed(seed);
    let space = env.action_spec().clone();
    let mut continuous = match space {
        ActionSpec::Continuous { dim, .. } => vec![0.0f32; dim],
        ActionSpec::Discrete(_) => Vec::new(),
    };
    let tasks: Vec<usize> = match task {
        Some(t) => vec![t],
        None => (0..env.num_tasks()).collect(),
    };
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut obs = vec![0.0; env.obs_spec().len()];
    println!(
        "{:<6} {:<16} {:>8} {:>10} {:>8}",
        "task", "name", "episode", "return", "length"
    );
    for t in tasks {
        env.set_task(t)?;
        let mut total = 0.0;
        for episode in 0..episodes {
            env.reset(&mut obs);
            record(env.as_ref());
            traced(serde_json::json!({
                "task": t, "episode": episode, "t": 0, "action": null,
                "reward": null, "done": false, "obs": obs,
            }))?;
            let (mut ret, mut len) = (0.0f32, 0u32);
            loop {
                let action = match (policy, &space) {
                    (Policy::Random, ActionSpec::Discrete(n)) => {
                        Action::Discrete(rng.random_range(0..*n))
                    }
                    (Policy::Random, &ActionSpec::Continuous { low, high, .. }) => {
                        continuous.fill_with(|| rng.random_range(low..=high));
                        Action::Continuous(&continuous)
                    }
                    (Policy::Expert, _) => Action::Discrete(
                        env.expert_action()
                            .with_context(|| format!("`{name}` has no expert policy"))?,
                    ),
                };
                let action_json = match action {
                    Action::Discrete(a) => serde_json::json!(a),
                    Action::Continuous(a) => serde_json::json!(a),
                };
                let s = env.step(action, &mut obs);
                record(env.as_ref());
                ret += s.reward;
                len += 1;
                traced(serde_json::json!({
                    "task": t, "episode": episode, "t": len, "action": action_json,
                    "reward": s.reward, "done": s.done, "obs": obs,
                }))?;
                if s.done {
                    break;
                }
            }
            total += ret;
            println!(
                "{t:<6} {:<16} {episode:>8} {ret:>10.6} {len:>8}",
                env.task_name(t)
            );
        }
        println!(
            "{t:<6} {:<16} {:>8} {:>10.6}",
            env.task_name(t),
            "mean",
            total / episodes as f32
        );
    }
    if let Some(mut w) = trace {
        w.flush().context("writing the trace")?;
    }
    if let (Some(path), Some(recorder)) = (animate, recorder) {
        recorder.write(125, &path)?;
        println!("wrote {} ({} frames)", path.display(), recorder.len());
    }
    Ok(())
}

fn replay(files: &[PathBuf], max_mismatches: usize) -> anyhow::Result<()> {
    let mut failed = 0;
    for path in files {
        let report = envs::vectors::replay(path)?;
        for m in report.mismatches.iter().take(max_mismatches) {
            println!("{}: {m}", path.display());
        }
        if report.mismatches.len() > max_mismatches {
            println!(
                "{}: ... {} more mismatches",
                path.display(),
                report.mismatches.len() - max_mismatches
            );
        }
        let verdict = if report.passed() { "PASS" } else { "FAIL" };
        println!(
            "{verdict} {} [{}]: {} checks, {} mismatches",
            path.display(),
            report.family,
            report.checks,
            report.mismatches.len()
        );
        failed += usize::from(!report.passed());
    }
    if failed > 0 {
        bail!("{failed} of {} files failed", files.len());
    }
    Ok(())
}
