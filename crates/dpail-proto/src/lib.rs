//! The gRPC protocol: the code protox and tonic generate from `proto/dpail/v1/learner.proto` at
//! build time, and nothing else, so that a client (`dpail status`, a monitor) builds without
//! MuJoCo, burn or the assets. Conversions to the transport's values live in `dpail-transport`.

#![allow(clippy::all, missing_docs)]

tonic::include_proto!("dpail.v1");

/// The encoded descriptor set of the .proto files, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/dpail_descriptor.bin"));

/// The service's full name, as health checks and reflection name it.
pub const LEARNER_SERVICE: &str = "dpail.v1.Learner";
