//! `maskrl enjoy RUN_DIR --task K`: watch what a checkpointed policy (any method) does on
//! task K. Its episodes run as the evaluator runs them (greedy for a categorical policy,
//! sampled for a Gaussian one, the same episode bound) and are written as an animated PNG.

use std::path::PathBuf;

use anyhow::{Context, ensure};

use envs::render::Recorder;
use learner::lifelong::RunPlan;
use learner::lifelong::checkpoint;

#[derive(clap::Args)]
pub struct EnjoyArgs {
    /// A run folder with a checkpoint (finished or not).
    run: PathBuf,
    /// The curriculum task to act on.
    #[arg(long)]
    task: usize,
    /// Episodes to run and record.
    #[arg(long, default_value_t = 1)]
    episodes: usize,
    /// The animation to write (APNG); default RUN_DIR/enjoy-task-K.png.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Frames per second of the animation.
    #[arg(long, default_value_t = 8)]
    fps: u16,
    /// Frames are enlarged by a whole factor up to this many pixels on their longer side.
    #[arg(long, default_value_t = 256)]
    size: usize,
    /// Record at most this many frames (the episodes still run to their end).
    #[arg(long, default_value_t = 2000)]
    max_frames: usize,
    /// Seeds the action samples of a stochastic (Gaussian) policy.
    #[arg(long, default_value_t = 0)]
    seed: u64,
}

pub fn run(args: EnjoyArgs) -> anyhow::Result<()> {
    ensure!(args.episodes > 0, "--episodes 0: nothing to watch");
    ensure!(args.fps > 0, "--fps 0: an animation needs a frame rate");
    let (cfg, run_id) = crate::run::stored_config(&args.run)?;
    let plan = RunPlan::new(cfg, run_id, args.run.clone())?;
    ensure!(
        args.task < plan.n_tasks,
        "--task {}: the curriculum has tasks 0..{}",
        args.task,
        plan.n_tasks
    );
    let (policy, at) = checkpoint::evaluated_policy(&plan, &[args.task])?;
    let mut env = envs::registry::make(&plan.cfg.curriculum)?;
    let rule = evaluator::continual::EpisodeRule {
        episodes: args.episodes,
        seed: args.seed,
        ..crate::run::eval_settings(&plan.cfg)
    };
    let mut recorder = Recorder::new(args.size, args.max_frames);
    let mut rng = evaluator::continual::episode_stream(args.seed, 0, args.task);
    let values = evaluator::continual::evaluate_task_watched(
        policy.as_ref(),
        env.as_mut(),
        args.task,
        &rule,
        &mut rng,
        &mut |env| recorder.record(env),
    )
    .context("running the episodes")?;
    let out = args
        .out
        .unwrap_or_else(|| plan.dir.join(format!("enjoy-task-{}.png", args.task)));
    recorder.write(1000 / args.fps, &out)?;
    let metric = match rule.value {
        evaluator::continual::EpisodeValue::Return => "return",
        evaluator::continual::EpisodeValue::Success => "success",
    };
    println!(
        "task {} ({}), checkpoint at global step {}",
        args.task,
        env.task_name(args.task),
        at.position.global_step
    );
    for (i, v) in values.iter().enumerate() {
        println!("episode {i}: {metric} {v}");
    }
    println!("wrote {} ({} frames)", out.display(), recorder.len());
    Ok(())
}
