//! Picket's gRPC protocols, generated at build time from the `.proto` files in
//! this folder (`picket/policy/v1/policy.proto`, `picket/admin/v1/admin.proto`,
//! `picket/trainer/v1/trainer.proto`).
//!
//! Protobuf types stop at the edge: each binary has one `convert` module that
//! turns these messages into the domain types of the `domain` crate.

/// `picket.policy.v1`: the `PolicyService` fleet controllers call every tick.
pub mod policy {
    /// Version 1.
    #[allow(clippy::all, missing_docs)]
    pub mod v1 {
        tonic::include_proto!("picket.policy.v1");
    }
}

/// `picket.admin.v1`: the authenticated `PolicyAdmin` service (weights,
/// versions, overrides, alerts), served on its own listener.
pub mod admin {
    /// Version 1.
    #[allow(clippy::all, missing_docs)]
    pub mod v1 {
        tonic::include_proto!("picket.admin.v1");
    }
}

/// `picket.trainer.v1`: the `TrainerService` of `trainer serve` (episode
/// uploads, status, checkpoints).
pub mod trainer {
    /// Version 1.
    #[allow(clippy::all, missing_docs)]
    pub mod v1 {
        tonic::include_proto!("picket.trainer.v1");
    }
}

/// The encoded `FileDescriptorSet` of every Picket protocol, for server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/picket_descriptor.bin"));
