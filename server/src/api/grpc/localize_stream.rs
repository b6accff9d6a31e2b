//! One `Localize` stream: keyframes and uploads in, one answer each in order, and, on a
//! map with a bandwidth budget, the budget's pushes (`wanted`, verified results) in
//! between (docs/budget.md). Counts every message's bytes per robot.

use super::super::watch::shutting_down;
use super::super::{Shared, StreamAuth};
use super::localize;
use crate::engine::budget::Push;
use crate::engine::RobotCounters;
use placedb_proto::v1 as pb;
use prost::Message;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;
use tonic::{Status, Streaming};

/// Longest a `Localize` answer waits for a client that is not reading.
const LOCALIZE_SEND_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(60);

type Tx = mpsc::Sender<Result<pb::LocalizeResponse, Status>>;

/// The map and robot the stream speaks for (set by its first message that succeeds),
/// their byte counters, and the budget mailbox once the map has one.
#[derive(Default)]
struct Ctx {
    map: String,
    robot: String,
    counters: Option<Arc<RobotCounters>>,
    mailbox: Option<(u64, mpsc::UnboundedReceiver<Push>)>,
    period: Option<Duration>,
}

/// What a message's blocking call hands back besides its answer: the stream's new
/// counters and mailbox when the message moved it to another map or robot.
struct Moved {
    counters: Arc<RobotCounters>,
    mailbox: Option<(u64, mpsc::UnboundedReceiver<Push>)>,
    period: Option<Duration>,
}

/// Bytes of a message by part: global descriptors, local features, the rest.
fn parts(m: &pb::LocalizeRequest) -> [u64; 3] {
    let mut global = 0;
    let mut local = 0;
    let features = |f: &Option<pb::LocalFeatures>| f.as_ref().map_or(0, |f| f.encoded_len() as u64);
    if let Some(k) = &m.keyframe {
        global +=
            k.global_descriptors.iter().map(|(name, v)| (name.len() + 4 * v.values.len() + 8) as u64).sum::<u64>();
        local += features(&k.vision) + features(&k.lidar);
    }
    if let Some(q) = &m.query {
        global += 4 * q.global_descriptor.len() as u64;
        local += features(&q.vision) + features(&q.lidar);
    }
    local += m.locals.iter().map(|l| l.encoded_len() as u64).sum::<u64>();
    let all = m.encoded_len() as u64;
    let local = local.min(all);
    let global = global.min(all - local);
    [global, local, all - global - local]
}

fn push_out(p: Push) -> pb::LocalizeResponse {
    match p {
        Push::Wanted(list) => pb::LocalizeResponse {
            wanted: list
                .into_iter()
                .map(|(place_id, m)| pb::LocalsWanted { place_id, modality: super::super::convert::modality_out(m) })
                .collect(),
            ..Default::default()
        },
        Push::Verified { for_place, hits, closures } => pb::LocalizeResponse {
            for_place,
            hits: hits.into_iter().map(super::super::convert::hit_out).collect(),
            closures: closures.into_iter().map(super::super::convert_closures::closure_out).collect(),
            ..Default::default()
        },
    }
}

async fn send(ctx: &Ctx, tx: &Tx, r: Result<pb::LocalizeResponse, Status>) -> bool {
    if let (Ok(resp), Some(c)) = (&r, &ctx.counters) {
        c.sent(resp.encoded_len() as u64);
    }
    // A client that stops reading loses the stream (and its slot) after the timeout.
    matches!(tokio::time::timeout(LOCALIZE_SEND_TIMEOUT, tx.send(r)).await, Ok(Ok(())))
}

async fn next_push(ctx: &mut Ctx) -> Option<Push> {
    match &mut ctx.mailbox {
        Some((_, rx)) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// Runs the map's period if one is due, off this stream: verifying the chosen pairs
/// must not hold up this robot's answers (at most one runs per period: `budget_tick`).
fn tick(shared: &Shared, map: &str) {
    let (engine, map) = (shared.engine.clone(), map.to_string());
    // Errors (a map deleted meanwhile) end nothing: the next message reports them.
    drop(tokio::task::spawn_blocking(move || engine.budget_tick(&map)));
}

/// Runs the stream until the client ends it, it fails, the token is revoked or the
/// server shuts down.
pub(super) async fn run(
    shared: Shared,
    auth: StreamAuth,
    mut input: Streaming<pb::LocalizeRequest>,
    tx: Tx,
    revocations: tokio::sync::watch::Receiver<u64>,
) {
    let mut ctx = Ctx::default();
    // A revocation on any node ends the stream at once, even between keyframes.
    let revoked = super::super::watch::revoked(&shared, &auth, revocations);
    tokio::pin!(revoked);
    let mut ticker = tokio::time::interval(Duration::from_secs(3600));
    loop {
        let mut msg = tokio::select! {
            biased;
            _ = shared.shutting_down() => {
                let _ = tx.send(Err(shutting_down())).await;
                break;
            }
            status = &mut revoked => {
                let _ = tokio::time::timeout(LOCALIZE_SEND_TIMEOUT, tx.send(Err(status))).await;
                break;
            }
            // The client dropped its end of the answers: the slot goes back now.
            _ = tx.closed() => break,
            push = next_push(&mut ctx) => match push {
                Some(p) => {
                    if !send(&ctx, &tx, Ok(push_out(p))).await {
                        break;
                    }
                    continue;
                }
                None => { ctx.mailbox = None; continue; }
            },
            _ = ticker.tick(), if ctx.period.is_some() => { tick(&shared, &ctx.map); continue; }
            msg = input.message() => match msg {
                Ok(Some(m)) => m,
                Ok(None) => break,
                Err(status) => {
                    let _ = tx.send(Err(status)).await;
                    break;
                }
            },
        };
        // Counted as the client sent it, before the map is filled in below.
        let bytes = parts(&msg);
        // The stream's map and robot: from the keyframe, else as before.
        let query = msg.query.get_or_insert_with(Default::default);
        if query.map.is_empty() {
            query.map = ctx.map.clone();
        }
        let map = query.map.clone();
        let robot = match (auth.who.owner(), &msg.keyframe) {
            (Some(owner), _) => owner.to_string(),
            (None, Some(k)) if !k.robot_id.is_empty() => k.robot_id.clone(),
            _ => ctx.robot.clone(),
        };
        let moving = !robot.is_empty() && (map.as_str(), robot.as_str()) != (ctx.map.as_str(), ctx.robot.as_str());
        // A permit per message, like any request: an overloaded server skips this
        // keyframe, in-band, and keeps the stream for the next one.
        let Some(permit) = shared.gate.admit().await else {
            let refused =
                pb::KeyframeRefused { code: tonic::Code::ResourceExhausted as i32, message: shared.gate.message() };
            let skipped = pb::LocalizeResponse { refused: Some(refused), ..Default::default() };
            if !send(&ctx, &tx, Ok(skipped)).await {
                break;
            }
            continue;
        };
        let auth2 = auth.clone();
        let old = ctx.mailbox.as_ref().map(|(n, _)| (ctx.map.clone(), ctx.robot.clone(), *n));
        let answer = shared
            .call("grpc", "Localize", move |e| {
                // Every message: a token revoked since the stream opened stops it.
                auth2.recheck(e)?;
                let answer = localize::localize_one(e, &auth2.who, msg)?;
                // Only a message that went through (so its map and robot were checked)
                // moves the stream, its counters and its mailbox.
                let moved = if moving {
                    if let Some((m, r, n)) = &old {
                        e.budget_detach(m, r, *n);
                    }
                    let mailbox = e.budget_attach(&map, &robot)?;
                    let period = e.budget_of(&map)?.map(|b| b.period());
                    Some(Moved { counters: e.robot_counters(&map, &robot)?, mailbox, period })
                } else {
                    None
                };
                Ok((answer, moved, map, robot))
            })
            .await
            .map_err(Status::from);
        drop(permit);
        let answer = match answer {
            Ok((answer, moved, map, robot)) => {
                if let Some(m) = moved {
                    ctx = Ctx { map, robot, counters: Some(m.counters), mailbox: m.mailbox, period: m.period };
                    ticker = tokio::time::interval(ctx.period.unwrap_or(Duration::from_secs(3600)));
                    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
                }
                if let Some(c) = &ctx.counters {
                    c.received(bytes);
                }
                Ok(answer)
            }
            Err(status) => Err(status),
        };
        let failed = answer.is_err();
        if !send(&ctx, &tx, answer).await || failed {
            break;
        }
    }
    if let Some((n, _)) = ctx.mailbox.take() {
        let engine = shared.engine.clone();
        drop(tokio::task::spawn_blocking(move || engine.budget_detach(&ctx.map, &ctx.robot, n)));
    }
}
