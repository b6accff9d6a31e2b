//! What operators' tools see: the server's log on a stderr that is not a terminal.

use placedb_client::pb;
use placedb_tests::{schema, Server};

/// Starts a server with `args`, makes it log a request and a shutdown, and returns its log.
async fn log_of_a_short_run(args: &[&str]) -> String {
    let tmp = tempfile::tempdir().unwrap();
    let data_dir = tmp.path().join("data");
    let s = Server::start_in(&data_dir, args).await;
    s.client().await.create_map("ops", schema(8, pb::Metric::Cosine)).await.unwrap();
    assert_eq!(s.terminate().await, Some(0));
    let log = std::fs::read(data_dir.with_extension("log")).unwrap();
    String::from_utf8(log).expect("the log is UTF-8")
}

#[tokio::test]
async fn logs_to_a_file_carry_no_colour_codes() {
    let log = log_of_a_short_run(&[]).await;
    assert!(log.contains("serving") && log.contains("shutdown requested"), "{log}");
    assert!(!log.contains("\x1b["), "ANSI escape codes in a log written to a file:\n{log:?}");
}

#[tokio::test]
async fn json_log_format_writes_one_json_object_per_line() {
    let log = log_of_a_short_run(&["--log-format", "json"]).await;
    assert!(!log.contains("\x1b["), "{log:?}");
    let mut messages = Vec::new();
    for line in log.lines() {
        let v: serde_json::Value =
            serde_json::from_str(line).unwrap_or_else(|e| panic!("not a JSON line ({e}): {line:?}"));
        assert!(v["level"].is_string() && v["timestamp"].is_string(), "{line}");
        messages.push(v["fields"]["message"].as_str().unwrap_or_default().to_string());
    }
    assert!(messages.iter().any(|m| m == "serving"), "{messages:?}");
    assert!(messages.iter().any(|m| m.starts_with("shutdown requested")), "{messages:?}");
}

/// `placedb serve` on a non-loopback address with auth off: refused with what to set,
/// unless explicitly allowed (then it serves).
#[tokio::test]
async fn an_exposed_address_without_auth_is_refused_unless_allowed() {
    let tmp = tempfile::tempdir().unwrap();
    let serve = |allow: bool| {
        let mut cmd = tokio::process::Command::new(placedb_tests::binary());
        cmd.arg("serve")
            .arg("--data-dir")
            .arg(tmp.path().join("data"))
            .args(["--grpc-addr", "0.0.0.0:0", "--http-addr", "127.0.0.1:0"])
            .env_remove("PLACEDB_ADMIN_TOKEN")
            .env_remove("PLACEDB_CONFIG")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .kill_on_drop(true);
        if allow {
            cmd.env("PLACEDB_ALLOW_UNAUTHENTICATED", "true");
        } else {
            cmd.env_remove("PLACEDB_ALLOW_UNAUTHENTICATED");
        }
        cmd
    };
    let out = serve(false).output().await.unwrap();
    assert!(!out.status.success(), "served 0.0.0.0 with auth off");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("PLACEDB_ADMIN_TOKEN") && err.contains("--allow-unauthenticated"), "{err}");

    let mut child = serve(true).spawn().unwrap();
    let stdout = child.stdout.take().unwrap();
    let mut lines = tokio::io::AsyncBufReadExt::lines(tokio::io::BufReader::new(stdout));
    let first = lines.next_line().await.unwrap().unwrap_or_default();
    assert!(first.starts_with("grpc listening on 0.0.0.0:"), "{first:?}");
    child.kill().await.unwrap();
}
