//! Loop closures from the command line: list them, add a back end's own (JSON Lines of
//! `Closure`), follow their changes, and ask for a robot's alignment (docs/closures.md).

use anyhow::{Context, Result};
use clap::Subcommand;
use placedb_client::{pb, Client};
use std::io::BufRead;
use std::path::PathBuf;
use tokio_stream::StreamExt;

#[derive(Subcommand)]
pub enum ClosuresCmd {
    /// List a map's closures by seq, as JSON Lines.
    ///
    /// Example: placedb-cli closures list etna --state accepted --robot rover-b
    List {
        map: String,
        /// pending, accepted, rejected or revoked.
        #[arg(long)]
        state: Option<String>,
        /// Only closures with a place of this robot.
        #[arg(long)]
        robot: Option<String>,
    },
    /// Add closures from a JSON Lines file (one Closure per line: from_place, to_place,
    /// transform as 16 row-major values, optional covariance and inliers, source; "-"
    /// reads stdin); prints each id and state.
    Add { map: String, file: PathBuf },
    /// Print every closure change after --after-seq, then live ones, until interrupted.
    Watch {
        map: String,
        #[arg(long, default_value_t = 0)]
        after_seq: u64,
    },
    /// A robot's trajectory frame in the map frame, as JSON.
    Align {
        map: String,
        robot: String,
        #[arg(long, default_value = "")]
        session: String,
        /// The alignment local to this place of the trajectory.
        #[arg(long, default_value_t = 0)]
        near_place: u64,
    },
}

fn state(s: &str) -> Result<pb::ClosureState> {
    Ok(match s {
        "pending" => pb::ClosureState::ClosurePending,
        "accepted" => pb::ClosureState::ClosureAccepted,
        "rejected" => pb::ClosureState::ClosureRejected,
        "revoked" => pb::ClosureState::ClosureRevoked,
        _ => anyhow::bail!("--state {s:?}: give pending, accepted, rejected or revoked"),
    })
}

pub async fn run(client: &Client, cmd: ClosuresCmd) -> Result<()> {
    match cmd {
        ClosuresCmd::List { map, state: st, robot } => {
            let st = st.as_deref().map(state).transpose()?.map_or(0, |s| s as i32);
            let mut after_seq = 0;
            loop {
                let req = pb::ListClosuresRequest {
                    map: map.clone(),
                    robot_id: robot.clone().unwrap_or_default(),
                    state: st,
                    after_seq,
                    limit: 0,
                };
                let page = client.raw().list_closures(req).await?.into_inner().closures;
                let Some(last) = page.last() else { break };
                after_seq = last.seq;
                for c in &page {
                    println!("{}", serde_json::to_string(c)?);
                }
            }
            Ok(())
        }
        ClosuresCmd::Add { map, file } => {
            let reader: Box<dyn BufRead> = if file.as_os_str() == "-" {
                Box::new(std::io::stdin().lock())
            } else {
                let f = std::fs::File::open(&file).with_context(|| format!("reading {}", file.display()))?;
                Box::new(std::io::BufReader::new(f))
            };
            let mut closures = Vec::new();
            for (i, line) in reader.lines().enumerate() {
                let line = line?;
                if line.trim().is_empty() {
                    continue;
                }
                let c: pb::Closure = serde_json::from_str(&line).with_context(|| {
                    format!("line {}: not a Closure in JSON (from_place, to_place, transform)", i + 1)
                })?;
                closures.push(c);
            }
            let r = client.raw().add_closures(pb::AddClosuresRequest { map, closures }).await?.into_inner();
            for (id, s) in r.ids.iter().zip(&r.states) {
                let name = pb::ClosureState::try_from(*s).map_or("?", |s| s.as_str_name());
                println!("{id} {name}");
            }
            Ok(())
        }
        ClosuresCmd::Watch { map, after_seq } => {
            let mut stream =
                client.raw().watch_closures(pb::WatchClosuresRequest { map, after_seq }).await?.into_inner();
            while let Some(ev) = stream.next().await {
                println!("{}", serde_json::to_string(&ev?)?);
            }
            Ok(())
        }
        ClosuresCmd::Align { map, robot, session, near_place } => {
            let req = pb::GetAlignmentRequest { map, robot_id: robot, session_id: session, near_place };
            println!("{}", serde_json::to_string_pretty(&client.raw().get_alignment(req).await?.into_inner())?);
            Ok(())
        }
    }
}
