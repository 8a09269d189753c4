//! The `Evaluator` gRPC service: answers queries about a run from its results store while
//! the run goes on. Every RPC reads the store through its own read-only connection (SQLite
//! WAL: readers never block the writers).

use std::net::SocketAddr;
use std::path::PathBuf;
use std::pin::Pin;
use std::time::Duration;

use ndarray::Array2;
use tokio_stream::Stream;
use tonic::{Request, Response, Status};

use proto::v1::{self, evaluator_server};
use transport::TransportError;
use transport::grpc::security::ServerTls;
use transport::grpc::{BearerCheck, MAX_MESSAGE, Server, StandardRoutes, tuned_server};
use transport::metrics::{Exposition, Kind};

use crate::store::{RunStatus, Store, StoreError};

/// How often `WatchResults` looks for new eval points.
const WATCH_POLL: Duration = Duration::from_millis(500);

/// What the service answers about.
#[derive(Clone, Debug)]
pub struct QueryTarget {
    pub store: PathBuf,
    pub run_id: String,
    pub task_names: Vec<String>,
}

/// Starts the service on `addr`.
pub fn serve(
    target: QueryTarget,
    addr: SocketAddr,
    token: Option<String>,
    tls: Option<&ServerTls>,
) -> Result<Server, TransportError> {
    let check = BearerCheck::new(token);
    let server = tuned_server(tls)?;
    let svc = evaluator_server::EvaluatorServer::new(Queries { target })
        .max_encoding_message_size(MAX_MESSAGE);
    let svc = tonic::service::interceptor::InterceptedService::new(svc, move |r| check.check(r));
    let routes = StandardRoutes::new(
        tonic::service::Routes::new(svc),
        <evaluator_server::EvaluatorServer<Queries> as tonic::server::NamedService>::NAME,
    )?;
    Server::start("evaluator", addr, move |incoming, shutdown| {
        Box::pin(routes.serve(server, incoming, shutdown))
    })
}

struct Queries {
    target: QueryTarget,
}

impl Queries {
    /// Runs `f` on a read-only store connection off the async threads.
    async fn read<T: Send + 'static>(
        &self,
        f: impl FnOnce(&Store, &str) -> Result<T, StoreError> + Send + 'static,
    ) -> Result<T, Status> {
        let (path, run_id) = (self.target.store.clone(), self.target.run_id.clone());
        tokio::task::spawn_blocking(move || {
            let store = Store::open_read_only(&path)?;
            f(&store, &run_id)
        })
        .await
        .map_err(|e| Status::internal(format!("store reader: {e}")))?
        .map_err(|e| Status::unavailable(e.to_string()))
    }

    fn check_task(&self, task: u32) -> Result<(), Status> {
        let n = self.target.task_names.len();
        if task as usize >= n {
            return Err(Status::invalid_argument(format!(
                "task = {task}: the curriculum has tasks 0..{n}"
            )));
        }
        Ok(())
    }
}

type BoxStream<T> = Pin<Box<dyn Stream<Item = Result<T, Status>> + Send>>;

#[tonic::async_trait]
impl evaluator_server::Evaluator for Queries {
    async fn status(
        &self,
        _req: Request<v1::StatusRequest>,
    ) -> Result<Response<v1::EvaluatorStatus>, Status> {
        let run_id = self.target.run_id.clone();
        let (points, finished) = self
            .read(|s, run| {
                let points = s.eval_points(run)?;
                let finished = s.run(run)?.status != RunStatus::Running;
                Ok((points, finished))
            })
            .await?;
        let last = points.last().map(|(p, _)| p);
        Ok(Response::new(v1::EvaluatorStatus {
            run_id,
            eval_points: points.len() as u64,
            last_eval_index: last.map_or(-1, |p| p.eval_index as i64),
            last_global_step: last.map_or(0, |p| p.global_step),
            finished,
        }))
    }

    async fn list_tasks(
        &self,
        _req: Request<v1::ListTasksRequest>,
    ) -> Result<Response<v1::TaskList>, Status> {
        let matrix = self.read(|s, run| s.eval_matrix(run)).await?;
        let last = matrix.means.last();
        let tasks = self
            .target
            .task_names
            .iter()
            .enumerate()
            .map(|(k, name)| v1::TaskInfo {
                task: k as u32,
                name: name.clone(),
                last_mean: last.and_then(|row| row.get(k).copied()),
            })
            .collect();
        Ok(Response::new(v1::TaskList { tasks }))
    }

    async fn get_curve(
        &self,
        req: Request<v1::CurveRequest>,
    ) -> Result<Response<v1::Curve>, Status> {
        let req = req.into_inner();
        self.check_task(req.task)?;
        let points = self.read(|s, run| s.eval_points(run)).await?;
        let points = points
            .into_iter()
            .filter(|(p, _)| p.global_step >= req.from_step)
            .filter_map(|(p, records)| {
                let r = records.into_iter().find(|r| r.task_k == req.task)?;
                Some(v1::CurvePoint {
                    eval_index: p.eval_index,
                    global_step: p.global_step,
                    policy_version: p.policy_version,
                    mean: r.mean,
                    returns: r.episode_returns,
                })
            })
            .collect();
        Ok(Response::new(v1::Curve {
            task: req.task,
            name: self.target.task_names[req.task as usize].clone(),
            points,
        }))
    }

    async fn get_metrics(
        &self,
        _req: Request<v1::MetricsRequest>,
    ) -> Result<Response<v1::Metrics>, Status> {
        let matrix = self.read(|s, run| s.eval_matrix(run)).await?;
        let (rows, cols) = (matrix.means.len(), matrix.n_tasks());
        let tpot = if rows == 0 {
            0.0
        } else {
            let eval = Array2::from_shape_vec((rows, cols), matrix.means.concat())
                .map_err(|e| Status::internal(e.to_string()))?;
            stats::total_eval_performance(eval.view(), stats::TepRule::Sum)
                .map_err(|e| Status::internal(e.to_string()))?
        };
        Ok(Response::new(v1::Metrics {
            tpot,
            r#final: matrix.means.last().cloned().unwrap_or_default(),
            eval_points: rows as u64,
        }))
    }

    type WatchResultsStream = BoxStream<v1::EvalPoint>;

    async fn watch_results(
        &self,
        req: Request<v1::WatchResultsRequest>,
    ) -> Result<Response<Self::WatchResultsStream>, Status> {
        let mut next = req.into_inner().from_index;
        let (path, run_id) = (self.target.store.clone(), self.target.run_id.clone());
        let (tx, rx) = tokio::sync::mpsc::channel(16);
        tokio::spawn(async move {
            loop {
                let (path, run) = (path.clone(), run_id.clone());
                let read = tokio::task::spawn_blocking(move || {
                    let store = Store::open_read_only(&path)?;
                    let finished = store.run(&run)?.status != RunStatus::Running;
                    Ok::<_, StoreError>((store.eval_points(&run)?, finished))
                })
                .await;
                let (points, finished) = match read {
                    Ok(Ok(r)) => r,
                    Ok(Err(e)) => {
                        let _ = tx.send(Err(Status::unavailable(e.to_string()))).await;
                        return;
                    }
                    Err(e) => {
                        let _ = tx.send(Err(Status::internal(e.to_string()))).await;
                        return;
                    }
                };
                let from = next;
                for (p, records) in points.into_iter().filter(|(p, _)| p.eval_index >= from) {
                    next = p.eval_index + 1;
                    let point = v1::EvalPoint {
                        eval_index: p.eval_index,
                        global_step: p.global_step,
                        train_task: p.train_task_k,
                        means: records.iter().map(|r| r.mean).collect(),
                    };
                    if tx.send(Ok(point)).await.is_err() {
                        return;
                    }
                }
                if finished {
                    return;
                }
                tokio::time::sleep(WATCH_POLL).await;
            }
        });
        Ok(Response::new(Box::pin(
            tokio_stream::wrappers::ReceiverStream::new(rx),
        )))
    }
}

/// [`eval_families`] for a scrape: a store that cannot be read (not made yet, busy) leaves
/// the families out and is logged, and the rest of the scrape still answers.
pub fn add_eval_families(target: &QueryTarget, out: &mut Exposition) {
    if let Err(e) = eval_families(target, out) {
        tracing::warn!(store = %target.store.display(), error = %e, "metrics: reading the results store");
    }
}

/// The run's continual evaluation so far as metric families (`--metrics-listen`): eval points
/// stored, where the last one was taken, whether the run has finished, and each task's mean
/// return at the last point. Reads the store once, read-only.
pub fn eval_families(target: &QueryTarget, out: &mut Exposition) -> Result<(), StoreError> {
    let store = Store::open_read_only(&target.store)?;
    let matrix = store.eval_matrix(&target.run_id)?;
    let finished = store.run(&target.run_id)?.status != RunStatus::Running;
    out.single(
        "maskrl_eval_points_total",
        Kind::Counter,
        "Eval points stored (every curriculum task evaluated on one pinned snapshot).",
        matrix.means.len() as f64,
    );
    out.single(
        "maskrl_eval_last_global_step",
        Kind::Gauge,
        "The global step (frames) of the last stored eval point.",
        matrix.global_steps.last().map_or(0.0, |&s| s as f64),
    );
    out.single(
        "maskrl_eval_run_finished",
        Kind::Gauge,
        "1 once the run's status in the results store is no longer running.",
        f64::from(u8::from(finished)),
    );
    if let Some(last) = matrix.means.last() {
        let ids: Vec<String> = (0..last.len()).map(|k| k.to_string()).collect();
        let labels: Vec<[(&str, &str); 2]> = ids
            .iter()
            .enumerate()
            .map(|(k, id)| {
                let name = target.task_names.get(k).map_or("", String::as_str);
                [("task", id.as_str()), ("name", name)]
            })
            .collect();
        out.family(
            "maskrl_eval_last_mean_return",
            Kind::Gauge,
            "Each task's mean episode return at the last stored eval point.",
            labels.iter().zip(last).map(|(l, &m)| (&l[..], m)),
        );
    }
    Ok(())
}
