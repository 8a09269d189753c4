//! `maskrl export RUN_DIR`: the evaluated policy's weights of every task (or `--tasks`) as one
//! safetensors file, for analysis in PyTorch or numpy (`maskrl_envs.load_state_dicts`); the
//! format is `learner::lifelong::checkpoint::EvaluatedWeights::to_safetensors`'s.

use std::path::PathBuf;

use anyhow::{Context, ensure};

use learner::lifelong::RunPlan;
use learner::lifelong::checkpoint;

#[derive(clap::Args)]
pub struct ExportArgs {
    /// A run folder with a checkpoint (finished or not).
    run: PathBuf,
    /// The curriculum tasks to export, comma-separated; default every task.
    #[arg(long, value_delimiter = ',')]
    tasks: Vec<usize>,
    /// The file to write; default RUN_DIR/state_dicts.safetensors.
    #[arg(long)]
    out: Option<PathBuf>,
}

pub fn run(args: ExportArgs) -> anyhow::Result<()> {
    let (cfg, run_id) = crate::run::stored_config(&args.run)?;
    let plan = RunPlan::new(cfg, run_id, args.run.clone())?;
    let tasks: Vec<usize> = if args.tasks.is_empty() {
        (0..plan.n_tasks).collect()
    } else {
        args.tasks.clone()
    };
    if let Some(&bad) = tasks.iter().find(|&&k| k >= plan.n_tasks) {
        anyhow::bail!(
            "--tasks {bad}: the curriculum has tasks 0..{}",
            plan.n_tasks
        );
    }
    let exported = checkpoint::evaluated_weights(&plan, &tasks)?;
    let names = exported.names();
    ensure!(!names.is_empty(), "no tensors to export");
    let bytes = exported.to_safetensors(&plan)?;
    let out = args
        .out
        .unwrap_or_else(|| plan.dir.join("state_dicts.safetensors"));
    std::fs::write(&out, bytes).with_context(|| format!("writing {}", out.display()))?;
    println!(
        "wrote {} ({} tasks × {} tensors, {}, checkpoint at global step {})",
        out.display(),
        exported.tasks.len(),
        names.len(),
        if exported.masked {
            "effective weights W ⊙ M"
        } else {
            "plain parameters"
        },
        exported.start.position.global_step
    );
    Ok(())
}
