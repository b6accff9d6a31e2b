# A loop closure placedb verified: keyframe 0 (a robot's keyframe that found the revisit)
# seen again in keyframe 1 (a place already in the map, of the same or another robot).
# Field names follow Swarm-SLAM's InterRobotLoopClosure and PoseGraphEdge; the covariance
# is Kimera-Multi's pose_graph_tools_msgs/PoseGraphEdge's. Published by placedb-ros2
# (docs/ros2.md) once per state change of the closure, reliable and transient local.

uint8 PENDING=1
uint8 ACCEPTED=2
uint8 REJECTED=3
uint8 REVOKED=4

# stamp: when placedb-ros2 published it; frame_id: the placedb map.
std_msgs/Header header
# The closure's id in the map: the same for every state change of one closure.
uint64 id
uint8 state
# Why it is in its state, for people.
string reason

string robot0_id
string robot0_session_id
# placedb's place id of the keyframe, and its sensor message's header stamp.
uint64 robot0_keyframe_id
builtin_interfaces/Time robot0_stamp

string robot1_id
string robot1_session_id
uint64 robot1_keyframe_id
builtin_interfaces/Time robot1_stamp

# Keyframe 0's sensor frame in keyframe 1's sensor frame (x1 = measurement * x0).
geometry_msgs/Pose measurement
# Of the measurement, in keyframe 0's frame (a right perturbation, as gtsam's Pose3),
# row-major over (x, y, z, rot x, rot y, rot z): the order of geometry_msgs' covariances.
float64[36] covariance
# The square roots of its diagonal, same order (PoseGraphEdge.noise_std).
float64[6] noise_std
# RANSAC inliers of the verification (0 for a back end's own closure).
uint32 inliers
# "localize", "query", or the back end that added it.
string source
