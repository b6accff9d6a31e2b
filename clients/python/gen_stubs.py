#!/usr/bin/env python3
"""Regenerate (or check) the committed gRPC/protobuf stubs of the placedb Python client.

The stubs under ``placedb/_proto/`` are generated from ``proto/placedb/v1/*.proto`` at
the repository root by grpcio-tools, with one change: protoc writes absolute imports
between the generated modules (``from placedb.v1 import placedb_pb2``), which are
rewritten to relative ones (``from . import placedb_pb2``) so they work inside the
``placedb`` package.

    python clients/python/gen_stubs.py           # rewrite placedb/_proto/ from the proto
    python clients/python/gen_stubs.py --check   # exit 1 if the committed stubs differ

The output depends on the grpcio-tools version (the protobuf gencode version is
written into the files), so both modes require the version pinned below; change the
pin, regenerate and raise the ``grpcio``/``protobuf`` floors in pyproject.toml together.
"""

from __future__ import annotations

import argparse
import difflib
import re
import sys
import tempfile
from pathlib import Path

#: The grpcio-tools release the committed stubs were generated with.
GRPCIO_TOOLS_VERSION = "1.86.0"

HERE = Path(__file__).resolve().parent
REPO = HERE.parent.parent
PROTO_ROOT = REPO / "proto"
PROTO_DIR = PROTO_ROOT / "placedb" / "v1"
OUT = HERE / "placedb" / "_proto"
# Files in OUT that are written by hand, not generated.
HAND_WRITTEN = {"__init__.py"}

_ABSOLUTE_IMPORT = re.compile(r"^from placedb\.v1 import (\w+)", re.MULTILINE)


def _tools_version() -> str | None:
    try:
        from importlib.metadata import PackageNotFoundError, version
    except ImportError:  # pragma: no cover - Python < 3.8
        return None
    try:
        return version("grpcio-tools")
    except PackageNotFoundError:
        return None


def generate() -> dict[str, str]:
    """Runs protoc on every proto of placedb.v1; returns {file name: contents}."""
    try:
        from grpc_tools import protoc
    except ImportError:
        sys.exit(f"gen_stubs: grpcio-tools is not installed; pip install grpcio-tools=={GRPCIO_TOOLS_VERSION}")
    try:
        import importlib.resources as resources

        well_known = str(resources.files("grpc_tools") / "_proto")
    except Exception:  # pragma: no cover - very old importlib
        import pkg_resources  # type: ignore[import-not-found]

        well_known = pkg_resources.resource_filename("grpc_tools", "_proto")
    protos = sorted(PROTO_DIR.glob("*.proto"))
    if not protos:
        sys.exit(f"gen_stubs: no .proto files in {PROTO_DIR}")
    with tempfile.TemporaryDirectory() as tmp:
        args = [
            "grpc_tools.protoc",
            f"-I{PROTO_ROOT}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            *(str(p) for p in protos),
        ]
        if protoc.main(args) != 0:
            sys.exit("gen_stubs: protoc failed (see above)")
        out: dict[str, str] = {}
        for f in sorted((Path(tmp) / "placedb" / "v1").iterdir()):
            if f.is_file():
                out[f.name] = _ABSOLUTE_IMPORT.sub(r"from . import \1", f.read_text(encoding="utf-8"))
    return out


def committed() -> dict[str, str]:
    return {
        f.name: f.read_text(encoding="utf-8")
        for f in sorted(OUT.iterdir())
        if f.is_file() and f.name not in HAND_WRITTEN and f.suffix in (".py", ".pyi")
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--check", action="store_true", help="fail if the committed stubs differ from the proto")
    args = ap.parse_args()
    have = _tools_version()
    if have != GRPCIO_TOOLS_VERSION:
        print(
            f"gen_stubs: grpcio-tools {have or '(not installed)'} is installed; the stubs are pinned to "
            f"{GRPCIO_TOOLS_VERSION} (pip install grpcio-tools=={GRPCIO_TOOLS_VERSION}, or change the pin "
            "in gen_stubs.py and the floors in pyproject.toml together)",
            file=sys.stderr,
        )
        return 2
    fresh = generate()
    if args.check:
        old = committed()
        bad = sorted(set(fresh) | set(old))
        bad = [n for n in bad if fresh.get(n) != old.get(n)]
        for name in bad:
            if name not in old:
                print(f"gen_stubs: {name} is missing from {OUT}", file=sys.stderr)
            elif name not in fresh:
                print(f"gen_stubs: {name} in {OUT} is stale (no proto generates it)", file=sys.stderr)
            else:
                diff = difflib.unified_diff(
                    old[name].splitlines(), fresh[name].splitlines(), f"committed/{name}", f"generated/{name}",
                    lineterm="", n=1,
                )
                print("\n".join(list(diff)[:40]), file=sys.stderr)
        if bad:
            print(
                f"gen_stubs: the committed stubs do not match {PROTO_DIR.relative_to(REPO)}; "
                "run python clients/python/gen_stubs.py and commit the result",
                file=sys.stderr,
            )
            return 1
        print(f"gen_stubs: {len(fresh)} stub files match the proto (grpcio-tools {GRPCIO_TOOLS_VERSION})")
        return 0
    for name in committed():
        if name not in fresh:
            (OUT / name).unlink()
    for name, text in fresh.items():
        (OUT / name).write_text(text, encoding="utf-8")
    print(f"gen_stubs: wrote {len(fresh)} files to {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
