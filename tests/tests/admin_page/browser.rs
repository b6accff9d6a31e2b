//! The admin page tests' browser: headless chromium driven over the DevTools protocol
//! by a small WebSocket client (no extra crates), and the base64 its screenshots come in.

use super::*;

pub(super) fn chromium() -> Option<PathBuf> {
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
pub(super) struct Browser {
    child: tokio::process::Child,
    ws: TcpStream,
    buf: Vec<u8>,
    next_id: u64,
    _profile: tempfile::TempDir,
}

impl Browser {
    pub(super) async fn open(bin: &PathBuf, url: &str) -> Browser {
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

    pub(super) async fn fill(&mut self, n: usize) {
        while self.buf.len() < n {
            let mut chunk = vec![0u8; 65536];
            let got = self.ws.read(&mut chunk).await.unwrap();
            assert!(got > 0, "DevTools connection closed");
            self.buf.extend_from_slice(&chunk[..got]);
        }
    }

    /// One whole text message (server frames are unmasked; fragments are joined).
    pub(super) async fn recv(&mut self) -> Value {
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
    pub(super) async fn command(&mut self, method: &str, params: Value) -> Result<Value, String> {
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
    pub(super) async fn eval(&mut self, expr: &str) -> Value {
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
    pub(super) async fn wait_for(&mut self, what: &str, cond: &str) -> Value {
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

    pub(super) async fn text(&mut self, selector: &str) -> String {
        let v = self.eval(&format!("(document.querySelector({selector:?}) || {{}}).innerText || ''")).await;
        v.as_str().unwrap_or("").to_string()
    }

    pub(super) async fn close(mut self) {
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
pub(super) async fn devtools_list(devtools: &str) -> Value {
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

/// Standard base64 (DevTools sends screenshots so).
pub(super) fn base64_decode(s: &str) -> Vec<u8> {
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
