"""Fixtures: the real ``placedb`` server binary on 127.0.0.1, port 0, a temporary data
directory; the bound addresses are read from the ``grpc listening on`` / ``http
listening on`` lines it prints on stdout (as the Rust end-to-end tests do).

The binary is ``$PLACEDB_BIN``, else ``target/debug/placedb`` at the repository root
(``cargo build -p placedb-server``; ``scripts/test-python`` builds it).
"""

from __future__ import annotations

import itertools
import json
import os
import selectors
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence

import pytest

import placedb

REPO = Path(__file__).resolve().parents[3]
# A bound on a hung start, not a timing assertion.
START_TIMEOUT_S = 60.0


def built(env: str, name: str, package: str) -> Path:
    """``$env``, else ``target/debug/NAME``; fails the test, saying how to build it, if missing."""
    value = os.environ.get(env)
    path = Path(value) if value else REPO / "target" / "debug" / name
    if not path.exists():
        pytest.fail(f"{path} is missing: run `cargo build -p {package}` (or set {env})")
    return path


def binary() -> Path:
    return built("PLACEDB_BIN", "placedb", "placedb-server")


class Server:
    """One running ``placedb serve``; ``grpc`` and ``http`` are its bound addresses."""

    def __init__(self, data_dir: Path, args: Sequence[str] = (), env: Optional[Dict[str, str]] = None) -> None:
        self.data_dir = data_dir
        self.log_path = data_dir.with_suffix(".log")
        # The server reads its settings from PLACEDB_* variables too: leave out all but the log
        # filter and the kernel switch.
        keep = {"PLACEDB_LOG", "PLACEDB_PORTABLE"}
        clean = {k: v for k, v in os.environ.items() if not k.startswith("PLACEDB_") or k in keep}
        clean.update(env or {})
        self._log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [str(binary()), "serve", "--data-dir", str(data_dir),
             "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", *args],
            stdout=subprocess.PIPE, stderr=self._log, stdin=subprocess.DEVNULL, env=clean,
        )  # fmt: skip
        self.grpc, self.http = self._read_addresses()
        # Keep draining stdout so the server never blocks on a full pipe.
        threading.Thread(target=self._drain, daemon=True).start()

    def _read_addresses(self) -> tuple:
        assert self.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stdout, selectors.EVENT_READ)
        found: Dict[str, str] = {}
        buf = b""
        deadline = time.monotonic() + START_TIMEOUT_S
        while len(found) < 2:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(timeout=left):
                self.stop()
                pytest.fail(f"placedb did not print its listening lines within {START_TIMEOUT_S} s; see {self.log_path}")
            chunk = os.read(self.proc.stdout.fileno(), 4096)
            if not chunk:
                self.stop()
                pytest.fail(f"placedb exited before listening:\n{self.log_path.read_text(errors='replace')[-4000:]}")
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                text = line.decode(errors="replace").strip()
                for face in ("grpc", "http"):
                    prefix = f"{face} listening on "
                    if text.startswith(prefix):
                        found[face] = text[len(prefix) :]
        sel.close()
        return found["grpc"], found["http"]

    def _drain(self) -> None:
        assert self.proc.stdout is not None
        while self.proc.stdout.read(4096):
            pass

    def client(self, token: Optional[str] = None) -> placedb.Client:
        return placedb.Client(self.grpc, token=token, timeout=60)

    def rest(self, method: str, path: str, body: Optional[dict] = None, token: Optional[str] = None) -> tuple:
        """One REST call: (status, parsed JSON body)."""
        req = urllib.request.Request(
            f"http://{self.http}{path}",
            method=method,
            data=json.dumps(body).encode() if body is not None else None,
            headers={"content-type": "application/json", **({"authorization": f"Bearer {token}"} if token else {})},
        )
        try:
            with urllib.request.urlopen(req, timeout=60) as r:
                return r.status, json.loads(r.read() or b"null")
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read() or b"null")

    def stop(self) -> Optional[int]:
        """SIGTERM, then the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """A server with auth off, shared by the tests (each uses its own maps)."""
    s = Server(tmp_path_factory.mktemp("open") / "data")
    yield s
    assert s.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {s.log_path}"


@pytest.fixture(scope="session")
def admin_token() -> str:
    return "test-admin-" + os.urandom(8).hex()


@pytest.fixture(scope="session")
def auth_server(tmp_path_factory: pytest.TempPathFactory, admin_token: str) -> Iterator[Server]:
    """A server with an admin token (given through PLACEDB_ADMIN_TOKEN, as the help advises)."""
    s = Server(tmp_path_factory.mktemp("auth") / "data", env={"PLACEDB_ADMIN_TOKEN": admin_token})
    yield s
    assert s.stop() == 0, f"placedb did not exit cleanly on SIGTERM; see {s.log_path}"


@pytest.fixture
def client(server: Server) -> Iterator[placedb.Client]:
    c = server.client()
    yield c
    c.close()


_names = itertools.count()


@pytest.fixture
def map_name(request: pytest.FixtureRequest) -> str:
    """A map name no other test uses."""
    return f"{request.node.name[:40]}_{next(_names)}".replace("[", "_").replace("]", "").replace("-", "_")


def place_ids(hits: List[placedb.Hit]) -> List[int]:
    return [h.place_id for h in hits]
