//! Compiles the protobuf schema with protox (pure Rust, no system `protoc`) and generates the
//! prost types.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let file = "proto/dynamite/v1/dynamite.proto";
    println!("cargo:rerun-if-changed={file}");
    let fds = protox::compile([file], ["proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
