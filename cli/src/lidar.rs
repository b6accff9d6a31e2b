//! LiDAR from the command line: a map whose channel a Scan Context encoder fills, places
//! added one per cloud file, and queries by cloud (`placedb_client::clouds` reads .npy,
//! .pcd, .ply and .las).

use anyhow::{bail, Context, Result};
use placedb_client::{pb, Client};
use std::path::{Path, PathBuf};

/// Channel `name` (dim 0: the encoder's 20 × 60) filled by Scan Context encoder `name`,
/// which also fills the LiDAR features (FPFH; a LiDAR schema left at 0 / 0 the server
/// sets to 33 / 3).
pub fn scan_context(schema: &mut pb::MapSchema, name: &str) {
    let mut channel = placedb_client::channel(name, 0, pb::Metric::L2);
    channel.encoder = name.to_string();
    schema.channels.push(channel);
    schema.lidar_encoders.push(pb::LidarEncoder {
        name: name.to_string(),
        kind: pb::LidarEncoderKind::LidarScanContext as i32,
        local_features: true,
        ..Default::default()
    });
}

pub fn read(path: &Path) -> Result<pb::PointCloud> {
    placedb_client::clouds::read(path).map_err(anyhow::Error::msg)
}

/// Adds one place per cloud file, `batch` files per request; prints `file id` lines.
pub async fn add(
    client: &Client,
    map: &str,
    files: &[PathBuf],
    robot: &str,
    session: &str,
    batch: usize,
) -> Result<()> {
    if files.is_empty() {
        bail!("give at least one cloud file (.npy, .pcd, .ply or .las)");
    }
    for chunk in files.chunks(batch.max(1)) {
        let places = chunk
            .iter()
            .map(|f| {
                Ok(pb::Place {
                    robot_id: robot.to_string(),
                    session_id: session.to_string(),
                    cloud: Some(read(f)?),
                    ..Default::default()
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let first = chunk[0].display().to_string();
        let ids = client.add_places(map, places).await.with_context(|| format!("adding the batch from {first}"))?.ids;
        for (f, id) in chunk.iter().zip(ids) {
            println!("{} {id}", f.display());
        }
    }
    Ok(())
}
