"""Tokens: the client sends ``authorization: Bearer <token>`` on every call and stream."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Server

import placedb


def test_admin_token_and_wrong_tokens(auth_server: Server, admin_token: str) -> None:
    for token in (None, "wrong-token", admin_token + "x"):
        with auth_server.client(token) as c:
            with pytest.raises(placedb.Error) as e:
                c.list_maps()
            assert e.value.code == "UNAUTHENTICATED", token
            assert e.value.message
    with auth_server.client(admin_token) as admin:
        admin.create_map("auth_admin", channels={"g": (4, "l2")})
        [pid] = admin.add_places("auth_admin", [placedb.Place(robot="r1", globals={"g": np.ones(4)})])
        assert "auth_admin" in [m.name for m in admin.list_maps()]
        assert admin.query("auth_admin", np.ones(4))[0].place_id == pid
        # Streams carry the token too.
        with admin.watch("auth_admin", timeout=60) as w:
            assert next(w).place.id == pid
        with admin.localize("auth_admin") as s:
            assert s.send(placedb.Place(robot="r2", globals={"g": np.ones(4)})).hits[0].place_id == pid
    with auth_server.client("wrong-token") as c:
        with pytest.raises(placedb.Error) as e:
            next(c.watch("auth_admin", timeout=60))
        assert e.value.code == "UNAUTHENTICATED"


def test_robot_token_writes_only_its_own_places(auth_server: Server, admin_token: str) -> None:
    with auth_server.client(admin_token) as admin:
        admin.create_map("auth_robot", channels={"g": (4, "l2")})
    status, body = auth_server.rest("POST", "/v1/maps/auth_robot/robots", {"robot_id": "r1"}, token=admin_token)
    assert status == 201, body
    with auth_server.client(body["token"]) as robot:
        [pid] = robot.add_places("auth_robot", [placedb.Place(robot="r1", globals={"g": np.ones(4)})])
        assert robot.get_place("auth_robot", pid).robot == "r1"
        with pytest.raises(placedb.Error) as e:
            robot.add_places("auth_robot", [placedb.Place(robot="r2", globals={"g": np.ones(4)})])
        assert e.value.code == "PERMISSION_DENIED" and "places[0]" in e.value.message
        with pytest.raises(placedb.Error) as e:
            robot.create_map("robot_made", channels={"g": (4, "l2")})
        assert e.value.code == "PERMISSION_DENIED"
