"""Encoders in the server (issue #12): places and queries that carry an image.

The server runs with ``--model-dir tests/models`` (the tiny committed ONNX models) and
``ORT_DYLIB_PATH`` from ``scripts/install-onnxruntime``; what it stores is compared with
``tools/encoders/reference.py`` (numpy + Python onnxruntime) computed here, and with the
committed ``tests/models/reference.json``, to 1e-4. The first tests need no server.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from typing import Any, Dict, Iterator

import numpy as np
import pytest
from conftest import REPO, Server

import placedb
from placedb import _convert as t
from placedb import pb

MODELS = REPO / "tests" / "models"
IMAGES = MODELS / "images"
TOL = 1e-4
IMAGENET = dict(mean=(0.485, 0.456, 0.406), std=(0.229, 0.224, 0.225))
TINY = placedb.Encoder(
    name="tiny", model="tiny_tokens.onnx", input="pixels", output="tokens", width=32, height=32,
    pooling="gem", normalize=True, local_features=True, **IMAGENET,
)  # fmt: skip


def reference_module() -> Any:
    """tools/encoders/reference.py (needs onnxruntime and pillow in this venv)."""
    pytest.importorskip("onnxruntime", reason="pip install onnxruntime==1.32.0 (scripts/test-python does)")
    pytest.importorskip("PIL", reason="pip install pillow (scripts/test-python does)")
    path = str(REPO / "tools" / "encoders")
    if path not in sys.path:
        sys.path.insert(0, path)
    import reference

    return reference


def spec_of(e: placedb.Encoder) -> Any:
    ref = reference_module()
    return ref.EncoderSpec(
        name=e.name, model=e.model, input=e.input, output=e.output, width=e.width, height=e.height,
        mean=list(e.mean), std=list(e.std), pooling=e.pooling, normalize=e.normalize, local_features=e.local_features,
    )  # fmt: skip


# -- the client's side (no server) ------------------------------------------------------


def test_encoder_declarations_convert_both_ways() -> None:
    msg = t.encoder_in(TINY, "schema.encoders[0]")
    assert msg.pooling == pb.POOLING_GEM and msg.local_features and msg.normalize
    assert list(msg.mean) == pytest.approx(IMAGENET["mean"]) and msg.width == 32
    assert t.encoder_out(msg) == TINY._replace(mean=tuple(msg.mean), std=tuple(msg.std))
    as_dict = t.encoder_in(dict(name="v", model="m.onnx", input="i", output="o", width=2, height=3,
                                pooling="POOLING_CLS"), "e")  # fmt: skip
    assert as_dict.pooling == pb.POOLING_CLS and not as_dict.mean and not as_dict.normalize
    for bad, words in [
        (dict(name="v", model="m", input="i", output="o", width=2, height=3, pooling="max"), "pooling"),
        (dict(name="v", model="m", input="i", output="o", width=2), "height is missing"),
        (dict(name="v", model="m", input="i", output="o", width=2, height=3, colour=1), "unknown field(s) colour"),
    ]:
        with pytest.raises(placedb.Error) as e:
            t.encoder_in(bad, "schema.encoders[1]")
        assert e.value.code == "INVALID_ARGUMENT" and "schema.encoders[1]" in e.value.message and words in e.value.message


def test_images_travel_as_file_bytes() -> None:
    path = IMAGES / "a_40x36.png"
    data = path.read_bytes()
    by_bytes = t.place_in(placedb.Place(robot="r", image=data), "places[0]")
    by_path = t.place_in(placedb.Place(robot="r", image=path), "places[0]")
    assert by_bytes.image == by_path.image == data and not by_bytes.global_descriptors
    assert t.place_in(placedb.Place(robot="r"), "places[0]").image == b""
    with pytest.raises(placedb.Error) as e:
        t.place_in(placedb.Place(robot="r", image=IMAGES / "missing.png"), "places[2]")
    assert e.value.message.startswith("places[2].image: cannot read")
    with pytest.raises(placedb.Error) as e:
        t.place_in(placedb.Place(robot="r", image=b""), "places[0]")
    assert "places[0].image: is empty" in e.value.message
    c = placedb.Client("127.0.0.1:1")
    for kwargs in ({}, {"v": np.ones(8), "image": data}):
        with pytest.raises(placedb.Error) as e:
            c.query("m", **kwargs)
        assert e.value.code == "INVALID_ARGUMENT" and "image" in e.value.message
    c.close()


# -- the server's side ------------------------------------------------------------------


def ort_dylib() -> str:
    """$ORT_DYLIB_PATH, else what scripts/install-onnxruntime installs (it downloads the
    onnxruntime wheel from PyPI once)."""
    env = os.environ.get("ORT_DYLIB_PATH")
    if env:
        return env
    out = subprocess.run(
        [str(REPO / "scripts" / "install-onnxruntime")], check=True, stdout=subprocess.PIPE, text=True
    ).stdout
    return out.strip().splitlines()[-1]


@pytest.fixture(scope="module")
def encoder_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server with the tiny models: --model-dir tests/models, ONNX Runtime from
    scripts/install-onnxruntime."""
    s = Server(
        tmp_path_factory.mktemp("encoders") / "data",
        args=["--model-dir", str(MODELS)],
        env={"ORT_DYLIB_PATH": ort_dylib()},
    )
    yield s
    assert s.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {s.log_path}"


@pytest.fixture
def eclient(encoder_server: Server) -> Iterator[placedb.Client]:
    c = encoder_server.client()
    yield c
    c.close()


def assert_close(got: Any, want: Any, what: str) -> None:
    got, want = np.asarray(got, dtype=np.float64), np.asarray(want, dtype=np.float64)
    assert got.shape == want.shape, f"{what}: shape {got.shape}, expected {want.shape}"
    diff = float(np.max(np.abs(got - want))) if got.size else 0.0
    assert diff <= TOL, f"{what}: max |server - reference| = {diff:.3g} > {TOL}"


def test_place_and_query_by_image_match_the_reference(eclient: placedb.Client, map_name: str) -> None:
    ref = reference_module()
    info = eclient.create_map(map_name, channels={"g": (8, "cosine", "tiny")}, vision=(8, 2), encoders=[TINY])
    assert info.channel_encoders == {"g": "tiny"}
    assert set(info.encoders) == {"tiny"} and info.encoders["tiny"].pooling == "gem"
    assert info.encoders["tiny"].local_features and info.encoders["tiny"].model == "tiny_tokens.onnx"

    names = ["a_40x36.png", "b_64x48.png", "c_32x32.png", "d_17x29.png", "g_48x40_rgba.png"]
    images = {n: (IMAGES / n).read_bytes() for n in names}
    places = [placedb.Place(robot="cam", session="s", stamp_ns=i + 1, pose=(float(i), 0.0, 0.0), image=images[n])
              for i, n in enumerate(names)]  # fmt: skip
    ids = dict(zip(names, eclient.add_places(map_name, places)))

    spec = spec_of(TINY)
    for n in names:
        want = ref.encode(spec, images[n], MODELS)
        got = eclient.get_place(map_name, ids[n])
        assert set(got.globals) == {"g"}, f"{n}: channels {sorted(got.globals)}"
        assert_close(got.globals["g"], want.global_descriptor, f"{n}: global g")
        assert np.linalg.norm(got.globals["g"]) == pytest.approx(1.0, abs=1e-5)
        assert got.vision is not None, f"{n}: no vision part (local_features is set)"
        assert_close(got.vision.keypoints, want.keypoints, f"{n}: vision keypoints")
        assert_close(got.vision.descriptors, want.descriptors, f"{n}: vision descriptors")
        assert_close(got.vision.scores, want.scores, f"{n}: vision scores")
        assert got.image is None

    for n in names:
        hits = eclient.query(map_name, image=images[n], k=3)
        assert hits and hits[0].place_id == ids[n], f"query by {n}: hits {[h.place_id for h in hits]}"
        assert hits[0].global_distance == pytest.approx(0.0, abs=1e-4)
        assert hits.timing is not None and 0.0 < hits.timing.encode_ms <= hits.timing.total_ms
    # A path works as well as bytes; the descriptor the server made answers the same.
    assert eclient.query(map_name, image=IMAGES / "c_32x32.png", k=1)[0].place_id == ids["c_32x32.png"]
    g = eclient.get_place(map_name, ids["d_17x29.png"]).globals["g"]
    assert eclient.query(map_name, g, k=1)[0].place_id == ids["d_17x29.png"]


def test_localize_keyframes_by_image(eclient: placedb.Client, map_name: str) -> None:
    ref = reference_module()
    eclient.create_map(map_name, channels={"g": (8, "cosine", "tiny")}, vision=(8, 2), encoders=[TINY])
    a, b = (IMAGES / "a_40x36.png").read_bytes(), (IMAGES / "b_64x48.png").read_bytes()
    with eclient.localize(map_name, k=3) as session:
        first = session.send(placedb.Place(robot="cam", stamp_ns=1, image=a), add=True)
        session.send(placedb.Place(robot="cam", stamp_ns=2, image=b), add=True)
        # Another robot's keyframe of the same view finds the first one.
        again = session.send(placedb.Place(robot="cam2", stamp_ns=3, image=a))
    assert first.place_id != 0 and again.place_id == 0
    assert again.hits and again.hits[0].place_id == first.place_id, [h.place_id for h in again.hits]
    stored = eclient.get_place(map_name, first.place_id)
    want = ref.encode(spec_of(TINY), a, MODELS)
    assert_close(stored.globals["g"], want.global_descriptor, "keyframe global g")
    assert stored.vision is not None
    assert_close(stored.vision.descriptors, want.descriptors, "keyframe vision descriptors")
    assert eclient.get_map(map_name).place_count == 2


def test_a_jpeg_encodes_near_its_png(eclient: placedb.Client, map_name: str) -> None:
    eclient.create_map(map_name, channels={"g": (8, "cosine", "tiny")}, vision=(8, 2), encoders=[TINY])
    names = ["a_40x36.png", "b_64x48.png", "c_32x32.png"]
    ids = dict(zip(names, eclient.add_places(map_name, [placedb.Place(robot="cam", image=IMAGES / n) for n in names])))
    hits = eclient.query(map_name, image=IMAGES / "b_64x48.jpg", k=3)
    assert hits[0].place_id == ids["b_64x48.png"], [h.place_id for h in hits]


def test_an_image_and_the_encoders_descriptor_together_are_refused(eclient: placedb.Client, map_name: str) -> None:
    eclient.create_map(map_name, channels={"g": (8, "cosine", "tiny")}, vision=(8, 2), encoders=[TINY])
    png = (IMAGES / "a_40x36.png").read_bytes()
    with pytest.raises(placedb.Error) as e:
        eclient.add_places(map_name, [placedb.Place(robot="cam", globals={"g": np.ones(8)}, image=png)])
    assert e.value.code == "INVALID_ARGUMENT", e.value
    with pytest.raises(placedb.Error) as e:
        eclient.add_places(map_name, [placedb.Place(robot="cam", image=b"not an image")])
    assert e.value.code == "INVALID_ARGUMENT", e.value
    assert eclient.get_map(map_name).place_count == 0


def _cases() -> list:
    data = json.loads((MODELS / "reference.json").read_text())
    return data["cases"]


@pytest.mark.parametrize("case", _cases(), ids=lambda c: c["name"])
def test_reference_json_cases(eclient: placedb.Client, map_name: str, case: Dict[str, Any]) -> None:
    """Every committed case (each pooling mode, normalize on/off, with and without
    ImageNet scaling, resized and not): the server's stored place equals reference.json,
    which equals what reference.py computes here."""
    enc = dict(case["encoder"])
    enc["mean"], enc["std"] = tuple(enc["mean"]), tuple(enc["std"])
    encoder = placedb.Encoder(**enc)
    dim = len(case["global"])
    vision = None
    if case["vision"] is not None:
        n = len(case["vision"]["scores"])
        vision = (len(case["vision"]["descriptors"]) // n, 2)
    eclient.create_map(map_name, channels={"g": (dim, "l2", encoder.name)}, vision=vision, encoders=[encoder])
    [pid] = eclient.add_places(map_name, [placedb.Place(robot="cam", image=MODELS / case["image"])])
    got = eclient.get_place(map_name, pid)
    assert_close(got.globals["g"], case["global"], "global")
    fresh = reference_module().encode(spec_of(encoder), MODELS / case["image"], MODELS)
    assert_close(fresh.global_descriptor, case["global"], "reference.py now vs reference.json")
    if case["vision"] is None:
        assert got.vision is None
    else:
        assert got.vision is not None
        assert_close(got.vision.keypoints.reshape(-1), case["vision"]["keypoints"], "vision keypoints")
        assert_close(got.vision.descriptors.reshape(-1), case["vision"]["descriptors"], "vision descriptors")
        assert_close(got.vision.scores, case["vision"]["scores"], "vision scores")
