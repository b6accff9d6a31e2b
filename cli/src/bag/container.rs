//! Bag containers: a rosbag2 folder (`metadata.yaml` naming its sqlite3 `.db3` or MCAP
//! files, split bags in order), a folder of such files without metadata, or a bare
//! `.mcap` file. Topics with their types and counts, and the messages of chosen
//! topics, file by file in each file's order — nothing is loaded whole (MCAP files
//! are memory-mapped, SQLite read row by row).

use anyhow::{bail, Context, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    Sqlite3,
    Mcap,
}

impl Storage {
    pub fn name(self) -> &'static str {
        match self {
            Storage::Sqlite3 => "sqlite3",
            Storage::Mcap => "mcap",
        }
    }
}

#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Topic {
    pub name: String,
    #[serde(rename = "type")]
    pub msg_type: String,
    pub serialization: String,
    pub count: u64,
}

#[derive(Debug)]
pub struct Bag {
    pub path: PathBuf,
    pub storage: Storage,
    pub files: Vec<PathBuf>,
    pub topics: Vec<Topic>,
    /// Log times of the first and last message (receive times, as the recorder wrote them).
    pub span_ns: Option<(i64, i64)>,
    /// Where a file stops being readable (an MCAP cut short by a crash): what comes
    /// before is counted and can be imported, then reading fails there.
    pub damage: Option<String>,
}

/// One message as stored: its file, topic, index within the topic (from 0, over every
/// file of the bag) and CDR bytes.
pub struct Msg<'a> {
    pub file: &'a Path,
    pub topic: &'a str,
    pub index: u64,
    pub data: &'a [u8],
}

#[derive(serde::Deserialize)]
struct Metadata {
    rosbag2_bagfile_information: Info,
}

#[derive(serde::Deserialize)]
struct Info {
    storage_identifier: String,
    #[serde(default)]
    relative_file_paths: Vec<String>,
    #[serde(default)]
    compression_mode: String,
}

fn storage_of(file: &Path) -> Option<Storage> {
    match file.extension()?.to_str()? {
        "mcap" => Some(Storage::Mcap),
        "db3" => Some(Storage::Sqlite3),
        _ => None,
    }
}

impl Bag {
    pub fn open(path: &Path) -> Result<Bag> {
        let (storage, files) = if path.is_dir() {
            let meta = path.join("metadata.yaml");
            if meta.exists() {
                let text = std::fs::read_to_string(&meta).with_context(|| format!("cannot read {}", meta.display()))?;
                let m: Metadata = serde_yaml_ng::from_str(&text)
                    .with_context(|| format!("{}: not a rosbag2 metadata file", meta.display()))?;
                let info = m.rosbag2_bagfile_information;
                if !info.compression_mode.is_empty() && info.compression_mode.to_lowercase() != "none" {
                    bail!(
                        "{}: compression_mode {:?} is not read; run `ros2 bag decompress` (or record with MCAP's own chunk compression)",
                        meta.display(),
                        info.compression_mode
                    );
                }
                let storage = match info.storage_identifier.as_str() {
                    "sqlite3" => Storage::Sqlite3,
                    "mcap" => Storage::Mcap,
                    other => bail!("{}: storage {other:?} is not read; sqlite3 and mcap are", meta.display()),
                };
                let files: Vec<PathBuf> = info.relative_file_paths.iter().map(|f| path.join(f)).collect();
                (storage, files)
            } else {
                let mut files: Vec<PathBuf> = std::fs::read_dir(path)
                    .with_context(|| format!("cannot list {}", path.display()))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| storage_of(p).is_some())
                    .collect();
                files.sort();
                let Some(storage) = files.first().and_then(|f| storage_of(f)) else {
                    bail!("{}: no metadata.yaml, .db3 or .mcap file here; is this a rosbag2 folder?", path.display());
                };
                if files.iter().any(|f| storage_of(f) != Some(storage)) {
                    bail!("{}: holds both .db3 and .mcap files and no metadata.yaml to say which", path.display());
                }
                (storage, files)
            }
        } else if path.is_file() {
            let storage = storage_of(path)
                .with_context(|| format!("{}: not a .mcap or .db3 file, nor a rosbag2 folder", path.display()))?;
            (storage, vec![path.to_path_buf()])
        } else {
            bail!("{}: no such bag (a rosbag2 folder or a .mcap file)", path.display());
        };
        if files.is_empty() {
            bail!("{}: the metadata names no storage files", path.display());
        }
        for f in &files {
            if !f.is_file() {
                bail!("{}: a file of the bag is missing (named in its metadata.yaml)", f.display());
            }
        }
        let mut bag = Bag { path: path.to_path_buf(), storage, files, topics: Vec::new(), span_ns: None, damage: None };
        bag.read_topics()?;
        Ok(bag)
    }

    pub fn topic(&self, name: &str) -> Option<&Topic> {
        self.topics.iter().find(|t| t.name == name)
    }

    /// Topics, types and counts from every file, counted from the storage itself
    /// (metadata can be stale after a recorder was killed).
    fn read_topics(&mut self) -> Result<()> {
        let mut topics: Vec<Topic> = Vec::new();
        let mut span: Option<(i64, i64)> = None;
        // One name, one type: messages are told apart by topic alone.
        let add = |topics: &mut Vec<Topic>, t: Topic| match topics.iter_mut().find(|x| x.name == t.name) {
            Some(x) if x.msg_type != t.msg_type && !t.msg_type.is_empty() && !x.msg_type.is_empty() => {
                bail!(
                    "{}: topic {} is recorded with two message types, {} and {}; placedb cannot tell its messages apart",
                    self.path.display(),
                    t.name,
                    x.msg_type,
                    t.msg_type
                )
            }
            Some(x) => {
                x.count += t.count;
                Ok(())
            }
            None => {
                topics.push(t);
                Ok(())
            }
        };
        let mut widen = |lo: i64, hi: i64| span = Some(span.map_or((lo, hi), |(a, b)| (a.min(lo), b.max(hi))));
        for file in &self.files {
            match self.storage {
                Storage::Sqlite3 => {
                    let db = sqlite(file)?;
                    let fail = |e: rusqlite::Error| anyhow::anyhow!("{}: {e}", file.display());
                    let mut st = db
                        .prepare(
                            "SELECT t.name, t.type, t.serialization_format, COUNT(m.id), MIN(m.timestamp), MAX(m.timestamp) \
                             FROM topics t LEFT JOIN messages m ON m.topic_id = t.id GROUP BY t.id ORDER BY t.id",
                        )
                        .map_err(fail)?;
                    let mut rows = st.query([]).map_err(fail)?;
                    while let Some(r) = rows.next().map_err(fail)? {
                        let count: i64 = r.get(3).map_err(fail)?;
                        if let (Some(lo), Some(hi)) =
                            (r.get::<_, Option<i64>>(4).map_err(fail)?, r.get::<_, Option<i64>>(5).map_err(fail)?)
                        {
                            widen(lo, hi);
                        }
                        let t = Topic {
                            name: r.get(0).map_err(fail)?,
                            msg_type: r.get(1).map_err(fail)?,
                            serialization: r.get(2).map_err(fail)?,
                            count: count as u64,
                        };
                        add(&mut topics, t)?;
                    }
                }
                Storage::Mcap => {
                    let map = mmap(file)?;
                    let summary = mcap::Summary::read(&map).ok().flatten().filter(|s| s.stats.is_some());
                    match summary {
                        Some(s) => {
                            let stats = s.stats.as_ref().expect("filtered on stats");
                            if stats.message_count > 0 {
                                widen(stats.message_start_time as i64, stats.message_end_time as i64);
                            }
                            let mut channels: Vec<_> = s.channels.values().collect();
                            channels.sort_by_key(|c| c.id);
                            for c in channels {
                                let count = stats.channel_message_counts.get(&c.id).copied().unwrap_or(0);
                                add(&mut topics, topic_of(c, count))?;
                            }
                        }
                        None => {
                            // No summary (a recording cut short): count by reading every message.
                            let mut seen: Vec<Topic> = Vec::new();
                            for (i, m) in
                                mcap::MessageStream::new(&map).map_err(|e| mcap_error(file, 0, e))?.enumerate()
                            {
                                match m {
                                    Ok(m) => {
                                        widen(m.log_time as i64, m.log_time as i64);
                                        add(&mut seen, topic_of(&m.channel, 1))?;
                                    }
                                    Err(e) => {
                                        self.damage.get_or_insert(format!("{:#}", mcap_error(file, i, e)));
                                        break;
                                    }
                                }
                            }
                            for t in seen {
                                add(&mut topics, t)?;
                            }
                        }
                    }
                }
            }
        }
        self.topics = topics;
        self.span_ns = span;
        Ok(())
    }

    /// Calls `f` with every message of `topics` (all when empty), file by file in each
    /// file's order, until it returns `Ok(false)` or an error.
    pub fn visit(&self, topics: &[&str], mut f: impl FnMut(Msg) -> Result<bool>) -> Result<()> {
        let wanted = |t: &str| topics.is_empty() || topics.contains(&t);
        let mut index: HashMap<String, u64> = HashMap::new();
        let mut next = |t: &str| {
            let i = index.entry(t.to_string()).or_insert(0);
            *i += 1;
            *i - 1
        };
        for file in &self.files {
            match self.storage {
                Storage::Sqlite3 => {
                    let db = sqlite(file)?;
                    let fail = |e: rusqlite::Error| anyhow::anyhow!("{}: {e}", file.display());
                    let mut names: HashMap<i64, String> = HashMap::new();
                    {
                        let mut st = db.prepare("SELECT id, name FROM topics").map_err(fail)?;
                        let mut rows = st.query([]).map_err(fail)?;
                        while let Some(r) = rows.next().map_err(fail)? {
                            names.insert(r.get(0).map_err(fail)?, r.get(1).map_err(fail)?);
                        }
                    }
                    let mut st =
                        db.prepare("SELECT topic_id, data FROM messages ORDER BY timestamp, id").map_err(fail)?;
                    let mut rows = st.query([]).map_err(fail)?;
                    while let Some(r) = rows.next().map_err(fail)? {
                        let id: i64 = r.get(0).map_err(fail)?;
                        let Some(topic) = names.get(&id).filter(|t| wanted(t)) else { continue };
                        let data = r
                            .get_ref(1)
                            .map_err(fail)?
                            .as_blob()
                            .map_err(|e| anyhow::anyhow!("{}: {e}", file.display()))?;
                        let msg = Msg { file, topic, index: next(topic), data };
                        if !f(msg)? {
                            return Ok(());
                        }
                    }
                }
                Storage::Mcap => {
                    let map = mmap(file)?;
                    for (i, m) in mcap::MessageStream::new(&map).map_err(|e| mcap_error(file, 0, e))?.enumerate() {
                        let m = m.map_err(|e| mcap_error(file, i, e))?;
                        let topic = m.channel.topic.as_str();
                        if !wanted(topic) {
                            continue;
                        }
                        let msg = Msg { file, topic, index: next(topic), data: &m.data };
                        if !f(msg)? {
                            return Ok(());
                        }
                    }
                }
            }
        }
        Ok(())
    }
}

fn topic_of(c: &mcap::Channel, count: u64) -> Topic {
    Topic {
        name: c.topic.clone(),
        msg_type: c.schema.as_ref().map(|s| s.name.clone()).unwrap_or_default(),
        serialization: c.message_encoding.clone(),
        count,
    }
}

fn mcap_error(file: &Path, i: usize, e: mcap::McapError) -> anyhow::Error {
    anyhow::anyhow!("{}: after {i} messages the file is unreadable ({e}); truncated or corrupt?", file.display())
}

fn mmap(file: &Path) -> Result<memmap2::Mmap> {
    let f = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
    // SAFETY: the bag is read, never written, by this process; a bag changed under a
    // running import is the one hazard, as for any reader of MCAP (the mcap crate's own
    // examples map files the same way).
    unsafe { memmap2::Mmap::map(&f) }.with_context(|| format!("cannot map {}", file.display()))
}

/// Opens a `.db3` read-only and immutable: no lock or journal file is made beside it,
/// so bags on read-only media (or a shared folder) open too.
fn sqlite(file: &Path) -> Result<rusqlite::Connection> {
    let abs = std::path::absolute(file).with_context(|| format!("cannot resolve {}", file.display()))?;
    let mut uri = String::from("file:");
    for c in abs.to_string_lossy().chars() {
        match c {
            '?' | '#' | '%' | ' ' => uri.push_str(&format!("%{:02X}", c as u32)),
            c => uri.push(c),
        }
    }
    uri.push_str("?immutable=1");
    use rusqlite::OpenFlags as F;
    let db = rusqlite::Connection::open_with_flags(
        &uri,
        F::SQLITE_OPEN_READ_ONLY | F::SQLITE_OPEN_URI | F::SQLITE_OPEN_NO_MUTEX,
    )
    .with_context(|| format!("{}: cannot open as SQLite", file.display()))?;
    // A file that is not a database only says so at its first query.
    db.query_row("SELECT COUNT(*) FROM sqlite_master WHERE name IN ('topics', 'messages')", [], |r| r.get::<_, i64>(0))
        .map_err(|e| anyhow::anyhow!("{}: not a readable SQLite database ({e}); truncated or corrupt?", file.display()))
        .and_then(|n| {
            if n == 2 {
                Ok(())
            } else {
                bail!("{}: a SQLite file without the rosbag2 tables topics and messages", file.display())
            }
        })?;
    Ok(db)
}

#[cfg(test)]
mod tests {
    use super::*;
    use placedb_ros::{msgs, poses::TfTree};

    /// The real ROS 2 recording in `shared/data` (sqlite3, /tf and /tf_static from a
    /// TurtleBot-like robot): its metadata, schema and CDR read, its TF tree joins
    /// odom → base_footprint → base_link, and a pose matches what PyPI rosbags reads
    /// for the same message.
    #[test]
    fn the_real_tf_example_recording_reads_through() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bags/tf_example");
        assert!(path.exists(), "{} is missing: the shared data folder sits beside the repository", path.display());
        let bag = Bag::open(&path).unwrap();
        assert_eq!(bag.storage, Storage::Sqlite3);
        let counts: Vec<_> = bag.topics.iter().map(|t| (t.name.as_str(), t.count)).collect();
        assert!(counts.contains(&("/tf", 517)) && counts.contains(&("/tf_static", 1)), "{counts:?}");
        let (mut fixed, mut moving) = (Vec::new(), Vec::new());
        bag.visit(&["/tf", "/tf_static"], |m| {
            let v = msgs::tf_message(m.data).unwrap();
            if m.topic == "/tf" {
                moving.extend(v)
            } else {
                fixed.extend(v)
            }
            Ok(true)
        })
        .unwrap();
        assert_eq!(moving.len(), 517);
        let tf = TfTree::new(&fixed, &moving);
        let track = tf.track("odom", "base_link").unwrap();
        assert_eq!(track.len(), 517);
        let p = tf.lookup("odom", "base_link", 1_714_741_189_983_496_618).unwrap().unwrap();
        assert!((p.t[0] - 0.4409837722411082).abs() < 1e-12 && (p.t[1] + 0.13001547346592052).abs() < 1e-12, "{p:?}");
    }

    #[test]
    fn what_is_not_a_bag_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let e = Bag::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("no metadata.yaml"), "{e}");
        let junk = dir.path().join("x.db3");
        std::fs::write(&junk, b"not sqlite at all, just bytes").unwrap();
        let e = format!("{:#}", Bag::open(&junk).unwrap_err());
        assert!(e.contains("x.db3") && e.contains("corrupt"), "{e}");
        let e = Bag::open(&dir.path().join("none.mcap")).unwrap_err().to_string();
        assert!(e.contains("no such bag"), "{e}");
    }
}
