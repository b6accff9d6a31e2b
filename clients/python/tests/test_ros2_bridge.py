"""``placedb-ros2`` against Eclipse Cyclone DDS, a DDS that ROS 2 ships as an rmw (PyPI
``cyclonedds``): the robot is played by Cyclone publishers with the ROS 2 message types
declared in IDL as rosidl would generate them, and Cyclone subscribers read what the
bridge (RustDDS) publishes. Rover a's bag is imported first; rover b drives live: its
scans and odometry (its frame shifted by (-10, -5)) go out on ROS 2 topics, and the test
receives ``placedb_msgs/LoopClosure`` messages (an ACCEPTED one with both endpoints) and the
``map -> b/odom`` TF with b's true offset."""


import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

import placedb
from conftest import REPO, Server, built

cy = pytest.importorskip("cyclonedds", reason="pip install cyclonedds (scripts/test-python does)")
pytest.importorskip("rosbags", reason="pip install rosbags (scripts/test-python does)")
from cyclonedds.core import Policy, Qos  # noqa: E402
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.idl import IdlStruct  # noqa: E402
from cyclonedds.idl.types import array, float64, int32, sequence, uint8, uint32, uint64  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402
from cyclonedds.util import duration  # noqa: E402

sys.path.insert(0, str(REPO / "tools" / "ros2"))
import ros2_bags as rb  # noqa: E402


# ---- ROS 2 message types in IDL, as rosidl generates them (type names `pkg::msg::dds_::Name_`) ----


@dataclass
class Time(IdlStruct, typename="builtin_interfaces::msg::dds_::Time_"):
    sec: int32
    nanosec: uint32


@dataclass
class Header(IdlStruct, typename="std_msgs::msg::dds_::Header_"):
    stamp: Time
    frame_id: str


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs::msg::dds_::Vector3_"):
    x: float64
    y: float64
    z: float64


@dataclass
class Quaternion(IdlStruct, typename="geometry_msgs::msg::dds_::Quaternion_"):
    x: float64
    y: float64
    z: float64
    w: float64


@dataclass
class Pose(IdlStruct, typename="geometry_msgs::msg::dds_::Pose_"):
    position: Vector3
    orientation: Quaternion


@dataclass
class PoseWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::PoseWithCovariance_"):
    pose: Pose
    covariance: array[float64, 36]


@dataclass
class Twist(IdlStruct, typename="geometry_msgs::msg::dds_::Twist_"):
    linear: Vector3
    angular: Vector3


@dataclass
class TwistWithCovariance(IdlStruct, typename="geometry_msgs::msg::dds_::TwistWithCovariance_"):
    twist: Twist
    covariance: array[float64, 36]


@dataclass
class Odometry(IdlStruct, typename="nav_msgs::msg::dds_::Odometry_"):
    header: Header
    child_frame_id: str
    pose: PoseWithCovariance
    twist: TwistWithCovariance


@dataclass
class PointField(IdlStruct, typename="sensor_msgs::msg::dds_::PointField_"):
    name: str
    offset: uint32
    datatype: uint8
    count: uint32


@dataclass
class PointCloud2(IdlStruct, typename="sensor_msgs::msg::dds_::PointCloud2_"):
    header: Header
    height: uint32
    width: uint32
    fields: sequence[PointField]
    is_bigendian: bool
    point_step: uint32
    row_step: uint32
    data: sequence[uint8]
    is_dense: bool


@dataclass
class Transform(IdlStruct, typename="geometry_msgs::msg::dds_::Transform_"):
    translation: Vector3
    rotation: Quaternion


@dataclass
class TransformStamped(IdlStruct, typename="geometry_msgs::msg::dds_::TransformStamped_"):
    header: Header
    child_frame_id: str
    transform: Transform


@dataclass
class TFMessage(IdlStruct, typename="tf2_msgs::msg::dds_::TFMessage_"):
    transforms: sequence[TransformStamped]


@dataclass
class LoopClosure(IdlStruct, typename="placedb_msgs::msg::dds_::LoopClosure_"):
    """ros/placedb_msgs/msg/LoopClosure.msg, field by field."""

    header: Header
    id: uint64
    state: uint8
    reason: str
    robot0_id: str
    robot0_session_id: str
    robot0_keyframe_id: uint64
    robot0_stamp: Time
    robot1_id: str
    robot1_session_id: str
    robot1_keyframe_id: uint64
    robot1_stamp: Time
    measurement: Pose
    covariance: array[float64, 36]
    noise_std: array[float64, 6]
    inliers: uint32
    source: str


def time_of(ns: int) -> Time:
    return Time(ns // 10**9, ns % 10**9)


def odometry(ns: int, x: float, y: float) -> Odometry:
    zero = Vector3(0.0, 0.0, 0.0)
    pose = Pose(Vector3(x, y, 0.0), Quaternion(0.0, 0.0, 0.0, 1.0))
    return Odometry(Header(time_of(ns), "b/odom"), "base_link", PoseWithCovariance(pose, [0.0] * 36),
                    TwistWithCovariance(Twist(zero, zero), [0.0] * 36))  # fmt: skip


def cloud(ns: int, pts: np.ndarray) -> PointCloud2:
    fields = [PointField(n, 4 * i, 7, 1) for i, n in enumerate("xyz")]
    data = np.asarray(pts, dtype="<f4").tobytes()
    return PointCloud2(Header(time_of(ns), "base_link"), 1, len(pts), fields, False, 12, 12 * len(pts),
                       list(data), False)  # fmt: skip


def test_the_bridge_talks_to_cyclone_dds(server: Server, client: placedb.Client, map_name: str, tmp_path: Path) -> None:
    client.create_map(map_name, channels={"scan": (0, "l2", "sc")},
                      lidar_encoders=[placedb.LidarEncoder(name="sc", local_features=True)], closures={},
                      defaults={"threshold": 8.0})  # fmt: skip
    rng = np.random.default_rng(11)
    terrain = rb.Terrain(rng)
    stops = [(-105.0 + 30.0 * i, 0.0, 0.0) for i in range(8)]
    bag_a, _ = rb.drive(terrain, rng, stops)
    path = bag_a.write(tmp_path / "rover_a", "mcap")
    cli = built("PLACEDB_CLI", "placedb-cli", "placedb-cli")
    subprocess.run([str(cli), "--server", server.grpc, "bag", "import", str(path), "--map", map_name, "--robot", "a",
                    "--session", "s"], check=True, capture_output=True, timeout=300)  # fmt: skip
    assert client.get_map(map_name).place_count == 8

    domain = 201 + os.getpid() % 30
    bridge_bin = built("PLACEDB_ROS2", "placedb-ros2", "placedb-ros2")
    bridge = subprocess.Popen(
        [str(bridge_bin), "--server", server.grpc, "--map", map_name, "--robot", "b", "--session", "s",
         "--domain-id", str(domain), "--cloud-topic", "/b/points", "--odom-topic", "/b/odom", "--odom-frame", "b/odom",
         "--k", "3", "--tf-period-s", "0.2"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert bridge.stdout is not None
        ready = bridge.stdout.readline()
        assert "placedb-ros2 ready" in ready, (ready, bridge.stderr.read() if bridge.poll() is not None else "")
        dp = DomainParticipant(domain)
        cdr1 = Policy.DataRepresentation(use_cdrv0_representation=True)
        sensor = Qos(Policy.Reliability.BestEffort, Policy.History.KeepLast(5), cdr1)
        latched = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.Durability.TransientLocal,
                      Policy.History.KeepLast(1000), cdr1)  # fmt: skip
        tfq = Qos(Policy.Reliability.Reliable(duration(seconds=1)), Policy.History.KeepLast(100), cdr1)
        points = DataWriter(dp, Topic(dp, "rt/b/points", PointCloud2), qos=sensor)
        odom = DataWriter(dp, Topic(dp, "rt/b/odom", Odometry), qos=sensor)
        closures = DataReader(dp, Topic(dp, "rt/placedb/closures", LoopClosure), qos=latched)
        tf = DataReader(dp, Topic(dp, "rt/tf", TFMessage), qos=tfq)

        # Robot b: the same route 0.5 m aside, its odometry frame the world shifted by
        # (-10, -5). Each scan again until the server has it (best effort may drop one;
        # the same message again is the same keyframe, stored once).
        t0 = 1_800_000_000 * 10**9
        for k, (x, y, _) in enumerate(stops[1:], start=1):
            q = (x + 0.4, y + 0.5)
            ns = t0 + k * 5 * 10**9
            msg = cloud(ns, terrain.scan(rng, q[0], q[1], 0.0))
            deadline = time.monotonic() + 90
            while client.get_map(map_name).place_count < 8 + k:
                for dt in (-5 * 10**8, 0, 5 * 10**8):
                    odom.write(odometry(ns + dt, q[0] - 10.0, q[1] - 5.0))
                points.write(msg)
                assert time.monotonic() < deadline, f"scan {k} never reached the server"
                time.sleep(0.2)
        assert client.get_map(map_name).place_count == 15

        accepted = None
        deadline = time.monotonic() + 90
        while accepted is None:
            assert time.monotonic() < deadline, "no ACCEPTED closure arrived"
            for c in closures.take(N=100):
                if c.state == 2:
                    accepted = c
            time.sleep(0.1)
        assert (accepted.robot0_id, accepted.robot1_id) == ("b", "a"), accepted
        m = accepted.measurement.position
        assert abs(m.x - 0.4) < 0.3 and abs(m.y - 0.5) < 0.3, accepted
        assert accepted.inliers > 0 and accepted.covariance[0] > 0 and accepted.noise_std[0] > 0

        offset = None
        while offset is None:
            assert time.monotonic() < deadline, "no map -> b/odom TF arrived"
            for msg in tf.take(N=100):
                for t in msg.transforms:
                    if t.child_frame_id == "b/odom" and t.header.frame_id == "map":
                        offset = (t.transform.translation.x, t.transform.translation.y)
            time.sleep(0.1)
        assert abs(offset[0] - 10.0) < 0.5 and abs(offset[1] - 5.0) < 0.5, offset
    finally:
        bridge.terminate()
        try:
            bridge.wait(timeout=30)
        except subprocess.TimeoutExpired:
            bridge.kill()
