//! Compiles the sim client's own `.proto` files (`proto/picket/sim/v1`, the
//! recording messages, and `proto/foxglove`, the subset of the Foxglove
//! schemas it writes) with the pure-Rust `protox` compiler: no system
//! `protoc`. The encoded descriptor set (with `google/protobuf` imports) is
//! kept: MCAP schema records are built from it.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = ["picket/sim/v1/record.proto", "foxglove/SceneUpdate.proto"];
    println!("cargo:rerun-if-changed=proto");
    let fds = protox::compile(files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("sim_client_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        .build_client(false)
        .build_server(false)
        .compile_fds(fds)?;
    Ok(())
}
