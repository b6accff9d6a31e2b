#!/usr/bin/env python3
"""The server's encoder pipeline (placedb.v1.Encoder) in numpy + Python onnxruntime: the
reference the server is compared with (to 1e-4), as a module and a CLI.

    python tools/encoders/reference.py --write tests/models/reference.json   # the cases
    python tools/encoders/reference.py --check tests/models/reference.json   # recompute, compare
    python tools/encoders/reference.py --model tests/models/tiny_tokens.onnx --input pixels \\
        --output tokens --width 32 --height 32 --pooling gem --normalize --local-features \\
        --imagenet tests/models/images/a_40x36.png                           # one image, JSON out

As a module (clients/python/tests/test_encoders.py uses it)::

    from reference import EncoderSpec, encode
    spec = EncoderSpec(model="tiny_tokens.onnx", input="pixels", output="tokens", width=32,
                       height=32, pooling="POOLING_GEM", normalize=True, local_features=True)
    out = encode(spec, png_bytes, model_dir="tests/models")
    out.global_descriptor, out.keypoints, out.descriptors, out.scores

The pipeline (tests/models/README.md says the same):

a. decode PNG/JPEG to RGB uint8 (PIL ``.convert("RGB")``: alpha dropped, gray replicated);
b. resize in_w x in_h -> W x H, bilinear, pixel centres aligned, no antialias, float32:
   sx = (x + 0.5) * in_w / W - 0.5 clamped to [0, in_w - 1], x0 = floor(sx),
   x1 = min(x0 + 1, in_w - 1), fx = sx - x0 (same for y), then
   v = (1-fy)*((1-fx)*p[y0,x0] + fx*p[y0,x1]) + fy*((1-fx)*p[y1,x0] + fx*p[y1,x1])
   on the 0..255 values;
c. (v/255 - mean[c]) / std[c] per RGB channel (empty: 0 and 1), NCHW [1,3,H,W] float32;
d. the model (onnxruntime, CPU), the named output;
e. pooling: NONE the output itself ([1,D] or [D]); CLS token 0 of [1,T,C]; MEAN the mean of tokens
   1..T-1; GEM (mean over tokens 1..T-1 of max(x, 1e-6)^3)^(1/3) per dim;
f. normalize: v / max(||v||_2, 1e-12);
g. local_features ([1,T,C], T >= 2): the patch tokens 1..T-1, gw = round(sqrt((T-1) * W / H)),
   gh = (T-1) // gw (refused unless gw * gh = T-1); patch k -> row k // gw, column k % gw; keypoint
   ((j + 0.5) * in_w / gw, (i + 0.5) * in_h / gh) in the original image's pixels;
   descriptor the token (L2-normalised as in f when normalize is set); score 1.

Steps a-d are float32 in the server's order of operations (server/src/encode/image.rs:
scale = in_w / W first, then sx = (x + 0.5) * scale - 0.5), so the model input should
match it bit for bit; e-g are computed in float64 from the float32 output and rounded to
float32 once.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import sys
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

REPO = Path(__file__).resolve().parents[2]
MODELS = REPO / "tests" / "models"

IMAGENET_MEAN = [0.485, 0.456, 0.406]
IMAGENET_STD = [0.229, 0.224, 0.225]
POOLINGS = ("POOLING_NONE", "POOLING_CLS", "POOLING_MEAN", "POOLING_GEM")
GEM_P = 3.0
GEM_EPS = 1e-6
NORM_EPS = 1e-12


@dataclass
class EncoderSpec:
    """The fields of a ``placedb.v1.Encoder`` (pooling by its proto enum name)."""

    model: str
    input: str
    output: str
    width: int
    height: int
    mean: List[float] = field(default_factory=list)
    std: List[float] = field(default_factory=list)
    pooling: str = "POOLING_NONE"
    normalize: bool = False
    local_features: bool = False
    name: str = ""

    def __post_init__(self) -> None:
        p = self.pooling.upper()
        if not p.startswith("POOLING_"):
            p = "POOLING_" + p
        if p not in POOLINGS:
            raise ValueError(f"pooling {self.pooling!r}: expected one of {', '.join(POOLINGS)}")
        self.pooling = p
        for what in ("mean", "std"):
            v = getattr(self, what)
            if len(v) not in (0, 3):
                raise ValueError(f"{what}: {len(v)} values; expected 0 or 3 (R, G, B)")


@dataclass
class Encoded:
    """What the server stores for one image: the global descriptor and, with
    local_features, the vision part (keypoints [N,2] as (x, y), descriptors [N,C],
    scores [N]); None without local_features."""

    global_descriptor: np.ndarray
    keypoints: Optional[np.ndarray] = None
    descriptors: Optional[np.ndarray] = None
    scores: Optional[np.ndarray] = None
    raw_output: Optional[np.ndarray] = None


# -- a. decode --------------------------------------------------------------------------


def decode_rgb(data: Union[bytes, str, Path]) -> np.ndarray:
    """[in_h, in_w, 3] uint8 from PNG/JPEG bytes (or a path)."""
    from PIL import Image

    if isinstance(data, (str, Path)):
        data = Path(data).read_bytes()
    with Image.open(io.BytesIO(data)) as im:
        if im.format not in ("PNG", "JPEG"):
            raise ValueError(f"image is {im.format}; expected PNG or JPEG")
        return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()


# -- b. resize --------------------------------------------------------------------------


def _taps(out_n: int, in_n: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i0, i1, frac) per output index, in float32 as the server computes them."""
    o = np.arange(out_n, dtype=np.float32)
    scale = np.float32(in_n) / np.float32(out_n)
    s = (o + np.float32(0.5)) * scale - np.float32(0.5)
    s = np.clip(s, np.float32(0.0), np.float32(in_n - 1)).astype(np.float32)
    i0 = np.floor(s).astype(np.int64)
    i1 = np.minimum(i0 + 1, in_n - 1)
    frac = (s - i0.astype(np.float32)).astype(np.float32)
    return i0, i1, frac


def resize_bilinear(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """[height, width, 3] float32 (0..255 values) from [in_h, in_w, 3] uint8."""
    in_h, in_w = rgb.shape[:2]
    p = rgb.astype(np.float32)
    x0, x1, fx = _taps(width, in_w)
    y0, y1, fy = _taps(height, in_h)
    one = np.float32(1.0)
    fx_, fy_ = fx[None, :, None], fy[:, None, None]
    top = (one - fx_) * p[y0][:, x0] + fx_ * p[y0][:, x1]
    bot = (one - fx_) * p[y1][:, x0] + fx_ * p[y1][:, x1]
    out = (one - fy_) * top + fy_ * bot
    assert out.dtype == np.float32
    return out


# -- c. scale ----------------------------------------------------------------------------


def to_tensor(resized: np.ndarray, mean: Sequence[float], std: Sequence[float]) -> np.ndarray:
    """NCHW [1,3,H,W] float32: (v/255 - mean[c]) / std[c]."""
    m = np.asarray(mean if len(mean) else [0.0, 0.0, 0.0], dtype=np.float32)
    s = np.asarray(std if len(std) else [1.0, 1.0, 1.0], dtype=np.float32)
    x = (resized / np.float32(255.0) - m) / s
    assert x.dtype == np.float32
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])


def preprocess(image: Union[bytes, str, Path], spec: EncoderSpec) -> Tuple[np.ndarray, int, int]:
    """(the model's input tensor, in_w, in_h)."""
    rgb = decode_rgb(image)
    in_h, in_w = rgb.shape[:2]
    return to_tensor(resize_bilinear(rgb, spec.width, spec.height), spec.mean, spec.std), in_w, in_h


# -- d. run ------------------------------------------------------------------------------

_SESSIONS: Dict[str, Any] = {}


def session(path: Union[str, Path]) -> Any:
    import onnxruntime as ort

    key = str(Path(path).resolve())
    if key not in _SESSIONS:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        _SESSIONS[key] = ort.InferenceSession(key, sess_options=opts, providers=["CPUExecutionProvider"])
    return _SESSIONS[key]


def run_model(path: Union[str, Path], input_name: str, output_name: str, x: np.ndarray) -> np.ndarray:
    out = session(path).run([output_name], {input_name: x})[0]
    return np.asarray(out, dtype=np.float32)


# -- e-g. pool, normalise, local features ------------------------------------------------


def _l2(v: np.ndarray) -> np.ndarray:
    """Row-wise v / max(||v||, 1e-12), float64 in and out."""
    n = np.sqrt(np.sum(v * v, axis=-1, keepdims=True))
    return v / np.maximum(n, NORM_EPS)


def _tokens(y: np.ndarray, what: str) -> np.ndarray:
    """[T, C] from a [1, T, C] (or [T, C]) output."""
    if y.ndim == 3 and y.shape[0] == 1 and y.shape[1] >= 2:
        return y[0]
    if y.ndim == 2 and y.shape[0] >= 2:
        return y
    raise ValueError(f"{what} needs a [1, T, C] output with T >= 2; the model gave {list(y.shape)}")


def pool(y: np.ndarray, pooling: str) -> np.ndarray:
    """The global descriptor (float64) of a model output."""
    if pooling == "POOLING_NONE":
        if not (y.ndim == 1 or (y.ndim == 2 and y.shape[0] == 1)) or y.size == 0:
            raise ValueError(f"POOLING_NONE needs a [1, D] output; the model gave {list(y.shape)}")
        return y.astype(np.float64).reshape(-1)
    t = _tokens(y, pooling).astype(np.float64)
    if pooling == "POOLING_CLS":
        return t[0]
    patches = t[1:]
    if pooling == "POOLING_MEAN":
        return patches.mean(axis=0)
    if pooling == "POOLING_GEM":
        return np.mean(np.maximum(patches, GEM_EPS) ** GEM_P, axis=0) ** (1.0 / GEM_P)
    raise ValueError(pooling)


def grid(tokens: int, width: int, height: int) -> Tuple[int, int]:
    """(gw, gh) of T-1 = ``tokens`` patch tokens of a width x height input; refused (as
    the server refuses it) when they do not fill gw x gh exactly."""
    gw = max(int(round(math.sqrt(tokens * width / height))), 1)
    if tokens % gw:
        raise ValueError(f"{tokens} patch tokens do not form a grid with the input's aspect {width}x{height}")
    return gw, tokens // gw


def local_features(
    y: np.ndarray, spec: EncoderSpec, in_w: int, in_h: int
) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = _tokens(y, "local_features").astype(np.float64)
    patches = t[1:]
    n = patches.shape[0]
    gw, gh = grid(n, spec.width, spec.height)
    k = np.arange(n)
    i, j = k // gw, k % gw
    kp = np.stack([(j + 0.5) * in_w / gw, (i + 0.5) * in_h / gh], axis=1)
    desc = _l2(patches) if spec.normalize else patches
    return kp.astype(np.float32), desc.astype(np.float32), np.ones(n, dtype=np.float32)


def encode(spec: EncoderSpec, image: Union[bytes, str, Path], model_dir: Union[str, Path] = MODELS) -> Encoded:
    """The whole pipeline on one image (bytes or a path)."""
    x, in_w, in_h = preprocess(image, spec)
    y = run_model(Path(model_dir) / spec.model, spec.input, spec.output, x)
    g = pool(y, spec.pooling)
    if spec.normalize:
        g = _l2(g)
    out = Encoded(global_descriptor=g.astype(np.float32), raw_output=y)
    if spec.local_features:
        out.keypoints, out.descriptors, out.scores = local_features(y, spec, in_w, in_h)
    return out


# -- reference.json ----------------------------------------------------------------------

IMNET = dict(mean=IMAGENET_MEAN, std=IMAGENET_STD)
TOKENS = dict(model="tiny_tokens.onnx", input="pixels", output="tokens", width=32, height=32)
RECT = dict(model="tiny_rect_tokens.onnx", input="pixels", output="tokens", width=32, height=16)
VECTOR = dict(model="tiny_vector.onnx", input="image", output="embedding", width=20, height=24)

#: (case name, encoder fields, image under tests/models/)
CASES: List[Tuple[str, Dict[str, Any], str]] = [
    ("tokens_gem_norm_imagenet_local", dict(TOKENS, pooling="POOLING_GEM", normalize=True, local_features=True, **IMNET), "images/a_40x36.png"),
    ("tokens_cls_raw_same_size", dict(TOKENS, pooling="POOLING_CLS"), "images/c_32x32.png"),
    ("tokens_mean_norm_imagenet_upscale_local", dict(TOKENS, pooling="POOLING_MEAN", normalize=True, local_features=True, **IMNET), "images/d_17x29.png"),
    ("tokens_gem_raw_local", dict(TOKENS, pooling="POOLING_GEM", local_features=True), "images/b_64x48.png"),
    ("tokens_cls_norm_imagenet_rgba", dict(TOKENS, pooling="POOLING_CLS", normalize=True, **IMNET), "images/g_48x40_rgba.png"),
    ("rect_cls_norm_imagenet_local", dict(RECT, pooling="POOLING_CLS", normalize=True, local_features=True, **IMNET), "images/b_64x48.png"),
    ("rect_mean_raw_same_size_local", dict(RECT, pooling="POOLING_MEAN", local_features=True), "images/e_32x16.png"),
    ("rect_gem_norm_imagenet_local", dict(RECT, pooling="POOLING_GEM", normalize=True, local_features=True, **IMNET), "images/a_40x36.png"),
    ("rect_gem_raw_gray", dict(RECT, pooling="POOLING_GEM"), "images/h_30x26_gray.png"),
    ("vector_none_norm_imagenet", dict(VECTOR, pooling="POOLING_NONE", normalize=True, **IMNET), "images/a_40x36.png"),
    ("vector_none_raw_same_size", dict(VECTOR, pooling="POOLING_NONE"), "images/f_20x24.png"),
    ("vector_none_raw_gray", dict(VECTOR, pooling="POOLING_NONE"), "images/h_30x26_gray.png"),
    ("vector_none_norm_upscale", dict(VECTOR, pooling="POOLING_NONE", normalize=True), "images/d_17x29.png"),
]  # fmt: skip


def _floats(a: Optional[np.ndarray]) -> List[float]:
    # float32 values as Python floats: repr gives the shortest string that reads back as
    # the same double, which is exactly the float32 value.
    return [float(v) for v in np.asarray(a, dtype=np.float32).reshape(-1)]


def case_json(name: str, fields: Dict[str, Any], image: str, model_dir: Path = MODELS) -> Dict[str, Any]:
    spec = EncoderSpec(name="tiny", **fields)
    out = encode(spec, model_dir / image, model_dir)
    enc = asdict(spec)
    enc = {k: enc[k] for k in ("name", "model", "input", "output", "width", "height", "mean", "std", "pooling",
                               "normalize", "local_features")}  # fmt: skip
    in_h, in_w = decode_rgb(model_dir / image).shape[:2]
    vision = None
    if spec.local_features:
        vision = {
            "keypoints": _floats(out.keypoints),
            "descriptors": _floats(out.descriptors),
            "scores": _floats(out.scores),
        }
    return {
        "name": name,
        "encoder": enc,
        "image": image,
        "image_width": in_w,
        "image_height": in_h,
        "output_shape": list(out.raw_output.shape) if out.raw_output is not None else [],
        "global": _floats(out.global_descriptor),
        "vision": vision,
    }


def reference(model_dir: Path = MODELS) -> Dict[str, Any]:
    import onnxruntime

    return {
        "about": "placedb encoder pipeline reference values (tools/encoders/reference.py; see tests/models/README.md). "
        "Compare to 1e-4 absolute.",
        "onnxruntime_version": onnxruntime.__version__,
        "tolerance": 1e-4,
        "cases": [case_json(n, f, i, model_dir) for n, f, i in CASES],
    }


def check(path: Path, tol: float = 1e-4) -> int:
    """Recomputes every case of a reference file; returns the number that differ."""
    data = json.loads(path.read_text())
    bad = 0
    for c in data["cases"]:
        fresh = case_json(c["name"], {k: v for k, v in c["encoder"].items() if k != "name"}, c["image"], path.parent)
        errs = []
        pairs = [("global", c["global"], fresh["global"])]
        if c["vision"] is not None or fresh["vision"] is not None:
            for k in ("keypoints", "descriptors", "scores"):
                pairs.append((f"vision.{k}", (c["vision"] or {}).get(k, []), (fresh["vision"] or {}).get(k, [])))
        for what, want, got in pairs:
            if len(want) != len(got):
                errs.append(f"{what}: {len(got)} values, reference has {len(want)}")
            elif len(want):
                d = float(np.max(np.abs(np.asarray(want) - np.asarray(got))))
                if d > tol:
                    errs.append(f"{what}: max |diff| {d:.3g} > {tol}")
        print(f"{'FAIL' if errs else 'ok  '} {c['name']}" + "".join(f"\n     {e}" for e in errs))
        bad += bool(errs)
    return bad


def main(argv: Optional[Sequence[str]] = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--write", type=Path, metavar="JSON", help="write the reference cases to this file")
    ap.add_argument("--check", type=Path, metavar="JSON", help="recompute the cases of this file and compare")
    ap.add_argument("--model-dir", type=Path, default=MODELS, help="where --write finds the models (tests/models)")
    ap.add_argument("--model", help="encode IMAGE with this model (a path) instead")
    ap.add_argument("--input", default="pixels")
    ap.add_argument("--output", default="tokens")
    ap.add_argument("--width", type=int, default=224)
    ap.add_argument("--height", type=int, default=224)
    ap.add_argument("--pooling", default="POOLING_NONE", help="none, cls, mean, gem (or POOLING_*)")
    ap.add_argument("--normalize", action="store_true")
    ap.add_argument("--local-features", action="store_true")
    ap.add_argument("--imagenet", action="store_true", help="ImageNet mean/std (else 0 and 1)")
    ap.add_argument("image", nargs="?", type=Path)
    args = ap.parse_args(argv)
    if args.write:
        data = reference(args.model_dir)
        args.write.write_text(json.dumps(data, indent=1) + "\n")
        print(f"reference: {len(data['cases'])} cases in {args.write}", file=sys.stderr)
        return 0
    if args.check:
        return 1 if check(args.check) else 0
    if not (args.model and args.image):
        ap.error("give --write JSON, --check JSON, or --model PATH ... IMAGE")
    model = Path(args.model).resolve()
    spec = EncoderSpec(
        model=model.name, input=args.input, output=args.output, width=args.width, height=args.height,
        pooling=args.pooling, normalize=args.normalize, local_features=args.local_features,
        **(IMNET if args.imagenet else {}),
    )  # fmt: skip
    out = encode(spec, args.image, model.parent)
    res: Dict[str, Any] = {"global": _floats(out.global_descriptor)}
    if spec.local_features:
        res["vision"] = {k: _floats(getattr(out, k)) for k in ("keypoints", "descriptors", "scores")}
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
