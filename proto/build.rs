//! Compiles `worldfly/v1/planner.proto` with tonic-prost-build.
//!
//! A fresh machine has no `protoc`, so unless the user points `PROTOC` at one we
//! use the binary vendored by the `protoc-bin-vendored` crate. The file
//! descriptor set is emitted too, for the server's gRPC reflection service.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        let protoc = protoc_bin_vendored::protoc_bin_path()?;
        // SAFETY: build scripts are single-threaded; nothing else reads the env concurrently.
        unsafe { std::env::set_var("PROTOC", protoc) };
    }
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    println!("cargo:rerun-if-changed=worldfly/v1/planner.proto");
    tonic_prost_build::configure()
        .file_descriptor_set_path(out_dir.join("worldfly_v1_descriptor.bin"))
        .compile_protos(&["worldfly/v1/planner.proto"], &["."])?;
    Ok(())
}
