//! The admin web page (`GET /`) in a real browser: Debian's headless `chromium` loads it
//! against a real server with places in it, driven over the DevTools protocol (a small
//! WebSocket client below, no extra crates), and the tests assert what a person sees —
//! map names and counts, one point per place, changes made through the Rust client
//! appearing without a reload, robots registered and revoked, deletes after a
//! confirmation, query hits, the API's errors in words. Every wait polls a condition in
//! the page with a bound; none sleeps for timing. Without chromium the browser tests
//! print SKIPPED and pass (`scripts/install-chromium` installs it). The page's event
//! stream (`GET /v1/maps/{map}/events`) is also checked without a browser: its cap and
//! its end at shutdown.
//!
//! `cargo test -p placedb-tests --test admin_page -- --ignored screenshot` rewrites
//! `docs/admin-page.png` from a realistic map.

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

fn chromium() -> Option<PathBuf> {
    let p = std::env::var_os("PLACEDB_CHROMIUM").map(PathBuf::from).unwrap_or_else(|| "/usr/bin/chromium".into());
    if p.exists() {
        return Some(p);
    }
    // Straight to stderr, past the test harness's capture, so that it shows in every run.
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "\n*** SKIPPED: chromium not installed (scripts/test installs it) ***\n");
    None
}

/// One headless chromium with one page, spoken to over the DevTools protocol.
struct Browser {
    child: tokio::process::Child,
    ws: TcpStream,
    buf: Vec<u8>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

impl Browser {
    async fn open(bin: &PathBuf, url: &str) -> Browser {
        let profile = tempfile::tempdir().expect("profile dir");
        let mut child = tokio::process::Command::new(bin)
            .args(["--headless", "--no-sandbox", "--disable-gpu", "--no-first-run", "--no-default-browser-check"])
            .args(["--hide-scrollbars", "--mute-audio", "--window-size=1280,900", "--remote-debugging-port=0"])
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .process_group(0)
            .kill_on_drop(true)
            .spawn()
            .expect("start chromium");
        let mut lines = BufReader::new(child.stderr.take().unwrap()).lines();
        let port = tokio::time::timeout(Duration::from_secs(60), async {
            loop {
                let line = lines.next_line().await.expect("chromium stderr").expect("chromium exited before DevTools");
                if let Some(rest) = line.split("DevTools listening on ws://127.0.0.1:").nth(1) {
                    return rest.split('/').next().unwrap().to_string();
                }
            }
        })
        .await
        .expect("chromium did not open DevTools within 60 s");
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        let devtools = format!("127.0.0.1:{port}");
        // The page target appears once chromium has opened the URL.
        let mut target = None;
        for _ in 0..600 {
            let list = devtools_list(&devtools).await;
            target = list.as_array().and_then(|l| {
                l.iter()
                    .find(|t| t["type"] == "page")
                    .and_then(|t| t["webSocketDebuggerUrl"].as_str().map(String::from))
            });
            if target.is_some() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let target = target.expect("chromium lists no page target");
        let path = &target[target.find("/devtools/").expect("DevTools URL")..];
        let mut ws = TcpStream::connect(&devtools).await.expect("connect DevTools");
        let head = format!(
            "GET {path} HTTP/1.1\r\nHost: {devtools}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        );
        ws.write_all(head.as_bytes()).await.unwrap();
        let mut buf = Vec::new();
        let end = loop {
            let mut chunk = vec![0u8; 4096];
            let n = ws.read(&mut chunk).await.unwrap();
            assert!(n > 0, "DevTools closed during the WebSocket handshake");
            buf.extend_from_slice(&chunk[..n]);
            if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
                break i + 4;
            }
        };
        let answer = String::from_utf8_lossy(&buf[..end]).to_string();
        assert!(answer.starts_with("HTTP/1.1 101"), "WebSocket handshake refused: {answer}");
        buf.drain(..end);
        let mut b = Browser { child, ws, buf, next_id: 0, _profile: profile };
        // Answered once the page's document has been replaced, so what follows runs in it.
        b.command("Page.navigate", json!({ "url": url })).await.expect("navigate");
        b
    }

    async fn fill(&mut self, n: usize) {
        while self.buf.len() < n {
            let mut chunk = vec![0u8; 65536];
            let got = self.ws.read(&mut chunk).await.unwrap();
            assert!(got > 0, "DevTools connection closed");
            self.buf.extend_from_slice(&chunk[..got]);
        }
    }

    /// One whole text message (server frames are unmasked; fragments are joined).
    async fn recv(&mut self) -> Value {
        let mut msg = Vec::new();
        loop {
            self.fill(2).await;
            let (fin, op, len7) = (self.buf[0] & 0x80 != 0, self.buf[0] & 0x0f, (self.buf[1] & 0x7f) as usize);
            let (len, start) = match len7 {
                126 => {
                    self.fill(4).await;
                    (u16::from_be_bytes([self.buf[2], self.buf[3]]) as usize, 4)
                }
                127 => {
                    self.fill(10).await;
                    (u64::from_be_bytes(self.buf[2..10].try_into().unwrap()) as usize, 10)
                }
                n => (n, 2),
            };
            self.fill(start + len).await;
            let payload: Vec<u8> = self.buf.drain(..start + len).skip(start).collect();
            assert_ne!(op, 8, "DevTools closed the connection");
            if op == 0 || op == 1 {
                msg.extend_from_slice(&payload);
                if fin {
                    return serde_json::from_slice(&msg).expect("DevTools message is JSON");
                }
            }
        }
    }

    /// A DevTools command; returns its `result`, or the protocol's error message.
    async fn command(&mut self, method: &str, params: Value) -> Result<Value, String> {
        self.next_id += 1;
        let id = self.next_id;
        let text = json!({ "id": id, "method": method, "params": params }).to_string();
        let mask = [0x5a, 0x13, 0xc7, 0x2e];
        let mut frame = vec![0x81u8];
        match text.len() {
            n if n < 126 => frame.push(0x80 | n as u8),
            n if n < 65536 => {
                frame.push(0x80 | 126);
                frame.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                frame.push(0x80 | 127);
                frame.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        frame.extend_from_slice(&mask);
        frame.extend(text.bytes().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.ws.write_all(&frame).await.unwrap();
        let answer = tokio::time::timeout(Duration::from_millis(BOUND_MS + 30_000), async {
            loop {
                let m = self.recv().await;
                if m["id"] == id {
                    return m;
                }
            }
        })
        .await
        .unwrap_or_else(|_| panic!("no answer to {method}"));
        match answer.get("error") {
            Some(e) => Err(format!("{method}: {e}")),
            None => Ok(answer["result"].clone()),
        }
    }

    /// Evaluates a JavaScript expression in the page (awaiting a promise) and returns its
    /// value. An evaluation cut short by the page's document being replaced is run again.
    async fn eval(&mut self, expr: &str) -> Value {
        let params = json!({ "expression": expr, "returnByValue": true, "awaitPromise": true });
        let mut tries = 0;
        let r = loop {
            match self.command("Runtime.evaluate", params.clone()).await {
                Ok(r) => break r,
                Err(e) if e.contains("context was destroyed") && tries < 20 => tries += 1,
                Err(e) => panic!("{e}"),
            }
        };
        assert!(r.get("exceptionDetails").is_none(), "{expr}: {}", r["exceptionDetails"]);
        r["result"]["value"].clone()
    }

    /// Waits (in the page, polling) until `cond` is truthy and returns its value; past the
    /// bound, fails with `what` and the text the page shows.
    async fn wait_for(&mut self, what: &str, cond: &str) -> Value {
        let expr = format!(
            "new Promise((resolve) => {{ const t0 = Date.now(); const tick = () => {{ let v = null; \
             try {{ v = ({cond}); }} catch (e) {{ v = null; }} \
             if (v) resolve({{ ok: v }}); \
             else if (Date.now() - t0 > {BOUND_MS}) resolve({{ page: document.body.innerText }}); \
             else setTimeout(tick, 20); }}; tick(); }})"
        );
        let r = self.eval(&expr).await;
        match r.get("ok") {
            Some(v) => v.clone(),
            None => panic!(
                "page never showed {what} (within {BOUND_MS} ms); it shows:\n{}",
                r["page"].as_str().unwrap_or("")
            ),
        }
    }

    async fn text(&mut self, selector: &str) -> String {
        let v = self.eval(&format!("(document.querySelector({selector:?}) || {{}}).innerText || ''")).await;
        v.as_str().unwrap_or("").to_string()
    }

    async fn close(mut self) {
        let _ = self.child.start_kill();
        let _ = self.child.wait().await;
    }
}

impl Drop for Browser {
    /// Chromium's helper processes share its process group; none outlives the test.
    fn drop(&mut self) {
        if let Some(pid) = self.child.id() {
            let _ = std::process::Command::new("kill").args(["-KILL", &format!("-{pid}")]).status();
        }
    }
}

/// DevTools' target list (its HTTP server keeps connections open: read by Content-Length).
async fn devtools_list(devtools: &str) -> Value {
    let mut conn = TcpStream::connect(devtools).await.expect("connect DevTools");
    conn.write_all(format!("GET /json/list HTTP/1.1\r\nHost: {devtools}\r\n\r\n").as_bytes()).await.unwrap();
    let mut buf = Vec::new();
    loop {
        let mut chunk = vec![0u8; 8192];
        let n = conn.read(&mut chunk).await.unwrap();
        assert!(n > 0, "DevTools closed the connection");
        buf.extend_from_slice(&chunk[..n]);
        let text = String::from_utf8_lossy(&buf);
        if let Some((head, body)) = text.split_once("\r\n\r\n") {
            let len = head.lines().find_map(|l| {
                let (k, v) = l.split_once(':')?;
                k.eq_ignore_ascii_case("content-length").then(|| v.trim().parse::<usize>().ok()).flatten()
            });
            if len.is_some_and(|n| body.len() >= n) {
                return serde_json::from_str(body).unwrap_or(Value::Null);
            }
        }
    }
}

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

/// Standard base64 (DevTools sends screenshots so).
fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        b'/' => 63,
        _ => panic!("not base64: {c}"),
    } as u32;
    let bytes: Vec<u8> = s.bytes().filter(|&c| c != b'=' && !c.is_ascii_whitespace()).collect();
    let mut out = Vec::with_capacity(bytes.len() * 3 / 4);
    for chunk in bytes.chunks(4) {
        let n = chunk.iter().enumerate().fold(0u32, |acc, (i, &c)| acc | (val(c) << (18 - 6 * i)));
        out.extend_from_slice(&n.to_be_bytes()[1..chunk.len()]);
    }
    out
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
