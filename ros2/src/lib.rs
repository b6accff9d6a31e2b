//! The live ROS 2 bridge as a library: DDS endpoints in ROS 2's naming and QoS
//! (`dds`), and the loop that turns a robot's topics into a Localize session and its
//! closures and alignment back into ROS messages (`bridge`). The `placedb-ros2` binary
//! parses [`Args`] and runs it; the end-to-end test drives it over real DDS.

pub mod bridge;
pub mod dds;

use clap::Parser;

/// Live ROS 2 bridge: a robot's sensor and odometry topics in, loop closures and its
/// map → odom TF out.
///
/// Example: placedb-ros2 --map moon --robot rover-b --session day1 --cloud-topic /rover_b/points
///            --odom-topic /rover_b/odom --odom-frame rover_b/odom
#[derive(Parser, Debug, Clone)]
#[command(name = "placedb-ros2", version)]
pub struct Args {
    /// gRPC address of the placedb server.
    #[arg(long, env = "PLACEDB_SERVER", default_value = "127.0.0.1:50051")]
    pub server: String,
    /// Token (a robot's or admin) when the server has auth on.
    #[arg(long, env = "PLACEDB_TOKEN", hide_env_values = true)]
    pub token: Option<String>,
    /// The map (it must exist, with LiDAR encoders for clouds or image encoders for images).
    #[arg(long)]
    pub map: String,
    #[arg(long)]
    pub robot: String,
    #[arg(long)]
    pub session: String,
    /// ROS domain id (as ROS_DOMAIN_ID).
    #[arg(long, env = "ROS_DOMAIN_ID", default_value_t = 0)]
    pub domain_id: u16,
    /// sensor_msgs/msg/PointCloud2 topic.
    #[arg(long)]
    pub cloud_topic: Option<String>,
    /// sensor_msgs/msg/Image topic (or CompressedImage with --compressed).
    #[arg(long)]
    pub image_topic: Option<String>,
    /// The image topic carries sensor_msgs/msg/CompressedImage.
    #[arg(long)]
    pub compressed: bool,
    /// nav_msgs/msg/Odometry topic: the robot's pose.
    #[arg(long, default_value = "/odom")]
    pub odom_topic: String,
    /// Static transforms for the sensor's extrinsic.
    #[arg(long, default_value = "/tf_static")]
    pub tf_static_topic: String,
    /// Where the closures go (placedb_msgs/msg/LoopClosure, reliable, transient local).
    #[arg(long, default_value = "/placedb/closures")]
    pub closures_topic: String,
    /// Where the alignment goes (tf2_msgs/msg/TFMessage).
    #[arg(long, default_value = "/tf")]
    pub tf_topic: String,
    /// Parent frame of the alignment's TF.
    #[arg(long, default_value = "map")]
    pub map_frame: String,
    /// Child frame of the alignment's TF (default: the odometry's header frame).
    #[arg(long)]
    pub odom_frame: Option<String>,
    #[command(flatten)]
    pub keyframes: placedb_ros::keyframe::KeyframeFlags,
    /// Keyframes in flight on the Localize stream at most; a sensor message that would
    /// make one more is skipped (the robot goes on; the next keyframe comes later).
    #[arg(long, default_value_t = 4)]
    pub window: usize,
    /// How long a sensor message waits for odometry past its stamp, in milliseconds.
    #[arg(long, default_value_t = 1000)]
    pub pose_wait_ms: u64,
    /// Seconds between re-publications of the alignment's TF.
    #[arg(long, default_value_t = 1.0)]
    pub tf_period_s: f64,
}
