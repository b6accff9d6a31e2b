"""Evaluation scenes for LiDAR place recognition (#34): several worlds and sensors, one
protocol, ground truth from the simulator.

Why more than `terrain.py`'s one world: a ranking tuned on one terrain can lose on the
next (#34's own finding was that FPFH inlier counts re-order candidates worse than Scan
Context on unstructured ground). Each scene here is a database route driven once and
query revisits at a random point of it, 0-5 m to either side and at any heading, which is
what a second robot (or a later lap) gives.

Scenes (``--scene``, several allowed; default all):

* ``moon``     terrain A: ``skimage.data.moon()`` as a height field with boulders and
               outcrops (terrain.py's world), 32 beams.
* ``craters``  terrain B: a synthetic cratered plain (seeded crater rims and bowls on fBm
               roughness) with a tenth of the rocks: low texture, as a mare or a desert.
* ``urban``    structured: flat streets between blocks of buildings, parked cars, poles.
* ``noisy``    terrain A with 6 cm range noise and 30 % dropout.
* ``beams16``  terrain A seen by a 16-beam sensor (-15..+15 deg, 1800 steps).
* ``beams64``  terrain A seen by a 64-beam sensor (-25..+15 deg, 2048 steps).
* ``occluded`` terrain A; each query has a 100 deg wedge of its scan blocked (a vehicle
               parked beside the sensor) at a random bearing.

Each scene folder holds terrain.py's layout (``scans/NNNN.npy``, ``meta.json`` with robot
``db`` or ``q``, ``params.json``) and, for ``placedb-cli eval``, ``database.pb`` and
``queries.pb`` (length-delimited ``placedb.v1.Place`` messages carrying the cloud and
the true pose) beside ``schema.json`` (one Scan Context channel with FPFH features).

CLI: ``python tools/lidar/scenes.py --out /tmp/scenes [--scene moon --scene urban]
[--queries 40] [--seed 34]``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

import terrain as tr

SCENES = ("moon", "craters", "urban", "noisy", "beams16", "beams64", "occluded")
EXTENT_CELLS = 1023  # fine grid of 0.25 m: 255.5 m square, as terrain A


def _route(extent: float, rng: np.random.Generator, urban: bool) -> np.ndarray:
    """The database route as a dense closed polyline: a wobbly loop on the terrains, a
    rectangle along two streets in the city."""
    c = extent / 2
    if urban:
        a, b = 60.0, 45.0
        corners = np.array([[c - a, c - b], [c + a, c - b], [c + a, c + b], [c - a, c + b], [c - a, c - b]])
        return np.concatenate([np.linspace(p, q, 1200, endpoint=False) for p, q in zip(corners, corners[1:])])
    th = np.linspace(0, 2 * np.pi, 4000)
    ph = rng.uniform(0, 2 * np.pi, 2)
    r = 55.0 + 8.0 * np.sin(3 * th + ph[0]) + 5.0 * np.cos(2 * th + ph[1])
    return c + r[:, None] * np.stack([np.cos(th), np.sin(th)], -1)


def _band(path: np.ndarray, half_width: float) -> np.ndarray:
    """Points covering the strip within ``half_width`` of the path (kept free of rocks)."""
    tan = np.gradient(path, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    normal = np.stack([tan[:, 1], -tan[:, 0]], -1)
    return np.concatenate([path + o * normal for o in np.arange(-half_width, half_width + 0.01, 1.0)])


def _craters(rng: np.random.Generator) -> np.ndarray:
    """Terrain B at the base 0.5 m grid: fBm roughness plus ~120 seeded craters (a bowl
    and a raised rim, Pike's depth ~0.2 x diameter, capped)."""
    from scipy import ndimage

    n = (EXTENT_CELLS + 1) // 2
    h = np.zeros((n, n))
    for octave, amp in ((64, 2.5), (16, 0.8), (4, 0.15)):
        h += amp * ndimage.zoom(rng.normal(0, 1, (n // octave + 2, n // octave + 2)), octave, order=3)[:n, :n]
    yy, xx = np.mgrid[0:n, 0:n] * 0.5
    for _ in range(120):
        cx, cy = rng.uniform(0, n * 0.5, 2)
        radius = rng.uniform(2.0, 18.0)
        depth = min(0.2 * 2 * radius, 4.0) * rng.uniform(0.4, 1.0)
        d = np.hypot(xx - cx, yy - cy) / radius
        bowl = np.where(d < 1, depth * (d**2 - 1), 0.0)
        rim = 0.25 * depth * np.exp(-((d - 1) / 0.25) ** 2)
        h += bowl + rim
    return ndimage.gaussian_filter(h, 1.0)


def _stamp(fine: np.ndarray, x: float, y: float, r: float, r2: float, angle: float, top: float, box: bool) -> None:
    n = fine.shape[0]
    lo = np.maximum((np.array([y, x]) - 1.5 * max(r, r2)) / tr.FINE_CELL_M, 0).astype(int)
    hi = np.minimum((np.array([y, x]) + 1.5 * max(r, r2)) / tr.FINE_CELL_M + 2, n).astype(int)
    yy, xx = np.mgrid[lo[0]:hi[0], lo[1]:hi[1]] * tr.FINE_CELL_M
    dx, dy = xx - x, yy - y
    if box:
        ca, sa = np.cos(angle), np.sin(angle)
        inside = (np.abs(ca * dx + sa * dy) <= r) & (np.abs(-sa * dx + ca * dy) <= r2)
    else:
        inside = dx * dx + dy * dy <= r * r
    win = fine[lo[0]:hi[0], lo[1]:hi[1]]
    win[inside] = np.maximum(win[inside], top)


def _upsample(base: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    idx = np.arange(EXTENT_CELLS) / 2.0
    return ndimage.map_coordinates(base, np.meshgrid(idx, idx, indexing="ij"), order=1)


def _rocks(fine: np.ndarray, clear: np.ndarray, rng: np.random.Generator, boulders: int, outcrops: int) -> int:
    from scipy.spatial import cKDTree

    tree, extent, placed = cKDTree(clear), (fine.shape[0] - 1) * tr.FINE_CELL_M, 0
    for count, r_lo, r_hi, h_lo, h_hi in ((boulders, 0.3, 1.2, 0.3, 1.6), (outcrops, 2.0, 6.0, 1.5, 5.0)):
        for _ in range(count):
            r = rng.uniform(r_lo, r_hi)
            c = rng.uniform(r + 1, extent - r - 1, size=2)
            if tree.query(c)[0] < r * 1.42 + 0.5:
                continue
            top = fine[int(c[1] / tr.FINE_CELL_M), int(c[0] / tr.FINE_CELL_M)] + rng.uniform(h_lo, h_hi)
            _stamp(fine, c[0], c[1], r, r * rng.uniform(0.5, 1.0), rng.uniform(0, np.pi), top, bool(rng.integers(2)))
            placed += 1
    return placed


def _city(fine: np.ndarray, route: np.ndarray, rng: np.random.Generator) -> int:
    """Blocks of buildings (3-18 m tall) on a 40 m street grid, cars along the kerbs,
    poles: every structure kept 6 m from the route's centre line (a 12 m street)."""
    from scipy.spatial import cKDTree

    tree, extent, placed = cKDTree(route), (fine.shape[0] - 1) * tr.FINE_CELL_M, 0
    for bx in np.arange(10.0, extent - 10, 40.0):
        for by in np.arange(10.0, extent - 10, 40.0):
            for _ in range(rng.integers(1, 4)):  # 1-3 buildings a block
                w, d = rng.uniform(4, 12, 2)
                x, y = bx + rng.uniform(w, 40 - w - 10), by + rng.uniform(d, 40 - d - 10)
                if tree.query([x, y])[0] < np.hypot(w, d) + 6.5:
                    continue
                _stamp(fine, x, y, w, d, rng.choice([0.0, np.pi / 2]) + rng.normal(0, 0.05), rng.uniform(3, 18), True)
                placed += 1
    for _ in range(220):  # cars and poles at the kerbs, 7-9 m off the centre line
        i = rng.integers(len(route))
        p, q = route[i], route[(i + 1) % len(route)]
        tan = (q - p) / max(np.linalg.norm(q - p), 1e-9)
        side = rng.choice([-1.0, 1.0]) * rng.uniform(7.0, 9.0)
        x, y = p + side * np.array([tan[1], -tan[0]])
        if rng.random() < 0.7:
            _stamp(fine, x, y, 2.2, 0.9, np.arctan2(tan[1], tan[0]), rng.uniform(1.4, 1.9), True)
        else:
            _stamp(fine, x, y, 0.15, 0.15, 0.0, rng.uniform(3, 7), False)
        placed += 1
    return placed


def _lidar(scene: str) -> tr.Lidar:
    if scene == "beams16":
        return tr.Lidar.with_beams(16)
    if scene == "beams64":
        return tr.Lidar(beams=64, azimuth_steps=2048)
    if scene == "noisy":
        return replace(tr.Lidar(), range_sigma_m=0.06, dropout=0.30)
    return tr.Lidar()


def world(scene: str, seed: int):
    """(terrain, dense route, structures placed) for a scene: the same seed, the same world."""
    rng = np.random.default_rng([seed, SCENES.index(scene) if scene in ("craters", "urban") else 0])
    urban = scene == "urban"
    route = _route((EXTENT_CELLS - 1) * tr.FINE_CELL_M, rng, urban)
    if urban:
        fine = 0.02 * rng.normal(0, 1, (EXTENT_CELLS, EXTENT_CELLS))
        placed = _city(fine, route, rng)
    elif scene == "craters":
        fine = _upsample(_craters(rng))
        placed = _rocks(fine, _band(route, 5.5), rng, 60, 6)
    else:
        fine = _upsample(tr.moon_heights())
        placed = _rocks(fine, _band(route, 5.5), rng, 600, 60)
    return tr.Terrain(fine, tr.FINE_CELL_M), route, placed


def _occlude(pts: np.ndarray, rng: np.random.Generator, wedge_deg: float = 100.0) -> np.ndarray:
    bearing = np.arctan2(pts[:, 1], pts[:, 0])
    centre = rng.uniform(-np.pi, np.pi)
    off = np.abs((bearing - centre + np.pi) % (2 * np.pi) - np.pi)
    return pts[off > np.radians(wedge_deg) / 2]


def generate(out: Path, scene: str, seed: int = 34, queries: int = 40, spacing_m: float = 5.0) -> list[dict]:
    """Writes one scene's folder (see the module docstring); returns its meta list."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "scans").mkdir(exist_ok=True)
    t0 = time.perf_counter()
    terrain, route, placed = world(scene, seed)
    lidar = _lidar(scene)
    rng = np.random.default_rng([seed, 7, SCENES.index(scene)])
    xy, yaw = tr._resample(np.concatenate([route, route[:1]]), spacing_m)
    poses = [("db", i, x, y, a) for i, ((x, y), a) in enumerate(zip(xy, yaw))]
    # Query revisits: a random point of the route, 0-5 m to either side, any heading.
    dense_xy, dense_yaw = tr._resample(np.concatenate([route, route[:1]]), 0.25)
    for i in range(queries):
        j = rng.integers(len(dense_xy))
        n = np.array([np.sin(dense_yaw[j]), -np.cos(dense_yaw[j])])
        x, y = dense_xy[j] + rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 5.0) * n
        poses.append(("q", i, x, y, rng.uniform(-np.pi, np.pi)))
    meta, sizes = [], []
    for sid, (robot, i, x, y, a) in enumerate(poses):
        srng = np.random.default_rng([seed, 1, SCENES.index(scene), sid])
        pts = tr.scan(terrain, x, y, a, lidar, srng)
        if scene == "occluded" and robot == "q":
            pts = _occlude(pts, srng)
        np.save(out / "scans" / f"{sid:04d}.npy", pts)
        sizes.append(len(pts))
        z = float(terrain.height(np.array([x]), np.array([y]))[0]) + tr.SENSOR_HEIGHT_M
        meta.append(dict(id=sid, file=f"scans/{sid:04d}.npy", robot=robot, index=i, x=float(x), y=float(y),
                         z=z, yaw=float(np.arctan2(np.sin(a), np.cos(a)))))
        print(f"\r{scene}: scan {sid + 1}/{len(poses)}", end="", flush=True)
    print()
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    params = dict(scene=scene, seed=seed, lidar=asdict(lidar), structures=placed, spacing_m=spacing_m,
                  queries=queries, points_mean=float(np.mean(sizes)), seconds=time.perf_counter() - t0)
    (out / "params.json").write_text(json.dumps(params, indent=1))
    write_places(out, meta)
    return meta


def _place(m: dict, pts: np.ndarray, pb):
    half = m["yaw"] / 2
    return pb.Place(robot_id=m["robot"], session_id="eval", labels={"scan": str(m["id"])},
                    pose=pb.Pose(x=m["x"], y=m["y"], z=m["z"], qw=np.cos(half), qz=np.sin(half)),
                    cloud=pb.PointCloud(points=pts.astype(np.float32).ravel().tolist()))


def write_places(out: Path, meta: list[dict]) -> None:
    """database.pb, queries.pb and schema.json for ``placedb-cli eval`` (skipped quietly
    without the placedb client installed)."""
    try:
        from google.protobuf.internal.encoder import _VarintBytes
        from placedb._proto import placedb_pb2 as pb
    except ImportError:
        return
    for robot, name in (("db", "database.pb"), ("q", "queries.pb")):
        with open(out / name, "wb") as f:
            for m in meta:
                if m["robot"] == robot:
                    msg = _place(m, np.load(out / m["file"]), pb).SerializeToString()
                    f.write(_VarintBytes(len(msg)) + msg)
    schema = {"channels": [{"name": "scan", "metric": "METRIC_L2", "encoder": "sc"}],
              "lidarEncoders": [{"name": "sc", "kind": "LIDAR_SCAN_CONTEXT", "localFeatures": True}]}
    (out / "schema.json").write_text(json.dumps(schema, indent=1))


def load(out: Path) -> tuple[list[np.ndarray], list[dict], list[np.ndarray], list[dict]]:
    """(database scans, their meta, query scans, their meta) of a scene folder."""
    scans, meta = tr.load(out)
    db = [i for i, m in enumerate(meta) if m["robot"] == "db"]
    q = [i for i, m in enumerate(meta) if m["robot"] == "q"]
    return [scans[i] for i in db], [meta[i] for i in db], [scans[i] for i in q], [meta[i] for i in q]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--scene", action="append", choices=SCENES, help="default: all")
    ap.add_argument("--seed", type=int, default=34)
    ap.add_argument("--queries", type=int, default=40)
    args = ap.parse_args()
    for scene in args.scene or SCENES:
        generate(args.out / scene, scene, args.seed, args.queries)


if __name__ == "__main__":
    main()
