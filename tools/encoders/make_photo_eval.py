#!/usr/bin/env python3
"""A place-recognition evaluation built from the real photographs scikit-image ships, for
the server's image encoders (issue #12) and ``placedb-cli eval``.

    target/tools-venv/bin/pip install scikit-image pillow protobuf    # once
    target/tools-venv/bin/python tools/encoders/make_photo_eval.py --out target/photo-eval

**Places.** Each photograph (and each tiled texture canvas, below) is a site 1000 m from
the next: photo *i* is offset by (1000 * i, 0) m. On each site, crop centres lie on a
regular grid of ``--spacing`` px (96 by default: side by side, neighbouring crops
overlap by 40..57 % of their width); every centre is one place: an axis-aligned square
crop of a random size in [``--min-window``, ``--max-window``] px (160..224), stored as a
PNG in ``Place.image``, with ``pose.x = 1000 * i + cx / 10``, ``pose.y = cy / 10``
(metres; crop centres 9.6 m apart) and ``robot_id = photo-<name>``.

**Queries.** A different view of a place's scene, rendered from the whole photograph (so a
warped view shows real neighbouring content, not black borders), with the place's crop
centre as its true pose. Four kinds, in turn:

* ``homography``: a moderate viewpoint change: each corner of the crop moved by up to
  8..16 % of the window in x and y (the bound drawn per query), a rotation of up to 8
  degrees, zoom 0.9..1.1;
* ``illumination``: gamma 0.45..2.2, contrast 0.5..1.5, brightness +-0.15, a colour cast
  (per-channel gain 0.8..1.2) and a linear shadow ramp, on a slight warp (3 %);
* ``occlusion``: a rectangle of 15..30 % of the image covered by a patch of another
  photograph (an object in front), on a slight warp (4 %);
* ``scale``: zoom 0.78..0.88 or 1.14..1.28, a rotation of up to 5 degrees, slight warp.

Every query also gets sensor noise (sigma 2/255) and a random size in [min, max]
window.

**Aliasing.** ``brick``, ``grass`` and ``gravel`` (512 x 512 texture photographs) become
three extra sites, each a 2 x 2 canvas of the texture (downscaled to ``--tile`` px) under
four *different* flips/rotations: crops from different tiles are the same texture and
look alike, but lie a tile (32 m) apart (other textures' sites 1000 m away), so they
are negatives for each other.

Writes to ``--out``: ``database.pb`` and ``queries.pb`` (streams of length-delimited
``placedb.v1.Place``: varint length + ``SerializeToString(deterministic=True)``),
``schema.json`` (the ``MapSchema``: channel ``vit`` 384-d COSINE filled by encoder
``vit``, the ViT-S/14 of ``scripts/fetch-vit`` with GeM pooling and patch-token local
features), ``schema_cls.json`` (the same with CLS pooling), ``manifest.json`` (what each
place and query is) and ``preview.png`` (a few places next to their queries). Seeded
(``--seed``, numpy ``default_rng``): the same arguments give the same bytes.

A query counts as found when a database place within ``--radius`` metres of its pose is
retrieved; its own crop centre is at 0 m and the nearest other crop at 9.6 m, so
``--radius 5`` accepts only the source crop, ``--radius 10`` also its four grid
neighbours (which overlap it by 40..57 %).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from pathlib import Path
from typing import Any, Dict, List, Tuple

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "clients" / "python" / "placedb" / "_proto"))

#: Photographs of scenes (skimage.data names) that ship with scikit-image 0.26 (no pooch).
SCENES = [
    "astronaut", "coffee", "chelsea", "rocket", "camera", "coins", "page", "text",
    "hubble_deep_field", "immunohistochemistry", "cell", "moon", "retina", "clock",
    "stereo_motorcycle",
]  # fmt: skip
#: Texture photographs: the look-alike sites.
TEXTURES = ["brick", "grass", "gravel"]
KINDS = ["homography", "illumination", "occlusion", "scale"]
SITE_SPACING_M = 1000.0
PX_PER_M = 10.0

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
VIT = {
    "name": "vit",
    "model": "vit_s14_tokens.onnx",
    "input": "input_image",
    "output": "/backbone/layernorm/Add_1_output_0",
    "width": 224,
    "height": 224,
    "mean": IMAGENET_MEAN,
    "std": IMAGENET_STD,
    "pooling": "POOLING_GEM",
    "normalize": True,
    "local_features": True,
}


def schema(pooling: str, inlier_threshold: float | None, output: str) -> Dict[str, Any]:
    s: Dict[str, Any] = {
        "channels": [{"name": "vit", "dim": 384, "metric": "METRIC_COSINE", "encoder": "vit"}],
        "vision": {"descriptor_dim": 384, "keypoint_dim": 2},
        "encoders": [dict(VIT, pooling=pooling, output=output)],
    }
    if inlier_threshold is not None:
        s["defaults"] = {"inlier_threshold_vision": inlier_threshold}
    return s


# -- images --------------------------------------------------------------------------------


def rgb_float(a: np.ndarray) -> np.ndarray:
    """[H, W, 3] float32 in 0..1 from a gray or RGB(A) uint8 array."""
    if a.ndim == 2:
        a = np.stack([a] * 3, axis=-1)
    a = a[..., :3]
    return a.astype(np.float32) / 255.0


def resize(img: np.ndarray, h: int, w: int) -> np.ndarray:
    from skimage.transform import resize as sk_resize

    return sk_resize(img, (h, w), order=1, anti_aliasing=True, preserve_range=True).astype(np.float32)


def load_scene(name: str) -> np.ndarray:
    """The photograph, scaled so its long side is 576 px (upscaled by at most 1.2) and its
    short side at least 288 px."""
    import skimage.data as data

    a = getattr(data, name)()
    if isinstance(a, tuple):  # stereo_motorcycle: (left, right, disparity)
        a = a[0]
    img = rgb_float(a)
    h, w = img.shape[:2]
    s = max(288.0 / min(h, w), min(1.2, 576.0 / max(h, w)))
    return resize(img, round(h * s), round(w * s)) if abs(s - 1.0) > 1e-6 else img


D4 = [
    lambda t: t,
    lambda t: np.rot90(t, 1),
    lambda t: np.rot90(t, 2),
    lambda t: np.rot90(t, 3),
    lambda t: t[:, ::-1],
    lambda t: t[::-1, :],
    lambda t: np.rot90(t, 1)[:, ::-1],
    lambda t: np.rot90(t, 1)[::-1, :],
]


def load_texture_canvas(name: str, tile: int, rng: np.random.Generator) -> Tuple[np.ndarray, List[int]]:
    """A 2 x 2 canvas of the texture under four different flips/rotations."""
    import skimage.data as data

    t = resize(rgb_float(getattr(data, name)()), tile, tile)
    ops = [int(i) for i in rng.permutation(len(D4))[:4]]
    tiles = [np.ascontiguousarray(D4[i](t)) for i in ops]
    canvas = np.concatenate([np.concatenate(tiles[:2], axis=1), np.concatenate(tiles[2:], axis=1)], axis=0)
    return canvas, ops


def png(img: np.ndarray) -> bytes:
    from PIL import Image

    b = io.BytesIO()
    Image.fromarray(np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8), "RGB").save(b, format="PNG")
    return b.getvalue()


def grid_centres(h: int, w: int, spacing: int, margin: int) -> List[Tuple[float, float]]:
    """(cx, cy) on a grid of `spacing` px, at least `margin` px from the borders, centred."""

    def axis(n_px: int) -> List[float]:
        free = n_px - 2 * margin
        if free < 0:
            return [n_px / 2.0]
        n = free // spacing + 1
        start = (n_px - (n - 1) * spacing) / 2.0
        return [start + k * spacing for k in range(n)]

    return [(x, y) for y in axis(h) for x in axis(w)]


def crop(img: np.ndarray, cx: float, cy: float, win: int) -> np.ndarray:
    x0, y0 = int(round(cx - win / 2)), int(round(cy - win / 2))
    h, w = img.shape[:2]
    x0, y0 = min(max(x0, 0), w - win), min(max(y0, 0), h - win)
    return img[y0 : y0 + win, x0 : x0 + win]


def render_view(
    img: np.ndarray,
    cx: float,
    cy: float,
    win: int,
    out: int,
    rng: np.random.Generator,
    jitter: float,
    rot_deg: float,
    zoom: float,
) -> np.ndarray:
    """The view an `out` x `out` camera gets of the source quad: the crop square (side
    `win` * `zoom`, rotated by up to `rot_deg`) with each corner moved by up to `jitter` *
    `win` px; a homography from the output square onto the quad, bilinear."""
    from skimage.transform import ProjectiveTransform, warp

    th = math.radians(rng.uniform(-rot_deg, rot_deg))
    c, s = math.cos(th), math.sin(th)
    half = win * zoom / 2.0
    unit = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    quad = unit * half @ np.array([[c, s], [-s, c]]) + [cx, cy]
    quad += rng.uniform(-jitter * win, jitter * win, size=quad.shape)
    dst = np.array([[0, 0], [out, 0], [out, out], [0, out]], dtype=np.float64)
    if hasattr(ProjectiveTransform, "from_estimate"):  # scikit-image >= 0.26
        t = ProjectiveTransform.from_estimate(dst, quad)
        if not t:
            raise RuntimeError("degenerate homography")
    else:
        t = ProjectiveTransform()
        if not t.estimate(dst, quad):
            raise RuntimeError("degenerate homography")
    # warp() maps output (col, row) to input (col, row) with the transform it is given.
    v = warp(img, t, output_shape=(out, out), order=1, mode="reflect", preserve_range=True)
    return v.astype(np.float32)


def photometric(v: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    gamma = math.exp(rng.uniform(math.log(0.45), math.log(2.2)))
    contrast = rng.uniform(0.5, 1.5)
    bright = rng.uniform(-0.15, 0.15)
    gain = rng.uniform(0.8, 1.2, size=3).astype(np.float32)
    h, w = v.shape[:2]
    a = rng.uniform(0, 2 * math.pi)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ramp = ((xx / w - 0.5) * math.cos(a) + (yy / h - 0.5) * math.sin(a)) + 0.5
    shade = 1.0 - rng.uniform(0.2, 0.5) * np.clip(ramp, 0, 1)
    v = np.clip(v, 0, 1) ** gamma
    v = (v - 0.5) * contrast + 0.5 + bright
    v = v * gain * shade[..., None]
    return np.clip(v, 0, 1).astype(np.float32)


def occlude(v: np.ndarray, other: np.ndarray, rng: np.random.Generator) -> Tuple[np.ndarray, float]:
    h, w = v.shape[:2]
    frac = rng.uniform(0.15, 0.30)
    aspect = math.exp(rng.uniform(math.log(0.5), math.log(2.0)))
    rh = min(h, int(round(math.sqrt(frac * h * w / aspect))))
    rw = min(w, int(round(frac * h * w / rh)))
    y0, x0 = int(rng.integers(0, h - rh + 1)), int(rng.integers(0, w - rw + 1))
    oy, ox = int(rng.integers(0, other.shape[0] - rh + 1)), int(rng.integers(0, other.shape[1] - rw + 1))
    v = v.copy()
    v[y0 : y0 + rh, x0 : x0 + rw] = other[oy : oy + rh, ox : ox + rw]
    return v, rh * rw / (h * w)


# -- output --------------------------------------------------------------------------------


def write_stream(path: Path, places: List[Any]) -> None:
    from google.protobuf.internal.encoder import _VarintBytes

    with open(path, "wb") as f:
        for p in places:
            b = p.SerializeToString(deterministic=True)  # map entries in key order: same bytes each run
            f.write(_VarintBytes(len(b)))
            f.write(b)


def preview(path: Path, pairs: List[Tuple[np.ndarray, np.ndarray, str, str]], thumb: int = 128) -> None:
    """A grid of (place, query) pairs, captioned."""
    from PIL import Image, ImageDraw

    cols, cap = 3, 28
    rows = -(-len(pairs) // cols)
    cell_w, cell_h = 2 * thumb + 12, thumb + cap
    sheet = Image.new("RGB", (cols * cell_w + 8, rows * cell_h + 8), "white")
    draw = ImageDraw.Draw(sheet)
    for k, (a, b, top, bottom) in enumerate(pairs):
        r, c = divmod(k, cols)
        x, y = 8 + c * cell_w, 8 + r * cell_h
        for j, im in enumerate((a, b)):
            t = Image.fromarray(np.clip(np.rint(im * 255), 0, 255).astype(np.uint8)).resize((thumb, thumb))
            sheet.paste(t, (x + j * (thumb + 2), y))
        draw.text((x, y + thumb + 2), top, fill="black")
        draw.text((x, y + thumb + 14), bottom, fill="black")
    sheet.quantize(256).save(path, optimize=True)  # a palette keeps the sheet small enough to commit


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "target" / "photo-eval")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--spacing", type=int, default=96, help="crop-centre grid spacing, px (10 px = 1 m)")
    ap.add_argument("--min-window", type=int, default=160)
    ap.add_argument("--max-window", type=int, default=224)
    ap.add_argument("--tile", type=int, default=320, help="texture tile side on the aliasing canvases, px")
    ap.add_argument("--queries", type=int, default=180, help="queries (places drawn without replacement)")
    ap.add_argument(
        "--inlier-threshold",
        type=float,
        default=None,
        help="write defaults.inlier_threshold_vision (px) into the schemas (default: the server's, 4)",
    )
    ap.add_argument(
        "--output-name",
        default=VIT["output"],
        help="the model output the schemas name (default: scripts/fetch-vit's; see docs/eval/vit/README.md)",
    )
    args = ap.parse_args()

    import placedb_pb2 as pb
    from google.protobuf import json_format

    rng = np.random.default_rng(args.seed)
    args.out.mkdir(parents=True, exist_ok=True)

    sites: List[Tuple[str, np.ndarray, str]] = [(n, load_scene(n), "scene") for n in SCENES]
    texture_ops: Dict[str, List[int]] = {}
    for n in TEXTURES:
        canvas, ops = load_texture_canvas(n, args.tile, rng)
        texture_ops[n] = ops
        sites.append((f"{n}-tiled", canvas, "texture"))

    # Places.
    db: List[Any] = []
    meta: List[Dict[str, Any]] = []  # per place: site index, centre, window
    crops: List[np.ndarray] = []
    margin = args.max_window // 2
    for si, (name, img, kind) in enumerate(sites):
        h, w = img.shape[:2]
        for cx, cy in grid_centres(h, w, args.spacing, margin):
            win = int(rng.integers(args.min_window, args.max_window + 1))
            win = min(win, h, w)
            c = crop(img, cx, cy, win)
            p = pb.Place(
                robot_id=f"photo-{name}",
                session_id="database",
                stamp_ns=len(db) + 1,
                pose=pb.Pose(x=SITE_SPACING_M * si + cx / PX_PER_M, y=cy / PX_PER_M, qw=1.0, frame="photo-eval"),
                labels={"photo": name, "kind": kind, "centre_px": f"{cx:.0f},{cy:.0f}", "window_px": str(win)},
                image=png(c),
            )
            db.append(p)
            meta.append({"site": si, "photo": name, "kind": kind, "cx": cx, "cy": cy, "window": win})
            crops.append(c)

    # Queries: a random subset of places, kinds in turn.
    n_q = min(args.queries, len(db))
    chosen = rng.choice(len(db), size=n_q, replace=False)
    scene_idx = [i for i, (_, _, k) in enumerate(sites) if k == "scene"]
    queries: List[Any] = []
    qmeta: List[Dict[str, Any]] = []
    shown: Dict[str, int] = {}
    pairs: List[Tuple[np.ndarray, np.ndarray, str, str]] = []
    for qi, pi in enumerate(chosen):
        m = meta[int(pi)]
        name, img, _ = sites[m["site"]]
        kind = KINDS[qi % len(KINDS)]
        out = int(rng.integers(args.min_window, args.max_window + 1))
        extra: Dict[str, Any] = {}
        if kind == "homography":
            jitter, zoom = rng.uniform(0.08, 0.16), rng.uniform(0.9, 1.1)
            v = render_view(img, m["cx"], m["cy"], m["window"], out, rng, jitter, 8.0, zoom)
        elif kind == "illumination":
            v = photometric(render_view(img, m["cx"], m["cy"], m["window"], out, rng, 0.03, 3.0, 1.0), rng)
        elif kind == "occlusion":
            v = render_view(img, m["cx"], m["cy"], m["window"], out, rng, 0.04, 4.0, 1.0)
            others = [i for i in scene_idx if i != m["site"]]
            v, frac = occlude(v, sites[int(rng.choice(others))][1], rng)
            extra["occluded"] = round(frac, 3)
        else:
            zoom = rng.uniform(0.78, 0.88) if rng.random() < 0.5 else rng.uniform(1.14, 1.28)
            extra["zoom"] = round(zoom, 3)
            v = render_view(img, m["cx"], m["cy"], m["window"], out, rng, 0.03, 5.0, zoom)
        v = np.clip(v + rng.normal(0, 2.0 / 255.0, size=v.shape).astype(np.float32), 0, 1)
        src = db[int(pi)]
        q = pb.Place(
            robot_id="query-camera",
            session_id="queries",
            stamp_ns=qi + 1,
            pose=pb.Pose(x=src.pose.x, y=src.pose.y, qw=1.0, frame="photo-eval"),
            labels={"photo": name, "change": kind, "source_place": str(int(pi))},
            image=png(v),
        )
        queries.append(q)
        qmeta.append({"source_place": int(pi), "photo": name, "change": kind, "size": out, **extra})
        if shown.get(kind, 0) < 2 and (m["kind"] == "scene") == (shown.get(kind, 0) == 0):
            shown[kind] = shown.get(kind, 0) + 1
            pairs.append((crops[int(pi)], v, f"place: {name} ({m['cx']:.0f},{m['cy']:.0f})", f"query: {kind}"))

    # Aliasing examples: the same texture on two tiles of one canvas.
    for name in TEXTURES:
        idx = [i for i, m in enumerate(meta) if m["photo"] == f"{name}-tiled"]
        a, b = idx[0], idx[-1]
        d = math.hypot(db[a].pose.x - db[b].pose.x, db[a].pose.y - db[b].pose.y)
        pairs.append((crops[a], crops[b], f"two places: {name}-tiled", f"{d:.0f} m apart (look-alikes)"))

    write_stream(args.out / "database.pb", db)
    write_stream(args.out / "queries.pb", queries)
    for fname, pooling in (("schema.json", "POOLING_GEM"), ("schema_cls.json", "POOLING_CLS")):
        s = schema(pooling, args.inlier_threshold, args.output_name)
        json_format.ParseDict(s, pb.MapSchema())  # a MapSchema in proto3 JSON
        (args.out / fname).write_text(json.dumps(s, indent=2) + "\n")
    (args.out / "manifest.json").write_text(
        json.dumps(
            {
                "about": "tools/encoders/make_photo_eval.py",
                "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(args).items()},
                "sites": [{"index": i, "photo": n, "kind": k, "height": im.shape[0], "width": im.shape[1]}
                          for i, (n, im, k) in enumerate(sites)],
                "texture_tile_ops": texture_ops,
                "places": meta,
                "queries": qmeta,
            },
            indent=1,
        )
        + "\n"
    )  # fmt: skip
    preview(args.out / "preview.png", pairs)

    n_scene = sum(m["kind"] == "scene" for m in meta)
    by_kind = {k: sum(q["change"] == k for q in qmeta) for k in KINDS}
    q_tex = sum(meta[q["source_place"]]["kind"] == "texture" for q in qmeta)
    size = lambda ps: sum(len(p.image) for p in ps) / 1e6
    print(f"make_photo_eval: {len(sites)} sites ({len(SCENES)} photographs, {len(TEXTURES)} tiled textures)")
    print(f"  database: {len(db)} places ({n_scene} scene, {len(db) - n_scene} texture), {size(db):.1f} MB of PNG")
    print(f"  queries:  {len(queries)} ({', '.join(f'{k} {v}' for k, v in by_kind.items())}; {q_tex} on textures), "
          f"{size(queries):.1f} MB of PNG")  # fmt: skip
    print(f"  crop centres {args.spacing / PX_PER_M:.1f} m apart, sites {SITE_SPACING_M:.0f} m apart; "
          f"--radius 5 = the source crop only, --radius 10 = it and its 4 grid neighbours")  # fmt: skip
    print(f"  wrote database.pb, queries.pb, schema.json, schema_cls.json, manifest.json, preview.png to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
