//! `maskrl evaluator`: pulls each eval boundary's pinned snapshot from the learner, evaluates
//! every curriculum task, stores the point, acknowledges it, and answers queries
//! (`Evaluator` service) about the run.
//!
//! Exactly once: the next point asked for is always the one after the last index in the
//! store, and the learner keeps a snapshot until it is acknowledged, so an evaluator killed
//! at any moment and restarted neither skips nor repeats a point.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use anyhow::Context;

use evaluator::continual::{EvalOutcome, evaluate_all};
use evaluator::service::QueryTarget;
use evaluator::store::{RunInfo, Store};
use transport::board::NextEval;
use transport::grpc::client::LearnerLink;

use crate::run::{method_name, rfc3339_now, store_outcome};
use crate::service::{Connect, ServeTls, Template, interrupted, joined_config};

#[derive(clap::Args)]
pub struct EvaluatorArgs {
    /// The learner's address (host:port).
    #[arg(long)]
    pub(crate) learner: String,
    /// The results store to write (the run folder's `results.sqlite` when on the learner's
    /// machine; created, with the run's row, when missing).
    #[arg(long)]
    pub(crate) store: PathBuf,
    /// Address of the Evaluator query service (port 0: any free port; the bound address is
    /// written beside the store as `evaluator.addr`).
    #[arg(long, default_value = "127.0.0.1:0")]
    pub(crate) listen: SocketAddr,
    /// The token (also required of the query service's clients) and TLS to the learner.
    #[command(flatten)]
    pub(crate) connect: Connect,
    /// TLS of the query service.
    #[command(flatten)]
    pub(crate) tls: ServeTls,
    #[arg(long, default_value_t = 60)]
    pub(crate) patience_s: u64,
}

/// The file beside the store that holds the query service's address.
pub(crate) const EVALUATOR_ADDR_FILE: &str = "evaluator.addr";

pub fn run(args: EvaluatorArgs) -> anyhow::Result<()> {
    let stop = interrupted();
    let link = LearnerLink::connect(
        &args.learner,
        &args.connect.security()?,
        Duration::from_secs(args.patience_s),
    )?;
    let join = link.join(&format!("evaluator-{}", std::process::id()), "evaluator")?;
    let cfg = joined_config(&join.config_toml)?;
    let template = Template::new(&cfg)?;
    let mut env = envs::registry::make(&cfg.curriculum)?;
    let mut store = Store::open(&args.store)?;
    if store.run(&join.run_id).is_err() {
        store.create_run(&RunInfo {
            run_id: join.run_id.clone(),
            benchmark: cfg.curriculum.to_uppercase(),
            method: method_name(cfg.method).into(),
            seed: cfg.seed,
            config_toml: join.config_toml.clone(),
            started_at: rfc3339_now(),
            maskrl_version: env!("CARGO_PKG_VERSION").into(),
        })?;
    }
    let server = evaluator::service::serve(
        QueryTarget {
            store: args.store.clone(),
            run_id: join.run_id.clone(),
            task_names: (0..template.n_tasks).map(|k| env.task_name(k)).collect(),
        },
        args.listen,
        args.connect.token.clone(),
        args.tls.load()?.as_ref(),
    )?;
    if let Some(dir) = args.store.parent() {
        std::fs::write(dir.join(EVALUATOR_ADDR_FILE), server.addr().to_string())
            .with_context(|| format!("writing {}", dir.join(EVALUATOR_ADDR_FILE).display()))?;
    }
    let started = Instant::now();
    let mut stored = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let after = store.last_eval_index(&join.run_id)?;
        let job = match link.next_eval(after, Duration::from_secs(5)) {
            Ok(NextEval::Job(job)) => job,
            Ok(NextEval::NotYet) => continue,
            Ok(NextEval::Finished) => break,
            Err(e) => return Err(e).context("asking the learner for the next eval point"),
        };
        let policy = (template.decode)(&job.weights)
            .map_err(|e| anyhow::anyhow!("eval point {}: {e}", job.eval_index))?;
        let returns = evaluate_all(
            policy.as_ref(),
            env.as_mut(),
            cfg.eval.episodes,
            cfg.eval.max_episode_steps,
        )?;
        // Store only while the learner that handed the job out is still the learner: a
        // restarted one has truncated the store to its checkpoint and hands the point out again.
        let epoch = link
            .status()
            .context("checking the learner before storing an eval point")?
            .epoch;
        if epoch != job.epoch {
            tracing::warn!(
                eval_index = job.eval_index,
                "the learner restarted; dropping its old eval point"
            );
            continue;
        }
        store_outcome(
            &mut store,
            &join.run_id,
            EvalOutcome {
                eval_index: job.eval_index,
                global_step: job.global_step,
                iteration: job.iteration,
                train_task: job.train_task,
                cycle: job.cycle,
                policy_version: job.policy_version,
                returns,
            },
            started.elapsed().as_secs_f64(),
        )?;
        link.ack_eval(job.eval_index)?;
        stored += 1;
        tracing::debug!(
            eval_index = job.eval_index,
            global_step = job.global_step,
            "eval point stored"
        );
    }
    tracing::info!(stored, "evaluator done");
    drop(server);
    Ok(())
}
