//! The gRPC codec of the `PlaceDb` service: prost, but each message is decoded from one
//! contiguous slice instead of through tonic's `DecodeBuf`. A keyframe is ~30 000
//! packed floats; decoded through `DecodeBuf` every float paid a bounds-checked
//! `advance` (perf: ~30 % of the server's CPU during ingest), from a slice it is a
//! plain copy loop. Taking the slice is free: tonic's buffer hands out the message's
//! bytes without copying. Encoding is prost's own.

use prost::Message;
use std::marker::PhantomData;
use tonic::codec::{Codec, DecodeBuf, Decoder};
use tonic::Status;
use tonic_prost::{ProstCodec, ProstEncoder};

/// Used by the generated client and server (`codec_path` in build.rs).
pub struct SliceCodec<T, U>(PhantomData<(T, U)>);

impl<T, U> Default for SliceCodec<T, U> {
    fn default() -> Self {
        SliceCodec(PhantomData)
    }
}

impl<T, U> Codec for SliceCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = SliceDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstCodec::<T, U>::default().encoder()
    }

    fn decoder(&mut self) -> Self::Decoder {
        SliceDecoder(PhantomData)
    }
}

pub struct SliceDecoder<U>(PhantomData<U>);

impl<U: Message + Default> Decoder for SliceDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        use prost::bytes::Buf;
        let bytes = buf.copy_to_bytes(buf.remaining());
        U::decode(&bytes[..])
            .map(Some)
            .map_err(|e| Status::internal(format!("failed to decode the protobuf message: {e}")))
    }
}
