//! Who may talk to a gRPC service, for runs across hosts: a shared bearer token on every
//! RPC ([`super::BearerCheck`], [`super::client::Bearer`]) and TLS through rustls. Both are
//! off by default, when services bind loopback only.

use std::path::Path;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, ServerTlsConfig};

use crate::TransportError;

/// A server's certificate chain and private key (PEM).
#[derive(Clone, Debug)]
pub struct ServerTls {
    identity: Identity,
}

impl ServerTls {
    pub fn from_pem(cert: impl AsRef<[u8]>, key: impl AsRef<[u8]>) -> Self {
        Self {
            identity: Identity::from_pem(cert, key),
        }
    }

    pub fn from_pem_files(cert: &Path, key: &Path) -> Result<Self, TransportError> {
        Ok(Self::from_pem(
            read("tls_cert", cert)?,
            read("tls_key", key)?,
        ))
    }

    pub(crate) fn config(&self) -> ServerTlsConfig {
        ServerTlsConfig::new().identity(self.identity.clone())
    }
}

/// The certificate authority a client trusts (PEM), and the name it expects the server's
/// certificate to carry (default: the host of the address it dials).
#[derive(Clone, Debug)]
pub struct ClientTls {
    ca: Certificate,
    domain: Option<String>,
}

impl ClientTls {
    pub fn from_pem(ca: impl AsRef<[u8]>, domain: Option<String>) -> Self {
        Self {
            ca: Certificate::from_pem(ca),
            domain,
        }
    }

    pub fn from_pem_file(ca: &Path, domain: Option<String>) -> Result<Self, TransportError> {
        Ok(Self::from_pem(read("tls_ca", ca)?, domain))
    }
}

/// What a client presents: the token (if the service wants one) and its TLS trust.
#[derive(Clone, Debug, Default)]
pub struct ClientSecurity {
    pub token: Option<String>,
    pub tls: Option<ClientTls>,
}

impl ClientSecurity {
    pub fn token(token: Option<&str>) -> Self {
        Self {
            token: token.map(str::to_owned),
            tls: None,
        }
    }

    /// The endpoint for `addr` (`host:port`, or a URI): `https` when TLS is set.
    pub fn endpoint(&self, addr: &str) -> Result<Endpoint, TransportError> {
        let uri = match (addr.contains("://"), &self.tls) {
            (true, _) => addr.to_owned(),
            (false, None) => format!("http://{addr}"),
            (false, Some(_)) => format!("https://{addr}"),
        };
        let bad = |e: &dyn std::fmt::Display| TransportError::invalid("address", addr, e);
        let endpoint = Endpoint::from_shared(uri).map_err(|e| bad(&e))?;
        let Some(tls) = &self.tls else {
            return Ok(endpoint);
        };
        let mut config = ClientTlsConfig::new().ca_certificate(tls.ca.clone());
        if let Some(domain) = &tls.domain {
            config = config.domain_name(domain.clone());
        }
        endpoint.tls_config(config).map_err(|e| bad(&e))
    }
}

fn read(field: &'static str, path: &Path) -> Result<Vec<u8>, TransportError> {
    std::fs::read(path).map_err(|e| TransportError::invalid(field, path.display(), e))
}
