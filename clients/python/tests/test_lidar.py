"""LiDAR point clouds: ``placedb.read_cloud``'s file readers, then clouds through the real
server (a Scan Context channel of dim 0 with FPFH local features), checked against the
true poses of scans of a synthetic terrain (the generator of
server/src/engine/lidar_tests.rs, in NumPy).
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Callable, Dict, Iterator, Optional, Tuple

import numpy as np
import numpy.typing as npt
import pytest
from conftest import Server

import placedb
from placedb import _convert as t
from placedb import _lidar
from placedb import pb

Arr = npt.NDArray[np.float32]
F64 = npt.NDArray[np.float64]

# -- the readers (no server) ------------------------------------------------------------


@pytest.fixture(scope="module")
def cloud() -> Tuple[Arr, Arr]:
    """300 points (one of them NaN, which is kept) with integer intensities (LAS keeps u16)."""
    rng = np.random.default_rng(11)
    points = rng.normal(0.0, 20.0, (300, 3)).astype(np.float32)
    points[7] = np.nan
    return points, rng.integers(0, 4096, 300).astype(np.float32)


def _g(v: float) -> str:
    return "%.9g" % v  # enough digits to give the float32 back


def write_npy(path: Path, points: Arr, intensity: Arr) -> None:
    np.save(path, np.column_stack([points, intensity]))


def _pcd_header(n: int, data: str) -> str:
    return (
        "# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity ring\n"
        "SIZE 4 4 4 4 2\nTYPE F F F F U\nCOUNT 1 1 1 1 1\n"
        f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n"
    )


def write_pcd_ascii(path: Path, points: Arr, intensity: Arr) -> None:
    rows = [" ".join(map(_g, (*p, i))) + f" {k % 16}" for k, (p, i) in enumerate(zip(points, intensity))]
    path.write_text(_pcd_header(len(points), "ascii") + "\n".join(rows) + "\n")


def write_pcd_binary(path: Path, points: Arr, intensity: Arr) -> None:
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4"), ("ring", "<u2")]
    rows = np.zeros(len(points), dtype=fields)
    rows["x"], rows["y"], rows["z"], rows["intensity"] = points[:, 0], points[:, 1], points[:, 2], intensity
    rows["ring"] = np.arange(len(points)) % 16
    path.write_bytes(_pcd_header(len(points), "binary").encode() + rows.tobytes())


def write_ply_ascii(path: Path, points: Arr, intensity: Arr) -> None:
    # CloudCompare's name for intensity, and a face element after the vertices.
    header = (
        f"ply\nformat ascii 1.0\ncomment placedb test\nelement vertex {len(points)}\nproperty float x\n"
        "property float y\nproperty float z\nproperty float scalar_intensity\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
    )
    rows = [" ".join(map(_g, (*p, i))) for p, i in zip(points, intensity)]
    path.write_text(header + "\n".join(rows) + "\n3 0 1 2\n")


def _write_ply_binary(path: Path, points: Arr, intensity: Arr, order: str) -> None:
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    header = (
        f"ply\nformat {fmt} 1.0\nelement vertex {len(points)}\nproperty double x\nproperty double y\n"
        "property double z\nproperty uchar red\nproperty float intensity\nend_header\n"
    )
    rows = np.zeros(len(points), dtype=[("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"),
                                        ("red", "u1"), ("intensity", order + "f4")])  # fmt: skip
    rows["x"], rows["y"], rows["z"], rows["intensity"], rows["red"] = *points.T, intensity, 200
    path.write_bytes(header.encode() + rows.tobytes())


def write_ply_binary_le(path: Path, points: Arr, intensity: Arr) -> None:
    _write_ply_binary(path, points, intensity, "<")


def write_ply_binary_be(path: Path, points: Arr, intensity: Arr) -> None:
    _write_ply_binary(path, points, intensity, ">")


WRITERS: Dict[str, Tuple[str, Callable[[Path, Arr, Arr], None]]] = {
    "npy": (".npy", write_npy),
    "pcd-ascii": (".pcd", write_pcd_ascii),
    "pcd-binary": (".pcd", write_pcd_binary),
    "ply-ascii": (".ply", write_ply_ascii),
    "ply-binary-le": (".ply", write_ply_binary_le),
    "ply-binary-be": (".ply", write_ply_binary_be),
}


def assert_same(got: Tuple[Arr, Optional[Arr]], points: Arr, intensity: Optional[Arr]) -> None:
    p, i = got
    assert p.dtype == np.float32 and p.shape == points.shape, (p.dtype, p.shape)
    np.testing.assert_allclose(p, points, rtol=1e-6, atol=1e-5)  # NaN where NaN went in
    if intensity is None:
        assert i is None
    else:
        assert i is not None and i.dtype == np.float32 and i.shape == intensity.shape
        np.testing.assert_allclose(i, intensity, rtol=1e-6)


@pytest.mark.parametrize("kind", list(WRITERS))
def test_files_read_back_the_cloud_written(kind: str, cloud: Tuple[Arr, Arr], tmp_path: Path) -> None:
    ext, write = WRITERS[kind]
    path = tmp_path / f"scan{ext}"
    write(path, *cloud)
    assert_same(placedb.read_cloud(path), *cloud)
    assert_same(placedb.read_cloud(str(path)), *cloud)
    # What a place sends is what was read: flattened row-major, NaN kept.
    msg = t.place_in(placedb.Place(robot="r", cloud=path), "places[0]").cloud
    np.testing.assert_array_equal(np.array(msg.points, dtype=np.float32).reshape(-1, 3), cloud[0])
    np.testing.assert_array_equal(np.array(msg.intensity, dtype=np.float32), cloud[1])


def test_las_reads_back_the_cloud_written(cloud: Tuple[Arr, Arr], tmp_path: Path) -> None:
    laspy = pytest.importorskip("laspy", reason="pip install laspy to test LAS reading")
    points, intensity = cloud[0][np.isfinite(cloud[0]).all(axis=1)], cloud[1][np.isfinite(cloud[0]).all(axis=1)]
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales, header.offsets = np.full(3, 1e-6), np.zeros(3)  # LAS stores integers
    las = laspy.LasData(header)
    las.x, las.y, las.z = points.astype(np.float64).T
    las.intensity = intensity.astype(np.uint16)
    las.write(str(tmp_path / "scan.las"))
    assert_same(placedb.read_cloud(tmp_path / "scan.las"), points, intensity)


def test_las_without_laspy_says_what_to_install(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "laspy", None)  # import laspy -> ImportError
    for ext, words in ((".las", "pip install laspy"), (".laz", "laspy[lazrs]")):
        path = tmp_path / f"scan{ext}"
        path.write_bytes(b"LASF")
        with pytest.raises(placedb.Error) as e:
            placedb.read_cloud(path)
        assert e.value.code == "FAILED_PRECONDITION" and words in e.value.message and str(path) in e.value.message


def test_arrays_in_every_accepted_shape(cloud: Tuple[Arr, Arr]) -> None:
    points, intensity = cloud
    assert_same(placedb.read_cloud(points), points, None)
    assert_same(placedb.read_cloud(points.astype(np.float64).tolist()), points, None)
    assert_same(placedb.read_cloud(np.column_stack([points, intensity])), points, intensity)
    assert_same(placedb.read_cloud((points, intensity)), points, intensity)
    assert_same(placedb.read_cloud(placedb.read_cloud((points, intensity))), points, intensity)
    assert_same(placedb.read_cloud(points.reshape(-1)), points, None)  # the wire's flat form
    rows = np.zeros(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f4")])
    rows["x"], rows["y"], rows["z"], rows["intensity"] = *points.T, intensity
    assert_same(placedb.read_cloud(rows), points, intensity)


def test_unreadable_clouds_raise_naming_the_file_or_field(cloud: Tuple[Arr, Arr], tmp_path: Path) -> None:
    points, intensity = cloud

    def refused(value: object, field: str = "places[0].cloud") -> str:
        with pytest.raises(placedb.Error) as e:
            t.place_in(placedb.Place(robot="r", cloud=value), "places[0]")  # type: ignore[arg-type]
        assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith(field + ":"), e.value.message
        return e.value.message

    compressed = tmp_path / "packed.pcd"
    compressed.write_bytes(_pcd_header(3, "binary_compressed").encode() + b"\x10\x00\x00\x00\x08\x00\x00\x00junk")
    with pytest.raises(placedb.Error) as e:
        placedb.read_cloud(compressed)
    assert e.value.code == "INVALID_ARGUMENT" and str(compressed) in e.value.message
    assert "binary_compressed" in e.value.message and "convert" in e.value.message
    assert str(compressed) in refused(compressed)

    truncated = tmp_path / "short.pcd"
    write_pcd_binary(truncated, points, intensity)
    truncated.write_bytes(truncated.read_bytes()[:-5])
    assert "truncated" in refused(truncated)
    assert "No such file" in refused(tmp_path / "missing.ply")
    assert ".xyz" in refused(tmp_path / "scan.xyz")
    assert "shape (300, 5)" in refused(np.ones((300, 5)), "places[0].cloud.points")
    assert "7 values, not a multiple of 3" in refused(np.ones(7), "places[0].cloud.points")
    assert "3 values for 300 points" in refused((points, np.ones(3)), "places[0].cloud.intensity")
    assert "is empty" in refused(np.zeros((0, 3)), "places[0].cloud.points")
    with placedb.Client("127.0.0.1:1") as c, pytest.raises(placedb.Error) as e:
        c.query("m", np.ones(3), cloud=points)
    assert e.value.code == "INVALID_ARGUMENT" and "not v and cloud" in e.value.message


def test_lidar_encoder_declarations_convert_both_ways() -> None:
    sc = placedb.LidarEncoder(name="sc", local_features=True, rings=10, voxel_m=0.5)
    msg = _lidar.lidar_encoder_in(sc, "schema.lidar_encoders[0]")
    assert msg.kind == pb.LIDAR_SCAN_CONTEXT and msg.rings == 10 and msg.voxel_m == 0.5 and msg.local_features
    assert _lidar.lidar_encoder_out(msg) == sc
    assert _lidar.lidar_encoder_in({"name": "x", "kind": "LIDAR_SCAN_CONTEXT"}, "e").kind == pb.LIDAR_SCAN_CONTEXT
    for bad, words in [
        ({"name": "x", "kind": "m2dp"}, "kind"),
        ({"rings": 3}, "name is missing"),
        ({"name": "x", "colour": 1}, "unknown field(s) colour"),
        ({"name": "x", "rings": -1}, "rings"),
    ]:
        with pytest.raises(placedb.Error) as e:
            _lidar.lidar_encoder_in(bad, "schema.lidar_encoders[1]")
        assert e.value.code == "INVALID_ARGUMENT" and "schema.lidar_encoders[1]" in e.value.message
        assert words in e.value.message


# -- through the server -----------------------------------------------------------------


class Terrain:
    """A height field in world coordinates: gentle ground and 400 flat-topped rocks."""

    def __init__(self, rng: np.random.Generator) -> None:
        n = 400
        self.rocks = np.column_stack(
            [rng.uniform(-150, 150, n), rng.uniform(-60, 60, n), rng.uniform(0.5, 3.0, n), rng.uniform(0.3, 3.5, n)]
        )

    def height(self, x: F64, y: F64, near: float = 0.0) -> F64:
        ground = 0.4 * np.sin(0.11 * x) * np.cos(0.07 * y)
        rocks = self.rocks
        if near:  # only the rocks that can cover a point within `near` of the first one
            rocks = rocks[np.abs(rocks[:, :2] - [x[0], y[0]]).max(axis=1) < near + rocks[:, 2]]
        cx, cy, half, top = rocks.T
        inside = (np.abs(x[:, None] - cx) < half) & (np.abs(y[:, None] - cy) < half)
        return np.maximum(ground, np.where(inside, top, -np.inf).max(axis=1, initial=-np.inf))

    def scan(self, rng: np.random.Generator, x0: float, y0: float, yaw: float, n: int = 30_000) -> Arr:
        """A sensor 1.8 m up at (x0, y0) heading ``yaw``: ``n`` surface points within 40 m,
        denser near the sensor as a spinning LiDAR's are, in the sensor's frame. (At 10 000
        points the verified translation is off by more than 0.5 m for about half the seeds;
        at 30 000, a 16-beam scan's size, it was within 0.5 m for all 50 seeds tried.)"""
        z0 = self.height(np.array([x0]), np.array([y0]))[0] + 1.8
        r = rng.uniform(1.0, 40.0, n) ** 1.3 / 40.0**0.3
        a = rng.uniform(0.0, 2 * math.pi, n)
        dx, dy = r * np.cos(a), r * np.sin(a)
        dz = self.height(np.r_[x0, x0 + dx], np.r_[y0, y0 + dy], near=40.0)[1:] - z0
        c, s = math.cos(yaw), math.sin(yaw)
        return np.column_stack([c * dx + s * dy, -s * dx + c * dy, dz]).astype(np.float32)


def angle(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


# Places 30 m apart along x, each heading a little further round; the query is 1 m from
# place 3 (index 2), turned by 1.2 rad.
POSES = [(-75.0 + 30.0 * i, 0.0, 0.3 * i) for i in range(6)]
TARGET, OFFSET, TURN = 2, (0.6, 0.8), 1.2


class LidarMap:
    def __init__(self, client: placedb.Client, name: str, info: placedb.MapInfo, query: Arr) -> None:
        self.client, self.name, self.info, self.query = client, name, info, query


@pytest.fixture(scope="module")
def lidar_map(server: Server) -> Iterator[LidarMap]:
    """One map with the six places, shared by the tests below (which add nothing to it)."""
    rng = np.random.default_rng(26)
    terrain = Terrain(rng)
    client = server.client()
    info = client.create_map(
        "lidar_terrain", channels={"scan": (0, "l2", "sc")},
        lidar_encoders=[placedb.LidarEncoder(name="sc", local_features=True)],
    )  # fmt: skip
    places = [
        placedb.Place(robot="a", session="s1", stamp_ns=i + 1, id=i + 1, cloud=terrain.scan(rng, x, y, h),
                      pose=(x, y, 0.0, math.cos(h / 2), 0.0, 0.0, math.sin(h / 2)))  # heading h about +z
        for i, (x, y, h) in enumerate(POSES)
    ]  # fmt: skip
    assert client.add_places("lidar_terrain", places) == [1, 2, 3, 4, 5, 6]
    x, y, h = POSES[TARGET]
    query = terrain.scan(rng, x + OFFSET[0], y + OFFSET[1], h + TURN)
    yield LidarMap(client, "lidar_terrain", info, query)
    client.close()


def test_the_stored_schema_shows_the_filled_in_defaults(lidar_map: LidarMap) -> None:
    for info in (lidar_map.info, lidar_map.client.get_map(lidar_map.name)):
        assert info.channels == {"scan": (1200, "l2")} and info.channel_encoders == {"scan": "sc"}
        assert info.lidar == placedb.LocalSchema(33, 3)
        sc = info.lidar_encoders["sc"]
        assert (sc.kind, sc.rings, sc.sectors, sc.max_range_m, sc.voxel_m) == ("scan_context", 20, 60, 80.0, 1.0)
        assert sc.local_features and sc.max_keypoints == 512 and sc.sensor_height_m == 2.0
    assert lidar_map.client.get_map(lidar_map.name).place_count == 6


def test_places_keep_what_the_encoder_made_not_the_cloud(lidar_map: LidarMap) -> None:
    p = lidar_map.client.get_place(lidar_map.name, 3)
    assert p.cloud is None and p.image is None
    assert p.globals["scan"].shape == (1200,)
    assert p.lidar is not None and p.lidar.descriptors.shape[1] == 33 and p.lidar.keypoints.shape[1] == 3
    assert len(p.lidar.keypoints) >= 50, f"{len(p.lidar.keypoints)} keypoints"


def truth() -> Tuple[float, npt.NDArray[np.float64]]:
    """The query -> place transform's yaw and translation: R_pᵀ (t_q − t_p)."""
    c, s = math.cos(POSES[TARGET][2]), math.sin(POSES[TARGET][2])
    dx, dy = OFFSET
    return TURN, np.array([c * dx + s * dy, -s * dx + c * dy])


def test_a_turned_revisit_finds_its_place_and_the_yaw(lidar_map: LidarMap) -> None:
    hits = lidar_map.client.query(lidar_map.name, cloud=lidar_map.query, k=3)
    assert hits[0].place_id == TARGET + 1, hits
    assert hits.timing is not None and hits.timing.encode_ms > 0
    assert all(h.yaw_rad is not None for h in hits)
    yaw, _ = truth()
    assert abs(angle(hits[0].yaw_rad - yaw)) <= math.radians(6), (hits[0].yaw_rad, yaw)  # type: ignore[operator]
    assert [h.global_distance for h in hits] == sorted(h.global_distance for h in hits)


def test_ransac_recovers_the_rigid_transform(lidar_map: LidarMap) -> None:
    hits = lidar_map.client.query(lidar_map.name, cloud=lidar_map.query, k=3, rerank="ransac", seed=1)
    top = hits[0]
    assert top.place_id == TARGET + 1, hits
    assert top.rigid_transform is not None and top.rigid_transform.shape == (4, 4), top
    m = top.rigid_transform
    yaw, shift = truth()
    found = math.atan2(m[1, 0], m[0, 0])
    assert abs(angle(found - yaw)) < math.radians(2), (found, yaw)
    err = float(np.hypot(*(m[:2, 3] - shift)))
    assert err < 0.5, f"translation off by {err:.2f} m ({top.inliers_lidar} inliers)"
    assert top.inliers_lidar > 0
    # The built-in geometric score: Scan Context similarity and overlap, a match past 0.5.
    assert top.overlap is not None and top.overlap > 0.5, top
    v = top.overlap if top.inliers_lidar >= 8 else 0.0  # fits on fewer inliers are no evidence
    assert top.score == pytest.approx(((1 - top.global_distance) + v) / 2, abs=1e-5), top
    assert top.is_match and all(0.0 <= h.score <= 1.0 for h in hits)
    counted = lidar_map.client.query(lidar_map.name, cloud=lidar_map.query, k=3, rerank="ransac", seed=1,
                                     scoring="count")
    assert counted[0].score == counted[0].inliers_lidar and not counted[0].is_match


def test_a_localize_keyframe_may_carry_a_cloud(lidar_map: LidarMap) -> None:
    with lidar_map.client.localize(lidar_map.name, k=3) as session:
        result = session.send(placedb.Place(robot="b", stamp_ns=100, cloud=lidar_map.query))
    assert result.place_id == 0 and result.hits, result
    assert result.hits[0].place_id == TARGET + 1 and result.hits[0].yaw_rad is not None, result.hits


def test_bad_clouds_are_refused_naming_the_field(lidar_map: LidarMap) -> None:
    c, name = lidar_map.client, lidar_map.name

    def refused(place: placedb.Place) -> str:
        with pytest.raises(placedb.Error) as e:
            c.add_places(name, [place])
        assert e.value.code == "INVALID_ARGUMENT", e.value
        return e.value.message

    # Sent as it is (the message), so the server's check answers.
    msg = refused(placedb.Place(robot="a", cloud=pb.PointCloud(points=[1.0] * 7)))
    assert msg.startswith("places[0].cloud.points"), msg
    # The client's own check names the same field.
    assert refused(placedb.Place(robot="a", cloud=np.ones(7))).startswith("places[0].cloud.points")
    both = placedb.Place(robot="a", cloud=lidar_map.query, globals={"scan": np.zeros(1200)})
    assert refused(both).startswith('places[0].global_descriptors["scan"]')
    assert c.get_map(name).place_count == 6, "nothing was added"


def test_a_map_without_lidar_encoders_refuses_clouds(client: placedb.Client, map_name: str) -> None:
    client.create_map(map_name, channels={"g": (4, "l2")})
    with pytest.raises(placedb.Error) as e:
        client.add_places(map_name, [placedb.Place(robot="r", cloud=np.ones((10, 3)))])
    assert e.value.code == "INVALID_ARGUMENT" and "schema.lidar_encoders" in e.value.message, e.value
    with pytest.raises(placedb.Error) as e:
        client.create_map(map_name + "_x", channels={"scan": (0, "cosine", "sc")}, lidar_encoders=[{"name": "sc"}])
    assert e.value.code == "INVALID_ARGUMENT" and "schema.channels[0].metric" in e.value.message, e.value
