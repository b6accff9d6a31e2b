"""ROS 2 bags with known ground truth, written by an independent writer (PyPI ``rosbags``,
which writes rosbag2 folders in sqlite3 and MCAP storage with its own CDR serializer):
``PointCloud2`` in any field layout, raw and compressed images, odometry, ``/tf`` and
``/tf_static``; a seeded terrain (the NumPy twin of ``placedb_verify::sim``) and robots
driving over it. The bag-import tests (``clients/python/tests/test_bags.py``) build their
cases from these parts; run as a script it writes two robots' demo bags for README's
"Your own bag" example:

    python3 tools/ros2/ros2_bags.py demo/     # demo/rover_a (MCAP), demo/rover_b (sqlite3)

Needs ``pip install rosbags numpy``.
"""

from __future__ import annotations

import argparse
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types
FLOAT32, FLOAT64, UINT16, UINT8 = 7, 8, 4, 2
NP_OF = {FLOAT32: "f4", FLOAT64: "f8", UINT16: "u2", UINT8: "u1"}


def stamp(ns: int):
    return T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)


def header(ns: int, frame: str):
    return T["std_msgs/msg/Header"](stamp=stamp(ns), frame_id=frame)


def quat_yaw(yaw: float) -> Tuple[float, float, float, float]:
    """x, y, z, w of a rotation by ``yaw`` about +z."""
    return (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))


# ---- messages ----


@dataclass
class Layout:
    """How a PointCloud2 lays out its points: the axes' datatype and order, an optional
    intensity, padding between fields and at the end of rows, byte order, and rows of an
    organized cloud (0: one row)."""

    axes: int = FLOAT32
    order: Tuple[str, ...] = ("x", "y", "z")
    intensity: Optional[int] = FLOAT32
    gap: int = 0
    row_pad: int = 0
    big: bool = False
    rows: int = 0
    fields_override: Optional[Sequence[str]] = None


def point_cloud2(ns: int, frame: str, points: np.ndarray, layout: Layout, intensity: Optional[np.ndarray] = None):
    n = len(points)
    rows = layout.rows or 1
    assert n % rows == 0
    width = n // rows
    names, formats, offsets = [], [], []
    at = 0
    for axis in layout.order:
        names.append(axis)
        formats.append(NP_OF[layout.axes])
        offsets.append(at)
        at += np.dtype(NP_OF[layout.axes]).itemsize + layout.gap
    if layout.intensity is not None:
        at = -(-at // 4) * 4
        names.append("intensity")
        formats.append(NP_OF[layout.intensity])
        offsets.append(at)
        at += 4
    step = at + layout.gap
    order = ">" if layout.big else "<"
    dt = np.dtype({"names": names, "formats": [order + f for f in formats], "offsets": offsets, "itemsize": step})
    arr = np.zeros(n, dtype=dt)
    for i, axis in enumerate("xyz"):
        if axis in names:
            arr[axis] = points[:, i]
    if layout.intensity is not None:
        arr["intensity"] = intensity if intensity is not None else np.arange(n) % 200
    raw = arr.tobytes()
    row = width * step + layout.row_pad
    data = bytearray(rows * row)
    for r in range(rows):
        data[r * row : r * row + width * step] = raw[r * width * step : (r + 1) * width * step]
    field_names = list(layout.fields_override) if layout.fields_override is not None else names
    fields = [
        T["sensor_msgs/msg/PointField"](name=fname, offset=off, datatype=_dt(f), count=1)
        for fname, off, f in zip(field_names, offsets, formats)
    ]
    return T["sensor_msgs/msg/PointCloud2"](
        header=header(ns, frame), height=rows, width=width, fields=fields, is_bigendian=layout.big,
        point_step=step, row_step=row, data=np.frombuffer(bytes(data), dtype=np.uint8), is_dense=False,
    )  # fmt: skip


def _dt(fmt: str) -> int:
    return {v: k for k, v in NP_OF.items()}[fmt]


def odometry(ns: int, xyz: Sequence[float], yaw: float, parent: str = "odom", child: str = "base_link"):
    P = T["geometry_msgs/msg/Pose"]
    pose = P(position=T["geometry_msgs/msg/Point"](x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2])),
             orientation=T["geometry_msgs/msg/Quaternion"](*quat_yaw(yaw)))  # fmt: skip
    twist = T["geometry_msgs/msg/Twist"](
        linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
        angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
    )
    return T["nav_msgs/msg/Odometry"](
        header=header(ns, parent), child_frame_id=child,
        pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
        twist=T["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36)),
    )  # fmt: skip


def tf_message(items: Sequence[Tuple[int, str, str, Sequence[float], Tuple[float, float, float, float]]]):
    """Transforms (stamp, parent, child, translation, quaternion x y z w)."""
    out = []
    for ns, parent, child, t, q in items:
        tr = T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=float(t[0]), y=float(t[1]), z=float(t[2])),
            rotation=T["geometry_msgs/msg/Quaternion"](*q),
        )
        out.append(T["geometry_msgs/msg/TransformStamped"](header=header(ns, parent), child_frame_id=child, transform=tr))
    return T["tf2_msgs/msg/TFMessage"](transforms=out)


def raw_image(ns: int, pixels: np.ndarray, encoding: str, big: bool = False, pad: int = 0):
    h, w = pixels.shape[:2]
    data = pixels.astype(">u2" if big else "<u2").tobytes() if pixels.dtype == np.uint16 else pixels.tobytes()
    row = len(data) // h
    padded = b"".join(data[r * row : (r + 1) * row] + b"\0" * pad for r in range(h))
    return T["sensor_msgs/msg/Image"](
        header=header(ns, "camera"), height=h, width=w, encoding=encoding, is_bigendian=int(big), step=row + pad,
        data=np.frombuffer(padded, dtype=np.uint8),
    )  # fmt: skip


def compressed_image(ns: int, data: bytes, fmt: str):
    return T["sensor_msgs/msg/CompressedImage"](header=header(ns, "camera"), format=fmt,
                                                data=np.frombuffer(data, dtype=np.uint8))  # fmt: skip


# ---- bags ----


@dataclass
class BagWriter:
    """Messages to write: (topic, type, log time ns, message)."""

    messages: List[Tuple[str, str, int, object]] = field(default_factory=list)

    def add(self, topic: str, msg: object, log_ns: int) -> None:
        self.messages.append((topic, msg.__msgtype__, log_ns, msg))  # type: ignore[attr-defined]

    def write(self, path: Path, storage: str = "mcap") -> Path:
        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        with Writer(path, version=8, storage_plugin=plugin) as w:
            # A connection per (topic, type), as a recorder makes them.
            conns: Dict[Tuple[str, str], object] = {}
            for topic, typ, _, _ in self.messages:
                if (topic, typ) not in conns:
                    conns[(topic, typ)] = w.add_connection(topic, typ, typestore=TS)
            for topic, typ, ns, msg in sorted(self.messages, key=lambda m: m[2]):
                w.write(conns[(topic, typ)], ns, TS.serialize_cdr(msg, typ))
        return path


# ---- a terrain and its scans (the NumPy twin of placedb_verify::sim::Terrain) ----


class Terrain:
    """Gentle ground and flat-topped rocks ([x, y, half width, height]) over a 300 × 120 m
    strip centred on the origin."""

    def __init__(self, rng: np.random.Generator) -> None:
        n = 400
        self.rocks = np.c_[rng.uniform(-150, 150, n), rng.uniform(-60, 60, n), rng.uniform(0.5, 3.0, n),
                           rng.uniform(0.3, 3.5, n)]  # fmt: skip

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.atleast_1d(x), np.atleast_1d(y)
        ground = 0.4 * np.sin(0.11 * x) * np.cos(0.07 * y)
        r = self.rocks
        inside = (np.abs(x[:, None] - r[None, :, 0]) < r[None, :, 2]) & (np.abs(y[:, None] - r[None, :, 1]) < r[None, :, 2])
        rock = np.where(inside, r[None, :, 3], -np.inf).max(axis=1)
        return np.maximum(ground, rock)

    def scan(self, rng: np.random.Generator, x0: float, y0: float, yaw: float, n: int = 10000) -> np.ndarray:
        """``n`` points within 40 m in the frame of a sensor 1.8 m up at (x0, y0, yaw):
        two thirds on the ground (denser near), a third on the rock faces that look towards
        the sensor, by apparent size."""
        z0 = float(self.height(np.array([x0]), np.array([y0]))[0]) + 1.8
        g = 2 * n // 3
        rr = rng.uniform(1.0, 40.0, g) ** 1.3 / 40.0**0.3
        a = rng.uniform(0, 2 * np.pi, g)
        wx, wy = x0 + rr * np.cos(a), y0 + rr * np.sin(a)
        world = [np.c_[wx, wy, self.height(wx, wy)]]
        faces = []
        for i, r in enumerate(self.rocks):
            d2 = (r[0] - x0) ** 2 + (r[1] - y0) ** 2
            if d2 > 38.0**2 or d2 < (r[2] + 1.0) ** 2:
                continue
            for nx, ny in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                cx, cy = r[0] + nx * r[2], r[1] + ny * r[2]
                if nx * (x0 - cx) + ny * (y0 - cy) > 0:
                    faces.append((i, nx, ny, 2 * r[2] * r[3] / d2))
        if faces:
            w = np.array([f[3] for f in faces])
            pick = rng.choice(len(faces), size=n - g, p=w / w.sum())
            pts = []
            for k in pick:
                i, nx, ny, _ = faces[k]
                r = self.rocks[i]
                along = rng.uniform(-r[2], r[2])
                fx, fy = r[0] + nx * r[2] + ny * along, r[1] + ny * r[2] + nx * along
                foot = float(self.height(np.array([fx + nx * 0.05]), np.array([fy + ny * 0.05]))[0])
                pts.append((fx, fy, rng.uniform(foot, max(r[3], foot))))
            world.append(np.array(pts))
        p = np.vstack(world)
        c, s = np.cos(yaw), np.sin(yaw)
        dx, dy = p[:, 0] - x0, p[:, 1] - y0
        return np.c_[c * dx + s * dy, -s * dx + c * dy, p[:, 2] - z0].astype(np.float32)


def drive(
    terrain: Terrain,
    rng: np.random.Generator,
    stops: Sequence[Tuple[float, float, float]],
    frame_offset: Tuple[float, float] = (0.0, 0.0),
    t0_ns: int = 1_700_000_000 * 10**9,
    odom_hz: float = 10.0,
    seconds_per_leg: float = 3.0,
    cloud_delay_s: float = 0.537,
) -> Tuple[BagWriter, List[Tuple[int, Tuple[float, float, float]]]]:
    """A robot driving from stop to stop at constant speed: odometry at ``odom_hz`` in its own
    frame (the world shifted by ``-frame_offset``), one scan per stop stamped
    ``cloud_delay_s`` after it reached it... and standing there meanwhile. Returns the bag and
    each scan's (stamp, true world pose)."""
    bag = BagWriter()
    scans = []
    ox, oy = frame_offset
    t = t0_ns
    step = int(1e9 / odom_hz)
    for k, (x, y, yaw) in enumerate(stops):
        nxt = stops[k + 1] if k + 1 < len(stops) else stops[k]
        # Stand at the stop for a second (the scan), then drive to the next one.
        stand = int(1.0 * 1e9)
        legs = int(seconds_per_leg * 1e9)
        for dt in range(0, stand + legs, step):
            s = 0.0 if dt < stand else (dt - stand) / legs
            px, py = x + s * (nxt[0] - x), y + s * (nxt[1] - y)
            pyaw = yaw + s * (nxt[2] - yaw)
            bag.add("/odom", odometry(t + dt, (px - ox, py - oy, 0.0), pyaw), t + dt)
        cs = t + int(cloud_delay_s * 1e9)
        pts = terrain.scan(rng, x, y, yaw)
        bag.add("/points", point_cloud2(cs, "base_link", pts.astype(np.float64), Layout()), cs + 20_000_000)
        scans.append((cs, (x, y, yaw)))
        t += stand + legs
    return bag, scans


def png_bytes(pixels: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="PNG")
    return out.getvalue()


def jpeg_bytes(pixels: np.ndarray) -> bytes:
    from PIL import Image

    out = io.BytesIO()
    Image.fromarray(pixels).save(out, format="JPEG", quality=95)
    return out.getvalue()


T0 = 1_700_000_000 * 10**9


def two_robots(out: Path, seed: int = 11) -> Tuple[Path, Path, Tuple[float, float]]:
    """Robot a scans 8 stops 30 m apart (MCAP); robot b the same route 0.4 m / 0.5 m aside
    (sqlite3), its odometry frame the world shifted by (-10, -5): a point at x in b's frame
    is at x + (10, 5) in a's. Returns both bags and that offset."""
    rng = np.random.default_rng(seed)
    terrain = Terrain(rng)
    stops = [(-105.0 + 30.0 * i, 0.0, 0.0) for i in range(8)]
    a, _ = drive(terrain, rng, stops, t0_ns=T0)
    b, _ = drive(terrain, rng, [(x + 0.4, y + 0.5, yaw) for x, y, yaw in stops[1:]], frame_offset=(10.0, 5.0),
                 t0_ns=T0 + 3600 * 10**9)  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    return a.write(out / "rover_a", "mcap"), b.write(out / "rover_b", "sqlite3"), (10.0, 5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description="Write two robots' demo bags (rover_a: MCAP, rover_b: sqlite3).")
    ap.add_argument("out", type=Path, help="folder to write rover_a/ and rover_b/ into (they must not exist)")
    ap.add_argument("--seed", type=int, default=11)
    a = ap.parse_args()
    bag_a, bag_b, offset = two_robots(a.out, a.seed)
    print(f"wrote {bag_a} and {bag_b}; rover_b's odometry frame is the map's moved by {offset}")


if __name__ == "__main__":
    main()
