//! gRPC (tonic) links: the learner's endpoint ([`server`]) and the actor's and evaluator's
//! clients ([`client`]). HTTP/2 windows and message limits are raised so that a 250 KB
//! ProcGen unroll moves at memory speed (STACK.md), and control RPCs use a connection of
//! their own so that a saturated unroll stream does not delay them.

pub mod client;
pub mod security;
pub mod server;

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::thread::JoinHandle;

use tokio::net::TcpListener;
use tokio::sync::oneshot;
use tonic::service::Routes;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Status};
use tonic_health::ServingStatus;
use tonic_health::server::HealthReporter;

use proto::v1;

use crate::TransportError;
use crate::board::{Head, RunState};
use security::ServerTls;

/// Largest message either side accepts (a batch of ProcGen unrolls as f32 is ~8 MB).
pub const MAX_MESSAGE: usize = 64 << 20;

/// A server builder with the raised HTTP/2 windows, serving TLS when `tls` is set.
pub fn tuned_server(tls: Option<&ServerTls>) -> Result<tonic::transport::Server, TransportError> {
    let server = tonic::transport::Server::builder()
        .initial_stream_window_size(16 << 20)
        .initial_connection_window_size(64 << 20)
        .max_frame_size(1 << 20)
        .tcp_nodelay(true);
    match tls {
        None => Ok(server),
        Some(tls) => server
            .tls_config(tls.config())
            .map_err(|e| TransportError::invalid("tls_cert", "<pem>", e)),
    }
}

/// A server's own service beside the standard ones every maskrl server carries: the
/// `grpc.health.v1` health service (SERVING for the server as a whole and for the service by
/// name, what orchestrators' probes and `maskrl health` ask) and server reflection, v1 and
/// v1alpha (what `grpcurl list` asks). Those two answer without the bearer token: probes
/// cannot send one, and they reveal only liveness and the public schema; TLS still applies.
pub struct StandardRoutes {
    routes: Routes,
    health: HealthReporter,
    name: &'static str,
}

impl StandardRoutes {
    /// `routes` (the server's own service) with the standard ones added; `name` is the own
    /// service's full name (`maskrl.v1.Learner`), whose health status is reported.
    pub fn new(routes: Routes, name: &'static str) -> Result<Self, TransportError> {
        let (health, health_service) = tonic_health::server::health_reporter();
        let reflection = || {
            tonic_reflection::server::Builder::configure()
                .register_encoded_file_descriptor_set(proto::FILE_DESCRIPTOR_SET)
                .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        };
        let reflection_v1 = reflection()
            .build_v1()
            .map_err(|e| TransportError::invalid("reflection", "maskrl.v1", e))?;
        let reflection_v1alpha = reflection()
            .build_v1alpha()
            .map_err(|e| TransportError::invalid("reflection", "maskrl.v1", e))?;
        let routes = routes
            .add_service(health_service)
            .add_service(reflection_v1)
            .add_service(reflection_v1alpha);
        Ok(Self {
            routes,
            health,
            name,
        })
    }

    /// Serves the routes on `incoming` until `shutdown`; the health service says SERVING
    /// from the first connection on.
    pub async fn serve(
        self,
        server: tonic::transport::Server,
        incoming: TcpIncoming,
        shutdown: Pin<Box<dyn Future<Output = ()> + Send>>,
    ) -> Result<(), tonic::transport::Error> {
        self.health
            .set_service_status(self.name, ServingStatus::Serving)
            .await;
        self.health
            .set_service_status("", ServingStatus::Serving)
            .await;
        let mut server = server;
        server
            .add_routes(self.routes)
            .serve_with_incoming_shutdown(incoming, shutdown)
            .await
    }
}

/// The `authorization: Bearer <token>` check of every RPC (none when no token is set).
#[derive(Clone)]
pub struct BearerCheck {
    expected: Option<String>,
}

impl BearerCheck {
    pub fn new(token: Option<String>) -> Self {
        Self {
            expected: token.map(|t| format!("Bearer {t}")),
        }
    }

    /// The interceptor: refuses a request without the expected token.
    #[allow(clippy::result_large_err)]
    pub fn check(&self, req: Request<()>) -> Result<Request<()>, Status> {
        let Some(expected) = &self.expected else {
            return Ok(req);
        };
        match req.metadata().get("authorization") {
            Some(got) if got.as_bytes() == expected.as_bytes() => Ok(req),
            Some(_) => Err(Status::unauthenticated("invalid bearer token")),
            None => Err(Status::unauthenticated(
                "missing `authorization: Bearer <token>` metadata",
            )),
        }
    }
}

/// What [`Server::start`] runs.
pub type ServeFuture = Pin<Box<dyn Future<Output = Result<(), tonic::transport::Error>> + Send>>;

/// A gRPC server on its own runtime thread; dropping it shuts the server down.
pub struct Server {
    addr: SocketAddr,
    shutdown: Option<oneshot::Sender<()>>,
    thread: Option<JoinHandle<()>>,
}

impl Server {
    /// Binds `addr` and runs `serve(incoming, shutdown)` on a two-thread runtime.
    pub fn start(
        name: &'static str,
        addr: SocketAddr,
        serve: impl FnOnce(TcpIncoming, Pin<Box<dyn Future<Output = ()> + Send>>) -> ServeFuture
        + Send
        + 'static,
    ) -> Result<Server, TransportError> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name(format!("{name}-grpc"))
            .enable_all()
            .build()?;
        let listener = runtime.block_on(TcpListener::bind(addr))?;
        let addr = listener.local_addr()?;
        let (tx, rx) = oneshot::channel::<()>();
        let thread = std::thread::Builder::new()
            .name(format!("{name}-grpc"))
            .spawn(move || {
                let signal: Pin<Box<dyn Future<Output = ()> + Send>> = Box::pin(async move {
                    let _ = rx.await;
                });
                // The builder's `tcp_nodelay` reaches only listeners it binds itself. Without it a
                // reply's last partial segment waits for the client's delayed ACK (40 ms).
                let incoming = TcpIncoming::from(listener).with_nodelay(Some(true));
                if let Err(e) = runtime.block_on(serve(incoming, signal)) {
                    tracing::error!(server = name, error = %e, "gRPC server failed");
                }
            })?;
        tracing::info!(server = name, %addr, "gRPC server listening");
        Ok(Server {
            addr,
            shutdown: Some(tx),
            thread: Some(thread),
        })
    }

    /// The bound address (the real port when 0 was asked for).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn head_to_wire(h: Head) -> v1::PolicyVersion {
    let state = match h.state {
        RunState::Starting => v1::RunState::Unspecified,
        RunState::Training => v1::RunState::Training,
        RunState::Switching => v1::RunState::Switching,
        RunState::Finished => v1::RunState::Finished,
    };
    v1::PolicyVersion {
        generation: h.generation,
        version: h.version,
        state: state as i32,
        task: h.task as u32,
        position: h.position,
    }
}

fn head_from_wire(v: &v1::PolicyVersion) -> Head {
    let state = match v1::RunState::try_from(v.state) {
        Ok(v1::RunState::Training) => RunState::Training,
        Ok(v1::RunState::Switching) => RunState::Switching,
        Ok(v1::RunState::Finished) => RunState::Finished,
        _ => RunState::Starting,
    };
    Head {
        generation: v.generation,
        version: v.version,
        state,
        task: v.task as usize,
        position: v.position,
    }
}
