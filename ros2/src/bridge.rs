//! The bridge's one loop: DDS messages in (sensor, odometry, /tf_static) through a
//! channel, Localize answers and closure changes from the server, and a timer; out go
//! keyframes on the Localize stream, `LoopClosure` messages and the alignment's TF.
//!
//! A sensor message waits (up to `--pose-wait-ms`) until odometry passes its stamp, so
//! its pose is interpolated, never extrapolated. At most `--window` keyframes are in
//! flight; a robot's sensor does not wait for the server, so one more is skipped and
//! counted. Each keyframe carries the idempotency key `placedb-cli bag import` would
//! give the same message, so a bag of the same run imported later adds nothing twice.

use crate::dds::{self, Node, Raw, RawAdapter};
use crate::Args;
use anyhow::{bail, Context, Result};
use futures::StreamExt;
use placedb_client::{pb, Client};
use placedb_ros::keyframe::{self, Poses, Selector, Sensor};
use placedb_ros::msgs::{self, Stamped};
use placedb_ros::placedb_msgs::{covariance_ros_order, derived_covariance, Endpoint, LoopClosure, LOOP_CLOSURE};
use placedb_ros::poses::Iso;
use rustdds::no_key::{DataReader, DataWriter};
use std::collections::{HashMap, VecDeque};
use std::time::{Duration, Instant, SystemTime};
use tokio::sync::mpsc;

enum Incoming {
    Sensor(Vec<u8>),
    Odom(Vec<u8>),
    TfStatic(Vec<u8>),
}

/// Odometry kept, in seconds of stamps: enough to pose a late sensor message.
const KEEP_POSES_S: i64 = 120;

fn now_ns() -> i64 {
    SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// Forwards a DDS reader's messages into the loop's channel.
fn forward(reader: DataReader<Raw, RawAdapter>, tx: mpsc::Sender<Incoming>, wrap: fn(Vec<u8>) -> Incoming) {
    tokio::spawn(async move {
        let mut stream = reader.async_sample_stream();
        while let Some(s) = stream.next().await {
            match s {
                Ok(sample) => {
                    if tx.send(wrap(sample.into_value().0)).await.is_err() {
                        return;
                    }
                }
                Err(e) => eprintln!("placedb-ros2: a DDS read failed: {e:?}"),
            }
        }
    });
}

#[derive(Default, Debug)]
struct Counts {
    sensor: u64,
    keyframes: u64,
    stored: u64,
    replayed: u64,
    outside_poses: u64,
    busy: u64,
    refused: u64,
    undecodable: u64,
    closures_published: u64,
}

struct Bridge {
    args: Args,
    client: Client,
    sensor: Sensor,
    sensor_topic: String,
    poses: Poses,
    selector: Selector,
    /// Sensor messages waiting for odometry past their stamp, with when they came.
    waiting: VecDeque<(Instant, Vec<u8>)>,
    /// Stamps of the keyframes in flight, oldest first (answers come in order).
    in_flight: VecDeque<i64>,
    own: HashMap<u64, Endpoint>,
    others: HashMap<u64, Endpoint>,
    aligned: Option<Iso>,
    odom_frame: Option<String>,
    query: pb::QueryRequest,
    /// The map's closure sigmas, for closures that come without a covariance.
    sigmas: (f64, f64),
    closures: DataWriter<Raw, RawAdapter>,
    tf: DataWriter<Raw, RawAdapter>,
    counts: Counts,
    warned_extrinsic: bool,
}

impl Bridge {
    fn on_odom(&mut self, data: &[u8]) {
        match msgs::odometry(data) {
            Ok(s) => {
                if self.poses.parent.is_empty() {
                    self.poses.parent = s.parent.clone();
                    self.poses.child = s.child.clone();
                }
                if self.odom_frame.is_none() {
                    self.odom_frame = Some(s.parent.clone());
                }
                self.poses.track.push(s.stamp_ns, s.pose);
                self.poses.track.trim_before(s.stamp_ns - KEEP_POSES_S * 1_000_000_000);
            }
            Err(e) => {
                self.counts.undecodable += 1;
                eprintln!("placedb-ros2: {}: an odometry message is undecodable: {e}", self.args.odom_topic);
            }
        }
    }

    fn on_tf_static(&mut self, data: &[u8]) {
        match msgs::tf_message(data) {
            Ok(v) => v.iter().for_each(|s| self.poses.tf.insert_fixed(s)),
            Err(e) => eprintln!("placedb-ros2: {}: undecodable: {e}", self.args.tf_static_topic),
        }
    }

    /// The keyframes the waiting sensor messages make now that odometry moved on.
    fn keyframes(&mut self) -> Vec<pb::LocalizeRequest> {
        let mut out = Vec::new();
        let wait = Duration::from_millis(self.args.pose_wait_ms);
        while let Some((came, data)) = self.waiting.front() {
            let header = match msgs::header_of(data) {
                Ok(h) => h,
                Err(e) => {
                    eprintln!("placedb-ros2: {}: undecodable: {e}", self.sensor_topic);
                    self.counts.undecodable += 1;
                    self.waiting.pop_front();
                    continue;
                }
            };
            let covered = self.poses.track.span().is_some_and(|(_, last)| last >= header.stamp_ns);
            if !covered && came.elapsed() < wait {
                break;
            }
            let (_, data) = self.waiting.pop_front().expect("a front");
            let pose = match self.poses.sensor_at(header.stamp_ns, &header.frame_id, self.args.keyframes.no_extrinsic) {
                Ok(Some(p)) => p,
                Ok(None) => {
                    self.counts.outside_poses += 1;
                    continue;
                }
                Err(e) => {
                    if !self.warned_extrinsic {
                        eprintln!("placedb-ros2: {}: {e}", self.sensor_topic);
                        self.warned_extrinsic = true;
                    }
                    self.counts.outside_poses += 1;
                    continue;
                }
            };
            if !self.selector.wants(&pose) {
                continue;
            }
            if self.in_flight.len() >= self.args.window.max(1) {
                self.counts.busy += 1;
                continue;
            }
            let payload = match keyframe::payload(self.sensor, &data) {
                Ok(p) => p,
                Err(e) => {
                    eprintln!("placedb-ros2: {}: a message at {} ns: {e}", self.sensor_topic, header.stamp_ns);
                    self.counts.undecodable += 1;
                    continue;
                }
            };
            self.selector.took(pose);
            let a = &self.args;
            let place = keyframe::place(&a.robot, &a.session, header.stamp_ns, &pose, &self.poses.parent, payload);
            self.in_flight.push_back(header.stamp_ns);
            self.counts.keyframes += 1;
            out.push(pb::LocalizeRequest {
                keyframe: Some(place),
                query: Some(self.query.clone()),
                add: true,
                idempotency_key: keyframe::key(&a.robot, &a.session, &self.sensor_topic, header.stamp_ns, &data),
                ..Default::default()
            });
        }
        out
    }

    async fn endpoint(&mut self, place: u64) -> Endpoint {
        if let Some(e) = self.own.get(&place).or_else(|| self.others.get(&place)) {
            return e.clone();
        }
        let e = match self.client.get_place(&self.args.map, place).await {
            Ok(p) => Endpoint { robot: p.robot_id, session: p.session_id, place, stamp_ns: p.stamp_ns },
            Err(e) => {
                // Published with the place id alone (a deleted place); asked again next time.
                eprintln!("placedb-ros2: place {place} of a closure: {e}");
                return Endpoint { place, ..Default::default() };
            }
        };
        self.others.insert(place, e.clone());
        e
    }

    /// Publishes a closure of this robot's (by either endpoint); whether it was one.
    async fn publish_closure(&mut self, c: &pb::Closure) -> bool {
        if !self.own.contains_key(&c.from_place) && !self.own.contains_key(&c.to_place) {
            return false;
        }
        let (from, to) = (self.endpoint(c.from_place).await, self.endpoint(c.to_place).await);
        let Some(measurement) = Iso::from_matrix(&c.transform) else {
            eprintln!(
                "placedb-ros2: closure {} has {} transform values, not 16: not published",
                c.id,
                c.transform.len()
            );
            return false;
        };
        let msg = LoopClosure {
            stamp_ns: now_ns(),
            map: self.args.map.clone(),
            id: c.id,
            state: c.state.clamp(0, 255) as u8,
            reason: c.reason.clone(),
            from,
            to,
            measurement,
            covariance: if c.covariance.len() == 36 {
                covariance_ros_order(&c.covariance)
            } else {
                derived_covariance(self.sigmas.0, self.sigmas.1, c.inliers)
            },
            inliers: c.inliers,
            source: c.source.clone(),
        };
        match self.closures.async_write(Raw(msg.to_cdr()), None).await {
            Ok(()) => self.counts.closures_published += 1,
            Err(e) => eprintln!("placedb-ros2: {}: cannot publish closure {}: {e:?}", self.args.closures_topic, c.id),
        }
        true
    }

    async fn refresh_alignment(&mut self) {
        let req = pb::GetAlignmentRequest {
            map: self.args.map.clone(),
            robot_id: self.args.robot.clone(),
            session_id: self.args.session.clone(),
            near_place: 0,
        };
        let Ok(a) = self.client.raw().get_alignment(self.client.request(req)).await.map(|r| r.into_inner()) else {
            return;
        };
        if a.state == pb::AlignmentState::AlignmentAligned as i32 {
            self.aligned = Iso::from_matrix(&a.transform);
            self.publish_tf().await;
        }
    }

    async fn publish_tf(&mut self) {
        let (Some(pose), Some(odom)) = (self.aligned, self.odom_frame.clone()) else { return };
        let s = Stamped { stamp_ns: now_ns(), parent: self.args.map_frame.clone(), child: odom, pose };
        if let Err(e) = self.tf.async_write(Raw(msgs::tf_message_cdr(&[s])), None).await {
            eprintln!("placedb-ros2: {}: cannot publish the alignment: {e:?}", self.args.tf_topic);
        }
    }

    /// One Localize answer: this robot's new place, and the closures it made.
    async fn on_answer(&mut self, r: pb::LocalizeResponse) {
        if r.place_id == 0 && r.refused.is_none() {
            // A budget's verified result for an earlier keyframe.
            let mut any = false;
            for c in &r.closures {
                any |= self.publish_closure(c).await;
            }
            if any {
                self.refresh_alignment().await;
            }
            return;
        }
        let stamp = self.in_flight.pop_front().unwrap_or_default();
        if let Some(refused) = &r.refused {
            self.counts.refused += 1;
            eprintln!("placedb-ros2: a keyframe was refused: {}", refused.message);
            return;
        }
        if r.replayed {
            self.counts.replayed += 1;
        } else {
            self.counts.stored += 1;
        }
        let a = &self.args;
        let own = Endpoint { robot: a.robot.clone(), session: a.session.clone(), place: r.place_id, stamp_ns: stamp };
        self.own.insert(r.place_id, own);
        let mut any = false;
        for c in &r.closures {
            any |= self.publish_closure(c).await;
        }
        if any {
            self.refresh_alignment().await;
        }
    }
}

/// Runs the bridge until Ctrl-C or a lost connection to the server.
pub async fn run(args: Args) -> Result<()> {
    let mut client =
        Client::connect(&args.server).await.with_context(|| format!("cannot reach placedb at {}", args.server))?;
    if let Some(t) = &args.token {
        client = client.with_token(t)?;
    }
    let info = client.get_map(&args.map).await.with_context(|| format!("map {:?}", args.map))?;
    let schema = info.schema.clone().unwrap_or_default();
    let (sensor, sensor_topic) = match (&args.cloud_topic, &args.image_topic) {
        (Some(t), _) => (Sensor::Cloud, t.clone()),
        (None, Some(t)) => (if args.compressed { Sensor::Compressed } else { Sensor::Image }, t.clone()),
        (None, None) => bail!("give --cloud-topic or --image-topic"),
    };
    let sigmas =
        schema.closures.as_ref().map_or((0.0, 0.0), |c| (c.closure_rotation_sigma_rad, c.closure_translation_sigma_m));
    let query = keyframe::session_query(&args.map, &schema, sensor, &sensor_topic, &args.keyframes)
        .map_err(anyhow::Error::msg)?;

    let node = Node::new(args.domain_id)?;
    let (tx, mut rx) = mpsc::channel::<Incoming>(64);
    forward(node.reader(&sensor_topic, sensor.msg_type(), dds::sensor_qos())?, tx.clone(), Incoming::Sensor);
    forward(node.reader(&args.odom_topic, msgs::ODOMETRY, dds::sensor_qos())?, tx.clone(), Incoming::Odom);
    forward(node.reader(&args.tf_static_topic, msgs::TF_MESSAGE, dds::latched_qos(100))?, tx, Incoming::TfStatic);
    let closures = node.writer(&args.closures_topic, LOOP_CLOSURE, dds::latched_qos(1000))?;
    let tf = node.writer(&args.tf_topic, msgs::TF_MESSAGE, dds::tf_qos())?;

    let (ltx, lrx) = mpsc::channel::<pb::LocalizeRequest>(args.window.max(1) * 2);
    let mut answers = client.localize(tokio_stream::wrappers::ReceiverStream::new(lrx)).await?;
    let watch_req = pb::WatchClosuresRequest { map: args.map.clone(), after_seq: info.last_seq };
    let mut watch = client.raw().watch_closures(client.request(watch_req)).await?.into_inner();
    let mut tick = tokio::time::interval(Duration::from_secs_f64(args.tf_period_s.max(0.05)));
    let odom_frame = args.odom_frame.clone();
    let mut b = Bridge {
        selector: Selector::new(args.keyframes.keyframe_m, args.keyframes.keyframe_deg),
        args,
        client,
        sensor,
        sensor_topic,
        poses: Poses::default(),
        waiting: VecDeque::new(),
        in_flight: VecDeque::new(),
        own: HashMap::new(),
        others: HashMap::new(),
        aligned: None,
        odom_frame,
        query,
        sigmas,
        closures,
        tf,
        counts: Counts::default(),
        warned_extrinsic: false,
    };
    // The line a supervisor (or a test) waits for: subscribed and publishing.
    println!("placedb-ros2 ready: map {} robot {} on ROS domain {}", b.args.map, b.args.robot, b.args.domain_id);
    let ctrl_c = tokio::signal::ctrl_c();
    tokio::pin!(ctrl_c);
    loop {
        tokio::select! {
            m = rx.recv() => {
                match m {
                    Some(Incoming::Sensor(d)) => {
                        b.counts.sensor += 1;
                        b.waiting.push_back((Instant::now(), d));
                        // Bounded: a sensor far ahead of its odometry loses its oldest messages.
                        while b.waiting.len() > 50 {
                            b.waiting.pop_front();
                            b.counts.outside_poses += 1;
                        }
                    }
                    Some(Incoming::Odom(d)) => b.on_odom(&d),
                    Some(Incoming::TfStatic(d)) => b.on_tf_static(&d),
                    None => bail!("the DDS readers stopped"),
                }
                for req in b.keyframes() {
                    ltx.send(req).await.context("the Localize stream closed")?;
                }
            }
            r = answers.message() => match r {
                Ok(Some(r)) => b.on_answer(r).await,
                Ok(None) => bail!("the server ended the Localize stream"),
                Err(s) => bail!("the server ended the Localize stream: {:?}: {}", s.code(), s.message()),
            },
            ev = watch.message() => match ev {
                Ok(Some(ev)) => {
                    if let Some(c) = ev.closure {
                        if b.publish_closure(&c).await {
                            b.refresh_alignment().await;
                        }
                    }
                }
                Ok(None) => bail!("the server ended the closure watch"),
                Err(s) => bail!("the closure watch failed: {:?}: {}", s.code(), s.message()),
            },
            _ = tick.tick() => {
                b.publish_tf().await;
                // Messages whose odometry never came.
                for req in b.keyframes() {
                    ltx.send(req).await.context("the Localize stream closed")?;
                }
            }
            _ = &mut ctrl_c => break,
        }
    }
    eprintln!("placedb-ros2: stopped: {:?}", b.counts);
    Ok(())
}
