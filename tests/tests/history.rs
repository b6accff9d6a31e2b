//! A recorded-history test in the manner of Jepsen (issue #23): three placedb nodes on
//! one PostgreSQL, concurrent clients (adds under idempotency keys, with explicit and
//! assigned ids; deletes; `min_seq` queries on another node; a Watch on every node;
//! robots registered and revoked; the map deleted and created again between phases)
//! while faults are injected round by round: kill -9 of a node (restarted), SIGSTOP for
//! longer than the clients' deadlines, a PostgreSQL restart, a dropped LISTEN
//! connection. Every call is recorded as ok / fail / unknown and `history::check`
//! compares the record with each incarnation's log and every node's Watch streams.
//!
//! `PLACEDB_HISTORY_ROUNDS` fault rounds (default 20), `PLACEDB_HISTORY_SEED` (default 23).
//! A PostgreSQL restart is `pg_ctlcluster 15 main restart` where that works (root on
//! Debian's packaging), otherwise every connection of the test database is terminated
//! (`PLACEDB_HISTORY_PG_RESTART=sim` forces that). On an anomaly the whole history is
//! written to `target/history-<seed>.txt`. Runs when `PLACEDB_TEST_POSTGRES` is set.

use placedb_client::{pb, Client};
use placedb_tests::history::{self, tag_of, Entry, Incarnation, LogEvent, Op, Outcome, PHASE_TAGS};
use placedb_tests::pg::{sql, Db};
use placedb_tests::{schema, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

const ADMIN: &str = "admin-token-for-tests-0123456789";
const NODES: usize = 3;
const WORKERS: usize = 4;
const DIM: usize = 4;
/// Every client call's deadline (sent as grpc-timeout too).
const CALL: Duration = Duration::from_millis(1500);
/// How long a node stays stopped: past every client deadline.
const STOPPED: Duration = Duration::from_millis(2200);
/// The bound on a revocation reaching every node.
const REVOKED_WITHIN: Duration = Duration::from_secs(1);

#[derive(Clone, Copy, Debug)]
enum Fault {
    Kill,
    Stop,
    PgRestart,
    DropListen,
}

/// An acknowledged add: (tag, id, last seq, global descriptor).
type Acked = (u64, u64, u64, Vec<f32>);
/// What one Watch stream has delivered so far.
type Recorded = Arc<Mutex<Vec<LogEvent>>>;

/// The shared state of one run: node clients (None while a node is down), the record.
struct Run {
    db: Db,
    clients: Mutex<Vec<Option<Client>>>,
    history: Mutex<Vec<Entry>>,
    clock: AtomicU64,
    phase: AtomicU64,
    /// Acknowledged adds not yet chosen for a delete: (tag, id, last_seq, vector).
    acked: Mutex<Vec<Acked>>,
    next_tag: AtomicU64,
    /// Watches of this phase: (node, events so far).
    watches: Mutex<Vec<(usize, Recorded)>>,
    uid: AtomicU64,
    /// Bumped when a node's process is replaced (its old streams stop resuming).
    generations: Mutex<Vec<u64>>,
}

impl Run {
    fn client(&self, node: usize) -> Option<Client> {
        self.clients.lock().unwrap()[node].clone()
    }
    fn tick(&self) -> u64 {
        self.clock.fetch_add(1, Ordering::SeqCst)
    }
    fn record(&self, node: usize, outcome: Outcome, op: Op, invoked: u64) {
        let phase = self.phase.load(Ordering::SeqCst) as usize;
        let returned = self.tick();
        self.history.lock().unwrap().push(Entry { phase, node, outcome, op, invoked, returned });
    }
}

fn outcome_of(e: &tonic::Status) -> Outcome {
    use tonic::Code::*;
    match e.code() {
        Unavailable | DeadlineExceeded | Unknown | Internal | Cancelled => Outcome::Unknown,
        _ => Outcome::Fail,
    }
}

/// One call with the run's deadline: Err(outcome) unless it answered.
async fn call<T>(
    f: impl std::future::Future<Output = Result<tonic::Response<T>, tonic::Status>>,
) -> Result<T, (Outcome, String)> {
    match tokio::time::timeout(CALL + Duration::from_millis(200), f).await {
        Err(_) => Err((Outcome::Unknown, "client timeout".into())),
        Ok(Err(s)) => Err((outcome_of(&s), format!("{}: {}", s.code(), s.message()))),
        Ok(Ok(r)) => Ok(r.into_inner()),
    }
}

fn timed<T>(c: &Client, msg: T) -> tonic::Request<T> {
    let mut r = c.request(msg);
    r.set_timeout(CALL);
    r
}

async fn worker(run: Arc<Run>, seed: u64, stop: Arc<AtomicBool>) {
    let mut rng = StdRng::seed_from_u64(seed);
    while !stop.load(Ordering::SeqCst) {
        let node = rng.random_range(0..NODES);
        let Some(c) = run.client(node) else {
            tokio::task::yield_now().await;
            continue;
        };
        let r: f64 = rng.random();
        if r < 0.5 {
            add(&run, &mut rng, node).await;
        } else if r < 0.65 {
            let picked = {
                let mut acked = run.acked.lock().unwrap();
                let n = acked.len();
                (n > 0).then(|| acked.swap_remove(rng.random_range(0..n)))
            };
            let Some((_, id, _, _)) = picked else { continue };
            let invoked = run.tick();
            let req = pb::DeletePlacesRequest { map: "h".into(), ids: vec![id] };
            let outcome = call(c.raw().delete_places(timed(&c, req))).await.err().map_or(Outcome::Ok, |e| e.0);
            run.record(node, outcome, Op::Delete { id }, invoked);
        } else {
            let picked = {
                let acked = run.acked.lock().unwrap();
                (!acked.is_empty()).then(|| acked[rng.random_range(0..acked.len())].clone())
            };
            let Some((tag, id, seq, v)) = picked else { continue };
            let invoked = run.tick();
            let q = pb::QueryRequest {
                map: "h".into(),
                global_descriptor: v,
                k: 1,
                min_seq: Some(seq),
                ..Default::default()
            };
            match call(c.raw().query(timed(&c, q))).await {
                Ok(resp) => {
                    let found = resp.hits.first().is_some_and(|h| h.place_id == id);
                    run.record(node, Outcome::Ok, Op::Read { min_seq: seq, tag, id, found }, invoked);
                }
                Err((outcome, _)) => {
                    run.record(node, outcome, Op::Read { min_seq: seq, tag, id, found: false }, invoked)
                }
            }
        }
    }
}

/// An add of 1–3 tagged places under a fresh key, retried under the same key on other
/// nodes while its outcome is unknown.
async fn add(run: &Run, rng: &mut StdRng, first_node: usize) {
    let phase = run.phase.load(Ordering::SeqCst);
    let n = rng.random_range(1..=3);
    let explicit = rng.random_bool(0.5);
    let mut places = Vec::new();
    let mut tags = Vec::new();
    for _ in 0..n {
        let k = run.next_tag.fetch_add(1, Ordering::SeqCst);
        let tag = phase * PHASE_TAGS + k;
        let v: Vec<f32> = (0..DIM).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut globals = std::collections::HashMap::new();
        globals.insert("g".to_string(), pb::Vector { values: v });
        // Explicit ids far apart, so that the ids the server assigns in between never
        // reach the next explicit one.
        let id = if explicit { (k + 1) * 1_000_000 } else { 0 };
        places.push(pb::Place {
            id,
            robot_id: history::robot_of(tag),
            stamp_ns: k as i64 + 1,
            global_descriptors: globals,
            ..Default::default()
        });
        tags.push(tag);
    }
    let key = format!("p{phase}-k{}", tags[0]);
    let ids_sent: Vec<u64> = places.iter().map(|p| p.id).collect();
    let mut node = first_node;
    for _attempt in 0..4 {
        let Some(c) = run.client(node) else {
            node = (node + 1) % NODES;
            continue;
        };
        let invoked = run.tick();
        let req = pb::AddPlacesRequest { map: "h".into(), places: places.clone(), idempotency_key: key.clone() };
        let op = |ids: Vec<u64>, last_seq| Op::Add {
            key: key.clone(),
            tags: tags.clone(),
            explicit: ids_sent.clone(),
            ids,
            last_seq,
        };
        match call(c.raw().add_places(timed(&c, req))).await {
            Ok(r) => {
                run.record(node, Outcome::Ok, op(r.ids.clone(), r.last_seq), invoked);
                let mut acked = run.acked.lock().unwrap();
                for (i, p) in places.iter().enumerate() {
                    acked.push((tags[i], r.ids[i], r.last_seq, p.global_descriptors["g"].values.clone()));
                }
                return;
            }
            Err((Outcome::Unknown, _)) => {
                run.record(node, Outcome::Unknown, op(vec![], 0), invoked);
                node = (node + 1) % NODES;
            }
            Err((outcome, _)) => {
                run.record(node, outcome, op(vec![], 0), invoked);
                return;
            }
        }
    }
}

/// A Watch of the current incarnation on `node`, recorded; when the stream breaks (a
/// database restart ends it with UNAVAILABLE) it resumes after the last seq it got, as a
/// client should, until the node's process is replaced or the phase ends.
fn watch(run: &Arc<Run>, node: usize) {
    let Some(c) = run.client(node) else { return };
    let generation = run.generations.lock().unwrap()[node];
    let events = Arc::new(Mutex::new(Vec::new()));
    run.watches.lock().unwrap().push((node, events.clone()));
    let uid = run.uid.load(Ordering::SeqCst);
    let run = run.clone();
    tokio::spawn(async move {
        while run.generations.lock().unwrap()[node] == generation && run.uid.load(Ordering::SeqCst) == uid {
            let after_seq = events.lock().unwrap().last().map_or(0, |e: &LogEvent| e.seq);
            let req = pb::WatchRequest { map: "h".into(), uid, after_seq, ..Default::default() };
            if let Ok(mut s) = c.watch(req).await {
                while let Some(Ok(e)) = s.next().await {
                    let place = e.place.unwrap_or_default();
                    let tag = tag_of(&place.robot_id).unwrap_or(u64::MAX);
                    let added = e.kind == pb::EventKind::EventAdded as i32;
                    events.lock().unwrap().push(LogEvent { seq: e.seq, added, id: place.id, tag });
                }
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
}

async fn start_node(db: &Db) -> Server {
    Server::start_with(&["--store", &db.url, "--admin-token", ADMIN]).await
}

/// Waits (bounded) until every node has applied `seq` of incarnation `uid`.
async fn converge(run: &Run, uid: u64, seq: u64) -> Vec<(usize, u64, u64)> {
    let deadline = Instant::now() + Duration::from_secs(60);
    let mut heads = Vec::new();
    for node in 0..NODES {
        let c = run.client(node).expect("every node is up between phases");
        loop {
            match c.get_map("h").await {
                Ok(i) if i.uid == uid && i.last_seq >= seq => {
                    heads.push((node, i.place_count, i.last_seq));
                    break;
                }
                _ => {}
            }
            assert!(Instant::now() < deadline, "node {node} did not reach seq {seq} of uid {uid} within 60 s");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    heads
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_recorded_history_under_faults_shows_no_anomaly() {
    let Some(db) = Db::new() else { return };
    let rounds: usize = std::env::var("PLACEDB_HISTORY_ROUNDS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    let seed: u64 = std::env::var("PLACEDB_HISTORY_SEED").ok().and_then(|v| v.parse().ok()).unwrap_or(23);
    let phases = rounds.div_ceil(5).max(1);
    let mut servers: Vec<Option<Server>> = Vec::new();
    for _ in 0..NODES {
        servers.push(Some(start_node(&db).await));
    }
    let mut clients = Vec::new();
    for s in &servers {
        clients.push(Some(s.as_ref().unwrap().client().await.with_token(ADMIN).unwrap()));
    }
    let run = Arc::new(Run {
        db,
        clients: Mutex::new(clients),
        history: Mutex::new(Vec::new()),
        clock: AtomicU64::new(0),
        phase: AtomicU64::new(0),
        acked: Mutex::new(Vec::new()),
        next_tag: AtomicU64::new(0),
        watches: Mutex::new(Vec::new()),
        uid: AtomicU64::new(0),
        generations: Mutex::new(vec![0; NODES]),
    });
    let mut rng = StdRng::seed_from_u64(seed);
    let mut incarnations = Vec::new();
    let mut faults = Vec::new();
    let mut refused_creates: Vec<String> = Vec::new();
    let started = Instant::now();
    let c0 = run.client(0).unwrap();
    let uid = c0.create_map("h", schema(DIM as u32, pb::Metric::L2)).await.unwrap().uid;
    run.uid.store(uid, Ordering::SeqCst);
    converge(&run, uid, 0).await;
    let mut round = 0;
    for phase in 0..phases {
        run.phase.store(phase as u64, Ordering::SeqCst);
        (0..NODES).for_each(|n| watch(&run, n));
        let stop = Arc::new(AtomicBool::new(false));
        let workers: Vec<_> = (0..WORKERS)
            .map(|w| tokio::spawn(worker(run.clone(), seed * 100 + (phase * WORKERS + w) as u64, stop.clone())))
            .collect();
        for _ in 0..5.min(rounds - round) {
            tokio::time::sleep(Duration::from_millis(300)).await;
            let fault = [Fault::Kill, Fault::Stop, Fault::PgRestart, Fault::DropListen][round % 4];
            let victim = rng.random_range(0..NODES);
            let what = match fault {
                Fault::Kill => {
                    run.clients.lock().unwrap()[victim] = None;
                    run.generations.lock().unwrap()[victim] += 1;
                    servers[victim].take().unwrap().kill9().await;
                    tokio::time::sleep(Duration::from_millis(300)).await;
                    let s = start_node(&run.db).await;
                    run.clients.lock().unwrap()[victim] = Some(s.client().await.with_token(ADMIN).unwrap());
                    servers[victim] = Some(s);
                    watch(&run, victim);
                    format!("kill -9 of node {victim}, restarted")
                }
                Fault::Stop => {
                    let s = servers[victim].as_ref().unwrap();
                    s.signal("-STOP");
                    tokio::time::sleep(STOPPED).await;
                    s.signal("-CONT");
                    format!("SIGSTOP of node {victim} for {STOPPED:?}")
                }
                Fault::PgRestart => run.db.restart_server("PLACEDB_HISTORY_PG_RESTART").to_string(),
                Fault::DropListen => {
                    let stmt = format!(
                        "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{}' AND query LIKE 'LISTEN%'",
                        run.db.name
                    );
                    sql(&run.db.admin, stmt);
                    "LISTEN connections dropped".to_string()
                }
            };
            faults.push(format!("round {round} (phase {phase}): {what}"));
            round += 1;
            tokio::time::sleep(Duration::from_millis(300)).await;
        }
        stop.store(true, Ordering::SeqCst);
        for w in workers {
            w.await.unwrap();
        }
        incarnations.push(end_phase(&run, phase, &servers).await);
        if phase + 1 < phases {
            // A new incarnation: deleted through one node, created through another.
            let by = run.client((phase + 1) % NODES).unwrap();
            by.delete_map("h").await.unwrap();
            let creator = run.client((phase + 2) % NODES).unwrap();
            let deadline = Instant::now() + Duration::from_secs(30);
            let uid = loop {
                match creator.create_map("h", schema(DIM as u32, pb::Metric::L2)).await {
                    Ok(info) => break info.uid,
                    Err(e) => {
                        // The name was freed on another node a moment ago: this one must
                        // ask the database rather than its own (stale) list.
                        refused_creates
                            .push(format!("phase {phase}: CreateMap right after DeleteMap on another node: {e}"));
                        assert!(Instant::now() < deadline, "CreateMap still refused after 30 s: {e}");
                        tokio::time::sleep(Duration::from_millis(50)).await;
                    }
                }
            };
            run.uid.store(uid, Ordering::SeqCst);
            run.acked.lock().unwrap().clear();
            converge(&run, uid, 0).await;
        }
    }
    let history = run.history.lock().unwrap().clone();
    let mut anomalies = history::check(&history, &incarnations, REVOKED_WITHIN);
    anomalies.extend(refused_creates.into_iter().take(1));
    let count = |f: &dyn Fn(&Entry) -> bool| history.iter().filter(|e| f(e)).count();
    eprintln!(
        "history: {} operations ({} adds: {} ok / {} unknown / {} failed; {} deletes; {} min_seq reads; {} revocation checks), \
         {} fault rounds, {} incarnations, {} logged changes, {} anomalies, {:.0} s",
        history.len(),
        count(&|e| matches!(e.op, Op::Add { .. })),
        count(&|e| matches!(e.op, Op::Add { .. }) && e.outcome == Outcome::Ok),
        count(&|e| matches!(e.op, Op::Add { .. }) && e.outcome == Outcome::Unknown),
        count(&|e| matches!(e.op, Op::Add { .. }) && e.outcome == Outcome::Fail),
        count(&|e| matches!(e.op, Op::Delete { .. })),
        count(&|e| matches!(e.op, Op::Read { .. })),
        count(&|e| matches!(e.op, Op::Refused { .. })),
        faults.len(),
        incarnations.len(),
        incarnations.iter().map(|i| i.log.len()).sum::<usize>(),
        anomalies.len(),
        started.elapsed().as_secs_f64()
    );
    if !anomalies.is_empty() {
        let path = format!("{}/../target/history-{seed}.txt", env!("CARGO_MANIFEST_DIR"));
        let text =
            format!("faults:\n{}\n\nhistory:\n{history:#?}\n\nincarnations:\n{incarnations:#?}\n", faults.join("\n"));
        std::fs::write(&path, text).unwrap();
        panic!("{} anomalies (history in {path}):\n{}", anomalies.len(), anomalies.join("\n"));
    }
}

/// Heals the cluster, records what each node holds of this incarnation and the Watch
/// streams, then registers and revokes a robot to time its refusal on every node.
async fn end_phase(run: &Arc<Run>, phase: usize, servers: &[Option<Server>]) -> Incarnation {
    let uid = run.uid.load(Ordering::SeqCst);
    let last = run.db.map_last_seq("h");
    let heads = converge(run, uid, last).await;
    // The log as node 0 streams it from the start.
    let c = run.client(0).unwrap();
    let mut s = c.watch(pb::WatchRequest { map: "h".into(), uid, ..Default::default() }).await.unwrap();
    let mut log = Vec::new();
    while (log.len() as u64) < last {
        let e =
            tokio::time::timeout(Duration::from_secs(30), s.next()).await.expect("the log streams").unwrap().unwrap();
        let place = e.place.unwrap_or_default();
        let tag = tag_of(&place.robot_id).unwrap_or(u64::MAX);
        log.push(LogEvent { seq: e.seq, added: e.kind == pb::EventKind::EventAdded as i32, id: place.id, tag });
    }
    // Every watch of a node that is still up reaches the head (those of killed nodes ended).
    let watches: Vec<(usize, Recorded)> = std::mem::take(&mut *run.watches.lock().unwrap());
    let deadline = Instant::now() + Duration::from_secs(30);
    let mut recorded = Vec::new();
    for (i, (node, events)) in watches.iter().enumerate() {
        // The newest watch per node is on the live process.
        let live = watches[i + 1..].iter().all(|(n, _)| n != node);
        while live && (events.lock().unwrap().len() as u64) < last {
            assert!(Instant::now() < deadline, "node {node}'s Watch did not reach seq {last} within 30 s");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        recorded.push((*node, events.lock().unwrap().clone()));
    }
    revocation_round(run, phase, servers).await;
    Incarnation { phase, uid, log, watches: recorded, heads }
}

/// A robot registered through one node, live on all (a call and a Watch each), revoked
/// through another: how long until each node refuses its calls and ends its stream.
async fn revocation_round(run: &Arc<Run>, phase: usize, servers: &[Option<Server>]) {
    let robot = format!("rover{phase}");
    let token = servers[phase % NODES].as_ref().unwrap().register_robot(ADMIN, "h", &robot).await;
    let uid = run.uid.load(Ordering::SeqCst);
    let mut streams = Vec::new();
    for s in servers.iter().flatten() {
        let c = s.client().await.with_token(&token).unwrap();
        // Registered on another node: the token is read from the store per call.
        c.get_map("h").await.expect("the new robot's token works on every node");
        streams
            .push((c.clone(), c.watch(pb::WatchRequest { map: "h".into(), uid, ..Default::default() }).await.unwrap()));
    }
    let via = servers[(phase + 1) % NODES].as_ref().unwrap();
    assert_eq!(via.http_as(ADMIN, "DELETE", &format!("/v1/maps/h/robots/{robot}"), None).await.0, 200);
    let revoked = Instant::now();
    let mut checks = Vec::new();
    for (node, (c, mut stream)) in streams.into_iter().enumerate() {
        let (run, robot) = (run.clone(), robot.clone());
        checks.push(tokio::spawn(async move {
            let invoked = run.tick();
            loop {
                if let Err(placedb_client::Error::Status(s)) = c.get_map("h").await {
                    assert_eq!(s.code(), tonic::Code::Unauthenticated, "{}", s.message());
                    break;
                }
                assert!(revoked.elapsed() < Duration::from_secs(30), "node {node} still takes a revoked token");
            }
            let after = revoked.elapsed();
            run.record(node, Outcome::Ok, Op::Refused { robot: robot.clone(), node, what: "call", after }, invoked);
            // Still open after 10 s is recorded as such (the checker reports it).
            let _ =
                tokio::time::timeout(Duration::from_secs(10), async { while let Some(Ok(_)) = stream.next().await {} })
                    .await;
            let after = revoked.elapsed();
            run.record(node, Outcome::Ok, Op::Refused { robot, node, what: "watch", after }, invoked);
        }));
    }
    for c in checks {
        c.await.unwrap();
    }
}
