//! The placedb v1 wire contract (`proto/placedb/v1/placedb.proto`): prost messages, the
//! tonic `PlaceDb` client and server (with the codec in `codec.rs`), and serde impls that follow proto3's JSON mapping
//! (snake_case field names, enum value names, 64-bit integers as numbers or strings).
//! Nothing else lives here.

pub mod codec;

pub mod v1 {
    #![allow(clippy::all, missing_docs)]
    tonic::include_proto!("placedb.v1");
    include!(concat!(env!("OUT_DIR"), "/placedb.v1.serde.rs"));

    /// Encoded `FileDescriptorSet` of the contract, for reflection or tooling.
    pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/placedb_descriptor.bin"));
}
