//! Picket's protobuf messages, generated at build time from the `.proto`
//! files in this folder: the gRPC protocols (`picket/policy/v1/policy.proto`,
//! `picket/admin/v1/admin.proto`, `picket/trainer/v1/trainer.proto`) and the
//! episode log's messages (`picket/sim/v1/record.proto`, plus the subset of
//! the Foxglove schemas under `foxglove/` its scenes are drawn with).
//!
//! Protobuf types stop at the edge: the `wire` crate turns these messages
//! into the domain types of the `domain` crate and back, once for every
//! binary.

use std::collections::BTreeSet;

use prost::Message;
use prost_types::{FileDescriptorProto, FileDescriptorSet};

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

/// `picket.sim.v1`: the episode log's own messages (episode start and end,
/// ground truth, transitions), written beside the policy protocol's
/// requests and answers.
pub mod sim {
    /// Version 1.
    #[allow(clippy::all, missing_docs)]
    pub mod v1 {
        tonic::include_proto!("picket.sim.v1");
    }
}

/// `foxglove`: the scene schemas Foxglove's 3D panel draws.
#[allow(clippy::all, missing_docs)]
pub mod foxglove {
    tonic::include_proto!("foxglove");
}

/// The encoded `FileDescriptorSet` of every Picket gRPC protocol, for server
/// reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/picket_descriptor.bin"));

/// The encoded `FileDescriptorSet` of the episode log's messages and the
/// Foxglove subset, with their `google/protobuf` imports.
const LOG_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/log_descriptor.bin"));

/// The serialized `FileDescriptorSet` MCAP wants as the schema of the
/// protobuf message `full_name` (e.g. `foxglove.SceneUpdate`): the file that
/// defines it plus every file it imports, transitively, dependencies first.
/// `None` if no known file defines it.
pub fn schema_for(full_name: &str) -> Option<Vec<u8>> {
    let mut files: Vec<FileDescriptorProto> = Vec::new();
    for bytes in [LOG_DESCRIPTOR_SET, FILE_DESCRIPTOR_SET] {
        let set = FileDescriptorSet::decode(bytes).expect("descriptor sets built by build.rs");
        for f in set.file {
            if !files.iter().any(|g| g.name == f.name) {
                files.push(f);
            }
        }
    }
    let (package, message) = full_name.rsplit_once('.').unwrap_or(("", full_name));
    let root = files
        .iter()
        .find(|f| f.package() == package && f.message_type.iter().any(|m| m.name() == message))?;
    let mut order = Vec::new();
    let mut seen = BTreeSet::new();
    fn visit<'a>(
        f: &'a FileDescriptorProto,
        all: &'a [FileDescriptorProto],
        seen: &mut BTreeSet<String>,
        order: &mut Vec<&'a FileDescriptorProto>,
    ) {
        if !seen.insert(f.name().to_string()) {
            return;
        }
        for dep in &f.dependency {
            if let Some(d) = all.iter().find(|g| g.name() == dep) {
                visit(d, all, seen, order);
            }
        }
        order.push(f);
    }
    visit(root, &files, &mut seen, &mut order);
    let set = FileDescriptorSet {
        file: order
            .into_iter()
            .map(|f| FileDescriptorProto {
                source_code_info: None,
                ..f.clone()
            })
            .collect(),
    };
    Some(set.encode_to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_update_schema_carries_its_imports() {
        let bytes = schema_for("foxglove.SceneUpdate").expect("known");
        let set = FileDescriptorSet::decode(bytes.as_slice()).unwrap();
        let names: Vec<&str> = set.file.iter().map(|f| f.name()).collect();
        assert_eq!(names.last(), Some(&"foxglove/SceneUpdate.proto"));
        for needed in [
            "google/protobuf/timestamp.proto",
            "google/protobuf/duration.proto",
            "foxglove/SceneEntity.proto",
            "foxglove/Pose.proto",
        ] {
            assert!(names.contains(&needed), "{needed} missing from {names:?}");
        }
        // Dependencies come before their dependents.
        let pos = |n: &str| names.iter().position(|m| *m == n).unwrap();
        assert!(pos("foxglove/Pose.proto") < pos("foxglove/SceneEntity.proto"));
    }

    #[test]
    fn policy_messages_have_schemas() {
        for m in [
            "picket.policy.v1.ActRequest",
            "picket.policy.v1.ActResponse",
            "picket.sim.v1.Step",
        ] {
            assert!(schema_for(m).is_some(), "{m}");
        }
        assert!(schema_for("picket.policy.v1.NoSuchThing").is_none());
    }
}
