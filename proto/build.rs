//! Generates the prost messages and tonic services from `proto/maskrl.proto` with `protox`
//! (a pure-Rust protobuf compiler), so `cargo build` needs no `protoc` on the machine, and
//! keeps the encoded descriptors for gRPC server reflection.

use prost::Message;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto");
    let descriptors = protox::compile(["maskrl.proto"], ["proto"])?;
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("maskrl_descriptor.bin"),
        descriptors.encode_to_vec(),
    )?;
    // `bytes(".")`: every `bytes` field decodes as `bytes::Bytes`, a view into the received
    // buffer, so a 250 KB observation block is never copied on the way in.
    tonic_prost_build::configure()
        .bytes(".")
        .compile_fds(descriptors)?;
    Ok(())
}
