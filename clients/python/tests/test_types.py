"""Conversions between the Python values and the wire messages (no server)."""

from __future__ import annotations

import numpy as np
import pytest

import placedb
from placedb import _convert as t
from placedb import pb


def test_local_features_are_flattened_row_major() -> None:
    kp = np.arange(6).reshape(3, 2)
    desc = np.arange(12).reshape(3, 4)
    msg = t.place_in(placedb.Place(robot="r", globals={"g": [1, 2]}, vision=(kp, desc)), "places[0]")
    assert list(msg.vision.keypoints) == [0, 1, 2, 3, 4, 5]
    assert list(msg.vision.descriptors) == list(range(12))
    back = t.place_out(msg)
    np.testing.assert_array_equal(back.vision.keypoints, kp)
    np.testing.assert_array_equal(back.vision.descriptors, desc)
    assert back.vision.keypoints.dtype == np.float32
    assert back.lidar is None


def test_super_features_take_their_row_count_from_the_schema() -> None:
    f = pb.LocalFeatures(superfeatures=list(range(12)))
    assert t.features_out(f, "vision", placedb.LocalSchema(8, 2, 4, 3)).superfeatures.shape == (3, 4)
    assert t.features_out(f, "vision", None).superfeatures.shape == (12,)


def test_poses() -> None:
    assert t.pose_in((1, 2, 3), "pose") == pb.Pose(x=1, y=2, z=3, qw=1)
    assert t.pose_in(np.array([1, 2, 3, 0, 1, 0, 0]), "pose") == pb.Pose(x=1, y=2, z=3, qx=1)
    assert t.pose_in(placedb.Pose(1, 2, 3, frame="map"), "pose").frame == "map"
    with pytest.raises(placedb.Error) as e:
        t.pose_in((1, 2), "places[3].pose")
    assert e.value.code == "INVALID_ARGUMENT" and e.value.message.startswith("places[3].pose: ")


def test_hit_matrices() -> None:
    h = t.hit_out(pb.Hit(place_id=3, homography=list(range(9)), rigid_transform=list(range(16))))
    assert h.homography.shape == (3, 3) and h.homography[1, 0] == 3
    assert h.rigid_transform.shape == (4, 4) and h.rigid_transform[0, 3] == 3
    assert t.hit_out(pb.Hit(place_id=3)).homography is None


def test_client_side_checks_raise_the_one_error_type() -> None:
    with pytest.raises(placedb.Error) as e:
        t.metric_of("manhattan", "schema.channels[0].metric")
    assert e.value.code == "INVALID_ARGUMENT" and "schema.channels[0].metric" in e.value.message
    assert t.metric_of("METRIC_COSINE", "m") == pb.METRIC_COSINE
    with pytest.raises(placedb.Error) as e:
        t.features_in((np.zeros((3, 2)), np.zeros((2, 8))), "vision")
    assert "vision.descriptors: has 2 rows for 3 keypoints" in e.value.message
    with pytest.raises(placedb.Error):
        t.vector(np.zeros((2, 2)), "global_descriptor")
    with pytest.raises(placedb.Error) as e:
        placedb.Client("127.0.0.1:1", token="bad\ntoken")
    assert e.value.code == "INVALID_ARGUMENT" and "token" in e.value.message
