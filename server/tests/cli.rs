//! The binary's command line. (Also makes `cargo test` build `placedb` for the
//! end-to-end suite in `tests/`.)

use std::process::Command;

fn placedb() -> Command {
    Command::new(env!("CARGO_BIN_EXE_placedb"))
}

#[test]
fn serve_help_explains_the_flags() {
    let out = placedb().args(["serve", "--help"]).output().unwrap();
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for flag in ["--data-dir", "--grpc-addr", "--http-addr", "--config", "--max-request-bytes", "PLACEDB_DATA_DIR"] {
        assert!(text.contains(flag), "serve --help lacks {flag}:\n{text}");
    }
}

#[test]
fn a_bad_config_file_is_reported_and_exits_2() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.toml");
    std::fs::write(&path, "grpc_addr = \"not an address\"\n").unwrap();
    let out = placedb().args(["serve", "--config"]).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("grpc_addr"), "{err}");
}
