//! ROS 2 data as placedb reads it, with no ROS install: the CDR encoding of messages,
//! the message types a robot's keyframes come in (clouds, images, odometry, TF), and
//! poses in time, and keyframes made of them. Used by `placedb-cli bag` and the `placedb-ros2` bridge; pure
//! functions on bytes and slices, no I/O.

pub mod cdr;
pub mod cloud;
pub mod image;
pub mod keyframe;
pub mod msgs;
pub mod placedb_msgs;
pub mod poses;
