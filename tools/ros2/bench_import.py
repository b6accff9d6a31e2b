"""Bag import against the server's own encode rate, same clouds, same run (issue #32).

Writes two robots' bags (MCAP and sqlite3) of N scans each with ``ros2_bags.py``, starts
the real server on a temporary data directory, and measures:

* ``encode``: the server's own rate for these clouds: each scan sent once as a place
  with its cloud (``AddPlaces``, one place per call, as a robot sends keyframes), so the
  server runs Scan Context + FPFH and stores it;
* ``import``: ``placedb-cli bag import`` of both bags into one map (decode, interpolate,
  Localize: query + RANSAC on k candidates + add + closures), keyframes/s wall-clock, and
  the CLI's own CPU time per keyframe (what the importer itself costs).

    python3 tools/ros2/bench_import.py --scans 40 --points 20000 [--release]

Needs ``pip install rosbags numpy`` and the placedb client (``clients/python``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "clients" / "python" / "tests"))

import ros2_bags as rb  # noqa: E402
from conftest import Server  # noqa: E402

import placedb  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scans", type=int, default=40)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--release", action="store_true", help="use target/release binaries")
    a = ap.parse_args()
    profile = "release" if a.release else "debug"
    os.environ.setdefault("PLACEDB_BIN", str(REPO / "target" / profile / "placedb"))
    cli = REPO / "target" / profile / "placedb-cli"
    work = Path(tempfile.mkdtemp(prefix="bench-import-"))
    rng = np.random.default_rng(32)
    terrain = rb.Terrain(rng)
    xs = np.linspace(-140, 140, a.scans)
    stops_a = [(float(x), 0.0, 0.0) for x in xs]
    stops_b = [(x + 0.4, 0.5, 0.0) for x, _, _ in stops_a]
    clouds = []
    bags = []
    for name, stops, storage, offset in (("a", stops_a, "mcap", (0.0, 0.0)), ("b", stops_b, "sqlite3", (10.0, 5.0))):
        bag = rb.BagWriter()
        t = rb.T0 + (0 if name == "a" else 3600 * 10**9)
        for k, (x, y, yaw) in enumerate(stops):
            ns = t + k * 2 * 10**9
            for dt in (-10**9 // 2, 0, 10**9 // 2):
                bag.add("/odom", rb.odometry(ns + dt, (x - offset[0], y - offset[1], 0.0), yaw), ns + dt)
            pts = terrain.scan(rng, x, y, yaw, n=a.points)
            clouds.append(pts)
            bag.add("/points", rb.point_cloud2(ns, "base_link", pts, rb.Layout()), ns)
        bags.append((name, bag.write(work / f"rover_{name}", storage)))
    server = Server(work / "data")
    c = placedb.Client(server.grpc, timeout=600)
    enc = placedb.LidarEncoder(name="sc", local_features=True)
    c.create_map("direct", channels={"scan": (0, "l2", "sc")}, lidar_encoders=[enc])
    c.create_map("bags", channels={"scan": (0, "l2", "sc")}, lidar_encoders=[enc], closures={},
                 defaults={"threshold": 8.0})  # fmt: skip
    t = time.perf_counter()
    for i, pts in enumerate(clouds):
        c.add_places("direct", [placedb.Place(robot="x", stamp_ns=i + 1, cloud=pts)])
    encode_s = time.perf_counter() - t
    out = {"scans": len(clouds), "points": a.points, "profile": profile,
           "encode_places_per_s": len(clouds) / encode_s}  # fmt: skip
    total_kf, total_wall, total_cpu, closures = 0, 0.0, 0.0, 0
    for name, path in bags:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        run = subprocess.run([str(cli), "--server", server.grpc, "bag", "import", str(path), "--map", "bags", "--robot",
                              name, "--session", "s", "--k", "3"], capture_output=True, text=True, check=True)  # fmt: skip
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        summary = json.loads(run.stdout.splitlines()[-1])["summary"]
        total_kf += summary["stored"]
        total_wall += wall
        total_cpu += cpu
        closures += summary["closures"]
    al = c.alignment("bags", "b", "s")
    out.update({
        "import_keyframes": total_kf,
        "import_keyframes_per_s": total_kf / total_wall,
        "importer_cpu_ms_per_keyframe": 1000 * total_cpu / max(total_kf, 1),
        "importer_cpu_share_of_wall": total_cpu / total_wall,
        "closures_recorded": closures,
        "accepted": sum(1 for x in c.all_closures("bags") if x.state == "accepted"),
        "alignment_state": al.state,
        "alignment_error_m": None if al.transform is None else float(np.hypot(al.transform[0, 3] - 10.0, al.transform[1, 3] - 5.0)),
    })
    c.close()
    server.stop()
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
