//! Compiles this crate's `.proto` files with the pure-Rust `protox` compiler
//! and generates prost messages (and, for the services, tonic clients and
//! servers) from the descriptor sets, so no system `protoc` is needed.
//!
//! Two sets: the services (`picket/{policy,admin,trainer}`), whose encoded
//! descriptor set is kept for server reflection, and the episode log
//! (`picket/sim/v1/record.proto` and the Foxglove subset it draws with),
//! whose descriptor set MCAP schema records are built from.

use std::path::{Path, PathBuf};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let mut services = Vec::new();
    for dir in ["picket/policy", "picket/admin", "picket/trainer"] {
        collect_protos(Path::new(dir), &mut services)?;
    }
    services.sort();
    compile(&services, &out.join("picket_descriptor.bin"), true)?;
    let log = [
        "picket/sim/v1/record.proto".to_string(),
        "foxglove/SceneUpdate.proto".to_string(),
    ];
    compile(&log, &out.join("log_descriptor.bin"), false)?;
    println!("cargo:rerun-if-changed=picket");
    println!("cargo:rerun-if-changed=foxglove");
    Ok(())
}

/// Compiles `files` (with their imports), writes their encoded descriptor
/// set to `descriptor`, and generates their Rust code.
fn compile(
    files: &[String],
    descriptor: &Path,
    grpc: bool,
) -> Result<(), Box<dyn std::error::Error>> {
    for f in files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    std::fs::write(descriptor, prost::Message::encode_to_vec(&fds))?;
    tonic_prost_build::configure()
        .build_client(grpc)
        .build_server(grpc)
        .compile_fds(fds)?;
    Ok(())
}

/// Every `.proto` file under `dir`, as paths relative to this crate.
fn collect_protos(dir: &Path, out: &mut Vec<String>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            collect_protos(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "proto") {
            out.push(path.to_string_lossy().into_owned());
        }
    }
    Ok(())
}
