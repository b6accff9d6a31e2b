"""`placedb-cli localize --defer` through the real server (docs/budget.md): a robot's keyframes
from a JSON Lines file go without their LiDAR features; the CLI uploads exactly the ones the
server asks for, prints each answer and verified pair, and reports the bytes it sent."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import numpy as np
from google.protobuf import json_format

import placedb
from conftest import Server, built

LD = 16


def _revisit(pts: np.ndarray, yaw: float, t: np.ndarray) -> np.ndarray:
    """The landmarks as seen from a pose turned by `yaw` and moved by `t`: q = Rᵀ (p − t)."""
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return (pts - t) @ rot


def test_the_cli_uploads_only_what_the_server_asks_for(server: Server, client: placedb.Client, map_name: str,
                                                       tmp_path: Path) -> None:
    rng = np.random.default_rng(25)
    client.create_map(map_name, channels={"g": (4, "l2")}, lidar=(LD, 3),
                      defaults={"threshold": 20.0},
                      budget=placedb.BandwidthBudget(verifications_per_period=1, period_s=0.1))
    # Robot a's place, with its features, is already in the map.
    pts = rng.uniform(-20, 20, size=(50, 3)) * [1, 1, 0.1]
    desc = rng.normal(size=(50, LD)).astype(np.float32)
    g = rng.normal(size=4)
    [a1] = client.add_places(map_name, [placedb.Place(robot="a", stamp_ns=1, pose=(0.0, 0.0, 0.0),
                                                      globals={"g": g}, lidar=(pts, desc))])
    # Robot b: a revisit of a1, then three keyframes elsewhere.
    lines = []
    for i in range(4):
        kp = _revisit(pts, 0.4, np.array([1.5, -1.0, 0.0])) if i == 0 else rng.uniform(-20, 20, size=(50, 3))
        d = desc + rng.normal(scale=0.01, size=desc.shape) if i == 0 else rng.normal(size=(50, LD))
        p = placedb.pb.Place(robot_id="b", stamp_ns=10**9 * (i + 1),
                             pose=placedb.pb.Pose(x=float(i), qw=1.0),
                             global_descriptors={"g": placedb.pb.Vector(values=(g + 0.01 if i == 0 else g + 5 + i).tolist())},
                             lidar=placedb.pb.LocalFeatures(keypoints=kp.astype(np.float32).ravel().tolist(),
                                                            descriptors=np.asarray(d, np.float32).ravel().tolist()))
        lines.append(json_format.MessageToJson(p, indent=None))
    keyframes = tmp_path / "b.jsonl"
    keyframes.write_text("\n".join(lines) + "\n")

    cli = built("PLACEDB_CLI", "placedb-cli", "placedb-cli")
    run = subprocess.run([str(cli), "--server", server.grpc, "localize", map_name, str(keyframes), "--defer",
                          "--k", "1", "--linger-s", "3"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    out = [json.loads(line) for line in run.stdout.splitlines()]
    answers = [r for r in out if "place_id" in r]
    verified = [r for r in out if "for_place" in r and "place_id" not in r]
    assert len(answers) == 4, run.stdout
    b1 = int(answers[0]["place_id"])
    by_keyframe = {int(r["for_place"]): r["hits"][0] for r in verified}
    assert by_keyframe[b1].get("is_match") is True and int(by_keyframe[b1]["place_id"]) == a1, run.stdout
    assert not any(h.get("is_match") for k, h in by_keyframe.items() if k != b1), "only the revisit verifies"
    # Every place the server asked for was uploaded, and only those: the rest stay
    # deferred on the server and held back by the CLI.
    asked = int(run.stderr.split(" requests answered")[0].rsplit(", ", 1)[1])
    held = int(run.stderr.split(" places still held back")[0].rsplit("; ", 1)[1])
    deferred = [client.get_place(map_name, int(r["place_id"])).locals_deferred for r in answers]
    assert deferred[0] is False, "b1's pair was verified, so its features are in"
    assert (asked, held) == (deferred.count(False), deferred.count(True)), run.stderr
    assert f"{len(verified)} verified results" in run.stderr, run.stderr
