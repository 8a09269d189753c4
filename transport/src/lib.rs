//! How maskrl's components talk (ARCHITECTURE.md, "transport").
//!
//! The learner owns an ingress [`queue::UnrollQueue`] and two boards
//! ([`board::PolicyBoard`], [`board::EvalBoard`]). Actors reach them through the
//! [`link::UnrollSink`] and [`link::PolicySource`] traits: in-process (the embedded `maskrl
//! run`: the queue and the board themselves) or over gRPC ([`grpc`]: `maskrl learner`,
//! `maskrl actor`) or, for same-host actors, over iceoryx2 shared memory ([`shm`]).
//! [`admission`] decides, for both, which actors may stream. [`codec`] turns unrolls into wire messages and refuses malformed ones. [`metrics`] serves
//! the counters to Prometheus.
//!
//! Knows unrolls and policies only as values and bytes: how a policy is encoded is the
//! caller's (`nn::wire`), what the learner does with an unroll is the learner's.

pub mod admission;
pub mod board;
pub mod codec;
pub mod grpc;
pub mod link;
pub mod metrics;
pub mod queue;
pub mod record;
pub mod report;
pub mod shm;
pub mod tape;
mod unroll;

pub use unroll::Unroll;

use std::fmt::Display;

/// A transport failure. Messages name the field and the value.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    #[error("invalid {field} = {value}: {reason}")]
    Invalid {
        field: &'static str,
        value: String,
        reason: String,
    },
    #[error("{0} is closed")]
    Closed(&'static str),
    /// The learner finished its curriculum and took no more unrolls: the end of the run,
    /// not a failure of the link.
    #[error("the run is finished: the learner takes no more unrolls")]
    RunFinished,
    #[error("connecting to {addr}: {reason}")]
    Connect { addr: String, reason: String },
    #[error("rpc {rpc}: {status}")]
    Rpc {
        rpc: &'static str,
        status: Box<tonic::Status>,
    },
    #[error("decoding the policy of generation {generation}: {reason}")]
    Policy { generation: u64, reason: String },
    #[error("shared memory {what}: {reason}")]
    Shm { what: &'static str, reason: String },
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

impl TransportError {
    pub fn invalid(field: &'static str, value: impl Display, reason: impl Display) -> Self {
        TransportError::Invalid {
            field,
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }

    pub(crate) fn rpc(rpc: &'static str, status: tonic::Status) -> Self {
        TransportError::Rpc {
            rpc,
            status: Box::new(status),
        }
    }
}
