//! The wire contract of maskrl's processes (`package maskrl.v1`): the messages and the
//! `Learner` and `Evaluator` gRPC services, generated from `proto/maskrl.proto`.
//!
//! No logic lives here. Encoding domain values (unrolls, policies) into these messages and
//! validating what arrives is the `transport` crate's job.

/// Generated code of `maskrl.v1`.
#[allow(clippy::all, clippy::pedantic, missing_docs)]
pub mod v1 {
    tonic::include_proto!("maskrl.v1");
}

/// The version of the contract, sent in `JoinReply` and checked by clients.
pub const PROTOCOL_VERSION: u32 = 1;

/// The encoded `FileDescriptorSet` of `maskrl.v1`, for gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/maskrl_descriptor.bin"));
