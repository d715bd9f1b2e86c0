//! Compiles `proto/picket/**/*.proto` with the pure-Rust `protox` compiler and
//! generates prost messages and tonic services from the descriptor set, so no
//! system `protoc` is needed. The encoded descriptor set is kept for server
//! reflection.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut files = Vec::new();
    collect_protos(std::path::Path::new("picket"), &mut files)?;
    files.sort();
    println!("cargo:rerun-if-changed=picket");
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("picket_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(fds)?;
    Ok(())
}

/// Every `.proto` file under `dir`, as paths relative to this crate.
fn collect_protos(dir: &std::path::Path, out: &mut Vec<String>) -> std::io::Result<()> {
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
