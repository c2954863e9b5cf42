//! Compiles the repository's proto/effloc.proto with the protoc that the `protoc-bin-vendored` crate
//! ships, so no protoc needs installing.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        std::env::set_var("PROTOC", protoc_bin_vendored::protoc_bin_path()?);
    }
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("effloc_descriptor.bin"))
        .compile_protos(&["../../proto/effloc.proto"], &["../../proto"])?;
    println!("cargo:rerun-if-changed=../../proto/effloc.proto");
    Ok(())
}
