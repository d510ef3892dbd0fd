//! Generates the gRPC client from the one API definition, proto/policystop/v1/policystop.proto —
//! the same file and generator the server crate uses. (Depending on the server crate for its `pb`
//! module would link libtorch into the load generator: a 90 MB binary that needs torch/lib at run
//! time to drive a server over a socket.)

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest_dir.join("../proto");
    let proto = proto_root.join("policystop/v1/policystop.proto");
    println!("cargo:rerun-if-changed={}", proto.display());
    let descriptors = protox::compile([&proto], [&proto_root])?;
    tonic_prost_build::configure().build_client(true).build_server(false).compile_fds(descriptors)?;
    Ok(())
}
