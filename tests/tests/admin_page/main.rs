//! The admin web page (`GET /`) in a real browser: Debian's headless `chromium` loads it
//! against a real server with places in it, driven over the DevTools protocol (a small
//! WebSocket client in `browser.rs`, no extra crates), and the tests assert what
//! a person sees — map names and counts, one point per place, changes made through the Rust
//! client appearing without a reload, robots registered and revoked, deletes after a
//! confirmation, query hits, the API's errors in words, and each robot's trajectory in
//! the map frame with its loop closures (the closures test's simulated world). Every wait polls a condition in the
//! page with a bound; none sleeps for timing. Without chromium the browser tests print
//! SKIPPED and pass (`scripts/install-chromium` installs it). The page's event stream (`GET
//! /v1/maps/{map}/events`) is also checked without a browser: its cap and its end at
//! shutdown.
//!
//! `cargo test -p placedb-tests --test admin_page -- --ignored screenshot` rewrites
//! `docs/admin-page.png` and `docs/admin-closures.png` from realistic maps.

use placedb_client::{pb, Client};
use placedb_tests::{random_place, random_vec, schema, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::net::TcpStream;

const ADMIN: &str = "admin-token-for-tests-0123456789";
/// The longest any condition in the page is waited for.
const BOUND_MS: u64 = 30_000;

mod browser;
use browser::*;
mod closures;
use closures::*;
mod link;

/// `n` random places of `robot` in `session` (poses within ±50 m).
fn places(rng: &mut StdRng, robot: &str, session: &str, n: usize) -> Vec<pb::Place> {
    (0..n).map(|i| pb::Place { session_id: session.into(), ..random_place(rng, 8, robot, i as i64 + 1) }).collect()
}

const CIRCLES: &str = "document.querySelectorAll('#place-layer circle').length";

#[tokio::test]
async fn the_page_shows_maps_places_and_live_changes_and_manages_robots() {
    let Some(bin) = chromium() else { return };
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("etna", schema(8, pb::Metric::Cosine)).await.unwrap();
    admin.create_map("vesuvio", schema(8, pb::Metric::Cosine)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(14);
    let mut batch = places(&mut rng, "rover-a", "day1", 40);
    batch.extend(places(&mut rng, "rover-a", "day2", 25));
    batch.extend(places(&mut rng, "rover-b", "day1", 30));
    batch.extend(places(&mut rng, "drone-c", "survey", 25));
    let known = batch[7].global_descriptors["g"].values.clone();
    let ids = admin.add_places("etna", batch).await.unwrap().ids;
    admin.add_places("vesuvio", places(&mut rng, "rover-a", "day1", 7)).await.unwrap();

    let mut b = Browser::open(&bin, &format!("http://{}/#token={ADMIN}&map=etna", s.http)).await;
    b.wait_for("120 points", &format!("{CIRCLES} === 120")).await;
    let maps = b.eval("[...document.querySelectorAll('#maps li')].map(li => li.innerText.replace(/\\s+/g, ' '))").await;
    assert_eq!(maps, json!(["etna 120", "vesuvio 7"]), "map names and counts");
    assert!(b.text("#map-summary").await.starts_with("120 places · 3 robots · 4 sessions"), "summary");
    let rows = b
        .eval("[...document.querySelectorAll('#counts tbody tr')].map(tr => [...tr.cells].slice(0, 2).map(td => td.innerText).join(' '))")
        .await;
    assert_eq!(
        rows,
        json!(["drone-c 25", "survey 25", "rover-a 65", "day1 40", "day2 25", "rover-b 30", "day1 30"]),
        "places per robot and session"
    );
    let legend = b.eval("[...document.querySelectorAll('#legend .item')].map(i => i.dataset.robot)").await;
    assert_eq!(legend, json!(["drone-c", "rover-a", "rover-b"]));
    let colours = b.eval("new Set([...document.querySelectorAll('#place-layer circle')].map(c => c.dataset.robot + c.getAttribute('fill'))).size").await;
    assert_eq!(colours, 3, "one colour per robot");
    assert!(!b.eval("location.href").await.as_str().unwrap().contains(ADMIN), "the token leaves the address bar");
    assert_eq!(b.eval("sessionStorage.getItem('placedb.admin_token')").await, ADMIN);
    b.wait_for("the live stream", "document.getElementById('live-status').textContent === 'live'").await;

    // Added and deleted through the Rust client: the page follows without a reload.
    b.eval("window.notReloaded = true").await;
    let mut p = places(&mut rng, "rover-new", "day9", 1).remove(0);
    p.pose = Some(pb::Pose { x: 140.0, y: -75.0, qw: 1.0, ..Default::default() });
    let added = admin.add_places("etna", vec![p]).await.unwrap();
    let id = added.ids[0];
    b.wait_for("the added place", &format!("document.querySelector('#place-layer circle[data-id=\"{id}\"]')")).await;
    assert_eq!(b.eval(CIRCLES).await, 121);
    assert_eq!(b.eval("window.notReloaded === true").await, true, "no reload");
    b.wait_for("the count in the map list", "document.querySelector('#maps li').innerText.includes('121')").await;
    let change = b.text("#changes li").await;
    assert!(
        change.contains(&added.last_seq.to_string()) && change.contains("added") && change.contains("rover-new"),
        "{change}"
    );
    admin.delete_places("etna", vec![ids[0]]).await.unwrap();
    b.wait_for(
        "the deletion",
        &format!("{CIRCLES} === 120 && !document.querySelector('circle[data-id=\"{}\"]')", ids[0]),
    )
    .await;
    assert!(b.text("#changes li").await.contains("deleted"));

    // Delete a session from the page, after the confirmation.
    b.eval("document.querySelector('button[data-del-robot=\"rover-a\"][data-del-session=\"day2\"]').click()").await;
    let ask = b
        .wait_for(
            "the confirmation",
            "document.getElementById('confirm').open && document.getElementById('confirm-text').textContent",
        )
        .await;
    assert_eq!(
        ask,
        "Delete the 25 places of robot \"rover-a\" in session \"day2\" from map \"etna\"? This cannot be undone."
    );
    assert_eq!(b.eval(CIRCLES).await, 120, "nothing deleted before the confirmation");
    b.eval("document.getElementById('confirm-ok').click()").await;
    b.wait_for("the session's places gone", &format!("{CIRCLES} === 95")).await;
    assert_eq!(admin.get_map("etna").await.unwrap().place_count, 95);

    // Register a robot (its token shown once, and it works), then revoke it.
    b.eval("document.getElementById('register-robot').value = 'rover-z'; document.getElementById('register-form').requestSubmit()").await;
    let token = b.wait_for("the new token", "document.getElementById('new-token-value').textContent").await;
    let token = token.as_str().unwrap().to_string();
    assert!(token.starts_with("pdb1_"), "{token}");
    b.wait_for("the robot listed", "document.querySelector('#robots tr[data-robot=\"rover-z\"]')").await;
    let robot = s.client().await.with_token(&token).unwrap();
    robot.get_map("etna").await.expect("the shown token works");
    b.eval("document.getElementById('new-token-done').click()").await;
    assert_eq!(b.text("#new-token-value").await, "", "the token is not kept on the page");
    b.eval("document.querySelector('button[data-revoke=\"rover-z\"]').click()").await;
    b.wait_for("the revoke confirmation", "document.getElementById('confirm').open").await;
    b.eval("document.getElementById('confirm-ok').click()").await;
    b.wait_for("the robot gone", "!document.querySelector('#robots tr[data-robot=\"rover-z\"]')").await;
    assert_eq!(robot.get_map("etna").await.unwrap_err().code(), Some(tonic::Code::Unauthenticated));

    // A query: the pasted vector finds its own place first.
    let pasted = known.iter().map(|v| v.to_string()).collect::<Vec<_>>().join(", ");
    b.eval(&format!("document.getElementById('query-vector').value = '{pasted}'; document.getElementById('query-form').requestSubmit()")).await;
    let first = b
        .wait_for(
            "hits",
            "!document.getElementById('hits').hidden && document.querySelector('#hits tbody tr').dataset.id",
        )
        .await;
    assert_eq!(first, ids[7].to_string());
    assert_eq!(b.eval("document.querySelectorAll('#hits tbody tr').length").await, 10);
    assert_eq!(b.eval("document.querySelectorAll('#hit-layer circle').length").await, 10, "hits ringed on the plot");

    // The API's error, in words.
    let (_, direct) = s
        .http_as(ADMIN, "POST", "/v1/maps/etna/query", Some(r#"{"global_descriptor":[1,2,3],"k":10,"channel":"g"}"#))
        .await;
    b.eval("document.getElementById('query-vector').value = '[1, 2, 3]'; document.getElementById('query-form').requestSubmit()").await;
    let shown = b
        .wait_for(
            "the error",
            "!document.getElementById('message').hidden && document.getElementById('message-text').textContent.startsWith('Query') && document.getElementById('message-text').textContent",
        )
        .await;
    assert_eq!(shown, format!("Query: {}", direct["error"]["message"].as_str().unwrap()));
    b.close().await;
}

#[tokio::test]
async fn the_page_asks_for_the_token_and_works_with_auth_off() {
    let Some(bin) = chromium() else { return };
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let c = s.client().await.with_token(ADMIN).unwrap();
    c.create_map("etna", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(15);
    c.add_places("etna", places(&mut rng, "rover-a", "day1", 12)).await.unwrap();
    let mut b = Browser::open(&bin, &format!("http://{}/", s.http)).await;
    let msg = b
        .wait_for(
            "the refusal",
            "!document.getElementById('message').hidden && document.getElementById('message-text').textContent",
        )
        .await;
    assert!(
        msg.as_str().unwrap().starts_with("Listing maps: ") && msg.as_str().unwrap().contains("Enter the admin token"),
        "{msg}"
    );
    b.eval(&format!("document.getElementById('token-input').value = '{ADMIN}'; document.getElementById('token-form').requestSubmit()")).await;
    b.wait_for("12 points", &format!("{CIRCLES} === 12")).await;
    assert!(b.eval("document.getElementById('message').hidden").await.as_bool().unwrap());
    b.close().await;

    let open = Server::start().await;
    let c = open.client().await;
    c.create_map("stromboli", schema(8, pb::Metric::L2)).await.unwrap();
    c.add_places("stromboli", places(&mut rng, "boat", "s1", 9)).await.unwrap();
    let mut b = Browser::open(&bin, &format!("http://{}/", open.http)).await;
    b.wait_for("9 points", &format!("{CIRCLES} === 9")).await;
    assert_eq!(b.text("#maps li").await.replace(char::is_whitespace, ""), "stromboli9");
    b.wait_for("the live stream", "document.getElementById('live-status').textContent === 'live'").await;
    c.add_places("stromboli", places(&mut rng, "boat", "s2", 2)).await.unwrap();
    b.wait_for("the added places", &format!("{CIRCLES} === 11")).await;
    // The map deleted elsewhere: the page says so and leaves it.
    c.delete_map("stromboli").await.unwrap();
    let said = b
        .wait_for(
            "the map's deletion",
            "!document.getElementById('message').hidden && document.getElementById('map-view').hidden \
             && document.getElementById('message-text').textContent",
        )
        .await;
    assert!(said.as_str().unwrap().starts_with("Map \"stromboli\" was deleted"), "{said}");
    b.wait_for("the emptied map list", "!document.getElementById('maps-empty').hidden").await;
    b.close().await;
}

/// Sends a GET on a raw connection and reads until `until` has arrived; the connection
/// stays open for more.
async fn stream_until(conn: &mut TcpStream, seen: &mut String, until: &str) {
    tokio::time::timeout(Duration::from_millis(BOUND_MS), async {
        while !seen.contains(until) {
            let mut chunk = vec![0u8; 8192];
            let n = conn.read(&mut chunk).await.expect("read the event stream");
            assert!(n > 0, "the event stream ended before {until:?}; got:\n{seen}");
            seen.push_str(&String::from_utf8_lossy(&chunk[..n]));
        }
    })
    .await
    .unwrap_or_else(|_| panic!("no {until:?} on the event stream; got:\n{seen}"));
}

async fn open_events(s: &Server, path: &str) -> TcpStream {
    let mut conn = TcpStream::connect(&s.http).await.unwrap();
    let head = format!("GET {path} HTTP/1.1\r\nHost: {}\r\nAccept: text/event-stream\r\n\r\n", s.http);
    conn.write_all(head.as_bytes()).await.unwrap();
    conn
}

#[tokio::test]
async fn the_event_stream_replays_follows_counts_against_the_cap_and_ends_at_shutdown() {
    let s = Server::start_with(&["--max-watch-streams", "1"]).await;
    let c = s.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(16);
    c.add_places("m", places(&mut rng, "r1", "s1", 3)).await.unwrap();

    let mut conn = open_events(&s, "/v1/maps/m/events?after_seq=1").await;
    let mut seen = String::new();
    stream_until(&mut conn, &mut seen, "id: 3\n").await;
    assert!(seen.starts_with("HTTP/1.1 200") && seen.contains("content-type: text/event-stream"), "{seen}");
    assert!(
        seen.contains("event: change\n") && seen.contains("\"seq\":\"2\"") && !seen.contains("\"seq\":\"1\""),
        "{seen}"
    );
    assert!(seen.contains("\"kind\":\"EVENT_ADDED\"") && !seen.contains("global_descriptors"), "{seen}");
    let id = c.add_places("m", places(&mut rng, "r2", "s1", 1)).await.unwrap().ids[0];
    c.delete_places("m", vec![id]).await.unwrap();
    stream_until(&mut conn, &mut seen, "id: 5\n").await;
    assert!(seen.contains("\"kind\":\"EVENT_DELETED\""), "{seen}");

    // It holds the one stream max_watch_streams allows: the next, REST or gRPC, is refused.
    let (status, v) = s.http_json("GET", "/v1/maps/m/events", None).await;
    assert_eq!(status, 429, "{v}");
    assert_eq!(v["error"]["code"], "RESOURCE_EXHAUSTED");
    assert!(v["error"]["message"].as_str().unwrap().starts_with("max_watch_streams: 1 "), "{v}");
    let req = pb::WatchRequest { map: "m".into(), ..Default::default() };
    assert_eq!(c.watch(req.clone()).await.unwrap_err().code(), Some(tonic::Code::ResourceExhausted));

    // A page that goes frees its stream.
    drop(conn);
    let mut freed = false;
    for _ in 0..500 {
        if c.watch(req.clone()).await.is_ok() {
            freed = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(freed, "the stream's slot was not released within 10 s of the page going");

    // Shutdown ends an open stream with an error event saying so.
    let other = Server::start().await;
    let c = other.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    c.add_places("m", places(&mut rng, "r1", "s1", 1)).await.unwrap();
    // Errors before the stream are the usual JSON ones.
    let (status, v) = other.http_json("GET", "/v1/maps/m/events?after_seq=99", None).await;
    assert_eq!((status, v["error"]["code"].as_str()), (400, Some("OUT_OF_RANGE")), "{v}");
    let (status, v) = other.http_json("GET", "/v1/maps/nope/events", None).await;
    assert_eq!((status, v["error"]["code"].as_str()), (404, Some("NOT_FOUND")), "{v}");
    let mut conn = open_events(&other, "/v1/maps/m/events").await;
    let mut seen = String::new();
    stream_until(&mut conn, &mut seen, "id: 1\n").await;
    let stopping = tokio::spawn(other.terminate());
    stream_until(&mut conn, &mut seen, "event: error\n").await;
    assert!(seen.contains("\"code\":\"UNAVAILABLE\"") && seen.contains("server shutting down"), "{seen}");
    let mut rest = Vec::new();
    tokio::time::timeout(Duration::from_millis(BOUND_MS), conn.read_to_end(&mut rest))
        .await
        .expect("stream ends")
        .unwrap();
    assert_eq!(stopping.await.unwrap(), Some(0));
}

/// A robot's session as a SLAM frontend would send it: keyframes every ~2 m along a
/// smooth path that stays within the site, with a descriptor each.
fn trajectory(rng: &mut StdRng, robot: &str, session: &str, n: usize, start: (f64, f64)) -> Vec<pb::Place> {
    let (mut x, mut y) = start;
    let mut heading: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    (0..n)
        .map(|i| {
            heading += rng.random_range(-0.35..0.35);
            if x.hypot(y) > 70.0 {
                heading = (-y).atan2(-x) + rng.random_range(-0.6..0.6);
            }
            x += 2.0 * heading.cos();
            y += 2.0 * heading.sin();
            pb::Place {
                robot_id: robot.into(),
                session_id: session.into(),
                stamp_ns: 1_760_000_000_000_000_000 + i as i64 * 500_000_000,
                pose: Some(pb::Pose { x, y, qw: 1.0, frame: "site".into(), ..Default::default() }),
                global_descriptors: [("umf".to_string(), pb::Vector { values: random_vec(rng, 64) })].into(),
                ..Default::default()
            }
        })
        .collect()
}

#[tokio::test]
#[ignore = "rewrites docs/admin-page.png; run by hand and look at the result"]
async fn screenshot() {
    let Some(bin) = chromium() else { return };
    let s = Server::start().await;
    let c: Client = s.client().await;
    let mut sch = schema(64, pb::Metric::Cosine);
    sch.channels[0].name = "umf".into();
    c.create_map("etna-north", sch.clone()).await.unwrap();
    c.create_map("vesuvio", sch.clone()).await.unwrap();
    c.create_map("lab-test", sch).await.unwrap();
    let mut rng = StdRng::seed_from_u64(2024);
    let fleet =
        [("rover-a", (-30.0, -20.0)), ("rover-b", (25.0, 10.0)), ("rover-c", (0.0, 35.0)), ("drone-d", (-10.0, 0.0))];
    for (robot, start) in fleet {
        for (k, session) in ["day1", "day2"].into_iter().enumerate() {
            let n = 40 + rng.random_range(0..25);
            let at = (start.0 + 8.0 * k as f64, start.1 - 6.0 * k as f64);
            c.add_places("etna-north", trajectory(&mut rng, robot, session, n, at)).await.unwrap();
        }
        s.register_robot("", "etna-north", robot).await;
    }
    c.add_places("vesuvio", trajectory(&mut rng, "rover-a", "day1", 57, (0.0, 0.0))).await.unwrap();
    c.add_places("lab-test", trajectory(&mut rng, "bench", "s1", 12, (0.0, 0.0))).await.unwrap();
    let total = c.get_map("etna-north").await.unwrap().place_count;

    let mut b = Browser::open(&bin, &format!("http://{}/#map=etna-north", s.http)).await;
    b.wait_for("the places", &format!("{CIRCLES} === {total}")).await;
    b.wait_for("the live stream", "document.getElementById('live-status').textContent === 'live'").await;
    // A few changes arrive live while the page is open.
    let live = trajectory(&mut rng, "rover-b", "day3", 6, (40.0, -30.0));
    let mut last = 0;
    for p in live {
        last = c.add_places("etna-north", vec![p]).await.unwrap().ids[0];
    }
    c.delete_places("etna-north", vec![3]).await.unwrap();
    b.wait_for(
        "the live changes",
        &format!("{CIRCLES} === {total} + 5 && document.querySelector('circle[data-id=\"{last}\"]')"),
    )
    .await;
    // A query with one place's descriptor, from its details.
    b.eval("document.querySelector('#place-layer circle[data-id=\"40\"]').dispatchEvent(new MouseEvent('click', { bubbles: true }))").await;
    b.wait_for("the place's details", "document.querySelector('button[data-query-with]')").await;
    b.eval("document.querySelector('button[data-query-with]').click()").await;
    b.wait_for(
        "hits",
        "!document.getElementById('hits').hidden && document.querySelectorAll('#hits tbody tr').length === 10",
    )
    .await;
    // Let the highlight of the newest points fade, as a person would see the page a moment later.
    b.eval("new Promise(r => setTimeout(r, 2600))").await;
    // The whole page at 1280 px wide, the query's hits and the robots included.
    let metrics = json!({ "width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": false });
    b.command("Emulation.setDeviceMetricsOverride", metrics).await.unwrap();
    let height = b.eval("document.documentElement.scrollHeight").await;
    let clip = json!({ "x": 0, "y": 0, "width": 1280, "height": height, "scale": 1 });
    let shot = b
        .command("Page.captureScreenshot", json!({ "format": "png", "captureBeyondViewport": true, "clip": clip }))
        .await
        .unwrap();
    let png = base64_decode(shot["data"].as_str().unwrap());
    let out = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/admin-page.png");
    std::fs::write(&out, &png).unwrap();
    eprintln!("wrote {} ({} bytes)", out.display(), png.len());
    b.close().await;
}

#[tokio::test]
async fn the_page_draws_each_trajectory_in_the_map_frame_with_its_closures() {
    let Some(bin) = chromium() else { return };
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("plain", schema(8, pb::Metric::L2)).await.unwrap();
    let cs = closure_map(&admin, 30).await;
    let mut b = Browser::open(&bin, &format!("http://{}/#token={ADMIN}&map=loop", s.http)).await;
    check_closures(&mut b, &admin).await;
    // The rest arrive while the page is open: it catches up without a reload.
    b.eval("window.notReloaded = true").await;
    add_closures(&admin, "loop", &cs[30..]).await;
    let counts = check_closures(&mut b, &admin).await;
    assert!(counts["accepted"].as_u64().unwrap() > 30 && counts["rejected"].as_u64().unwrap() > 5, "{counts}");
    assert_eq!(b.eval("window.notReloaded === true").await, true, "no reload");
    let (_, _, aligns) = closure_truth(&admin).await;
    let aligned: Vec<&str> = aligns.iter().filter(|(_, a)| a == "aligned").map(|(r, _)| r.as_str()).collect();
    assert_eq!(aligned, ["r0", "r1", "r2"], "the world's robots aligned, r9 not");
    // Revoked closures on request; Refresh lists the same again.
    b.eval("document.getElementById('show-revoked').click()").await;
    let revoked = b.eval("document.querySelector('#closure-legend .item[data-state=revoked]').dataset.count").await;
    assert_eq!(
        b.eval("document.querySelectorAll('#closure-lines line[data-state=revoked]').length").await.to_string(),
        revoked.as_str().unwrap()
    );
    b.eval("document.getElementById('show-revoked').click(); document.getElementById('closure-plot').dataset.seq = ''; document.getElementById('closures-refresh').click()").await;
    check_closures(&mut b, &admin).await;
    // A map without closures shows no closures card.
    b.eval("document.querySelector('#maps li[data-map=\"plain\"]').click()").await;
    b.wait_for(
        "the other map",
        "document.getElementById('map-name').textContent === 'plain' && document.getElementById('place-count')",
    )
    .await;
    b.eval("new Promise(r => setTimeout(r, 300))").await;
    assert_eq!(b.eval("document.getElementById('closures-card').hidden").await, true);
    b.close().await;
}

#[tokio::test]
#[ignore = "rewrites docs/admin-closures.png; run by hand and look at the result"]
async fn screenshot_closures() {
    let Some(bin) = chromium() else { return };
    let s = Server::start().await;
    let c: Client = s.client().await;
    let cs = closure_map(&c, 0).await;
    add_closures(&c, "loop", &cs).await;
    let mut b = Browser::open(&bin, &format!("http://{}/#map=loop", s.http)).await;
    let metrics = json!({ "width": 1280, "height": 900, "deviceScaleFactor": 1, "mobile": false });
    b.command("Emulation.setDeviceMetricsOverride", metrics).await.unwrap();
    check_closures(&mut b, &c).await;
    b.eval("window.dispatchEvent(new Event('resize'))").await;
    let rect = b
        .eval("(() => { const r = document.getElementById('closures-card').getBoundingClientRect(); return [r.x + scrollX, r.y + scrollY, r.width, r.height]; })()")
        .await;
    let r: Vec<f64> = rect.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let pad = 8.0;
    let clip =
        json!({ "x": r[0] - pad, "y": r[1] - pad, "width": r[2] + 2.0 * pad, "height": r[3] + 2.0 * pad, "scale": 1 });
    let shot = b
        .command("Page.captureScreenshot", json!({ "format": "png", "captureBeyondViewport": true, "clip": clip }))
        .await
        .unwrap();
    let png = base64_decode(shot["data"].as_str().unwrap());
    let out = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../docs/admin-closures.png");
    std::fs::write(&out, &png).unwrap();
    eprintln!("wrote {} ({} bytes)", out.display(), png.len());
    b.close().await;
}
