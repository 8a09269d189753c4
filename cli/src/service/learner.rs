//! `maskrl learner`: the IMPALA learner as a gRPC service. Actors (`maskrl actor`) join it;
//! an evaluator process (`maskrl evaluator`) pulls its eval points when
//! `--external-evaluator` is given, otherwise a thread of the learner evaluates.

use std::net::SocketAddr;
use std::path::Path;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context;

use evaluator::service::QueryTarget;
use learner::lifelong::checkpoint::CHECKPOINT_DIR;
use learner::lifelong::{Links, RunPlan};
use transport::admission::Admission;
use transport::codec::UnrollShape;
use transport::grpc::security::ServerTls;
use transport::grpc::server::{DEFAULT_ROOM_PATIENCE, JoinInfo, LearnerEndpoint};
use transport::metrics::{Exposition, MetricsServer, Render};
use transport::report::Reporter;
use transport::shm::{self, IngressTarget};

use crate::run::{self, RunArgs};
use crate::service::ServeTls;

/// The learner as a service: where it listens and who evaluates.
#[derive(Clone, Debug)]
pub(crate) struct ServiceOpts {
    pub(crate) listen: SocketAddr,
    pub(crate) token: Option<String>,
    /// An evaluator process (`maskrl evaluator`) pulls the eval points; otherwise a thread
    /// of the learner evaluates them.
    pub(crate) external_evaluator: bool,
    /// IMPALA actor threads inside the learner process, beside the remote ones.
    pub(crate) local_actors: usize,
    /// Unrolls whose policy is more than this many versions old are dropped (counted).
    pub(crate) max_policy_lag: Option<u64>,
    /// Also take unrolls from same-host actors over iceoryx2 shared memory.
    pub(crate) shm: bool,
    /// Serve TLS.
    pub(crate) tls: Option<ServerTls>,
    /// PPO: the actor shards each iteration waits for (they split `ppo.n_workers`).
    pub(crate) ppo_shards: usize,
    /// Serve Prometheus metrics here.
    pub(crate) metrics_listen: Option<SocketAddr>,
}

/// The file in the run folder that holds the learner's bound address.
pub(crate) const LEARNER_ADDR_FILE: &str = "learner.addr";
/// The file in the run folder that holds the learner's metrics endpoint address.
pub(crate) const LEARNER_METRICS_ADDR_FILE: &str = "learner.metrics.addr";

/// How often the learner service logs its rates.
const REPORT_EVERY: Duration = Duration::from_secs(10);

#[derive(clap::Args)]
pub struct LearnerArgs {
    #[command(flatten)]
    pub(crate) run: RunArgs,
    /// Address of the Learner service. The default binds loopback only; port 0 picks a free
    /// port. The bound address is written to RUN_DIR/learner.addr.
    #[arg(long, default_value = "127.0.0.1:50051")]
    pub(crate) listen: SocketAddr,
    /// Shared bearer token every RPC must carry (`authorization: Bearer <token>`).
    #[arg(long, env = "MASKRL_TOKEN", hide_env_values = true)]
    pub(crate) token: Option<String>,
    #[command(flatten)]
    pub(crate) tls: ServeTls,
    /// Leave evaluation to a `maskrl evaluator` process (the learner keeps each eval
    /// boundary's snapshot until the evaluator acknowledges it).
    #[arg(long)]
    pub(crate) external_evaluator: bool,
    /// Actor threads inside the learner process, beside the remote ones.
    #[arg(long, default_value_t = 0)]
    pub(crate) local_actors: usize,
    /// Drop unrolls acted with a policy more than this many learner steps old (counted).
    #[arg(long)]
    pub(crate) max_policy_lag: Option<u64>,
    /// Also take unrolls from same-host actors (`maskrl actor --shm`) over iceoryx2 shared
    /// memory; the service's name reaches them in their `JoinReply`.
    #[arg(long)]
    pub(crate) shm: bool,
    /// PPO configs: how many actors (`maskrl actor --shard 0..N`) split the config's
    /// `ppo.n_workers`; each iteration waits for one rollout from each. One shard gives
    /// `maskrl run`'s numbers exactly.
    #[arg(long, default_value_t = 1)]
    pub(crate) ppo_shards: usize,
    /// Serve Prometheus metrics (`GET /metrics`: frames/s, queue depth, policy lag, drops by
    /// cause, actors, pending eval points; without `--external-evaluator` also the stored
    /// eval points and each task's last mean) on this address; port 0 picks a free one,
    /// written to RUN_DIR/learner.metrics.addr. Plain HTTP: bind it where only the
    /// scraper reaches.
    #[arg(long)]
    pub(crate) metrics_listen: Option<SocketAddr>,
}

pub fn run(args: LearnerArgs) -> anyhow::Result<()> {
    let opts = ServiceOpts {
        listen: args.listen,
        token: args.token,
        external_evaluator: args.external_evaluator,
        local_actors: args.local_actors,
        max_policy_lag: args.max_policy_lag,
        shm: args.shm,
        tls: args.tls.load()?,
        ppo_shards: args.ppo_shards,
        metrics_listen: args.metrics_listen,
    };
    run::execute(args.run, Some(&opts))
}

/// The learner's endpoint for other processes: the gRPC server and the shared-memory
/// ingress. Dropping it stops both.
pub(crate) struct Remote {
    _report: Reporter,
    _server: transport::grpc::Server,
    _ingress: Option<shm::Ingress>,
    _metrics: Option<MetricsServer>,
}

/// Serves `links` to actor and evaluator processes as `opts` says and writes the bound
/// address to RUN_DIR/learner.addr.
pub(crate) fn serve_remote(
    plan: &RunPlan,
    opts: &ServiceOpts,
    links: &Links,
) -> anyhow::Result<Remote> {
    let cfg = &plan.cfg;
    let (envs_per_actor, unroll_len, ppo_shards) = match cfg.algorithm {
        learner::config::Algorithm::Ppo => (
            cfg.ppo.n_workers / links.ppo_shards.max(1),
            cfg.ppo.rollout_len,
            links.ppo_shards as u32,
        ),
        learner::config::Algorithm::Impala => (cfg.impala.envs_per_actor, cfg.impala.unroll_len, 0),
    };
    let admission = Arc::new(Admission::new());
    let shape = UnrollShape {
        unroll_len,
        n_envs: envs_per_actor,
        obs_len: plan.obs_len,
        n_tasks: plan.n_tasks,
        n_actions: plan.n_actions,
        action_dim: plan.action_dim,
    };
    // Before the server: a joining shm actor must find the subscriber there.
    let ingress = opts
        .shm
        .then(|| {
            let target = IngressTarget {
                queue: links.queue.clone(),
                policy: links.board.clone(),
                admission: admission.clone(),
                shape,
                room_patience: DEFAULT_ROOM_PATIENCE,
            };
            shm::Ingress::start(&plan.run_id, target)
        })
        .transpose()?;
    let report = Reporter::start(
        links.queue.clone(),
        links.gauges.clone(),
        admission.clone(),
        REPORT_EVERY,
    )?;
    let endpoint = LearnerEndpoint {
        queue: links.queue.clone(),
        policy: links.board.clone(),
        evals: links.evals.clone(),
        gauges: links.gauges.clone(),
        admission,
        shape,
        join: JoinInfo {
            config_toml: toml::to_string(cfg).context("serialising the run config")?,
            envs_per_actor,
            unroll_len,
            run_id: plan.run_id.clone(),
            shm_service: ingress.as_ref().map(|i| i.service().to_owned()),
            ppo_shards,
        },
        token: opts.token.clone(),
        tls: opts.tls.clone(),
        checkpoint: Arc::new(Mutex::new(Some(
            plan.dir.join(CHECKPOINT_DIR).display().to_string(),
        ))),
        room_patience: DEFAULT_ROOM_PATIENCE,
    };
    let metrics = opts
        .metrics_listen
        .map(|addr| {
            let evals = (!opts.external_evaluator)
                .then(|| query_target(plan))
                .transpose()?;
            let render = learner_metrics(endpoint.clone(), evals);
            let server = MetricsServer::start(addr, render)?;
            write_addr(&plan.dir, LEARNER_METRICS_ADDR_FILE, server.addr())?;
            anyhow::Ok(server)
        })
        .transpose()?;
    let server = transport::grpc::server::serve(endpoint, opts.listen)?;
    write_addr(&plan.dir, LEARNER_ADDR_FILE, server.addr())?;
    Ok(Remote {
        _report: report,
        _server: server,
        _ingress: ingress,
        _metrics: metrics,
    })
}

/// Writes a bound address to a file of the run folder, for clients and tests that asked for
/// port 0.
pub(crate) fn write_addr(dir: &Path, file: &str, addr: SocketAddr) -> anyhow::Result<()> {
    let path = dir.join(file);
    std::fs::write(&path, addr.to_string()).with_context(|| format!("writing {}", path.display()))
}

/// What the run folder's results store answers about.
fn query_target(plan: &RunPlan) -> anyhow::Result<QueryTarget> {
    let env = envs::registry::make(&plan.cfg.curriculum)?;
    Ok(QueryTarget {
        store: plan.dir.join("results.sqlite"),
        run_id: plan.run_id.clone(),
        task_names: (0..plan.n_tasks).map(|k| env.task_name(k)).collect(),
    })
}

/// One scrape: the endpoint's status, then the stored evaluation when this process stores it.
fn learner_metrics(endpoint: LearnerEndpoint, evals: Option<QueryTarget>) -> Render {
    Arc::new(move || {
        let mut out = Exposition::new();
        transport::metrics::learner_families(&endpoint.status(), &mut out);
        if let Some(target) = &evals {
            evaluator::service::add_eval_families(target, &mut out);
        }
        out.finish()
    })
}
