"""``placedb-cli bag info`` and ``bag import`` (docs/ros2.md) on bags written by an independent
writer (PyPI ``rosbags``, both storage formats) and on a real ROS 2 recording
(``shared/data/bags/tf_example``), against the real server: every PointCloud2 layout and image
encoding arrives as the same descriptors as the cloud or image sent directly; poses are the
odometry interpolated at the header stamp with the sensor's extrinsic; two robots' bags give
closures and an alignment; a rerun or a resumed run stores nothing twice; bad bags are refused
naming the file, topic and message, keeping what was acknowledged before."""

from __future__ import annotations

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np
import pytest

import placedb
from conftest import REPO, Server, built

pytest.importorskip("rosbags", reason="pip install rosbags (scripts/test-python does)")
sys.path.insert(0, str(REPO / "tools" / "ros2"))
import ros2_bags as rs  # noqa: E402  (tools/ros2/ros2_bags.py: the bags' parts and ground truth)

TF_EXAMPLE = REPO.parent / "shared" / "data" / "bags" / "tf_example"
T0 = rs.T0


def cli(server: Server | None, *args: str, check: bool = True) -> subprocess.CompletedProcess:
    exe = built("PLACEDB_CLI", "placedb-cli", "placedb-cli")
    pre = ["--server", server.grpc] if server is not None else []
    run = subprocess.run([str(exe), *pre, *args], capture_output=True, text=True, timeout=600)
    if check:
        assert run.returncode == 0, f"{args}: {run.stderr}"
    return run


def lines(run: subprocess.CompletedProcess) -> Tuple[List[Dict[str, Any]], Dict[str, Any]]:
    out = [json.loads(line) for line in run.stdout.splitlines() if line.strip()]
    summary = [o["summary"] for o in out if "summary" in o]
    assert len(summary) == 1, run.stdout
    return [o for o in out if "summary" not in o], summary[0]


def scan_map(client: placedb.Client, name: str, closures: bool = False) -> None:
    client.create_map(name, channels={"scan": (0, "l2", "sc")},
                      lidar_encoders=[placedb.LidarEncoder(name="sc", local_features=True)],
                      closures={} if closures else None)  # fmt: skip


def ring(rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """A cloud with structure in every Scan Context bin ring: points up to 30 m."""
    r = rng.uniform(2, 30, n)
    a = rng.uniform(0, 2 * np.pi, n)
    return np.c_[r * np.cos(a), r * np.sin(a), rng.uniform(-1.5, 3.0, n)]


# ---- bag info ----


def test_info_reads_a_real_ros2_recording() -> None:
    if not TF_EXAMPLE.exists():
        pytest.fail(f"{TF_EXAMPLE} is missing: the shared data folder sits beside the repository")
    info = json.loads(cli(None, "bag", "info", str(TF_EXAMPLE), "--json").stdout)
    assert info["storage"] == "sqlite3"
    topics = {t["name"]: t for t in info["topics"]}
    assert topics["/tf"]["count"] == 517 and topics["/tf_static"]["count"] == 1
    assert topics["/tf"]["type"] == "tf2_msgs/msg/TFMessage"
    assert info["start_ns"] == 1714741164111822142
    assert abs((info["end_ns"] - info["start_ns"]) - 51684723334) < 10**6
    table = cli(None, "bag", "info", str(TF_EXAMPLE)).stdout
    assert "/tf_static" in table and "517" in table and "sqlite3" in table


def _small_bag(n: int = 4) -> "rs.BagWriter":
    rng = np.random.default_rng(3)
    b = rs.BagWriter()
    for i in range(n):
        b.add("/odom", rs.odometry(T0 + 10**9 * i, (i, 0, 0), 0.0), T0 + 10**9 * i)
        b.add("/points", rs.point_cloud2(T0 + 10**9 * i, "base_link", ring(rng, 40), rs.Layout()), T0 + 10**9 * i)
    return b


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_info_lists_topics_types_counts_and_span_of_each_storage(storage: str, tmp_path: Path) -> None:
    bag = _small_bag().write(tmp_path / "bag", storage)
    info = json.loads(cli(None, "bag", "info", str(bag), "--json").stdout)
    assert info["storage"] == storage and len(info["files"]) == 1
    topics = {t["name"]: (t["type"], t["count"]) for t in info["topics"]}
    assert topics == {"/odom": ("nav_msgs/msg/Odometry", 4), "/points": ("sensor_msgs/msg/PointCloud2", 4)}
    assert (info["start_ns"], info["end_ns"]) == (T0, T0 + 3 * 10**9)
    if storage == "mcap":
        # The bare .mcap file reads the same.
        bare = json.loads(cli(None, "bag", "info", str(next(bag.glob("*.mcap"))), "--json").stdout)
        assert {t["name"]: t["count"] for t in bare["topics"]} == {"/odom": 4, "/points": 4}


def _split(tmp_path: Path, storage: str) -> Path:
    """A split bag: two storage files, in order, named by one metadata.yaml."""
    whole = _small_bag(6)
    first, second = rs.BagWriter(whole.messages[:6]), rs.BagWriter(whole.messages[6:])
    a, b = first.write(tmp_path / "a", storage), second.write(tmp_path / "b", storage)
    out = tmp_path / "split"
    out.mkdir()
    ext = "mcap" if storage == "mcap" else "db3"
    shutil.copy(next(a.glob(f"*.{ext}")), out / f"split_0.{ext}")
    shutil.copy(next(b.glob(f"*.{ext}")), out / f"split_1.{ext}")
    meta = (a / "metadata.yaml").read_text()
    import yaml

    m = yaml.safe_load(meta)
    m["rosbag2_bagfile_information"]["relative_file_paths"] = [f"split_0.{ext}", f"split_1.{ext}"]
    (out / "metadata.yaml").write_text(yaml.safe_dump(m))
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_split_bag_reads_as_one(storage: str, tmp_path: Path, server: Server, client: placedb.Client,
                                  map_name: str) -> None:  # fmt: skip
    bag = _split(tmp_path, storage)
    info = json.loads(cli(None, "bag", "info", str(bag), "--json").stdout)
    assert len(info["files"]) == 2
    assert {t["name"]: t["count"] for t in info["topics"]} == {"/odom": 6, "/points": 6}
    scan_map(client, map_name)
    _, s = lines(cli(server, "bag", "import", str(bag), "--map", map_name, "--robot", "r", "--session", "s",
                     "--keyframe-m", "0"))  # fmt: skip
    assert s["stored"] == 6, s


# ---- every field layout and image encoding ----

LAYOUTS = {
    "float32": rs.Layout(),
    "float64": rs.Layout(axes=rs.FLOAT64),
    "big_endian_float64": rs.Layout(axes=rs.FLOAT64, big=True),
    "shuffled_offsets_padding": rs.Layout(order=("z", "x", "y"), gap=3, row_pad=5, intensity=rs.UINT16),
    "no_intensity": rs.Layout(intensity=None),
    "uint8_intensity_big_endian": rs.Layout(intensity=rs.UINT8, big=True),
    "organized": rs.Layout(rows=20, row_pad=7),
}


def test_every_cloud_layout_gives_the_descriptor_of_the_same_points(server: Server, client: placedb.Client,
                                                                    map_name: str, tmp_path: Path) -> None:  # fmt: skip
    scan_map(client, map_name)
    rng = np.random.default_rng(32)
    pts = ring(rng)
    bag = rs.BagWriter()
    names = list(LAYOUTS)
    for i, name in enumerate(names):
        cloud = pts.copy()
        if name == "organized":
            # An organized cloud's misses are NaN: dropped, the rest as before.
            cloud = np.vstack([pts, np.full((20, 3), np.nan)])
        bag.add("/odom", rs.odometry(T0 + 10**9 * i, (10.0 * i, 0, 0), 0.0), T0 + 10**9 * i)
        bag.add("/points", rs.point_cloud2(T0 + 10**9 * i, "base_link", cloud, LAYOUTS[name]), T0 + 10**9 * i)
    for storage in ("mcap", "sqlite3"):
        path = bag.write(tmp_path / storage, storage)
        out, s = lines(cli(server, "bag", "import", str(path), "--map", map_name, "--robot", storage, "--session", "s",
                           "--keyframe-m", "0"))  # fmt: skip
        assert s["stored"] == len(names) and s["outside_poses"] == 0, s
        [direct] = client.add_places(map_name, [placedb.Place(robot="direct", stamp_ns=1, cloud=pts.astype(np.float32))])
        want = client.get_place(map_name, direct).globals["scan"]
        for name, line in zip(names, out):
            got = client.get_place(map_name, line["place_id"]).globals["scan"]
            np.testing.assert_allclose(got, want, atol=1e-6, err_msg=f"{storage} {name}")


def test_clouds_without_xyz_are_refused_naming_file_topic_and_message_and_the_rest_stays(
    server: Server, client: placedb.Client, map_name: str, tmp_path: Path
) -> None:
    scan_map(client, map_name)
    rng = np.random.default_rng(5)
    bag = rs.BagWriter()
    for i in range(4):
        layout = rs.Layout(fields_override=("x", "y", "height", "intensity")) if i == 2 else rs.Layout()
        bag.add("/odom", rs.odometry(T0 + 10**9 * i, (5.0 * i, 0, 0), 0.0), T0 + 10**9 * i)
        bag.add("/points", rs.point_cloud2(T0 + 10**9 * i, "base_link", ring(rng), layout), T0 + 10**9 * i)
    path = bag.write(tmp_path / "bad", "mcap")
    run = cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s",
              "--keyframe-m", "0", check=False)  # fmt: skip
    assert run.returncode != 0
    assert "bad.mcap" in run.stderr and "/points" in run.stderr and "message 2" in run.stderr, run.stderr
    assert 'no "z" field' in run.stderr, run.stderr
    assert client.get_map(map_name).place_count == 2, "the two keyframes before the bad one stay, nothing after"


# ---- poses ----


def test_the_pose_is_the_odometry_at_the_header_stamp_with_the_extrinsic(server: Server, client: placedb.Client,
                                                                        map_name: str, tmp_path: Path) -> None:  # fmt: skip
    """Ground truth: a robot on a circle of 20 m at 1 m/s, odometry at 10 Hz; clouds stamped
    between odometry messages (and logged later than stamped); a LiDAR 0.5 m ahead and 1 m up,
    turned 90°, from /tf_static. Clouds before the first or after the last odometry are skipped."""
    scan_map(client, map_name)
    radius, speed = 20.0, 1.0

    def truth(t: float) -> Tuple[np.ndarray, float]:
        th = speed * t / radius
        return np.array([radius * np.sin(th), radius * (1 - np.cos(th)), 0.2 * t]), th

    rng = np.random.default_rng(7)
    bag = rs.BagWriter()
    for k in range(0, 301):
        t = k / 10
        p, yaw = truth(t)
        bag.add("/odom", rs.odometry(T0 + int(t * 1e9), p, yaw), T0 + int(t * 1e9))
    ext_t, ext_yaw = np.array([0.5, 0.0, 1.0]), np.pi / 2
    bag.add("/tf_static", rs.tf_message([(T0, "base_link", "velodyne", ext_t, rs.quat_yaw(ext_yaw))]), T0)
    stamps = [-0.5, 1.037, 7.291, 13.777, 22.503, 29.999, 30.4]
    for s in stamps:
        ns = T0 + int(round(s * 1e9))
        bag.add("/points", rs.point_cloud2(ns, "velodyne", ring(rng), rs.Layout()), ns + 80_000_000)
    path = bag.write(tmp_path / "circle", "sqlite3")
    out, summary = lines(cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s",
                             "--keyframe-m", "0"))  # fmt: skip
    assert summary["outside_poses"] == 2 and summary["stored"] == 5, summary
    for line, s in zip(out, stamps[1:-1]):
        place = client.get_place(map_name, line["place_id"])
        assert place.stamp_ns == T0 + int(round(s * 1e9)), "the header stamp, not the log time"
        body, yaw = truth(s)
        c, sn = np.cos(yaw), np.sin(yaw)
        want = body + np.array([c * ext_t[0] - sn * ext_t[1], sn * ext_t[0] + c * ext_t[1], ext_t[2]])
        got = np.array([place.pose.x, place.pose.y, place.pose.z])
        assert np.linalg.norm(got - want) <= 0.01, (s, got, want)
        got_yaw = 2 * np.arctan2(place.pose.qz, place.pose.qw)
        assert abs(np.angle(np.exp(1j * (got_yaw - (yaw + ext_yaw))))) < 1e-3
        assert place.pose.frame == "odom"


def test_poses_from_tf_with_a_frame_pair(server: Server, client: placedb.Client, map_name: str,
                                         tmp_path: Path) -> None:  # fmt: skip
    scan_map(client, map_name)
    rng = np.random.default_rng(8)
    bag = rs.BagWriter()
    for k in range(11):
        ns = T0 + k * 10**9
        bag.add("/tf", rs.tf_message([(ns, "odom", "base_link", (2.0 * k, 0, 0), rs.quat_yaw(0.0)),
                                      (ns, "map", "odom", (100.0, 0, 0), rs.quat_yaw(0.0))]), ns)  # fmt: skip
    for s in (2.5, 7.25):
        ns = T0 + int(s * 1e9)
        bag.add("/points", rs.point_cloud2(ns, "base_link", ring(rng), rs.Layout()), ns)
    path = bag.write(tmp_path / "tf", "mcap")
    run = cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s", check=False)
    assert run.returncode != 0 and "--tf-frames" in run.stderr and "odom:base_link" in run.stderr, run.stderr
    out, _ = lines(cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s",
                       "--tf-frames", "map:base_link"))  # fmt: skip
    xs = [client.get_place(map_name, o["place_id"]).pose.x for o in out]
    assert np.allclose(xs, [105.0, 114.5], atol=1e-6), xs


def test_keyframes_are_chosen_by_travel(server: Server, client: placedb.Client, map_name: str, tmp_path: Path) -> None:
    scan_map(client, map_name)
    rng = np.random.default_rng(9)
    bag = rs.BagWriter()
    # 0.3 m per message for 10 messages, then 10 turns of 5° on the spot.
    poses = [(0.3 * i, 0.0) for i in range(10)] + [(2.7, np.radians(5 * (i + 1))) for i in range(10)]
    for i, (x, yaw) in enumerate(poses):
        ns = T0 + i * 10**9
        bag.add("/odom", rs.odometry(ns, (x, 0, 0), yaw), ns)
        bag.add("/points", rs.point_cloud2(ns, "base_link", ring(rng, 60), rs.Layout()), ns)
    path = bag.write(tmp_path / "kf", "mcap")
    out, s = lines(cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s",
                       "--keyframe-m", "1.0", "--keyframe-deg", "15"))  # fmt: skip
    # Travel: messages 0, 4 (1.2 m), 8 (2.4 m); turns: 3 × 5° after message 9 → 12, 15, 18.
    assert [o["index"] for o in out] == [0, 4, 8, 12, 15, 18], out
    assert s["keyframes"] == 6 and s["messages"] == 20


# ---- images ----


@pytest.fixture(scope="module")
def image_server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    from test_encoders import ort_dylib

    s = Server(tmp_path_factory.mktemp("bag-images") / "data", args=["--model-dir", str(REPO / "tests" / "models")],
               env={"ORT_DYLIB_PATH": ort_dylib()})  # fmt: skip
    yield s
    s.stop()


def test_every_image_encoding_gives_the_descriptor_of_the_same_picture(image_server: Server, tmp_path: Path) -> None:
    client = image_server.client()
    name = "bag_images"
    from test_encoders import TINY

    client.create_map(name, channels={"g": (8, "cosine", "tiny")}, vision=(8, 2), encoders=[TINY])
    rng = np.random.default_rng(12)
    rgb = rng.integers(0, 255, size=(32, 32, 3), dtype=np.uint8)
    gray = rng.integers(0, 255, size=(32, 32), dtype=np.uint8)
    cases = [
        ("rgb8", rs.raw_image(0, rgb, "rgb8", pad=4), rgb),
        ("bgr8", rs.raw_image(0, rgb[:, :, ::-1].copy(), "bgr8"), rgb),
        ("mono8", rs.raw_image(0, gray, "mono8", pad=3), gray),
        ("mono16", rs.raw_image(0, gray.astype(np.uint16) * 257, "mono16", big=True), gray),
    ]
    bag = rs.BagWriter()
    for i, (_, msg, _) in enumerate(cases):
        ns = T0 + i * 10**9
        msg.header = rs.header(ns, "camera")
        bag.add("/odom", rs.odometry(ns, (5.0 * i, 0, 0), 0.0), ns)
        bag.add("/camera/image", msg, ns)
    path = bag.write(tmp_path / "images", "mcap")
    out, s = lines(cli(image_server, "bag", "import", str(path), "--map", name, "--robot", "r", "--session", "s",
                       "--keyframe-m", "0", "--no-extrinsic"))  # fmt: skip
    assert s["stored"] == len(cases), s
    for (label, _, pixels), line in zip(cases, out):
        [direct] = client.add_places(name, [placedb.Place(robot="direct", stamp_ns=1, image=rs.png_bytes(pixels))])
        want = client.get_place(name, direct).globals["g"]
        got = client.get_place(name, line["place_id"]).globals["g"]
        # mono16 → PNG L16 → the encoder's 8-bit view: within one level of the mono8 image.
        np.testing.assert_allclose(got, want, atol=2e-2 if label == "mono16" else 1e-6, err_msg=label)
    # CompressedImage, PNG or JPEG, goes as it is: the descriptor of the same file sent directly.
    files = [rs.png_bytes(rgb), rs.jpeg_bytes(rgb)]
    bag = rs.BagWriter()
    bag.add("/odom", rs.odometry(T0, (0, 0, 0), 0.0), T0)
    bag.add("/odom", rs.odometry(T0 + 10**9, (1, 0, 0), 0.0), T0 + 10**9)
    for i, (data, fmt) in enumerate(zip(files, ["png", "rgb8; jpeg compressed bgr8"])):
        ns = T0 + (i + 1) * 3 * 10**8
        bag.add("/camera/compressed", rs.compressed_image(ns, data, fmt), ns)
    path = bag.write(tmp_path / "compressed", "sqlite3")
    out, _ = lines(cli(image_server, "bag", "import", str(path), "--map", name, "--robot", "r", "--session", "c",
                       "--keyframe-m", "0", "--no-extrinsic"))  # fmt: skip
    assert len(out) == 2
    for data, line in zip(files, out):
        [direct] = client.add_places(name, [placedb.Place(robot="direct", stamp_ns=1, image=data)])
        np.testing.assert_allclose(client.get_place(name, line["place_id"]).globals["g"],
                                   client.get_place(name, direct).globals["g"], atol=1e-6)  # fmt: skip
    client.close()


# ---- two robots, reruns, resumes ----


def test_two_robots_bags_give_closures_and_an_alignment_and_a_rerun_stores_nothing(
    server: Server, client: placedb.Client, map_name: str, tmp_path: Path
) -> None:
    scan_map(client, map_name, closures=True)
    bag_a, bag_b, offset = rs.two_robots(tmp_path)
    flags = ["--map", map_name, "--session", "day1", "--threshold", "8", "--k", "3"]
    _, sa = lines(cli(server, "bag", "import", str(bag_a), "--robot", "a", *flags))
    out_b, sb = lines(cli(server, "bag", "import", str(bag_b), "--robot", "b", *flags))
    assert sa["stored"] == 8 and sb["stored"] == 7, (sa, sb)
    assert sb["closures"] >= 5, sb
    closures = list(client.all_closures(map_name))
    accepted = [c for c in closures if c.state == "accepted"]
    assert len(accepted) >= 3, closures
    al = client.alignment(map_name, "b", "day1")
    assert al.state == "aligned", al
    assert al.transform is not None
    err = np.hypot(al.transform[0, 3] - offset[0], al.transform[1, 3] - offset[1])
    assert err < 0.5, (al.transform, err)
    # The same bag again: every keyframe is recognised, nothing is stored or recorded twice.
    count = client.get_map(map_name).place_count
    again, s2 = lines(cli(server, "bag", "import", str(bag_b), "--robot", "b", *flags))
    assert s2["replayed"] == 7 and s2["stored"] == 0, s2
    assert [o["place_id"] for o in again] == [o["place_id"] for o in out_b]
    assert client.get_map(map_name).place_count == count
    assert len(list(client.all_closures(map_name))) == len(closures)


def test_an_import_stopped_by_ctrl_c_resumes_without_duplicates(server: Server, client: placedb.Client,
                                                                map_name: str, tmp_path: Path) -> None:  # fmt: skip
    scan_map(client, map_name)
    rng = np.random.default_rng(13)
    bag = rs.BagWriter()
    n = 30
    for i in range(n):
        ns = T0 + i * 10**9
        bag.add("/odom", rs.odometry(ns, (2.0 * i, 0, 0), 0.0), ns)
        bag.add("/points", rs.point_cloud2(ns, "base_link", ring(rng, 3000), rs.Layout()), ns)
    path = bag.write(tmp_path / "long", "mcap")
    exe = built("PLACEDB_CLI", "placedb-cli", "placedb-cli")
    args = [str(exe), "--server", server.grpc, "bag", "import", str(path), "--map", map_name, "--robot", "r",
            "--session", "s", "--window", "1"]  # fmt: skip
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    first = json.loads(proc.stdout.readline())
    assert first["place_id"] > 0
    proc.send_signal(signal.SIGINT)
    rest, err = proc.communicate(timeout=120)
    assert proc.returncode != 0 and "interrupted" in err, err
    done = 1 + sum(1 for line in rest.splitlines() if line.strip() and "summary" not in line)
    assert done < n, "stopped before the end"
    assert client.get_map(map_name).place_count == done
    _, s = lines(cli(server, "bag", "import", str(path), "--map", map_name, "--robot", "r", "--session", "s"))
    assert s["replayed"] == done and s["stored"] == n - done, s
    assert client.get_map(map_name).place_count == n


def test_a_keyed_keyframe_is_stored_once_and_answered_as_replayed(client: placedb.Client, map_name: str) -> None:
    """What the importer relies on, through the Python client: the same keyframe and key
    again, in another session, is not queried or added; without a key it is added again."""
    scan_map(client, map_name)
    kf = placedb.Place(robot="r", session="s", stamp_ns=T0, pose=(0.0, 0.0, 0.0),
                       cloud=ring(np.random.default_rng(4)).astype(np.float32))  # fmt: skip
    with client.localize(map_name, k=3) as s1:
        first = s1.send(kf, add=True, idempotency_key="ros1-test-key")
    assert first.place_id > 0 and not first.replayed
    with client.localize(map_name, k=3) as s2:
        again = s2.send(kf, add=True, idempotency_key="ros1-test-key")
        assert (again.place_id, again.replayed, len(again.hits)) == (first.place_id, True, 0), again
        assert client.get_map(map_name).place_count == 1
        plain = s2.send(kf, add=True)
    assert plain.place_id != first.place_id and not plain.replayed
    assert client.get_map(map_name).place_count == 2


# ---- bad bags ----


def test_bad_bags_and_flags_are_refused_naming_what_is_wrong(server: Server, client: placedb.Client, map_name: str,
                                                             tmp_path: Path) -> None:  # fmt: skip
    scan_map(client, map_name)
    good = _small_bag(6)
    mcap = good.write(tmp_path / "m", "mcap")
    db3 = good.write(tmp_path / "q", "sqlite3")
    base = ["--map", map_name, "--robot", "r", "--session", "s", "--keyframe-m", "0"]

    def refused(bag: Path, *extra: str) -> str:
        run = cli(server, "bag", "import", str(bag), *base, *extra, check=False)
        assert run.returncode != 0, run.stdout
        return run.stderr

    err = refused(mcap, "--cloud-topic", "/lidar")
    assert "/lidar" in err and "/points" in err, err
    err = refused(mcap, "--cloud-topic", "/odom")
    assert "nav_msgs/msg/Odometry" in err and "PointCloud2" in err, err
    err = refused(mcap, "--odom-topic", "/points")
    assert "--odom-topic /points" in err, err
    # A truncated MCAP: the messages read before the cut are imported, then the error.
    cut = tmp_path / "cut.mcap"
    data = next(mcap.glob("*.mcap")).read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    err = refused(cut)
    assert "cut.mcap" in err and ("truncated" in err or "unreadable" in err), err
    # A corrupt SQLite file.
    db = next(db3.glob("*.db3"))
    raw = bytearray(db.read_bytes())
    raw[0:100] = b"\xff" * 100
    db.write_bytes(bytes(raw))
    err = refused(db3)
    assert ".db3" in err and ("corrupt" in err or "not a" in err), err
    # One topic recorded with two types (writers allow it; ROS does not).
    mixed = rs.BagWriter()
    mixed.add("/odom", rs.odometry(T0, (0, 0, 0), 0.0), T0)
    mixed.add("/camera", rs.raw_image(T0, np.zeros((2, 2), np.uint8), "mono8"), T0)
    mixed.add("/camera", rs.compressed_image(T0 + 1, rs.png_bytes(np.zeros((2, 2), np.uint8)), "png"), T0 + 1)
    err = refused(mixed.write(tmp_path / "mixed", "mcap"))
    assert "/camera" in err and "two message types" in err and "CompressedImage" in err, err
    err = refused(tmp_path / "nowhere")
    assert "no such bag" in err, err
    assert cli(server, "map", "create", "plain_" + map_name, "--channel", "g:4:l2").returncode == 0
    run = cli(server, "bag", "import", str(mcap), "--map", "plain_" + map_name, "--robot", "r", "--session", "s",
              check=False)  # fmt: skip
    assert run.returncode != 0 and "no LiDAR encoder" in run.stderr, run.stderr
    assert client.get_map("plain_" + map_name).place_count == 0
