#!/usr/bin/env python3
"""A ROS 2 (rclpy) node sketch: loop-closure candidates from placedb for a SLAM frontend.

For a robot whose clouds or images and odometry are on ROS 2 topics, the ready-made bridge
is ``placedb-ros2`` (docs/ros2.md): it keyframes them, runs the encoders in the server and
publishes verified closures with both endpoints and covariance, and the map -> odom TF.
This sketch is for a frontend that computes its own global descriptors.

Copy it into your package and adapt the topics. It needs no ROS install to be read or
imported: the placedb part (:class:`LoopClosureDetector`) is plain Python, and rclpy and
the message packages are imported only in :func:`main`.

Wiring (standard messages only):
- ``odom`` (``nav_msgs/Odometry``): the robot's latest pose, stored with each keyframe;
- ``keyframe/descriptor`` (``std_msgs/Float32MultiArray``): one global descriptor per
  keyframe, from your place-recognition encoder;
- publishes ``loop_closure`` (``geometry_msgs/PoseStamped``): the pose of the best
  verified match in the shared map, for the back end to add a constraint.

Parameters: ``server`` (``127.0.0.1:50051``), ``token`` (a robot token; prefer the
``PLACEDB_TOKEN`` env var), ``map``, ``robot_id``, ``session_id``, ``channel``, ``k``,
``threshold`` (a hit is a loop closure when its score exceeds it; with no re-ranking
the score is minus the distance, so e.g. -0.2 means "cosine distance below 0.2").

    ros2 run my_pkg placedb_loop_closure --ros-args -p map:=etna -p robot_id:=rover_a
"""

from __future__ import annotations

import os
from typing import Optional, Sequence, Tuple

import numpy as np

import placedb


class LoopClosureDetector:
    """Sends each keyframe through one ``Localize`` session: queried against the map
    (the robot's own recent keyframes are skipped by the server), then stored, so the
    fleet's other robots and later sessions can close loops against it."""

    def __init__(
        self,
        client: placedb.Client,
        map: str,
        robot_id: str,
        session_id: str,
        *,
        channel: str = "",
        k: int = 5,
        threshold: float = -0.2,
    ) -> None:
        self.robot_id, self.session_id = robot_id, session_id
        # The keyframe's descriptor goes under the channel queried: by default the map's first.
        self.channel = channel or next(iter(client.get_map(map).channels))
        self.session = client.localize(map, k=k, channel=channel, threshold=threshold)

    def on_keyframe(
        self,
        stamp_ns: int,
        pose: Tuple[float, ...],
        descriptor: Sequence[float],
        vision: Optional[placedb.Features] = None,
    ) -> Tuple[int, Optional[placedb.Hit]]:
        """Stores the keyframe; returns (its place id, the best match or None)."""
        keyframe = placedb.Place(
            robot=self.robot_id,
            session=self.session_id,
            stamp_ns=stamp_ns,
            pose=pose,
            globals={self.channel: np.asarray(descriptor, dtype=np.float32)},
            vision=vision,
        )
        result = self.session.send(keyframe, add=True)
        best = next((h for h in result.hits if h.is_match), None)
        return result.place_id, best

    def close(self) -> None:
        self.session.close()


def main(args: Optional[Sequence[str]] = None) -> None:  # pragma: no cover - needs ROS 2
    try:
        import rclpy
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Odometry
        from rclpy.node import Node
        from std_msgs.msg import Float32MultiArray
    except ImportError as e:
        raise SystemExit(f"this node needs a ROS 2 environment (source /opt/ros/<distro>/setup.bash): {e}")

    class PlacedbLoopClosure(Node):  # type: ignore[misc]
        def __init__(self) -> None:
            super().__init__("placedb_loop_closure")
            p = {
                name: self.declare_parameter(name, default).value
                for name, default in [
                    ("server", "127.0.0.1:50051"), ("token", ""), ("map", "fleet"), ("robot_id", "rover_a"),
                    ("session_id", "run-1"), ("channel", ""), ("k", 5), ("threshold", -0.2),
                ]
            }  # fmt: skip
            token = os.environ.get("PLACEDB_TOKEN") or p["token"] or None
            self.client = placedb.Client(p["server"], token=token)
            self.detector = LoopClosureDetector(
                self.client, p["map"], p["robot_id"], p["session_id"],
                channel=p["channel"], k=int(p["k"]), threshold=float(p["threshold"]),
            )  # fmt: skip
            self.map = p["map"]
            self.pose: Tuple[float, ...] = (0.0, 0.0, 0.0)
            self.create_subscription(Odometry, "odom", self.on_odom, 10)
            self.create_subscription(Float32MultiArray, "keyframe/descriptor", self.on_descriptor, 10)
            self.pub = self.create_publisher(PoseStamped, "loop_closure", 10)

        def on_odom(self, msg: "Odometry") -> None:
            q, o = msg.pose.pose.position, msg.pose.pose.orientation
            self.pose = (q.x, q.y, q.z, o.w, o.x, o.y, o.z)

        def on_descriptor(self, msg: "Float32MultiArray") -> None:
            stamp = self.get_clock().now()
            try:
                place_id, best = self.detector.on_keyframe(stamp.nanoseconds, self.pose, msg.data)
            except placedb.Error as e:
                # A refused keyframe ends the session: log it and open a new one.
                self.get_logger().error(f"placedb: {e.code}: {e.message}")
                self.detector = LoopClosureDetector(
                    self.client, self.map, self.detector.robot_id, self.detector.session_id
                )
                return
            if best is None or best.pose is None:
                return
            self.get_logger().info(
                f"keyframe {place_id}: loop closure with place {best.place_id} of {best.robot_id} "
                f"(score {best.score:.3f})"
            )
            out = PoseStamped()
            out.header.stamp = stamp.to_msg()
            out.header.frame_id = best.pose.frame or "map"
            out.pose.position.x, out.pose.position.y, out.pose.position.z = best.pose[:3]
            o = out.pose.orientation
            o.w, o.x, o.y, o.z = best.pose[3:7]
            self.pub.publish(out)

    rclpy.init(args=args)
    node = PlacedbLoopClosure()
    try:
        rclpy.spin(node)
    finally:
        node.detector.close()
        node.client.close()
        node.destroy_node()
        rclpy.shutdown()


if __name__ == "__main__":
    main()
