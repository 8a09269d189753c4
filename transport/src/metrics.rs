//! A Prometheus scrape endpoint: `GET /metrics` answers the text exposition format (0.0.4)
//! that a caller renders on each scrape, `GET /healthz` answers `ok`. HTTP/1.1 on one
//! runtime thread of its own, so a scrape never takes a core from the learner's loop for
//! longer than the rendering.

use std::convert::Infallible;
use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::Arc;
use std::thread::JoinHandle;

use bytes::Bytes;
use http_body_util::Full;
use hyper::body::Incoming;
use hyper::{Method, Request, Response, StatusCode};
use hyper_util::rt::TokioIo;
use tokio::net::TcpListener;
use tokio::sync::oneshot;

use proto::v1;

use crate::TransportError;

/// The content type of the text exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// What a metric family is, for its `# TYPE` line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    /// Only ever grows (its name ends in `_total`).
    Counter,
    /// Goes up and down.
    Gauge,
}

/// One scrape's text, family by family.
#[derive(Debug, Default)]
pub struct Exposition {
    text: String,
}

impl Exposition {
    pub fn new() -> Self {
        Self::default()
    }

    /// A family without labels.
    pub fn single(&mut self, name: &str, kind: Kind, help: &str, value: f64) {
        self.family(name, kind, help, [(&[][..], value)]);
    }

    /// A family of samples, each with its labels (`[("task", "3")]`).
    pub fn family<'a>(
        &mut self,
        name: &str,
        kind: Kind,
        help: &str,
        samples: impl IntoIterator<Item = (&'a [(&'a str, &'a str)], f64)>,
    ) {
        debug_assert!(valid_name(name), "metric name {name}");
        debug_assert!(kind == Kind::Gauge || name.ends_with("_total"));
        let kind = match kind {
            Kind::Counter => "counter",
            Kind::Gauge => "gauge",
        };
        let _ = writeln!(self.text, "# HELP {name} {}", escape_help(help));
        let _ = writeln!(self.text, "# TYPE {name} {kind}");
        for (labels, value) in samples {
            self.text.push_str(name);
            if !labels.is_empty() {
                self.text.push('{');
                for (i, (k, v)) in labels.iter().enumerate() {
                    if i > 0 {
                        self.text.push(',');
                    }
                    let _ = write!(self.text, "{k}=\"{}\"", escape_label(v));
                }
                self.text.push('}');
            }
            let _ = writeln!(self.text, " {}", number(value));
        }
    }

    pub fn finish(self) -> String {
        self.text
    }
}

fn valid_name(name: &str) -> bool {
    let mut chars = name.chars();
    chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_' || c == ':')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || c == ':')
}

fn escape_help(s: &str) -> String {
    s.replace('\\', "\\\\").replace('\n', "\\n")
}

fn escape_label(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

/// Prometheus spells the non-finite values `+Inf`, `-Inf` and `NaN`.
fn number(x: f64) -> String {
    if x.is_nan() {
        "NaN".into()
    } else if x == f64::INFINITY {
        "+Inf".into()
    } else if x == f64::NEG_INFINITY {
        "-Inf".into()
    } else {
        format!("{x}")
    }
}

/// The learner's `Status` (what `maskrl status` prints) as metric families.
pub fn learner_families(s: &v1::LearnerStatus, out: &mut Exposition) {
    use Kind::{Counter, Gauge};
    let head = s.version.unwrap_or_default();
    let state = v1::RunState::try_from(head.state).unwrap_or_default();
    out.single(
        "maskrl_learner_frames_total",
        Counter,
        "Environment frames the learner has trained on (the run's global step).",
        s.global_step as f64,
    );
    out.single(
        "maskrl_learner_frames_per_second",
        Gauge,
        "Frames per second the learner trained on over its last report interval.",
        s.frames_per_s,
    );
    out.single(
        "maskrl_learner_policy_version",
        Gauge,
        "The version of the policy the learner publishes (its step count).",
        head.version as f64,
    );
    out.single(
        "maskrl_learner_task",
        Gauge,
        "The curriculum task the learner is training.",
        f64::from(head.task),
    );
    let states = [
        v1::RunState::Unspecified,
        v1::RunState::Training,
        v1::RunState::Switching,
        v1::RunState::Finished,
    ];
    let names: Vec<(&str, f64)> = states
        .iter()
        .map(|&st| (run_state_name(st), f64::from(u8::from(st == state))))
        .collect();
    let labels: Vec<[(&str, &str); 1]> = names.iter().map(|(n, _)| [("state", *n)]).collect();
    out.family(
        "maskrl_learner_run_state",
        Gauge,
        "1 for the state the run is in, 0 for the others.",
        labels.iter().zip(&names).map(|(l, (_, v))| (&l[..], *v)),
    );
    out.single(
        "maskrl_learner_queue_depth",
        Gauge,
        "Unrolls waiting in the learner's ingress queue.",
        f64::from(s.queue_depth),
    );
    out.single(
        "maskrl_learner_queue_capacity",
        Gauge,
        "The ingress queue's capacity in unrolls.",
        f64::from(s.queue_capacity),
    );
    out.single(
        "maskrl_learner_policy_lag_mean",
        Gauge,
        "Mean policy lag (learner steps between acting and training) of the unrolls trained on.",
        s.mean_policy_lag,
    );
    out.single(
        "maskrl_learner_unrolls_accepted_total",
        Counter,
        "Unrolls admitted to the ingress queue.",
        s.unrolls_accepted as f64,
    );
    out.family(
        "maskrl_learner_unrolls_dropped_total",
        Counter,
        "Unrolls not trained on, by cause: rejected (malformed or not admitted), \
         queue_full (the oldest dropped for a newer one), stale (past the policy-lag limit).",
        [
            (&[("cause", "rejected")][..], s.unrolls_rejected as f64),
            (&[("cause", "queue_full")][..], s.dropped_oldest as f64),
            (&[("cause", "stale")][..], s.dropped_stale as f64),
        ],
    );
    out.single(
        "maskrl_learner_actors_connected",
        Gauge,
        "Actor streams connected now (gRPC and shared memory).",
        f64::from(s.actors_connected),
    );
    out.single(
        "maskrl_learner_evals_pending",
        Gauge,
        "Eval points whose snapshot waits for the evaluator's acknowledgement.",
        f64::from(s.evals_pending),
    );
    out.single(
        "maskrl_learner_epoch",
        Gauge,
        "The learner's admission epoch (grows when it restarts from a checkpoint).",
        s.epoch as f64,
    );
}

fn run_state_name(s: v1::RunState) -> &'static str {
    match s {
        v1::RunState::Unspecified => "starting",
        v1::RunState::Training => "training",
        v1::RunState::Switching => "switching",
        v1::RunState::Finished => "finished",
    }
}

/// Renders one scrape; may block (it may read a results store), so it runs off the
/// server's async thread.
pub type Render = Arc<dyn Fn() -> String + Send + Sync>;

/// The endpoint on its own thread; dropping it shuts it down.
pub struct MetricsServer {
    addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl MetricsServer {
    /// Binds `addr` (port 0 picks a free one) and serves `render`'s text at `/metrics`.
    pub fn start(addr: SocketAddr, render: Render) -> Result<Self, TransportError> {
        let runtime = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let listener = runtime.block_on(TcpListener::bind(addr))?;
        let addr = listener.local_addr()?;
        let (tx, mut rx) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name("metrics-http".into())
            .spawn(move || {
                runtime.block_on(async move {
                    loop {
                        let stream = tokio::select! {
                            _ = &mut rx => break,
                            accepted = listener.accept() => match accepted {
                                Ok((stream, _)) => stream,
                                Err(e) => {
                                    tracing::warn!(error = %e, "metrics endpoint: accept failed");
                                    continue;
                                }
                            },
                        };
                        let render = render.clone();
                        tokio::spawn(async move {
                            let service =
                                hyper::service::service_fn(move |req| answer(req, render.clone()));
                            if let Err(e) = hyper::server::conn::http1::Builder::new()
                                .serve_connection(TokioIo::new(stream), service)
                                .await
                            {
                                tracing::debug!(error = %e, "metrics endpoint: connection");
                            }
                        });
                    }
                });
            })?;
        tracing::info!(%addr, "metrics endpoint listening (GET /metrics)");
        Ok(Self {
            addr,
            shutdown: Some(tx),
            thread: Some(thread),
        })
    }

    /// The bound address.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for MetricsServer {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

async fn answer(
    req: Request<Incoming>,
    render: Render,
) -> Result<Response<Full<Bytes>>, Infallible> {
    let reply = |status: StatusCode, content_type: &str, body: String| {
        let mut resp = Response::new(Full::new(Bytes::from(body)));
        *resp.status_mut() = status;
        if let Ok(v) = content_type.parse() {
            resp.headers_mut().insert(hyper::header::CONTENT_TYPE, v);
        }
        resp
    };
    if req.method() != Method::GET && req.method() != Method::HEAD {
        return Ok(reply(
            StatusCode::METHOD_NOT_ALLOWED,
            "text/plain",
            "GET only\n".into(),
        ));
    }
    Ok(match req.uri().path() {
        "/metrics" => match tokio::task::spawn_blocking(move || render()).await {
            Ok(text) => reply(StatusCode::OK, CONTENT_TYPE, text),
            Err(e) => reply(
                StatusCode::INTERNAL_SERVER_ERROR,
                "text/plain",
                format!("rendering the metrics failed: {e}\n"),
            ),
        },
        "/healthz" => reply(StatusCode::OK, "text/plain", "ok\n".into()),
        other => reply(
            StatusCode::NOT_FOUND,
            "text/plain",
            format!("{other}: not found (try /metrics)\n"),
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::{Read, Write};

    #[test]
    fn families_follow_the_text_format() {
        let mut e = Exposition::new();
        e.single("maskrl_x_total", Kind::Counter, "Things.\nMore.", 3.0);
        e.family(
            "maskrl_y",
            Kind::Gauge,
            "Per task.",
            [
                (&[("task", "0"), ("name", "a\"b")][..], 0.5),
                (&[("task", "1"), ("name", "c\\d")][..], f64::NAN),
            ],
        );
        assert_eq!(
            e.finish(),
            "# HELP maskrl_x_total Things.\\nMore.\n# TYPE maskrl_x_total counter\nmaskrl_x_total 3\n\
             # HELP maskrl_y Per task.\n# TYPE maskrl_y gauge\n\
             maskrl_y{task=\"0\",name=\"a\\\"b\"} 0.5\nmaskrl_y{task=\"1\",name=\"c\\\\d\"} NaN\n"
        );
    }

    #[test]
    fn learner_status_names_every_drop_cause_and_one_state() {
        let s = v1::LearnerStatus {
            version: Some(v1::PolicyVersion {
                state: v1::RunState::Training as i32,
                task: 2,
                version: 7,
                ..Default::default()
            }),
            global_step: 1000,
            unrolls_rejected: 1,
            dropped_oldest: 2,
            dropped_stale: 3,
            ..Default::default()
        };
        let mut e = Exposition::new();
        learner_families(&s, &mut e);
        let text = e.finish();
        for line in [
            "maskrl_learner_frames_total 1000",
            "maskrl_learner_task 2",
            "maskrl_learner_policy_version 7",
            "maskrl_learner_unrolls_dropped_total{cause=\"rejected\"} 1",
            "maskrl_learner_unrolls_dropped_total{cause=\"queue_full\"} 2",
            "maskrl_learner_unrolls_dropped_total{cause=\"stale\"} 3",
            "maskrl_learner_run_state{state=\"training\"} 1",
            "maskrl_learner_run_state{state=\"finished\"} 0",
        ] {
            assert!(
                text.lines().any(|l| l == line),
                "{line} missing from\n{text}"
            );
        }
    }

    #[test]
    fn the_endpoint_serves_metrics_health_and_refuses_the_rest() {
        let server = MetricsServer::start(
            "127.0.0.1:0".parse().unwrap(),
            Arc::new(|| "maskrl_up 1\n".to_owned()),
        )
        .unwrap();
        let get = |path: &str| {
            let mut s = std::net::TcpStream::connect(server.addr()).unwrap();
            write!(
                s,
                "GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
            )
            .unwrap();
            let mut out = String::new();
            s.read_to_string(&mut out).unwrap();
            out
        };
        let metrics = get("/metrics");
        assert!(metrics.starts_with("HTTP/1.1 200"), "{metrics}");
        assert!(metrics.contains(CONTENT_TYPE), "{metrics}");
        assert!(metrics.ends_with("\r\n\r\nmaskrl_up 1\n"), "{metrics}");
        assert!(get("/healthz").ends_with("ok\n"));
        assert!(get("/nope").starts_with("HTTP/1.1 404"));
    }
}
