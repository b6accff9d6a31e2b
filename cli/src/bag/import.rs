//! `bag import`: two passes over the bag. The first reads the pose stream (odometry,
//! or /tf) and /tf_static whole — they are small — so that the second can pose every
//! sensor message at its header stamp, whatever order the recorder wrote them in. The
//! second pass runs on a blocking thread: it picks keyframes by travel and decodes
//! them (clouds to points, raw images to PNG) while the async side keeps up to
//! `--window` of them in flight on one Localize stream.
//!
//! Each keyframe carries an idempotency key made from the robot, session, topic, stamp
//! and a digest of the message's bytes, so a second run (or one resumed after Ctrl-C)
//! gets its places back as `replayed` and stores nothing twice.

use super::container::{Bag, Msg};
use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use placedb_client::{pb, Client};
use placedb_ros::keyframe::{self, Poses, Selector, Sensor};
use placedb_ros::msgs::{self, Stamped};
use placedb_ros::poses::{TfTree, Track};
use std::collections::VecDeque;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// `placedb-cli bag import`: which topics of which bag become which map's places.
#[derive(Args)]
pub struct ImportArgs {
    /// A rosbag2 folder (metadata.yaml with sqlite3 .db3 or MCAP files) or a bare .mcap file.
    pub bag: PathBuf,
    /// The map (it must exist, with LiDAR encoders for clouds or image encoders for images).
    #[arg(long)]
    pub map: String,
    /// The robot the places belong to.
    #[arg(long)]
    pub robot: String,
    /// The session (a run of the robot).
    #[arg(long)]
    pub session: String,
    /// sensor_msgs/msg/PointCloud2 topic (default: the bag's only one).
    #[arg(long)]
    pub cloud_topic: Option<String>,
    /// sensor_msgs/msg/Image or CompressedImage topic (default: the bag's only one, when it has no cloud topic).
    #[arg(long)]
    pub image_topic: Option<String>,
    /// nav_msgs/msg/Odometry (or geometry_msgs/msg/PoseStamped) topic for poses (default:
    /// the bag's only one; without one, /tf with --tf-frames).
    #[arg(long)]
    pub odom_topic: Option<String>,
    /// Poses from /tf + /tf_static instead of odometry: the PARENT:CHILD pair whose
    /// transform is the robot's pose, e.g. odom:base_link.
    #[arg(long, value_name = "PARENT:CHILD")]
    pub tf_frames: Option<String>,
    #[command(flatten)]
    pub keyframes: placedb_ros::keyframe::KeyframeFlags,
    /// Keyframes in flight on the stream at once.
    #[arg(long, default_value_t = 8)]
    pub window: usize,
}

/// Where a message came from, for errors a person can find again.
#[derive(Clone, Debug)]
struct Origin {
    file: PathBuf,
    topic: String,
    index: u64,
}

impl std::fmt::Display for Origin {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: topic {}, message {}", self.file.display(), self.topic, self.index)
    }
}

fn origin(m: &Msg) -> Origin {
    Origin { file: m.file.to_path_buf(), topic: m.topic.to_string(), index: m.index }
}

/// What the second pass sends on, one keyframe at a time, or the error that ended it.
struct Keyframe {
    req: pb::LocalizeRequest,
    at: Origin,
}

#[derive(Default, Debug, serde::Serialize)]
struct Tally {
    messages: u64,
    keyframes: u64,
    stored: u64,
    replayed: u64,
    refused_retried: u64,
    outside_poses: u64,
    closures: u64,
    seconds: f64,
    keyframes_per_s: f64,
}

fn topics_line(bag: &Bag) -> String {
    bag.topics.iter().map(|t| format!("{} ({})", t.name, t.msg_type)).collect::<Vec<_>>().join(", ")
}

/// The sensor topic the flags name, or the bag's only cloud (else image) topic.
fn sensor_topic(bag: &Bag, a: &ImportArgs) -> Result<(String, Sensor)> {
    let named = |flag: &str, name: &str, ok: &[&str]| -> Result<(String, Sensor)> {
        let t = bag
            .topic(name)
            .with_context(|| format!("{flag} {name}: the bag has no such topic; it has {}", topics_line(bag)))?;
        match Sensor::of_type(&t.msg_type).filter(|_| ok.contains(&t.msg_type.as_str())) {
            Some(k) => Ok((name.to_string(), k)),
            None => bail!("{flag} {name}: the topic is {}, not {}", t.msg_type, ok.join(" or ")),
        }
    };
    match (&a.cloud_topic, &a.image_topic) {
        (Some(_), Some(_)) => bail!("give --cloud-topic or --image-topic, not both (one sensor per import)"),
        (Some(c), None) => named("--cloud-topic", c, &[msgs::POINT_CLOUD2]),
        (None, Some(i)) => named("--image-topic", i, &[msgs::IMAGE, msgs::COMPRESSED_IMAGE]),
        (None, None) => {
            for kinds in [&[Sensor::Cloud][..], &[Sensor::Image, Sensor::Compressed]] {
                let found: Vec<_> = bag
                    .topics
                    .iter()
                    .filter_map(|t| {
                        Sensor::of_type(&t.msg_type).filter(|k| kinds.contains(k)).map(|k| (t.name.clone(), k))
                    })
                    .collect();
                match found.len() {
                    0 => continue,
                    1 => return Ok(found.into_iter().next().expect("one")),
                    _ => {
                        let names: Vec<_> = found.iter().map(|f| f.0.as_str()).collect();
                        let flag = if kinds[0] == Sensor::Cloud { "--cloud-topic" } else { "--image-topic" };
                        bail!("the bag has several sensor topics ({}); choose one with {flag}", names.join(", "));
                    }
                }
            }
            bail!("the bag has no PointCloud2, Image or CompressedImage topic; it has {}", topics_line(bag))
        }
    }
}

/// Pass 1: the pose stream and the TF tree.
fn read_poses(bag: &Bag, a: &ImportArgs) -> Result<Poses> {
    let is_pose = |t: &str| t == msgs::ODOMETRY || t == msgs::POSE_STAMPED;
    let odom = match (&a.odom_topic, &a.tf_frames) {
        (Some(_), Some(_)) => bail!("give --odom-topic or --tf-frames, not both"),
        (Some(o), None) => {
            let t = bag
                .topic(o)
                .with_context(|| format!("--odom-topic {o}: the bag has no such topic; it has {}", topics_line(bag)))?;
            if !is_pose(&t.msg_type) {
                bail!(
                    "--odom-topic {o}: the topic is {}, not {} or {}",
                    t.msg_type,
                    msgs::ODOMETRY,
                    msgs::POSE_STAMPED
                );
            }
            Some(o.clone())
        }
        (None, Some(_)) => None,
        (None, None) => {
            let found: Vec<&str> =
                bag.topics.iter().filter(|t| is_pose(&t.msg_type)).map(|t| t.name.as_str()).collect();
            match found.as_slice() {
                [one] => Some(one.to_string()),
                [] => None,
                many => bail!("the bag has several pose topics ({}); choose one with --odom-topic", many.join(", ")),
            }
        }
    };
    let (mut fixed, mut moving, mut stream) = (Vec::new(), Vec::new(), Vec::new());
    let tf_topics: Vec<&str> = ["/tf", "/tf_static"].into_iter().filter(|t| bag.topic(t).is_some()).collect();
    let mut wanted = tf_topics.clone();
    if let Some(o) = &odom {
        wanted.push(o);
    }
    let odom_type = odom.as_deref().and_then(|o| bag.topic(o)).map(|t| t.msg_type.clone());
    bag.visit(&wanted, |m| {
        let decoded = match m.topic {
            "/tf_static" => msgs::tf_message(m.data).map(|v| fixed.extend(v)),
            "/tf" => msgs::tf_message(m.data).map(|v| moving.extend(v)),
            _ if odom_type.as_deref() == Some(msgs::ODOMETRY) => msgs::odometry(m.data).map(|s| stream.push(s)),
            _ => msgs::pose_stamped(m.data).map(|s| stream.push(s)),
        };
        decoded.map_err(|e| anyhow::anyhow!("{}: {e}", origin(&m)))?;
        Ok(true)
    })?;
    let tf = TfTree::new(&fixed, &moving);
    if let Some(o) = odom {
        let Some(first) = stream.first() else { bail!("--odom-topic {o}: the topic has no messages") };
        let (parent, child) = (first.parent.clone(), first.child.clone());
        let samples =
            stream.iter().filter(|s| s.parent == parent && s.child == child).map(|s| (s.stamp_ns, s.pose)).collect();
        return Ok(Poses { parent, child, track: Track::new(samples), tf });
    }
    let pairs = || {
        let mut p: Vec<String> = moving.iter().map(|s: &Stamped| format!("{}:{}", s.parent, s.child)).collect();
        p.sort();
        p.dedup();
        p.join(", ")
    };
    let Some(frames) = &a.tf_frames else {
        if moving.is_empty() {
            bail!("the bag has no odometry (nav_msgs/msg/Odometry, geometry_msgs/msg/PoseStamped) and no /tf to pose its keyframes");
        }
        bail!(
            "the bag has no odometry topic: give --tf-frames PARENT:CHILD for the robot's pose in /tf (its pairs: {})",
            pairs()
        );
    };
    let Some((parent, child)) = frames.split_once(':') else {
        bail!("--tf-frames {frames}: give PARENT:CHILD, e.g. odom:base_link")
    };
    let track = tf
        .track(parent, child)
        .map_err(|e| anyhow::anyhow!("--tf-frames {frames}: {e} (the bag's /tf pairs: {})", pairs()))?;
    if track.is_empty() {
        bail!("--tf-frames {frames}: no transform of {parent} to {child} in /tf (its pairs: {})", pairs());
    }
    Ok(Poses { parent: parent.into(), child: child.into(), track, tf })
}

/// What the second pass reads, and how it makes keyframes of it.
struct Pass2 {
    bag: Bag,
    args: ImportArgs,
    poses: Poses,
    topic: String,
    sensor: Sensor,
    query: pb::QueryRequest,
}

/// Pass 2 on a blocking thread: keyframes (or the error that stopped it) into `out`,
/// each message read counted on `bar`; returns the messages outside the poses' span.
fn produce(p: &Pass2, out: &mpsc::Sender<Result<Keyframe>>, bar: &ProgressBar) -> Result<u64> {
    let Pass2 { bag, args: a, poses, topic, sensor, query } = p;
    let sensor = *sensor;
    let mut selector = Selector::new(a.keyframes.keyframe_m, a.keyframes.keyframe_deg);
    let mut outside = 0;
    bag.visit(&[topic.as_str()], |m| {
        bar.inc(1);
        let at = origin(&m);
        let fail = |e: String| anyhow::anyhow!("{at}: {e}");
        let header = msgs::header_of(m.data).map_err(|e| fail(e.0))?;
        let Some(pose) = poses.sensor_at(header.stamp_ns, &header.frame_id, a.keyframes.no_extrinsic).map_err(fail)?
        else {
            outside += 1;
            return Ok(true);
        };
        if !selector.wants(&pose) {
            return Ok(true);
        }
        let payload = keyframe::payload(sensor, m.data).map_err(fail)?;
        selector.took(pose);
        let place = keyframe::place(&a.robot, &a.session, header.stamp_ns, &pose, &poses.parent, payload);
        let req = pb::LocalizeRequest {
            keyframe: Some(place),
            query: Some(query.clone()),
            add: true,
            idempotency_key: keyframe::key(&a.robot, &a.session, m.topic, header.stamp_ns, m.data),
            ..Default::default()
        };
        // A closed channel: the session stopped (an error or Ctrl-C); stop reading.
        Ok(out.blocking_send(Ok(Keyframe { req, at })).is_ok())
    })?;
    Ok(outside)
}

pub async fn run(client: &Client, a: ImportArgs) -> Result<()> {
    let started = Instant::now();
    let bag = Bag::open(&a.bag)?;
    let (topic, sensor) = sensor_topic(&bag, &a)?;
    let info = client.get_map(&a.map).await.map_err(|e| match e.code() {
        Some(tonic::Code::NotFound) => anyhow::anyhow!(
            "map {:?} does not exist; create it first, e.g. placedb-cli map create {} --scan-context scan --closures",
            a.map,
            a.map
        ),
        _ => anyhow::Error::from(e),
    })?;
    let schema = info.schema.unwrap_or_default();
    let query = keyframe::session_query(&a.map, &schema, sensor, &topic, &a.keyframes).map_err(anyhow::Error::msg)?;
    let poses = read_poses(&bag, &a)?;
    let total = bag.topic(&topic).map_or(0, |t| t.count);
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {pos}/{len} messages, {msg} ({per_sec}, eta {eta})",
        )
        .expect("a valid template"),
    );
    bar.set_message("0 keyframes");

    let window = a.window.max(1);
    let (kf_tx, mut kf_rx) = mpsc::channel::<Result<Keyframe>>(window);
    let producer = {
        let bar = bar.clone();
        let topic = topic.clone();
        tokio::task::spawn_blocking(move || {
            let pass = Pass2 { bag, args: a, poses, topic, sensor, query };
            let r = produce(&pass, &kf_tx, &bar);
            if let Err(e) = &r {
                // The session reports it after every keyframe before it is answered.
                let _ = kf_tx.blocking_send(Err(anyhow::anyhow!("{e:#}")));
            }
            (r.unwrap_or(0), pass.args)
        })
    };

    let (tx, rx) = mpsc::channel::<pb::LocalizeRequest>(64);
    let mut answers = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await?;
    let mut in_flight: VecDeque<Keyframe> = VecDeque::new();
    let mut tally = Tally::default();
    let mut failure: Option<anyhow::Error> = None;
    let mut producing = true;
    let mut interrupted = false;
    let mut backoff = Duration::from_millis(50);
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        if !producing && in_flight.is_empty() {
            break;
        }
        tokio::select! {
            next = kf_rx.recv(), if producing && in_flight.len() < window && failure.is_none() => match next {
                Some(Ok(kf)) => {
                    tally.keyframes += 1;
                    tx.send(kf.req.clone()).await.context("the Localize stream closed")?;
                    in_flight.push_back(kf);
                    bar.set_message(format!("{} keyframes", tally.keyframes));
                }
                Some(Err(e)) => { failure = Some(e); producing = false; }
                None => producing = false,
            },
            answer = answers.message(), if !in_flight.is_empty() => {
                let r = match answer {
                    Ok(Some(r)) => r,
                    Ok(None) => bail!("the server ended the Localize stream with {} keyframes unanswered", in_flight.len()),
                    Err(s) => {
                        let at = in_flight.front().map(|k| k.at.to_string()).unwrap_or_default();
                        bail!("{at}: the server refused the keyframe: {:?}: {}", s.code(), s.message());
                    }
                };
                if r.place_id == 0 && r.refused.is_none() {
                    // A budget's verified result for an earlier keyframe, or a request
                    // for features this import never defers: its closures count.
                    tally.closures += r.closures.len() as u64;
                    continue;
                }
                let kf = in_flight.pop_front().expect("an answer is for the oldest keyframe in flight");
                if r.refused.is_some() {
                    // The server was saturated: send this keyframe again, a little later.
                    tally.refused_retried += 1;
                    tokio::time::sleep(backoff).await;
                    backoff = (backoff * 2).min(Duration::from_secs(2));
                    tx.send(kf.req.clone()).await.context("the Localize stream closed")?;
                    in_flight.push_back(kf);
                    continue;
                }
                backoff = Duration::from_millis(50);
                if r.replayed { tally.replayed += 1 } else { tally.stored += 1 }
                tally.closures += r.closures.len() as u64;
                let hits: Vec<_> = r.hits.iter().map(|h| serde_json::json!({"place_id": h.place_id, "score": h.score, "is_match": h.is_match})).collect();
                let closures: Vec<_> = r.closures.iter().map(|c| serde_json::json!({"id": c.id, "from_place": c.from_place, "to_place": c.to_place, "state": c.state})).collect();
                let line = serde_json::json!({
                    "topic": kf.at.topic, "index": kf.at.index,
                    "stamp_ns": kf.req.keyframe.as_ref().map_or(0, |p| p.stamp_ns),
                    "place_id": r.place_id, "replayed": r.replayed, "hits": hits, "closures": closures,
                });
                bar.suspend(|| println!("{line}"));
            },
            _ = &mut ctrl_c, if !interrupted => {
                // Stop reading; the keyframes in flight are still answered and counted.
                interrupted = true;
                producing = false;
                kf_rx.close();
            }
        }
    }
    drop(tx);
    bar.finish_and_clear();
    kf_rx.close();
    let (outside, a) = producer.await.context("the bag reader stopped")?;
    tally.outside_poses = outside;
    tally.messages = bar.position();
    tally.seconds = started.elapsed().as_secs_f64();
    tally.keyframes_per_s = (tally.stored + tally.replayed) as f64 / tally.seconds.max(1e-9);
    println!("{}", serde_json::json!({ "summary": &tally }));
    eprintln!(
        "{}: {} messages, {} keyframes ({} stored, {} already stored), {} outside the poses' span, {} closures; {:.1} keyframes/s",
        a.bag.display(),
        tally.messages,
        tally.keyframes,
        tally.stored,
        tally.replayed,
        tally.outside_poses,
        tally.closures,
        tally.keyframes_per_s
    );
    if let Some(e) = failure {
        return Err(
            e.context(format!("stopped; the {} keyframes before were stored and stay", tally.stored + tally.replayed))
        );
    }
    if interrupted {
        bail!("interrupted; run the same command again to go on (nothing is stored twice)");
    }
    Ok(())
}
