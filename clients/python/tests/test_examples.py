"""The examples run as written: the plain script end to end, the ROS 2 node's placedb
part without ROS (rclpy is imported only in its main())."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
from conftest import Server

import placedb

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


def test_quickstart_script(server: Server) -> None:
    env = {**os.environ, "PLACEDB_MAP": "example_quickstart"}
    env.pop("PLACEDB_TOKEN", None)
    out = subprocess.run(
        [sys.executable, str(EXAMPLES / "quickstart.py"), server.grpc],
        env=env, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    ids = next(line for line in lines if line.startswith("added 50 places"))
    first = int(ids.split("ids ")[1].split("..")[0])
    # Keyframe 20 is the one revisited; RANSAC verifies it.
    assert any(line.startswith(f"re-ranked: place {first + 20} ") and "match=True" in line for line in lines), out.stdout
    assert "refused as expected: INVALID_ARGUMENT: places[0].global_descriptors" in out.stdout
    assert sum(line.startswith("event seq ") for line in lines) == 5
    assert lines[-1] == "deleted 10 places; 40 left"


def test_ros2_node_detector_without_ros(client: placedb.Client) -> None:
    spec = importlib.util.spec_from_file_location("ros2_node", EXAMPLES / "ros2_node.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert "rclpy" not in sys.modules, "reading the sketch must not need ROS"

    rng = np.random.default_rng(21)
    client.create_map("example_ros2", channels={"umf": (32, "cosine")})
    route = [rng.normal(size=32) for _ in range(10)]
    a = mod.LoopClosureDetector(client, "example_ros2", "rover_a", "a-1", threshold=-0.2)
    stored = [a.on_keyframe(i * 10**9, (float(i), 0.0, 0.0), d) for i, d in enumerate(route)]
    assert all(best is None for _, best in stored), "nothing to close a loop with yet"
    a.close()
    b = mod.LoopClosureDetector(client, "example_ros2", "rover_b", "b-1", threshold=-0.2)
    place_id, best = b.on_keyframe(10**12, (6.1, 0.2, 0.0), route[6] + 0.05 * rng.normal(size=32))
    b.close()
    assert place_id not in (0, *(pid for pid, _ in stored))
    assert best is not None and best.is_match
    assert (best.place_id, best.robot_id) == (stored[6][0], "rover_a")
    assert best.pose is not None and best.pose.x == 6.0
