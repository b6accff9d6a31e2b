//! `placedb-cli localize`: a robot's keyframes (JSON Lines of `Place`) through one
//! `Localize` session, as a thin-link robot would send them on a map with a bandwidth
//! budget: with `--defer`, each keyframe goes without its local features, which this
//! session keeps and uploads when the server asks (docs/budget.md). Prints every answer
//! and verified result as JSON Lines; a summary of the bytes to stderr.

use anyhow::{bail, Context, Result};
use clap::Args;
use placedb_client::{pb, Client};
use prost::Message;
use std::collections::{HashMap, VecDeque};
use std::io::BufRead;
use std::path::PathBuf;
use std::time::Duration;
use tokio::sync::mpsc;

#[derive(Args)]
pub struct LocalizeArgs {
    /// The map.
    map: String,
    /// Keyframes, one `Place` per line (proto3 JSON), sent in order and added.
    file: PathBuf,
    /// Send each keyframe without its vision and LiDAR features (`locals_deferred`); upload
    /// them when the server asks.
    #[arg(long)]
    defer: bool,
    /// Hits per keyframe.
    #[arg(long, default_value_t = 5)]
    k: u32,
    /// Seconds to wait after the last keyframe for requests and verified results still to come.
    #[arg(long, default_value_t = 5.0)]
    linger_s: f64,
}

/// What the next direct answer of the stream is for.
enum Pending {
    /// A keyframe, with the features kept back from it.
    Keyframe(Option<pb::LocalFeatures>, Option<pb::LocalFeatures>),
    Upload,
}

#[derive(Default)]
struct Tally {
    keyframes: u64,
    whole: u64,
    sent: u64,
    uploaded: u64,
    asked: u64,
    verified: u64,
    matches: u64,
}

/// A verified pair arrives as an answer with `for_place` set and `place_id` 0.
fn is_push(r: &pb::LocalizeResponse) -> bool {
    !r.wanted.is_empty() || (r.for_place != 0 && r.place_id == 0)
}

struct Session {
    map: String,
    tx: mpsc::Sender<pb::LocalizeRequest>,
    pending: VecDeque<Pending>,
    kept: HashMap<u64, (Option<pb::LocalFeatures>, Option<pb::LocalFeatures>)>,
    tally: Tally,
}

impl Session {
    async fn send(&mut self, req: pb::LocalizeRequest, what: Pending) -> Result<()> {
        self.tally.sent += req.encoded_len() as u64;
        self.pending.push_back(what);
        self.tx.send(req).await.context("the Localize stream closed")
    }

    /// One message from the server: an answer, a request for features, a verified pair.
    async fn handle(&mut self, r: pb::LocalizeResponse) -> Result<()> {
        if !r.wanted.is_empty() {
            let mut locals = Vec::new();
            for w in &r.wanted {
                self.tally.asked += 1;
                match self.kept.remove(&w.place_id) {
                    Some((vision, lidar)) => locals.push(pb::PlaceLocals { place_id: w.place_id, vision, lidar }),
                    None => eprintln!("the server asked for place {}, which this session does not hold", w.place_id),
                }
            }
            if !locals.is_empty() {
                self.tally.uploaded += locals.iter().map(|l| l.encoded_len() as u64).sum::<u64>();
                let query = pb::QueryRequest { map: self.map.clone(), ..Default::default() };
                let req = pb::LocalizeRequest {
                    keyframe: None,
                    query: Some(query),
                    add: false,
                    locals,
                    ..Default::default()
                };
                self.send(req, Pending::Upload).await?;
            }
            return Ok(());
        }
        if is_push(&r) {
            self.tally.verified += 1;
            self.tally.matches += u64::from(r.hits.iter().any(|h| h.is_match));
        } else {
            match self.pending.pop_front() {
                Some(Pending::Keyframe(vision, lidar)) => {
                    if vision.is_some() || lidar.is_some() {
                        self.kept.insert(r.place_id, (vision, lidar));
                    }
                }
                Some(Pending::Upload) => return Ok(()),
                None => bail!("an answer the session did not ask for: {r:?}"),
            }
        }
        println!("{}", serde_json::to_string(&r)?);
        Ok(())
    }
}

pub async fn run(client: &Client, a: LocalizeArgs) -> Result<()> {
    let file = std::fs::File::open(&a.file).with_context(|| format!("cannot read {}", a.file.display()))?;
    let mut keyframes = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line?;
        if !line.trim().is_empty() {
            let p: pb::Place = serde_json::from_str(&line)
                .with_context(|| format!("{}:{}: not a Place in proto3 JSON", a.file.display(), i + 1))?;
            keyframes.push(p);
        }
    }
    let (tx, rx) = mpsc::channel(16);
    let mut answers = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await?;
    let mut s =
        Session { map: a.map.clone(), tx, pending: VecDeque::new(), kept: HashMap::new(), tally: Tally::default() };
    for mut kf in keyframes {
        s.tally.keyframes += 1;
        let query = pb::QueryRequest { map: a.map.clone(), k: a.k, ..Default::default() };
        let whole = pb::LocalizeRequest {
            keyframe: Some(kf.clone()),
            query: Some(query.clone()),
            add: true,
            locals: vec![],
            ..Default::default()
        };
        s.tally.whole += whole.encoded_len() as u64;
        let kept = if a.defer {
            kf.locals_deferred = true;
            (kf.vision.take(), kf.lidar.take())
        } else {
            (None, None)
        };
        let req = pb::LocalizeRequest {
            keyframe: Some(kf),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        };
        s.send(req, Pending::Keyframe(kept.0, kept.1)).await?;
        // Answers and pushes until this keyframe's own answer is in.
        while s.pending.iter().any(|p| matches!(p, Pending::Keyframe(..))) {
            let r = answers.message().await?.context("the server ended the stream")?;
            s.handle(r).await?;
        }
    }
    // Requests and verified results still to come.
    let until = tokio::time::Instant::now() + Duration::from_secs_f64(a.linger_s.max(0.0));
    while let Ok(r) = tokio::time::timeout_at(until, answers.message()).await {
        match r? {
            Some(r) => s.handle(r).await?,
            None => break,
        }
    }
    let t = &s.tally;
    let share = if t.whole > 0 { 100.0 * t.sent as f64 / t.whole as f64 } else { 0.0 };
    eprintln!(
        "{} keyframes: sent {} bytes ({} of them uploaded features, {} requests answered) = {share:.1} % of the {} bytes of sending them whole; {} verified results, {} matches; {} places still held back",
        t.keyframes, t.sent, t.uploaded, t.asked, t.whole, t.verified, t.matches, s.kept.len()
    );
    Ok(())
}
