//! Snapshot files: the reader and `verify` on the raw input, and — with the framing and
//! SHA-256 trailer put right, which a mutation almost never gets — a real import
//! (`Engine::import_map` over a `MemStore`) of frames made of arbitrary bytes. An
//! accepted import must export again, and that export must import again. No input may
//! panic, allocate without bound, or end in a server fault.
//!
//! Input: the first byte's low bit picks the mode. 1: the rest is the file as it is.
//! 0: the rest is [`placedb_fuzz::parts`], each a frame: the tag's low 2 bits
//! 0 header, 1 robot, 2 place, 3 raw (its first byte is the frame kind).
#![no_main]

use libfuzzer_sys::fuzz_target;
use placedb_server::engine::snapshot::format::{self, Frame, SnapshotReader};
use placedb_server::engine::Error;
use std::io::Cursor;

fn read_all(file: &[u8]) -> Result<usize, format::FormatError> {
    let mut r = SnapshotReader::new(Cursor::new(file))?;
    let mut n = 0;
    while let Some(frame) = r.next_frame()? {
        if let Frame::Header(h) = &frame {
            if let Some(m) = &h.map {
                let _ = m.schema();
            }
        }
        n += 1;
    }
    Ok(n)
}

fn import(file: &[u8]) {
    let verified = format::verify(Cursor::new(file));
    let read = read_all(file);
    if let (Ok(_), Err(e)) = (&verified, &read) {
        // `verify` checks framing, order and checksum, not what the frames hold.
        assert!(e.0.contains("undecodable frame"), "a verified file failed to read: {e}");
    }
    let engine = placedb_fuzz::blank_engine(2);
    let path = placedb_fuzz::scratch().join("import.snapshot");
    std::fs::write(&path, file).expect("write the snapshot");
    match engine.import_map("imp", &path) {
        Ok(info) => {
            assert!(verified.is_ok(), "an import succeeded on a file verify refuses");
            assert_eq!(engine.get_map("imp").expect("the imported map").place_count, info.place_count);
            let mut again = Vec::new();
            engine.export_map("imp", &mut again).expect("an imported map exports");
            std::fs::write(&path, &again).expect("write the export");
            let copy = engine.import_map("imp2", &path).expect("an export of an imported map imports again");
            assert_eq!(
                (copy.place_count, copy.last_seq, &copy.schema),
                (info.place_count, info.last_seq, &info.schema),
                "export → import changed the map"
            );
        }
        Err(Error::Invalid(_)) => {}
        Err(e) => panic!("import answered {e:?}: only INVALID_ARGUMENT is a client's fault here"),
    }
}

fuzz_target!(|data: &[u8]| {
    let Some((&mode, rest)) = data.split_first() else { return };
    if mode & 1 == 1 {
        import(rest);
        return;
    }
    let frames: Vec<(u8, &[u8])> = placedb_fuzz::parts(rest)
        .into_iter()
        .filter_map(|(tag, b)| match tag & 3 {
            0 => Some((1, b)),
            1 => Some((2, b)),
            2 => Some((3, b)),
            _ => b.split_first().map(|(&k, b)| (k, b)),
        })
        .collect();
    let file = placedb_fuzz::snapshot_file(&frames);
    // The reader hands the frames out in the order and of the kinds they were written.
    if let Ok(mut r) = SnapshotReader::new(Cursor::new(&file[..])) {
        for (kind, _) in &frames {
            match r.next_frame() {
                Ok(Some(Frame::Header(_))) => assert_eq!(*kind, 1),
                Ok(Some(Frame::Robot(_))) => assert_eq!(*kind, 2),
                Ok(Some(Frame::Place(_))) => assert_eq!(*kind, 3),
                Ok(None) => panic!("the reader ended before the last frame"),
                Err(_) => break,
            }
        }
    }
    import(&file);
});
