//! `maskrl status RUN_DIR` and `maskrl query ADDR ...`: clients of the Learner and
//! Evaluator services, for a run that is going on (or finished).

use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;

use proto::v1::{self, evaluator_client::EvaluatorClient};
use transport::grpc::client::{Bearer, LearnerLink};
use transport::grpc::security::ClientSecurity;

use crate::service::Connect;
use crate::service::evaluator::EVALUATOR_ADDR_FILE;
use crate::service::learner::LEARNER_ADDR_FILE;

#[derive(clap::Args)]
pub struct StatusArgs {
    /// The run folder (`maskrl launch` writes the learner's and evaluator's addresses there).
    run: PathBuf,
    #[command(flatten)]
    connect: Connect,
}

#[derive(clap::Args)]
pub struct QueryArgs {
    /// The evaluator's address (host:port), or a run folder holding `evaluator.addr`.
    addr: String,
    #[command(subcommand)]
    what: Query,
    #[command(flatten)]
    connect: Connect,
}

#[derive(clap::Subcommand)]
enum Query {
    /// Every curriculum task with its mean at the last eval point.
    Tasks,
    /// One task's continual-evaluation curve.
    Curve {
        #[arg(long)]
        task: u32,
        /// Only points at or after this global step.
        #[arg(long, default_value_t = 0)]
        from_step: u64,
    },
    /// TPOT and final per-task performance so far.
    Metrics,
    /// Prints every eval point from `--from` on, then new ones as they are stored.
    Watch {
        #[arg(long, default_value_t = 0)]
        from: u64,
    },
}

#[derive(clap::Args)]
pub struct HealthArgs {
    /// The server's address (host:port): a learner or an evaluator.
    addr: String,
    /// The service to ask about (`maskrl.v1.Learner`, `maskrl.v1.Evaluator`; default: the
    /// server as a whole).
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 5)]
    timeout_s: u64,
    #[command(flatten)]
    connect: Connect,
}

/// `maskrl health ADDR`: the standard gRPC health check (what an orchestrator's probe runs);
/// succeeds only when the server says SERVING.
pub fn health(args: HealthArgs) -> anyhow::Result<()> {
    use tonic_health::pb::{HealthCheckRequest, health_check_response::ServingStatus};
    let security = args.connect.security()?;
    let timeout = Duration::from_secs(args.timeout_s);
    let status = block_on(async {
        let channel = security
            .endpoint(&args.addr)?
            .connect_timeout(timeout)
            .timeout(timeout)
            .connect()
            .await
            .with_context(|| format!("connecting to {}", args.addr))?;
        let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
        let reply = client
            .check(HealthCheckRequest {
                service: args.service.clone(),
            })
            .await
            .with_context(|| format!("health check of {}", args.addr))?;
        Ok(reply.into_inner().status())
    })?;
    let what = if args.service.is_empty() {
        "server"
    } else {
        &args.service
    };
    println!("{} {what}: {}", args.addr, status.as_str_name());
    anyhow::ensure!(
        status == ServingStatus::Serving,
        "{} {what} is not serving",
        args.addr
    );
    Ok(())
}

pub fn status(args: StatusArgs) -> anyhow::Result<()> {
    let security = args.connect.security()?;
    match read_addr(&args.run, LEARNER_ADDR_FILE) {
        Ok(addr) => match LearnerLink::connect(&addr, &security, Duration::from_secs(2))
            .and_then(|l| l.status())
        {
            Ok(s) => {
                let head = s.version.unwrap_or_default();
                println!("learner    {addr}");
                println!(
                    "  state {:?}, task {}, position {}, policy version {}",
                    v1::RunState::try_from(head.state).unwrap_or_default(),
                    head.task,
                    head.position,
                    head.version
                );
                println!(
                    "  global step {}, {:.0} frames/s",
                    s.global_step, s.frames_per_s
                );
                println!(
                    "  actors {}, queue {}/{}, mean policy lag {:.2}",
                    s.actors_connected, s.queue_depth, s.queue_capacity, s.mean_policy_lag
                );
                println!(
                    "  unrolls accepted {}, rejected {}, dropped oldest {}, dropped stale {}, evals pending {}",
                    s.unrolls_accepted,
                    s.unrolls_rejected,
                    s.dropped_oldest,
                    s.dropped_stale,
                    s.evals_pending
                );
            }
            Err(e) => println!("learner    {addr}: not reachable ({e})"),
        },
        Err(e) => println!("learner    {e}"),
    }
    match read_addr(&args.run, EVALUATOR_ADDR_FILE) {
        Ok(addr) => {
            let s = block_on(async {
                let mut c = evaluator_client(&addr, &security).await?;
                Ok(c.status(v1::StatusRequest {}).await?.into_inner())
            });
            match s {
                Ok(s) => println!(
                    "evaluator  {addr}\n  run {}, {} eval points (last index {}, global step {}){}",
                    s.run_id,
                    s.eval_points,
                    s.last_eval_index,
                    s.last_global_step,
                    if s.finished { ", run finished" } else { "" }
                ),
                Err(e) => println!("evaluator  {addr}: not reachable ({e})"),
            }
        }
        Err(e) => println!("evaluator  {e}"),
    }
    Ok(())
}

pub fn query(args: QueryArgs) -> anyhow::Result<()> {
    let addr = if Path::new(&args.addr).is_dir() {
        read_addr(Path::new(&args.addr), EVALUATOR_ADDR_FILE)?
    } else {
        args.addr.clone()
    };
    let security = args.connect.security()?;
    block_on(async {
        let mut c = evaluator_client(&addr, &security).await?;
        match args.what {
            Query::Tasks => {
                for t in c
                    .list_tasks(v1::ListTasksRequest {})
                    .await?
                    .into_inner()
                    .tasks
                {
                    let last = t.last_mean.map_or("-".to_owned(), |m| format!("{m:.3}"));
                    println!("{:>3}  {:<40} {last}", t.task, t.name);
                }
            }
            Query::Curve { task, from_step } => {
                let curve = c
                    .get_curve(v1::CurveRequest { task, from_step })
                    .await?
                    .into_inner();
                println!("task {} ({})", curve.task, curve.name);
                println!("eval_index,global_step,policy_version,mean");
                for p in curve.points {
                    println!(
                        "{},{},{},{}",
                        p.eval_index, p.global_step, p.policy_version, p.mean
                    );
                }
            }
            Query::Metrics => {
                let m = c.get_metrics(v1::MetricsRequest {}).await?.into_inner();
                println!("eval points {}", m.eval_points);
                println!("TPOT {:.2}", m.tpot);
                let finals: Vec<String> = m.r#final.iter().map(|x| format!("{x:.3}")).collect();
                println!("final per-task means [{}]", finals.join(", "));
            }
            Query::Watch { from } => {
                let mut stream = c
                    .watch_results(v1::WatchResultsRequest { from_index: from })
                    .await?
                    .into_inner();
                while let Some(p) = stream.message().await? {
                    let means: Vec<String> = p.means.iter().map(|x| format!("{x:.3}")).collect();
                    println!(
                        "{} step {} task {} [{}]",
                        p.eval_index,
                        p.global_step,
                        p.train_task,
                        means.join(", ")
                    );
                }
            }
        }
        Ok(())
    })
}

fn read_addr(dir: &Path, file: &str) -> anyhow::Result<String> {
    let path = dir.join(file);
    Ok(std::fs::read_to_string(&path)
        .with_context(|| format!("no address at {} (is the service running?)", path.display()))?
        .trim()
        .to_owned())
}

type Client = EvaluatorClient<
    tonic::service::interceptor::InterceptedService<tonic::transport::Channel, Bearer>,
>;

async fn evaluator_client(addr: &str, security: &ClientSecurity) -> anyhow::Result<Client> {
    // A TLS handshake on a host whose cores the run keeps busy can take seconds.
    let channel = security
        .endpoint(addr)?
        .connect_timeout(Duration::from_secs(10))
        .connect()
        .await
        .with_context(|| format!("connecting to the evaluator at {addr}"))?;
    Ok(EvaluatorClient::with_interceptor(
        channel,
        Bearer::new(security.token.as_deref())?,
    ))
}

fn block_on<T>(f: impl std::future::Future<Output = anyhow::Result<T>>) -> anyhow::Result<T> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?
        .block_on(f)
}
