//! `maskrl evaluator`: pulls each eval boundary's pinned snapshot from the learner, evaluates
//! every curriculum task, stores the point, acknowledges it, and answers queries
//! (`Evaluator` service) about the run.
//!
//! The loop is `evaluator::follow`'s, as for the thread of `maskrl run`: exactly once,
//! whenever it is killed and restarted.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use evaluator::follow::follow;
use evaluator::service::QueryTarget;
use evaluator::store::{RunInfo, Store};
use transport::grpc::client::LearnerLink;
use transport::metrics::{Exposition, MetricsServer, Render};

use crate::run::{method_name, rfc3339_now};
use crate::service::learner::write_addr;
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
    /// Serve Prometheus metrics (`GET /metrics`: stored eval points, the last one's step,
    /// each task's last mean return) on this address; port 0 picks a free one, written
    /// beside the store as `evaluator.metrics.addr`. Plain HTTP.
    #[arg(long)]
    pub(crate) metrics_listen: Option<SocketAddr>,
    /// Also evaluate, at every eval point, each task seen so far with its identity hidden
    /// (task inference, as the run's `eval.task_inference` says), into the store's
    /// `inference_records` beside the oracle's records. On when the run's config says so.
    #[arg(long)]
    pub(crate) task_inference: bool,
}

/// The file beside the store that holds the query service's address.
pub(crate) const EVALUATOR_ADDR_FILE: &str = "evaluator.addr";
/// The file beside the store that holds the metrics endpoint's address.
pub(crate) const EVALUATOR_METRICS_ADDR_FILE: &str = "evaluator.metrics.addr";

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
    let target = QueryTarget {
        store: args.store.clone(),
        run_id: join.run_id.clone(),
        task_names: (0..template.n_tasks).map(|k| env.task_name(k)).collect(),
    };
    let dir = args.store.parent().unwrap_or(Path::new("."));
    let metrics = args
        .metrics_listen
        .map(|addr| {
            let target = target.clone();
            let render: Render = Arc::new(move || {
                let mut out = Exposition::new();
                evaluator::service::add_eval_families(&target, &mut out);
                out.finish()
            });
            let server = MetricsServer::start(addr, render)?;
            write_addr(dir, EVALUATOR_METRICS_ADDR_FILE, server.addr())?;
            anyhow::Ok(server)
        })
        .transpose()?;
    let server = evaluator::service::serve(
        target,
        args.listen,
        args.connect.token.clone(),
        args.tls.load()?.as_ref(),
    )?;
    write_addr(dir, EVALUATOR_ADDR_FILE, server.addr())?;
    let settings = crate::run::eval_settings(&cfg);
    let mut inference = crate::infer::inference_eval(&cfg, args.task_inference)?;
    let mut source = link.eval_source(template.decode);
    let stored = follow(
        &mut source,
        env.as_mut(),
        settings,
        inference.as_mut(),
        &mut store,
        &join.run_id,
        &stop,
    )
    .context("evaluating the learner's eval points")?;
    tracing::info!(stored, "evaluator done");
    drop(server);
    drop(metrics);
    Ok(())
}
