"""Point clouds from arrays and files, for ``Place(cloud=...)`` and ``query(cloud=...)``.

Pure functions on NumPy: ``.npy``, PCD (ASCII and binary) and PLY (ASCII and binary, either
byte order) are parsed here; LAS / LAZ go through ``laspy``, imported only when needed.
Non-finite points are kept: the server skips them.
"""

from __future__ import annotations

import io
import os
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np
import numpy.typing as npt

from ._types import CloudLike, Error

__all__ = ["read_cloud"]

#: ``(points (N, 3) float32, intensity (N,) float32 or None)``
Cloud = Tuple[npt.NDArray[np.float32], Optional[npt.NDArray[np.float32]]]

# Names an intensity column goes by (compared lower-case): PCL / PDAL, CloudCompare.
_INTENSITY = ("intensity", "scalar_intensity")
_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}  # fmt: skip
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}  # fmt: skip
_PLY_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}


class _Bad(ValueError):
    """A cloud that cannot be read; ``part`` is the sub-field (``.points``, ``.intensity``)."""

    def __init__(self, message: str, part: str = "", code: str = "INVALID_ARGUMENT") -> None:
        super().__init__(message)
        self.part, self.code = part, code


def read_cloud(source: CloudLike) -> Cloud:
    """A point cloud as ``(points, intensity)``: ``points`` a float32 ``(N, 3)`` array of
    x, y, z (metres, in the sensor frame), ``intensity`` float32 ``(N,)`` or None.

    ``source`` is an ``(N, 3)`` array, ``(N, 4)`` with intensity as the last column, a
    flat ``x, y, z, x, y, z, ...`` vector, a structured array with fields ``x``, ``y``,
    ``z`` (and ``intensity``), a ``(points, intensity)`` pair, or the path of a ``.npy``
    file (any of those arrays), a ``.pcd`` (``DATA ascii`` or ``binary``), a ``.ply``
    (``ascii``, ``binary_little_endian`` or ``binary_big_endian``; vertex ``x``, ``y``,
    ``z`` and optionally ``intensity`` / ``scalar_intensity``) or a ``.las`` / ``.laz``
    (needs ``pip install laspy``, and ``laspy[lazrs]`` for ``.laz``). Non-finite points
    are kept (the server skips them). Coordinates come as stored: the server wants the
    sensor frame, so move a georeferenced LAS tile there first (Scan Context bins only
    points within ``max_range_m`` of the origin). Raises :class:`placedb.Error` naming the file:
    ``INVALID_ARGUMENT`` for what cannot be read (a ``binary_compressed`` PCD included:
    convert it first), ``FAILED_PRECONDITION`` when laspy is missing.
    """
    return load(source, "cloud")


def load(source: Any, field_name: str) -> Cloud:
    """:func:`read_cloud` with errors naming ``field_name`` (``places[0].cloud``)."""
    path = os.fspath(source) if isinstance(source, (str, os.PathLike)) else None
    try:
        if path is None:
            return _from_value(source)
        return _read_file(path)
    except OSError as e:
        raise Error("INVALID_ARGUMENT", f"{field_name}: cannot read {path!r} ({e.strerror or e})") from None
    except ValueError as e:  # _Bad, or NumPy refusing what a header promised
        part, code = (e.part, e.code) if isinstance(e, _Bad) else ("", "INVALID_ARGUMENT")
        where = f"{path!r}: " if path is not None else ""
        raise Error(code, f"{field_name}{part}: {where}{e}") from None


def _floats(value: Any, part: str) -> npt.NDArray[np.float32]:
    try:
        return np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as e:
        raise _Bad(f"is not a numeric array ({e})", part) from None


def _from_value(value: Any) -> Cloud:
    if isinstance(value, tuple) and len(value) == 2 and np.ndim(value[0]) == 2:
        points, intensity = _from_value(value[0])
        if value[1] is not None:
            intensity = _floats(value[1], ".intensity").reshape(-1)
            if len(intensity) != len(points):
                raise _Bad(f"has {len(intensity)} values for {len(points)} points (one each, or none)", ".intensity")
        return points, intensity
    a = np.asarray(value)
    if a.dtype.names:
        return _pick({n: a[n].reshape(a.size, -1)[:, 0] for n in a.dtype.names}, "the array")
    a = _floats(a, ".points")
    if a.ndim == 1:
        if a.size % 3:
            raise _Bad(f"has {a.size} values, not a multiple of 3 (x, y, z)", ".points")
        return a.reshape(-1, 3), None
    if a.ndim != 2 or a.shape[1] not in (3, 4):
        raise _Bad(f"expected an (N, 3) or (N, 4) array (x, y, z[, intensity]), got shape {a.shape}", ".points")
    return np.ascontiguousarray(a[:, :3]), (np.ascontiguousarray(a[:, 3]) if a.shape[1] == 4 else None)


def _pick(columns: Mapping[str, Any], what: str) -> Cloud:
    """x, y, z (and intensity) out of named columns, compared case-insensitively."""
    lower = {k.lower(): v for k, v in columns.items()}
    missing = [a for a in "xyz" if a not in lower]
    if missing:
        raise _Bad(f"{what} has no {', '.join(missing)} field (it has {', '.join(columns) or 'none'})")
    points = np.stack([np.asarray(lower[a], dtype=np.float32) for a in "xyz"], axis=1)
    found = next((lower[k] for k in _INTENSITY if k in lower), None)
    return points, (None if found is None else np.asarray(found, dtype=np.float32))


def _read_file(path: str) -> Cloud:
    ext = os.path.splitext(path)[1].lower()
    if ext in (".las", ".laz"):
        return _las(path, ext)
    readers = {".npy": _npy, ".pcd": _pcd, ".ply": _ply}
    if ext not in readers:
        raise _Bad(f"unknown cloud file type {ext or '(no extension)'!r}; expected .npy, .pcd, .ply, .las or .laz")
    with open(path, "rb") as f:
        data = f.read()
    return readers[ext](data)


def _npy(data: bytes) -> Cloud:
    return _from_value(np.load(io.BytesIO(data), allow_pickle=False))


def _unique(names: List[str]) -> List[str]:
    """Field names NumPy accepts: PCL pads with repeated ``_`` fields."""
    out: List[str] = []
    for i, n in enumerate(names):
        out.append(n if n and n not in out else f"{n or 'field'}__{i}")
    return out


def _pcd_points(header: Mapping[str, List[str]]) -> int:
    """POINTS, else WIDTH x HEIGHT."""
    try:
        if header.get("POINTS"):
            return int(header["POINTS"][0])
        return int(header["WIDTH"][0]) * int(header.get("HEIGHT", ["1"])[0])
    except (KeyError, IndexError, ValueError):
        raise _Bad("the header has no valid POINTS (or WIDTH and HEIGHT)") from None


def _pcd(data: bytes) -> Cloud:
    header: Dict[str, List[str]] = {}
    pos = 0
    while "DATA" not in header:
        end = data.find(b"\n", pos)
        if end < 0:
            raise _Bad("no DATA line in the header: not a PCD file?")
        words = data[pos:end].decode("ascii", "replace").split()
        pos = end + 1
        if words and not words[0].startswith("#"):
            header[words[0].upper()] = words[1:]
    names, types = header.get("FIELDS", []), [t.upper() for t in header.get("TYPE", [])]
    sizes = [int(s) for s in header.get("SIZE", [])]
    counts = [int(c) for c in header.get("COUNT", ["1"] * len(names))]
    if not names or not len(names) == len(types) == len(sizes) == len(counts):
        raise _Bad("FIELDS, SIZE, TYPE and COUNT do not describe the same fields")
    n = _pcd_points(header)
    kind = (header["DATA"] or ["?"])[0].lower()
    if kind == "binary_compressed":
        raise _Bad(
            "is a binary_compressed PCD, which placedb does not read; convert it to binary or ascii first "
            "(pcl_convert_pcd_ascii_binary IN OUT 1, or Open3D: o3d.io.write_point_cloud(OUT, "
            "o3d.io.read_point_cloud(IN), compressed=False))"
        )
    if kind == "ascii":
        values = np.array(data[pos:].decode("ascii", "replace").split(), dtype=np.float64)
        width = sum(counts)
        if values.size != n * width:
            raise _Bad(f"has {values.size} values for {n} points of {width} (truncated?)")
        values, starts = values.reshape(n, width), np.cumsum([0, *counts])
        return _pick({f: values[:, s] for f, s in zip(names, starts)}, "the PCD")
    if kind != "binary":
        raise _Bad(f"DATA is {kind!r}; expected ascii or binary")
    fields = []
    for f, t, s, c in zip(_unique(names), types, sizes, counts):
        if (t, s) not in _PCD_TYPES:
            raise _Bad(f"field {f!r} has TYPE {t} SIZE {s}, which PCD does not define")
        fields.append((f, "<" + _PCD_TYPES[t, s], (c,) if c > 1 else ()))
    dtype = np.dtype(fields)
    if len(data) - pos < n * dtype.itemsize:
        raise _Bad(f"has {len(data) - pos} bytes of data for {n} points of {dtype.itemsize} bytes (truncated?)")
    rows = np.frombuffer(data, dtype, count=n, offset=pos)
    return _pick({f: rows[u].reshape(n, -1)[:, 0] for f, u in zip(names, dtype.names or ())}, "the PCD")


def _ply(data: bytes) -> Cloud:
    end = data.find(b"\nend_header")
    if not data.startswith(b"ply") or end < 0:
        raise _Bad("not a PLY file (no 'ply' ... 'end_header' header)")
    body = data.find(b"\n", end + 1) + 1 or len(data)
    fmt, elements = "", []  # type: str, List[Tuple[str, int, List[Tuple[str, Optional[str]]]]]
    for line in data[:end].decode("ascii", "replace").splitlines()[1:]:
        w = line.split()
        if not w or w[0] in ("comment", "obj_info"):
            continue
        if w[0] == "format" and len(w) > 1:
            fmt = w[1]
        elif w[0] == "element" and len(w) == 3:
            elements.append((w[1], int(w[2]), []))
        elif w[0] == "property" and elements and len(w) >= 3:
            kind = None if w[1] == "list" else _PLY_TYPES.get(w[1])
            if kind is None and w[1] != "list":
                raise _Bad(f"property {w[-1]!r} has unknown type {w[1]!r}")
            elements[-1][2].append((w[-1], kind))
    if fmt not in _PLY_FORMATS:
        raise _Bad(f"format is {fmt!r}; expected ascii, binary_little_endian or binary_big_endian")
    skip = 0  # lines (ascii) or bytes (binary) of the elements before the vertices
    for name, count, props in elements:
        if name == "vertex":
            break
        if fmt != "ascii" and any(t is None for _, t in props):
            raise _Bad(f"element {name!r} comes before vertex and has list properties, which this reader cannot skip")
        skip += count if fmt == "ascii" else count * sum(np.dtype(t).itemsize for _, t in props)
    else:
        raise _Bad("has no vertex element")
    if any(t is None for _, t in props):
        raise _Bad("vertex has a list property; expected scalar x, y, z (and intensity)")
    if fmt == "ascii":
        lines = data[body:].decode("ascii", "replace").splitlines()[skip : skip + count]
        values = np.array(" ".join(lines).split(), dtype=np.float64)
        if len(lines) < count or values.size != count * len(props):
            raise _Bad(f"has {len(lines)} vertex lines / {values.size} values for {count} vertices (truncated?)")
        values = values.reshape(count, len(props))
        return _pick({p: values[:, i] for i, (p, _) in enumerate(props)}, "the PLY vertex")
    names = [p for p, _ in props]
    dtype = np.dtype([(u, _PLY_FORMATS[fmt] + str(t)) for u, (_, t) in zip(_unique(names), props)])
    if len(data) - body - skip < count * dtype.itemsize:
        have = len(data) - body - skip
        raise _Bad(f"has {have} bytes of vertex data for {count} vertices of {dtype.itemsize} bytes (truncated?)")
    rows = np.frombuffer(data, dtype, count=count, offset=body + skip)
    return _pick({p: rows[u] for p, u in zip(names, dtype.names or ())}, "the PLY vertex")


def _las(path: str, ext: str) -> Cloud:
    lazrs = " (and 'laspy[lazrs]' for .laz)" if ext == ".laz" else ""
    try:
        import laspy  # type: ignore[import-not-found, import-untyped, unused-ignore]
    except ImportError:
        raise _Bad(f"reading {ext} files needs laspy: pip install laspy{lazrs}", code="FAILED_PRECONDITION") from None
    try:
        las = laspy.read(path)
    except OSError:
        raise
    except Exception as e:  # laspy.errors.LaspyException and what its backends raise
        hint = "; pip install 'laspy[lazrs]' to read .laz" if ext == ".laz" and "laz" in str(e).lower() else ""
        raise _Bad(f"laspy cannot read it ({e}){hint}") from None
    points = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)], axis=1).astype(np.float32)
    return points, np.asarray(las.intensity, dtype=np.float32)
