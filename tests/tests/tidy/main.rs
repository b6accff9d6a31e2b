//! Tidy: rules over the whole repository that the compiler cannot hold (after
//! rust-analyzer's xtask tidy test).
//! - Transport stays in the adapters: no tonic, axum or serde_json outside `server/src/api`
//!   and the wiring that starts them (`lib.rs`, `main.rs`, `net.rs`, `tls.rs`), and none in the
//!   re-ranking crate.
//! - Every Rust source file opens with a `//!` doc saying what it is for.
//! - `placedb-ros` (`ros/src`) does no I/O: no files, sockets, DDS or gRPC.
//! - Every file a doc names exists: paths in the Markdown files and in Rust comments.
//!   The project's steering documents live beside the repository, in `../shared/`, and
//!   are named with that prefix.
//! - No import cycle between files, in any crate of the workspace or the Python client
//!   (`imports.rs` computes the graphs), and no `#[path]`: a module lives where its name says.
//! - Layers: `engine/map/` never names the `Engine`, REST never names the gRPC adapter.

use std::path::{Path, PathBuf};

mod imports;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the repository").to_path_buf()
}

/// Every file under `dir` whose name ends with `ext`, skipping build output and VCS data.
fn files(dir: &Path, ext: &str, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let p = e.path();
        let name = e.file_name().to_string_lossy().into_owned();
        if p.is_dir() {
            if !matches!(name.as_str(), "target" | ".git" | "corpus" | "artifacts" | "node_modules" | "__pycache__")
                && !name.starts_with('.')
                && !name.ends_with("-venv")
            {
                files(&p, ext, out);
            }
        } else if name.ends_with(ext) {
            out.push(p);
        }
    }
}

fn all(ext: &str) -> Vec<PathBuf> {
    let mut out = Vec::new();
    files(&repo(), ext, &mut out);
    out.sort();
    out
}

fn rel(p: &Path) -> String {
    p.strip_prefix(repo()).unwrap_or(p).display().to_string()
}

#[test]
fn transport_types_stay_in_the_adapters() {
    let adapters =
        ["server/src/api/", "server/src/lib.rs", "server/src/main.rs", "server/src/net.rs", "server/src/tls.rs"];
    let forbidden = ["tonic::", "axum::", "serde_json", "use tonic", "use axum"];
    let mut bad = Vec::new();
    for f in all(".rs") {
        let r = rel(&f);
        let guarded = (r.starts_with("server/src/") && !adapters.iter().any(|a| r.starts_with(a)))
            || r.starts_with("verify/src/");
        if !guarded {
            continue;
        }
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if line.trim_start().starts_with("//") {
                continue;
            }
            if let Some(word) = forbidden.iter().find(|w| line.contains(*w)) {
                bad.push(format!("{r}:{}: `{word}` outside the adapters", i + 1));
            }
        }
    }
    assert!(bad.is_empty(), "move transport code into server/src/api:\n{}", bad.join("\n"));
}

#[test]
fn every_rust_file_opens_with_a_module_doc() {
    let bad: Vec<String> = all(".rs")
        .into_iter()
        .filter(|f| !std::fs::read_to_string(f).unwrap().trim_start().starts_with("//!"))
        .map(|f| rel(&f))
        .collect();
    assert!(bad.is_empty(), "start these with a `//!` line saying what the file is for:\n{}", bad.join("\n"));
}

/// Extensions of the files docs refer to.
const NAMED: [&str; 7] = [".rs", ".md", ".toml", ".proto", ".py", ".png", ".yml"];

/// Candidate file names in `text`: words ending in a known extension, without the
/// punctuation around them; templates (`<dir>`, `{a,b}`, `*`) and URLs are skipped.
fn named_files(text: &str) -> Vec<String> {
    text.split(|c: char| c.is_whitespace() || "()[]`'\",;|".contains(c))
        .map(|w| w.trim_end_matches(['.', ':', '!', '?']).trim_start_matches("./"))
        .filter(|w| NAMED.iter().any(|e| w.ends_with(e) && w.len() > e.len()))
        .filter(|w| !w.contains("://") && !w.contains(['<', '>', '{', '}', '*', '$', '=', '#']))
        .map(str::to_string)
        .collect()
}

#[test]
fn every_file_a_doc_names_exists() {
    let root = repo();
    let shared = root.join("../shared");
    let names: std::collections::HashSet<String> =
        all("").iter().filter_map(|p| p.file_name().map(|n| n.to_string_lossy().into_owned())).collect();
    let mut docs: Vec<(PathBuf, String)> =
        all(".md").into_iter().map(|f| (f.clone(), std::fs::read_to_string(&f).unwrap())).collect();
    for f in all(".rs") {
        let comments: String = std::fs::read_to_string(&f)
            .unwrap()
            .lines()
            .filter(|l| l.trim_start().starts_with("//"))
            .map(|l| format!("{l}\n"))
            .collect();
        docs.push((f, comments));
    }
    let mut bad = Vec::new();
    for (doc, text) in &docs {
        let here = doc.parent().unwrap();
        for name in named_files(text) {
            let found = if let Some(s) = name.strip_prefix("../shared/") {
                // Beside the repository; check it where that copy is present.
                !shared.exists() || shared.join(s).exists()
            } else if name.contains('/') {
                [root.join(&name), here.join(&name), root.join("server/src").join(&name)].iter().any(|p| p.exists())
            } else {
                names.contains(&name)
            };
            if !found {
                bad.push(format!("{}: names `{name}`, which is not in the repository", rel(doc)));
            }
        }
    }
    bad.sort();
    bad.dedup();
    assert!(
        bad.is_empty(),
        "fix these references (steering documents: prefix them with ../shared/):\n{}",
        bad.join("\n")
    );
}

/// `placedb-ros` is pure functions on bytes and slices: no files, sockets, DDS or gRPC.
/// The bag containers live in the CLI, DDS in `placedb-ros2`.
#[test]
fn the_ros_message_crate_does_no_io() {
    let forbidden = ["std::fs", "std::net", "tokio", "tonic", "rustdds", "std::process", "File::"];
    let mut bad = Vec::new();
    for f in all(".rs").into_iter().filter(|f| rel(f).starts_with("ros/src/")) {
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if line.trim_start().starts_with("//") {
                continue;
            }
            if let Some(word) = forbidden.iter().find(|w| line.contains(*w)) {
                bad.push(format!("{}:{}: `{word}` in placedb-ros", rel(&f), i + 1));
            }
        }
    }
    assert!(
        bad.is_empty(),
        "keep I/O out of ros/src (the CLI reads bags, placedb-ros2 speaks DDS):\n{}",
        bad.join("\n")
    );
}

/// The crates whose files the cycle rule covers: every workspace member's `src/`.
const CRATES: [&str; 8] =
    ["server/src", "verify/src", "proto/src", "client/src", "cli/src", "ros/src", "ros2/src", "tests/src"];

#[test]
fn no_import_cycle_between_files() {
    let mut bad = Vec::new();
    for krate in CRATES {
        let g = imports::rust_crate(&repo().join(krate));
        for c in g.cycles() {
            bad.push(format!("{krate}: {}", g.describe(&c)));
        }
    }
    let g = imports::python_package(&repo().join("clients/python/placedb"));
    for c in g.cycles() {
        bad.push(format!("clients/python/placedb: {}", g.describe(&c)));
    }
    assert!(
        bad.is_empty(),
        "{} import cycles; move what both sides need into a file below both (a parent module \
         re-exports its children; it does not define what they import):\n{}",
        bad.len(),
        bad.join("\n")
    );
}

#[test]
fn the_import_graph_sees_a_cycle() {
    // The rule's own check: two files that import each other, one through a re-export.
    let dir = tempfile::tempdir().unwrap();
    let w = |f: &str, t: &str| {
        let p = dir.path().join(f);
        std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        std::fs::write(p, t).unwrap();
    };
    w("lib.rs", "//! root\nmod a;\nmod b;\npub use b::Thing;\n");
    w("a.rs", "//! a\nuse crate::Thing;\npub struct A;\n");
    w("b.rs", "//! b\npub struct Thing(super::a::A);\nconst S: &str = \"crate::c::D\"; // crate::a\n");
    let g = imports::rust_crate(dir.path());
    let cycles: Vec<String> = g.cycles().iter().map(|c| g.describe(c)).collect();
    assert_eq!(cycles.len(), 1, "{cycles:?}");
    assert!(cycles[0].starts_with("a.rs, b.rs"), "{cycles:?}");
    w("b.rs", "//! b\npub struct Thing;\n");
    assert!(imports::rust_crate(dir.path()).cycles().is_empty());
}

#[test]
fn no_module_is_given_a_path() {
    let mut bad = Vec::new();
    for f in all(".rs") {
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if line.trim_start().starts_with("#[path") {
                bad.push(format!("{}:{}", rel(&f), i + 1));
            }
        }
    }
    assert!(
        bad.is_empty(),
        "drop `#[path]`: put the file where its module's name says (foo.rs's child in foo/child.rs):\n{}",
        bad.join("\n")
    );
}

/// Lines of the files under `prefix` (comments left out) that contain one of `words`.
fn naming(prefix: &str, words: &[&str]) -> Vec<String> {
    let mut bad = Vec::new();
    for f in all(".rs").into_iter().filter(|f| rel(f).starts_with(prefix)) {
        let text = std::fs::read_to_string(&f).unwrap();
        for (i, line) in text.lines().enumerate() {
            if line.trim_start().starts_with("//") {
                continue;
            }
            if let Some(w) = words.iter().find(|w| line.contains(*w)) {
                bad.push(format!("{}:{}: `{w}`", rel(&f), i + 1));
            }
        }
    }
    bad
}

/// Both faces stand on the shared adapter code (`api/{error,shared,snapshots,convert}`);
/// neither borrows from the other.
#[test]
fn rest_never_names_the_grpc_adapter() {
    let bad = naming("server/src/api/http", &["grpc::", "api::grpc"]);
    assert!(
        bad.is_empty(),
        "move what both faces need below them (server/src/api/shared.rs, snapshots.rs):\n{}",
        bad.join("\n")
    );
}

/// A live map is the map and nothing built on it: the engine, closures, the budget and
/// traffic keep their state in the map's typed feature slots (`LiveMap::feature`).
#[test]
fn the_live_map_names_nothing_built_on_it() {
    let bad = naming(
        "server/src/engine/live.rs",
        &["Engine", "closures::", "budget::", "traffic::", "ClosureBook", "BudgetBook", "Traffic"],
    );
    assert!(bad.is_empty(), "keep engine/live.rs below the features built on it:\n{}", bad.join("\n"));
}
