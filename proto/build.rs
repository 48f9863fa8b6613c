//! Compiles `miles/v1/*.proto` with a vendored `protoc`, so a fresh machine needs no system
//! protobuf compiler. An explicit `PROTOC` in the environment wins.
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    if std::env::var_os("PROTOC").is_none() {
        let protoc = protoc_bin_vendored::protoc_bin_path()?;
        // SAFETY: build scripts are single-threaded; nothing else reads the environment yet.
        unsafe { std::env::set_var("PROTOC", protoc) };
    }
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let protos = [
        "miles/v1/types.proto",
        "miles/v1/robot_control.proto",
        "miles/v1/sim_control.proto",
        "miles/v1/perception.proto",
        "miles/v1/orchestrator.proto",
    ];
    for p in &protos {
        println!("cargo:rerun-if-changed={p}");
    }
    tonic_prost_build::configure()
        .file_descriptor_set_path(out.join("miles_v1_descriptor.bin"))
        .compile_protos(&protos, &["."])?;
    Ok(())
}
