//! `maskrl export RUN_DIR`: the evaluated policy's weights of every task (or `--tasks`) as one
//! safetensors file, for analysis in PyTorch or numpy (`maskrl_envs.load_state_dicts`).
//!
//! Tensors are `task{k}.{name}` (F32, the network's names and shapes: `l1` … `critic` as
//! effective weights `W ⊙ M` of a mask method, `l1.weight`, `l1.bias`, … of a plain one).
//! `__metadata__`: `format` = `maskrl.state_dicts`, `format_version` = `1`, `run_id`,
//! `method`, `curriculum`, `form` (`effective` / `plain`), `tasks` and `names` (JSON lists),
//! `global_step` of the checkpoint, and `normaliser` (its JSON) where inputs are standardised.

use std::collections::BTreeMap;
use std::path::PathBuf;

use anyhow::{Context, ensure};

use learner::lifelong::RunPlan;
use learner::lifelong::checkpoint;

/// The `format` metadata value of an export.
pub const FORMAT: &str = "maskrl.state_dicts";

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
    let plan = RunPlan::new(cfg, run_id.clone(), args.run.clone())?;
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
    let names: Vec<&str> = exported
        .tasks
        .first()
        .map(|t| t.tensors.iter().map(|(n, _)| n.as_str()).collect())
        .unwrap_or_default();
    ensure!(!names.is_empty(), "no tensors to export");
    let mut tensors = BTreeMap::new();
    for t in &exported.tasks {
        for (name, value) in &t.tensors {
            tensors.insert(format!("task{}.{name}", t.task), value.clone());
        }
    }
    let mut metadata = BTreeMap::from([
        ("format".to_owned(), FORMAT.to_owned()),
        ("format_version".to_owned(), "1".to_owned()),
        ("run_id".to_owned(), run_id),
        (
            "method".to_owned(),
            serde_json::to_value(plan.cfg.method)?
                .as_str()
                .unwrap_or_default()
                .to_owned(),
        ),
        ("curriculum".to_owned(), plan.cfg.curriculum.clone()),
        (
            "form".to_owned(),
            if exported.masked {
                "effective"
            } else {
                "plain"
            }
            .to_owned(),
        ),
        ("tasks".to_owned(), serde_json::to_string(&tasks)?),
        ("names".to_owned(), serde_json::to_string(&names)?),
        (
            "global_step".to_owned(),
            exported.start.position.global_step.to_string(),
        ),
    ]);
    if let Some(n) = &exported.normaliser {
        metadata.insert(
            "normaliser".to_owned(),
            String::from_utf8(n.to_json()).context("the normaliser's JSON")?,
        );
    }
    let bytes = nn::snapshot::tensors_to_bytes(&tensors, &metadata)?;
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
