//! Compiles proto/ with protox (pure Rust, no protoc binary needed) and embeds an rpath to the
//! libtorch that torch-sys linked, so the binary runs without LD_LIBRARY_PATH; with the `cuda`
//! feature, keeps libtorch_cuda linked.

use std::path::PathBuf;
use std::process::Command;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let manifest_dir = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?);
    let proto_root = manifest_dir.join("../proto");
    let proto = proto_root.join("policystop/v1/policystop.proto");
    println!("cargo:rerun-if-changed={}", proto.display());

    let descriptors = protox::compile([&proto], [&proto_root])?;
    let out_dir = PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out_dir.join("policystop_descriptor.bin"),
        prost::Message::encode_to_vec(&descriptors),
    )?;
    tonic_prost_build::configure()
        .build_client(true)
        .build_server(true)
        .compile_fds(descriptors)?;

    // Where the linked libtorch lives: the same sources torch-sys reads.
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=LIBTORCH_USE_PYTORCH");
    let torch_lib = if let Ok(libtorch) = std::env::var("LIBTORCH") {
        Some(PathBuf::from(libtorch).join("lib"))
    } else if std::env::var("LIBTORCH_USE_PYTORCH").is_ok() {
        let out = Command::new("python3")
            .args(["-c", "import torch, os; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))"])
            .output()?;
        Some(PathBuf::from(String::from_utf8(out.stdout)?.trim()))
    } else {
        None
    };
    // $ORIGIN/../lib is where the container image puts the libtorch libraries.
    println!("cargo:rustc-link-arg=-Wl,-rpath,$ORIGIN/../lib");
    if let Some(dir) = &torch_lib {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
    // The `cuda` feature: torch-sys names libtorch_cuda on the link line, but the linker's
    // --as-needed drops it (nothing calls into it directly), and without it loaded libtorch sees
    // no CUDA device. Off by default: it pulls the CUDA libraries (gigabytes) into every image.
    if std::env::var_os("CARGO_FEATURE_CUDA").is_some() {
        let found = torch_lib.as_ref().is_some_and(|dir| dir.join("libtorch_cuda.so").exists());
        if !found {
            return Err(format!("the cuda feature needs a libtorch with libtorch_cuda.so; found none in {torch_lib:?}").into());
        }
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
    }
    Ok(())
}
