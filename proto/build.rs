//! Compiles the proto with the pure-Rust `protox` (no `protoc` needed), then generates
//! the prost messages, the tonic service, and proto3-JSON serde impls (pbjson).
use prost::Message as _;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let proto = "placedb/v1/placedb.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["."])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    let descriptor_path = out.join("placedb_descriptor.bin");
    std::fs::write(&descriptor_path, fds.encode_to_vec())?;

    // Messages are decoded from one contiguous slice (see src/codec.rs).
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .codec_path("crate::codec::SliceCodec")
        .compile_fds(fds)?;

    pbjson_build::Builder::new()
        .register_descriptors(&std::fs::read(&descriptor_path)?)?
        .preserve_proto_field_names()
        .build(&[".placedb.v1"])?;
    Ok(())
}
