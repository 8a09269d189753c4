//! The multi-process run (ARCHITECTURE.md, "service"): `maskrl learner`, `maskrl actor`,
//! `maskrl evaluator`, each usable alone given addresses, and `maskrl launch`, which starts
//! them as child processes on one machine and keeps them running.

pub mod actor;
pub mod evaluator;
pub mod launch;
pub mod learner;
pub mod query;

use std::path::PathBuf;
use std::sync::{Arc, Mutex};

use ::learner::config::RunConfig;
use nn::wire::PolicyWeights;
use transport::grpc::client::DecodePolicy;
use transport::grpc::security::{ClientSecurity, ClientTls, ServerTls};

use ::learner::lifelong::{build_trainer, curriculum_shape};

/// What a remote actor or evaluator needs to act like the learner: the curriculum's sizes
/// and a decoder of published weights on a template network built from the same config.
pub(crate) struct Template {
    pub(crate) n_tasks: usize,
    pub(crate) decode: DecodePolicy,
}

impl Template {
    pub(crate) fn new(cfg: &RunConfig) -> anyhow::Result<Self> {
        let shape = curriculum_shape(cfg)?;
        let n_tasks = shape.n_tasks;
        let net = Mutex::new(build_trainer(cfg, &shape)?);
        let decode: DecodePolicy = Box::new(move |bytes: &[u8]| {
            let weights = PolicyWeights::from_bytes(bytes).map_err(|e| e.to_string())?;
            let net = net.lock().unwrap_or_else(|e| e.into_inner());
            net.snapshot_from(weights, n_tasks)
                .map_err(|e| e.to_string())
        });
        Ok(Self { n_tasks, decode })
    }
}

/// TLS for the service this process serves (off: plain HTTP/2, for loopback).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct ServeTls {
    /// Serve TLS with this certificate chain (PEM).
    #[arg(long, env = "MASKRL_TLS_CERT", requires = "tls_key")]
    pub(crate) tls_cert: Option<PathBuf>,
    /// The certificate's private key (PEM).
    #[arg(long, env = "MASKRL_TLS_KEY", requires = "tls_cert")]
    pub(crate) tls_key: Option<PathBuf>,
}

impl ServeTls {
    pub(crate) fn load(&self) -> anyhow::Result<Option<ServerTls>> {
        Ok(match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Some(ServerTls::from_pem_files(cert, key)?),
            _ => None,
        })
    }
}

/// How this process dials the services: the shared token and, across hosts, TLS. Global, so
/// that they may follow a subcommand (`maskrl query ADDR tasks --tls-ca ca.pem`).
#[derive(clap::Args, Clone, Debug, Default)]
pub struct Connect {
    /// Shared bearer token every RPC carries (`authorization: Bearer <token>`).
    #[arg(long, env = "MASKRL_TOKEN", hide_env_values = true, global = true)]
    pub(crate) token: Option<String>,
    /// Dial over TLS, trusting this certificate authority (PEM).
    #[arg(long, env = "MASKRL_TLS_CA", global = true)]
    pub(crate) tls_ca: Option<PathBuf>,
    /// The name the servers' certificates carry (default: the host dialled).
    #[arg(long, env = "MASKRL_TLS_DOMAIN", requires = "tls_ca", global = true)]
    pub(crate) tls_domain: Option<String>,
}

impl Connect {
    pub(crate) fn security(&self) -> anyhow::Result<ClientSecurity> {
        let tls = self
            .tls_ca
            .as_deref()
            .map(|ca| ClientTls::from_pem_file(ca, self.tls_domain.clone()))
            .transpose()?;
        Ok(ClientSecurity {
            token: self.token.clone(),
            tls,
        })
    }
}

/// The run config a learner sent in its `JoinReply`.
pub(crate) fn joined_config(toml: &str) -> anyhow::Result<RunConfig> {
    RunConfig::from_toml(toml).map_err(|e| anyhow::anyhow!("the learner's run config: {e}"))
}

/// A tiny shared flag set by Ctrl-C.
pub(crate) fn interrupted() -> Arc<std::sync::atomic::AtomicBool> {
    let flag = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let f = flag.clone();
    // A second handler (tests call this more than once per process) is not an error worth
    // failing on: the first one already sets a flag.
    let _ = ctrlc::set_handler(move || f.store(true, std::sync::atomic::Ordering::Relaxed));
    flag
}
