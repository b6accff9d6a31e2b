//! The gRPC codec of the `PlaceDb` service: prost, but each message is decoded from one
//! contiguous slice instead of through tonic's `DecodeBuf`. A keyframe is ~30 000
//! packed floats; decoded through `DecodeBuf` every float paid a bounds-checked
//! `advance` (perf: ~30 % of the server's CPU during ingest), from a slice it is a
//! plain copy loop. Taking the slice is free: tonic's buffer hands out the message's
//! bytes without copying. Encoding is prost's own.

use prost::Message;
use std::any::TypeId;
use std::marker::PhantomData;
use std::sync::atomic::{AtomicUsize, Ordering};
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

impl<U: Message + Default + 'static> Decoder for SliceDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        use prost::bytes::Buf;
        let bytes = buf.copy_to_bytes(buf.remaining());
        counted::<U>(&bytes)?;
        U::decode(&bytes[..])
            .map(Some)
            .map_err(|e| Status::internal(format!("failed to decode the protobuf message: {e}")))
    }
}

/// Places per `AddPlacesRequest` and ids per `DeletePlacesRequest` a server accepts
/// (`[limits] max_batch_places`, `max_delete_ids`; 0: unchecked). Checked on the wire,
/// before a message is decoded: 17 MiB of minimal places decode to ~2 GiB.
static MAX_PLACES: AtomicUsize = AtomicUsize::new(0);
static MAX_IDS: AtomicUsize = AtomicUsize::new(0);

/// Set once by the server at start-up.
pub fn set_batch_limits(max_places: usize, max_ids: usize) {
    MAX_PLACES.store(max_places, Ordering::Relaxed);
    MAX_IDS.store(max_ids, Ordering::Relaxed);
}

/// Refuses an AddPlaces or DeletePlaces whose count of places or ids is past the limit,
/// by walking the message's top-level fields (a tag and a length each; nothing decoded).
fn counted<U: 'static>(msg: &[u8]) -> Result<(), Status> {
    use crate::v1::{AddPlacesRequest, DeletePlacesRequest};
    let t = TypeId::of::<U>();
    let (field, limit, what, name) = if t == TypeId::of::<AddPlacesRequest>() {
        (2, MAX_PLACES.load(Ordering::Relaxed), "places", "max_batch_places")
    } else if t == TypeId::of::<DeletePlacesRequest>() {
        (2, MAX_IDS.load(Ordering::Relaxed), "ids", "max_delete_ids")
    } else {
        return Ok(());
    };
    if limit == 0 {
        return Ok(());
    }
    // A malformed message is left to the decoder, which says what is wrong with it.
    let Some(n) = count_field(msg, field, what == "ids") else { return Ok(()) };
    if n > limit {
        return Err(Status::invalid_argument(format!(
            "{what}: has {n} {what}, the limit is {limit} (limits.{name}); split the request"
        )));
    }
    Ok(())
}

/// How often top-level field `field` occurs in `msg`; with `packed_varints`, the varints
/// inside a length-delimited occurrence count one each (a packed `repeated uint64`).
/// `None` for a message that does not parse.
pub fn count_field(mut msg: &[u8], field: u64, packed_varints: bool) -> Option<usize> {
    let mut n = 0usize;
    while !msg.is_empty() {
        let tag = varint(&mut msg)?;
        let (number, wire) = (tag >> 3, tag & 7);
        match wire {
            0 => {
                varint(&mut msg)?;
                n += usize::from(number == field);
            }
            1 => msg = msg.get(8..)?,
            5 => msg = msg.get(4..)?,
            2 => {
                let len = usize::try_from(varint(&mut msg)?).ok()?;
                let (body, rest) = (msg.get(..len)?, msg.get(len..)?);
                if number == field {
                    n += if packed_varints { body.iter().filter(|b| **b < 0x80).count() } else { 1 };
                }
                msg = rest;
            }
            _ => return None,
        }
    }
    Some(n)
}

fn varint(b: &mut &[u8]) -> Option<u64> {
    let mut v = 0u64;
    for i in 0..10 {
        let byte = *b.get(i)?;
        v |= u64::from(byte & 0x7f) << (7 * i);
        if byte < 0x80 {
            *b = &b[i + 1..];
            return Some(v);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::v1::{AddPlacesRequest, DeletePlacesRequest, Place};

    #[test]
    fn counts_match_the_decoded_message() {
        let add = AddPlacesRequest {
            map: "m".into(),
            places: vec![Place { robot_id: "r".into(), ..Default::default() }; 37],
            idempotency_key: "k".into(),
        };
        assert_eq!(count_field(&add.encode_to_vec(), 2, false), Some(37));
        let del = DeletePlacesRequest { map: "m".into(), ids: vec![1, 300, u64::MAX, 0, 1 << 40] };
        assert_eq!(count_field(&del.encode_to_vec(), 2, true), Some(5));
        assert_eq!(count_field(&[0x12, 0x05, 0x01], 2, false), None, "truncated");
    }

    #[test]
    fn past_the_limit_is_refused_before_decoding() {
        set_batch_limits(10, 3);
        let add = AddPlacesRequest { places: vec![Place::default(); 11], ..Default::default() };
        let e = counted::<AddPlacesRequest>(&add.encode_to_vec()).unwrap_err();
        assert_eq!(e.code(), tonic::Code::InvalidArgument);
        assert!(e.message().contains("max_batch_places"), "{}", e.message());
        let ok = AddPlacesRequest { places: vec![Place::default(); 10], ..Default::default() };
        assert!(counted::<AddPlacesRequest>(&ok.encode_to_vec()).is_ok());
        let del = DeletePlacesRequest { ids: vec![7; 4], ..Default::default() };
        assert!(counted::<DeletePlacesRequest>(&del.encode_to_vec()).unwrap_err().message().contains("max_delete_ids"));
        assert!(counted::<Place>(&add.encode_to_vec()).is_ok(), "other messages are not counted");
    }
}
