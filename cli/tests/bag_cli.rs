//! `placedb-cli bag info` as a user runs it, on the real ROS 2 recording in
//! `../shared/data/bags/tf_example`: the binary's JSON and its table. (Also what makes
//! `cargo test` build the `placedb-cli` binary that the Python suite drives.)

use std::path::Path;
use std::process::Command;

fn bag_info(args: &[&str]) -> String {
    let bag = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data/bags/tf_example");
    assert!(bag.exists(), "{} is missing: the shared data folder sits beside the repository", bag.display());
    let out =
        Command::new(env!("CARGO_BIN_EXE_placedb-cli")).args(["bag", "info"]).arg(&bag).args(args).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn bag_info_reads_the_real_recording_without_a_server() {
    let v: serde_json::Value = serde_json::from_str(&bag_info(&["--json"])).unwrap();
    assert_eq!(v["storage"], "sqlite3");
    assert_eq!(v["messages"], 518);
    assert_eq!(v["start_ns"], 1_714_741_164_111_822_142i64);
    let tf = v["topics"].as_array().unwrap().iter().find(|t| t["name"] == "/tf").unwrap();
    assert_eq!((tf["type"].as_str(), tf["count"].as_u64()), (Some("tf2_msgs/msg/TFMessage"), Some(517)));
    let table = bag_info(&[]);
    assert!(table.contains("duration: 51.685 s") && table.contains("/tf_static"), "{table}");
}
