//! The snapshot file: pure encoding and decoding, no store or engine.
//!
//! ```text
//! magic "PLACEDBS" | version u32 LE
//! frame*            kind u8 | length u32 LE | prost message
//!                   (one HEADER, with the map's idempotency keys, then ROBOT frames,
//!                   then PLACE frames in seq order)
//! trailer           0xFF | SHA-256 of every byte before the digest (32 bytes) | EOF
//! ```
//!
//! The messages reuse the store's on-disk records (`store::records`), whose tags are
//! already a stable format. Any truncation or changed byte is detected: a cut file
//! ends before its trailer, a changed byte breaks the framing or the checksum.

use crate::store::records::{LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use prost::Message;
use sha2::{Digest, Sha256};
use std::io::{Read, Write};

pub const MAGIC: &[u8; 8] = b"PLACEDBS";
pub const VERSION: u32 = 1;
/// A frame larger than this is taken as corruption rather than allocated.
const MAX_FRAME: u32 = 1 << 30;

const HEADER: u8 = 1;
const ROBOT: u8 = 2;
const PLACE: u8 = 3;
/// After every place (its places must exist when it is read back).
const CLOSURE: u8 = 4;
const TRAILER: u8 = 0xFF;

/// The first frame: everything about the map but its robots and places.
#[derive(Clone, PartialEq, prost::Message)]
pub struct HeaderFrame {
    /// Schema, defaults and creation time (the name is the exported map's, informational).
    #[prost(message, optional, tag = "1")]
    pub map: Option<MapRecord>,
    #[prost(uint64, tag = "2")]
    pub next_id: u64,
    #[prost(uint64, tag = "3")]
    pub last_seq: u64,
    #[prost(uint64, tag = "4")]
    pub robot_count: u64,
    #[prost(uint64, tag = "5")]
    pub place_count: u64,
    /// When the export was taken (server clock).
    #[prost(int64, tag = "6")]
    pub exported_ns: i64,
    /// The map's idempotency keys, so a robot's retry after a restore is still
    /// answered once (absent in files of older versions; they ignore it).
    #[prost(message, repeated, tag = "7")]
    pub batches: Vec<BatchFrame>,
    /// Closure frames that follow the places (0 in files of older versions).
    #[prost(uint64, tag = "8")]
    pub closure_count: u64,
}

/// One idempotency key (`store::BatchKey`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct BatchFrame {
    #[prost(string, tag = "1")]
    pub key: String,
    #[prost(bytes = "vec", tag = "2")]
    pub digest: Vec<u8>,
    #[prost(uint64, repeated, tag = "3")]
    pub ids: Vec<u64>,
    #[prost(uint64, tag = "4")]
    pub last_seq: u64,
    #[prost(int64, tag = "5")]
    pub time_ns: i64,
}

/// One place with all its parts.
#[derive(Clone, PartialEq, prost::Message)]
pub struct PlaceFrame {
    #[prost(message, optional, tag = "1")]
    pub place: Option<PlaceRecord>,
    #[prost(message, optional, tag = "2")]
    pub local: Option<LocalRecord>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum Frame {
    Header(HeaderFrame),
    Robot(RobotRecord),
    Place(PlaceFrame),
    Closure(crate::store::closure_records::ClosureRecord),
}

/// What is wrong with a file, worded for the person who sent it.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct FormatError(pub String);

fn err(msg: impl Into<String>) -> FormatError {
    FormatError(msg.into())
}

/// Writes a snapshot frame by frame, hashing as it goes.
pub struct SnapshotWriter<W: Write> {
    out: W,
    hash: Sha256,
    bytes: u64,
}

impl<W: Write> SnapshotWriter<W> {
    pub fn new(out: W) -> std::io::Result<Self> {
        let mut w = SnapshotWriter { out, hash: Sha256::new(), bytes: 0 };
        w.put(MAGIC)?;
        w.put(&VERSION.to_le_bytes())?;
        Ok(w)
    }

    fn put(&mut self, b: &[u8]) -> std::io::Result<()> {
        self.hash.update(b);
        self.bytes += b.len() as u64;
        self.out.write_all(b)
    }

    fn frame(&mut self, kind: u8, msg: &impl Message) -> std::io::Result<()> {
        let body = msg.encode_to_vec();
        let len = u32::try_from(body.len()).ok().filter(|n| *n <= MAX_FRAME).ok_or_else(|| {
            std::io::Error::new(
                std::io::ErrorKind::InvalidData,
                format!("a frame of {} bytes is too large", body.len()),
            )
        })?;
        self.put(&[kind])?;
        self.put(&len.to_le_bytes())?;
        self.put(&body)
    }

    pub fn write(&mut self, f: &Frame) -> std::io::Result<()> {
        match f {
            Frame::Header(h) => self.frame(HEADER, h),
            Frame::Robot(r) => self.frame(ROBOT, r),
            Frame::Place(p) => self.frame(PLACE, p),
            Frame::Closure(c) => self.frame(CLOSURE, c),
        }
    }

    /// Writes the trailer; returns the writer and the file's total size.
    pub fn finish(mut self) -> std::io::Result<(W, u64)> {
        self.put(&[TRAILER])?;
        let digest = self.hash.finalize();
        self.out.write_all(&digest)?;
        self.out.flush()?;
        Ok((self.out, self.bytes + digest.len() as u64))
    }
}

/// Reads frames back, checking framing, order and (at the end) the checksum. A frame
/// is handed out before the checksum is known: call [`verify`] first to learn that
/// the whole file is intact before acting on any of it.
pub struct SnapshotReader<R: Read> {
    input: R,
    hash: Sha256,
    offset: u64,
    last_kind: u8,
    done: bool,
}

impl<R: Read> SnapshotReader<R> {
    pub fn new(input: R) -> Result<Self, FormatError> {
        let mut r = SnapshotReader { input, hash: Sha256::new(), offset: 0, last_kind: 0, done: false };
        let mut head = [0u8; 12];
        let n = r.fill(&mut head)?;
        if head[..n.min(8)] != MAGIC[..n.min(8)] {
            return Err(err("not a placedb snapshot (the file does not start with PLACEDBS)"));
        }
        if n < head.len() {
            return Err(r.truncated());
        }
        let version = u32::from_le_bytes([head[8], head[9], head[10], head[11]]);
        if version != VERSION {
            return Err(err(format!("unsupported snapshot version {version} (this server reads version {VERSION})")));
        }
        r.hash.update(head);
        r.offset = head.len() as u64;
        Ok(r)
    }

    fn truncated(&self) -> FormatError {
        err(format!("snapshot truncated after {} bytes", self.offset))
    }

    /// Reads as much of `buf` as there is; the count read.
    fn fill(&mut self, buf: &mut [u8]) -> Result<usize, FormatError> {
        let mut n = 0;
        while n < buf.len() {
            match self.input.read(&mut buf[n..]) {
                Ok(0) => break,
                Ok(k) => n += k,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(err(format!("cannot read the snapshot: {e}"))),
            }
        }
        Ok(n)
    }

    fn exact(&mut self, buf: &mut [u8], hashed: bool) -> Result<(), FormatError> {
        let n = self.fill(buf)?;
        if n < buf.len() {
            self.offset += n as u64;
            return Err(self.truncated());
        }
        if hashed {
            self.hash.update(&buf[..]);
        }
        self.offset += n as u64;
        Ok(())
    }

    /// The next frame's kind and raw body, `None` after a verified trailer.
    fn raw(&mut self) -> Result<Option<(u8, Vec<u8>)>, FormatError> {
        if self.done {
            return Ok(None);
        }
        let at = self.offset;
        let mut kind = [0u8; 1];
        self.exact(&mut kind, true)?;
        let kind = kind[0];
        if kind == TRAILER {
            let mut digest = [0u8; 32];
            let expected = self.hash.clone().finalize();
            self.exact(&mut digest, false)?;
            if digest[..] != expected[..] {
                return Err(err(format!("checksum mismatch: the snapshot's {} bytes are corrupt", self.offset)));
            }
            if self.last_kind == 0 {
                return Err(err("corrupt snapshot: no header frame"));
            }
            let mut extra = [0u8; 1];
            if self.fill(&mut extra)? != 0 {
                return Err(err(format!("corrupt snapshot: bytes follow the checksum at byte {}", self.offset)));
            }
            self.done = true;
            return Ok(None);
        }
        let order_ok = match kind {
            HEADER => self.last_kind == 0,
            ROBOT => self.last_kind == HEADER || self.last_kind == ROBOT,
            PLACE => self.last_kind != 0 && self.last_kind != CLOSURE,
            CLOSURE => self.last_kind != 0,
            _ => return Err(err(format!("corrupt snapshot: unknown frame kind {kind} at byte {at}"))),
        };
        if !order_ok {
            return Err(err(format!("corrupt snapshot: frame kind {kind} out of order at byte {at}")));
        }
        self.last_kind = kind;
        let mut len = [0u8; 4];
        self.exact(&mut len, true)?;
        let len = u32::from_le_bytes(len);
        if len > MAX_FRAME {
            return Err(err(format!("corrupt snapshot: a frame of {len} bytes at byte {at}")));
        }
        // Grown as the bytes arrive: a frame that claims a gigabyte in a short (hostile or
        // truncated) upload allocates only what is really there.
        let mut body = Vec::with_capacity((len as usize).min(1 << 20));
        let mut chunk = [0u8; 64 * 1024];
        let mut left = len as usize;
        while left > 0 {
            let n = left.min(chunk.len());
            self.exact(&mut chunk[..n], true)?;
            body.extend_from_slice(&chunk[..n]);
            left -= n;
        }
        Ok(Some((kind, body)))
    }

    /// The next frame, decoded; `None` at the (verified) end.
    pub fn next_frame(&mut self) -> Result<Option<Frame>, FormatError> {
        let at = self.offset;
        let Some((kind, body)) = self.raw()? else { return Ok(None) };
        let bad = |e: prost::DecodeError| err(format!("corrupt snapshot: undecodable frame at byte {at}: {e}"));
        Ok(Some(match kind {
            HEADER => Frame::Header(HeaderFrame::decode(body.as_slice()).map_err(bad)?),
            ROBOT => Frame::Robot(RobotRecord::decode(body.as_slice()).map_err(bad)?),
            CLOSURE => Frame::Closure(Message::decode(body.as_slice()).map_err(bad)?),
            _ => Frame::Place(PlaceFrame::decode(body.as_slice()).map_err(bad)?),
        }))
    }
}

/// Hashes everything read through it except the last 32 bytes seen (the digest, if
/// the input is whole), independently of the framing.
struct Tee<R> {
    inner: R,
    hash: Sha256,
    tail: Vec<u8>,
}

impl<R: Read> Read for Tee<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.tail.extend_from_slice(&buf[..n]);
        if self.tail.len() > 32 {
            let cut = self.tail.len() - 32;
            self.hash.update(&self.tail[..cut]);
            self.tail.drain(..cut);
        }
        Ok(n)
    }
}

/// Checks a whole file (framing, order, checksum) without decoding it; its size. A
/// changed byte that breaks the framing is still reported as a checksum mismatch.
pub fn verify(input: impl Read) -> Result<u64, FormatError> {
    let mut r = SnapshotReader::new(Tee { inner: input, hash: Sha256::new(), tail: Vec::new() })?;
    loop {
        match r.raw() {
            Ok(Some(_)) => {}
            Ok(None) => return Ok(r.offset),
            // These are reported as they are: the framing got as far as the end.
            Err(e)
                if [
                    "snapshot truncated",
                    "checksum mismatch",
                    "corrupt snapshot: bytes follow",
                    "corrupt snapshot: no header",
                ]
                .iter()
                .any(|p| e.0.starts_with(p)) =>
            {
                return Err(e)
            }
            Err(e) => {
                let total = r.offset + std::io::copy(&mut r.input, &mut std::io::sink()).unwrap_or(0);
                let tee = &r.input;
                if tee.tail.len() < 32 || tee.hash.clone().finalize()[..] != tee.tail[..] {
                    return Err(err(format!("checksum mismatch: the snapshot's {total} bytes are corrupt")));
                }
                return Err(e);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Channel, LocalFeatures, MapSchema, Metric, Place};

    fn sample() -> (Vec<Frame>, Vec<u8>) {
        let schema = MapSchema {
            closures: None,
            budget: None,
            encoders: Vec::new(),
            channels: vec![Channel::new("g", 2, Metric::L2)],
            vision: Default::default(),
            lidar: Default::default(),
            defaults: Default::default(),
            lidar_encoders: Vec::new(),
        };
        let mut place = Place { id: 7, seq: 3, robot_id: "r".into(), ..Default::default() };
        place.globals.insert("g".into(), vec![0.5, -1.0]);
        place.vision = LocalFeatures { keypoints: vec![1.0, 2.0], descriptors: vec![3.0], ..Default::default() };
        let frames = vec![
            Frame::Header(HeaderFrame {
                map: Some(MapRecord::new("m", &schema, 11)),
                next_id: 8,
                last_seq: 3,
                robot_count: 1,
                place_count: 1,
                exported_ns: 12,
                closure_count: 0,
                batches: vec![BatchFrame {
                    key: "k".into(),
                    digest: vec![1; 32],
                    ids: vec![7],
                    last_seq: 3,
                    time_ns: 4,
                }],
            }),
            Frame::Robot(RobotRecord { robot_id: "r".into(), secret_hash: vec![9; 32], created_ns: 5 }),
            Frame::Place(PlaceFrame {
                place: Some(PlaceRecord::from_place(&place)),
                local: LocalRecord::from_place(&place),
            }),
        ];
        let mut w = SnapshotWriter::new(Vec::new()).unwrap();
        frames.iter().for_each(|f| w.write(f).unwrap());
        let (bytes, n) = w.finish().unwrap();
        assert_eq!(n, bytes.len() as u64);
        (frames, bytes)
    }

    fn read_all(b: &[u8]) -> Result<Vec<Frame>, FormatError> {
        let mut r = SnapshotReader::new(b)?;
        let mut out = Vec::new();
        while let Some(f) = r.next_frame()? {
            out.push(f);
        }
        Ok(out)
    }

    #[test]
    fn round_trip() {
        let (frames, bytes) = sample();
        assert_eq!(verify(bytes.as_slice()).unwrap(), bytes.len() as u64);
        assert_eq!(read_all(&bytes).unwrap(), frames);
    }

    #[test]
    fn every_truncation_is_detected() {
        let (_, bytes) = sample();
        for cut in 0..bytes.len() {
            let e = verify(&bytes[..cut]).unwrap_err();
            assert!(e.0.contains("truncated") || e.0.contains("not a placedb snapshot"), "cut at {cut}: {e}");
            if cut >= 12 {
                assert_eq!(e.0, format!("snapshot truncated after {cut} bytes"));
            }
        }
    }

    #[test]
    fn every_flipped_byte_is_detected() {
        let (_, bytes) = sample();
        for i in 0..bytes.len() {
            let mut b = bytes.clone();
            b[i] ^= 0x5A;
            assert!(verify(b.as_slice()).is_err(), "a change at byte {i} went unnoticed");
        }
        let mut b = bytes.clone();
        let mid = bytes.len() - 40;
        b[mid] ^= 1;
        let e = verify(b.as_slice()).unwrap_err();
        assert!(e.0.contains("checksum mismatch"), "{e}");
        let mut extra = bytes.clone();
        extra.push(0);
        assert!(verify(extra.as_slice()).unwrap_err().0.contains("follow the checksum"));
    }

    #[test]
    fn foreign_files_and_other_versions_are_named() {
        assert!(verify(&b"{\"json\": true}"[..]).unwrap_err().0.contains("not a placedb snapshot"));
        let (_, mut bytes) = sample();
        bytes[8] = 9;
        assert!(verify(bytes.as_slice()).unwrap_err().0.contains("unsupported snapshot version 9"));
    }

    #[test]
    fn a_frame_claiming_more_than_the_file_holds_is_reported_as_truncation() {
        let (_, bytes) = sample();
        // Keep the magic, version and first frame kind, then claim a 1 GiB frame.
        let mut b = bytes[..13].to_vec();
        b.extend_from_slice(&(1u32 << 30).to_le_bytes());
        b.extend_from_slice(&[0u8; 100]);
        let e = verify(b.as_slice()).unwrap_err();
        assert!(e.0.contains("truncated"), "{e}");
    }

    proptest::proptest! {
        /// Whatever an upload holds, reading it ends in frames or an error, never a panic.
        #[test]
        fn arbitrary_bytes_never_panic_the_reader(tail in proptest::collection::vec(proptest::num::u8::ANY, 0..512), cut in 0usize..64) {
            let (_, bytes) = sample();
            let mut b = bytes[..cut.min(bytes.len())].to_vec();
            b.extend_from_slice(&tail);
            let _ = verify(b.as_slice());
            if let Ok(mut r) = SnapshotReader::new(b.as_slice()) {
                while let Ok(Some(_)) = r.next_frame() {}
            }
        }
    }
}
