//! Compiles ONNX's own schema (`proto/onnx/onnx.proto3`, as the ONNX project publishes it) with
//! protox and generates its prost types, so that graphs are built from maintained message
//! types rather than hand-written bytes.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let file = "proto/onnx/onnx.proto3";
    println!("cargo:rerun-if-changed={file}");
    let fds = protox::compile([file], ["proto"])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
