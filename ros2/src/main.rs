//! `placedb-ros2`: a robot's live ROS 2 topics into a shared placedb map, with no ROS
//! install. It subscribes the robot's cloud (or image) topic, its odometry and
//! /tf_static over DDS, picks keyframes by travel as `placedb-cli bag import` does,
//! runs one Localize session, and publishes each verified loop closure (and every
//! later state change of it) as `placedb_msgs/msg/LoopClosure`, and the robot's
//! alignment to the map frame as a TF once it is ALIGNED (docs/ros2.md).

use anyhow::Result;
use clap::Parser;
use placedb_ros2::{bridge, Args};

#[tokio::main]
async fn main() -> Result<()> {
    let args = Args::parse();
    if args.cloud_topic.is_some() == args.image_topic.is_some() {
        anyhow::bail!("give --cloud-topic or --image-topic (one sensor per bridge)");
    }
    bridge::run(args).await
}
