//! `placedb-cli bag`: ROS 2 bags in. `info` lists a bag's topics; `import` turns a
//! robot's recording into places through one Localize session, as the robot would have
//! sent them live (docs/ros2.md).

mod container;
mod import;
pub use import::ImportArgs;

use anyhow::Result;
use clap::Subcommand;
use placedb_client::Client;
use std::path::PathBuf;

#[derive(Subcommand)]
pub enum BagCmd {
    /// Topics, message types, counts, time span and storage of a bag.
    ///
    /// BAG is a rosbag2 folder (metadata.yaml with sqlite3 .db3 or MCAP files, split bags
    /// too) or a bare .mcap file. No ROS install is needed.
    ///
    /// Example: placedb-cli bag info ~/bags/rover_a
    Info {
        /// A rosbag2 folder or a bare .mcap file.
        bag: PathBuf,
        /// Print JSON instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// A robot's recording into a map: keyframes chosen by travel, each posed by the
    /// odometry (or /tf) interpolated at its header stamp, sent through Localize with
    /// add, so the map gets the places and loop closures the robot would have made live.
    ///
    /// Run it again, or after Ctrl-C, and nothing is stored twice. Several robots' bags
    /// into one map, one after another, give inter-robot closures and alignments.
    ///
    /// Example: placedb-cli bag import rover_a/ --map etna --robot rover-a --session day1
    Import(Box<ImportArgs>),
}

pub async fn import(client: &Client, a: Box<ImportArgs>) -> Result<()> {
    import::run(client, *a).await
}

fn stamp(ns: i64) -> String {
    format!("{}.{:09}", ns.div_euclid(1_000_000_000), ns.rem_euclid(1_000_000_000))
}

/// `bag info`: needs no server.
pub fn info(path: &std::path::Path, json: bool) -> Result<()> {
    let bag = container::Bag::open(path)?;
    if json {
        let v = serde_json::json!({
            "path": bag.path,
            "storage": bag.storage.name(),
            "files": bag.files,
            "start_ns": bag.span_ns.map(|s| s.0),
            "end_ns": bag.span_ns.map(|s| s.1),
            "messages": bag.topics.iter().map(|t| t.count).sum::<u64>(),
            "topics": bag.topics,
            "damage": bag.damage,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("bag:      {}", bag.path.display());
    println!(
        "storage:  {} ({} file{})",
        bag.storage.name(),
        bag.files.len(),
        if bag.files.len() == 1 { "" } else { "s" }
    );
    for f in &bag.files {
        let size = std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
        println!("          {} ({size} bytes)", f.display());
    }
    match bag.span_ns {
        Some((a, b)) => {
            println!("start:    {} s", stamp(a));
            println!("end:      {} s", stamp(b));
            println!("duration: {:.3} s", (b - a) as f64 / 1e9);
        }
        None => println!("duration: no messages"),
    }
    println!("messages: {}", bag.topics.iter().map(|t| t.count).sum::<u64>());
    if let Some(d) = &bag.damage {
        println!("damaged:  {d} (counts are of the messages before)");
    }
    let wide = bag.topics.iter().map(|t| t.name.len()).max().unwrap_or(5).max(5);
    let wide_type = bag.topics.iter().map(|t| t.msg_type.len()).max().unwrap_or(4).max(4);
    println!("{:<wide$}  {:<wide_type$}  {:>8}  format", "topic", "type", "count");
    for t in &bag.topics {
        println!("{:<wide$}  {:<wide_type$}  {:>8}  {}", t.name, t.msg_type, t.count, t.serialization);
    }
    Ok(())
}
