#!/usr/bin/env python3
"""Writes the tiny committed ONNX models and test images of tests/models/.

    python tools/encoders/make_tiny_models.py            # writes into tests/models/
    python tools/encoders/make_tiny_models.py --out DIR

Needs numpy and onnx (scripts/fetch-vit's venv target/tools-venv has both). Every weight
comes from a seeded numpy Generator and the PNGs are written with zlib/struct, so a
re-run gives the same tensors and pixels (the bytes may differ with another onnx or
zlib release; the committed files are the reference, see tests/models/README.md).

Models (opset 17, IR version 9, float32, batch 1, fixed shapes):

* tiny_tokens.onnx       "pixels" [1,3,32,32] -> "tokens" [1,17,8]: a ViT-like patch
  embedding, Conv(3->8, kernel 8, stride 8) -> [1,8,4,4] -> [1,8,16] -> [1,16,8], and a
  class token Tanh(MatMul(ReduceMean over the patches, W)) concatenated first.
* tiny_rect_tokens.onnx  "pixels" [1,3,16,32] (H 16, W 32) -> "tokens" [1,9,6]: the same
  with 6 channels on a 2 x 4 patch grid.
* tiny_vector.onnx       "image" [1,3,24,20] (H 24, W 20) -> "embedding" [1,6]:
  MatMul(GlobalAveragePool(x), W) + Tanh(GlobalAveragePool(Relu(Conv 4x4 stride 4 (x)))).
"""

from __future__ import annotations

import argparse
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, checker, helper, numpy_helper

REPO = Path(__file__).resolve().parents[2]
OPSET = 17
IR_VERSION = 9
PRODUCER = "placedb tools/encoders/make_tiny_models.py"


def _init(name: str, a: np.ndarray) -> onnx.TensorProto:
    return numpy_helper.from_array(np.ascontiguousarray(a), name=name)


def _model(graph: onnx.GraphProto, doc: str) -> onnx.ModelProto:
    m = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        producer_name=PRODUCER,
        producer_version="1",
        doc_string=doc,
    )
    m.ir_version = IR_VERSION
    checker.check_model(m, full_check=True)
    return m


def token_model(
    seed: int, h: int, w: int, channels: int, patch: int, input_name: str = "pixels", output_name: str = "tokens"
) -> onnx.ModelProto:
    """[1,3,h,w] -> [1, 1 + (h/patch)*(w/patch), channels]: class token first, then the
    patch tokens row-major over the patch grid (as a ViT's)."""
    assert h % patch == 0 and w % patch == 0
    rng = np.random.default_rng(seed)
    n = (h // patch) * (w // patch)
    fan_in = 3 * patch * patch
    wconv = rng.standard_normal((channels, 3, patch, patch)) * (3.0 / math.sqrt(fan_in))
    # Zero-mean filters: a token answers the patch's structure, not its brightness, so
    # every dim takes both signs across patches even on [0, 1] inputs (mean/std empty).
    wconv = (wconv - wconv.mean(axis=(1, 2, 3), keepdims=True)).astype(np.float32)
    bconv = (rng.standard_normal(channels) * 0.1).astype(np.float32)
    wcls = (rng.standard_normal((channels, channels)) * (1.5 / math.sqrt(channels))).astype(np.float32)
    nodes = [
        helper.make_node("Conv", ["x_in", "w_patch", "b_patch"], ["grid"], kernel_shape=[patch, patch],
                         strides=[patch, patch], name="patch_embed"),
        helper.make_node("Reshape", ["grid", "flat_shape"], ["flat"], name="flatten_grid"),
        helper.make_node("Transpose", ["flat"], ["patches"], perm=[0, 2, 1], name="to_tokens"),
        helper.make_node("ReduceMean", ["patches"], ["pooled"], axes=[1], keepdims=1, name="pool"),
        helper.make_node("MatMul", ["pooled", "w_cls"], ["cls_lin"], name="cls_proj"),
        helper.make_node("Tanh", ["cls_lin"], ["cls"], name="cls_act"),
        helper.make_node("Concat", ["cls", "patches"], ["y_out"], axis=1, name="prepend_cls"),
    ]  # fmt: skip
    # Rename the graph's ends to the requested input/output names.
    for node in nodes:
        node.input[:] = [input_name if i == "x_in" else i for i in node.input]
        node.output[:] = [output_name if o == "y_out" else o for o in node.output]
    graph = helper.make_graph(
        nodes,
        f"tiny_tokens_{h}x{w}_c{channels}",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, [1, 3, h, w])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, [1, 1 + n, channels])],
        initializer=[
            _init("w_patch", wconv),
            _init("b_patch", bconv),
            _init("flat_shape", np.array([1, channels, n], dtype=np.int64)),
            _init("w_cls", wcls),
        ],
    )
    doc = (
        f"placedb test model: {input_name} [1,3,{h},{w}] -> {output_name} [1,{1 + n},{channels}] "
        f"(class token, then {h // patch}x{w // patch} patch tokens row-major); seed {seed}"
    )
    return _model(graph, doc)


def vector_model(seed: int) -> onnx.ModelProto:
    """"image" [1,3,24,20] -> "embedding" [1,6]."""
    rng = np.random.default_rng(seed)
    wlin = (rng.standard_normal((3, 6)) * 1.2).astype(np.float32)
    wconv = (rng.standard_normal((6, 3, 4, 4)) * (2.0 / math.sqrt(48))).astype(np.float32)
    bconv = (rng.standard_normal(6) * 0.2).astype(np.float32)
    nodes = [
        helper.make_node("GlobalAveragePool", ["image"], ["gap"], name="gap"),
        helper.make_node("Flatten", ["gap"], ["gap_flat"], axis=1, name="gap_flat"),
        helper.make_node("MatMul", ["gap_flat", "w_lin"], ["lin"], name="lin"),
        helper.make_node("Conv", ["image", "w_conv", "b_conv"], ["feat"], kernel_shape=[4, 4], strides=[4, 4],
                         name="conv"),
        helper.make_node("Relu", ["feat"], ["feat_relu"], name="relu"),
        helper.make_node("GlobalAveragePool", ["feat_relu"], ["feat_gap"], name="feat_gap"),
        helper.make_node("Flatten", ["feat_gap"], ["feat_flat"], axis=1, name="feat_flat"),
        helper.make_node("Tanh", ["feat_flat"], ["feat_tanh"], name="feat_tanh"),
        helper.make_node("Add", ["lin", "feat_tanh"], ["embedding"], name="sum"),
    ]  # fmt: skip
    graph = helper.make_graph(
        nodes,
        "tiny_vector_24x20",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, [1, 3, 24, 20])],
        [helper.make_tensor_value_info("embedding", TensorProto.FLOAT, [1, 6])],
        initializer=[_init("w_lin", wlin), _init("w_conv", wconv), _init("b_conv", bconv)],
    )
    return _model(graph, f"placedb test model: image [1,3,24,20] (H 24, W 20) -> embedding [1,6]; seed {seed}")


# -- images ---------------------------------------------------------------------------


def _png(path: Path, pixels: np.ndarray) -> None:
    """An 8-bit PNG: [H,W] gray, [H,W,3] RGB or [H,W,4] RGBA; filter 0 on every row."""
    a = np.ascontiguousarray(pixels, dtype=np.uint8)
    color = {2: 0, 3: {3: 2, 4: 6}.get(a.shape[-1])}[a.ndim]
    if color is None:
        raise ValueError(f"unsupported pixel array shape {a.shape}")
    h, w = a.shape[:2]
    raw = b"".join(b"\x00" + a[y].tobytes() for y in range(h))

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, color, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(raw, 9)) + chunk(b"IEND", b""))


def scene(seed: int, w: int, h: int) -> np.ndarray:
    """[h,w,3] uint8: smooth gradients, a few sinusoids and soft discs, little noise."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    u, v = x / max(w - 1, 1), y / max(h - 1, 1)
    img = np.zeros((h, w, 3))
    for c in range(3):
        a, b, ph = rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0, 2 * np.pi)
        fx, fy = rng.uniform(0.5, 3.0), rng.uniform(0.5, 3.0)
        img[..., c] = 0.5 + 0.25 * (a * u + b * v) + 0.2 * np.sin(2 * np.pi * (fx * u + fy * v) + ph)
    for _ in range(3):
        cx, cy, r = rng.uniform(0, 1), rng.uniform(0, 1), rng.uniform(0.12, 0.3)
        col = rng.uniform(0, 1, 3)
        m = np.clip(1.5 - np.hypot(u - cx, (v - cy) * h / w) / r, 0.0, 1.0)[..., None]
        img = img * (1 - 0.8 * m) + 0.8 * m * col
    img += rng.normal(0, 0.01, img.shape)
    return np.clip(np.round(img * 255.0), 0, 255).astype(np.uint8)


#: name -> (seed, width, height, kind); kind: rgb, rgba (alpha varies; decoders drop
#: it) or gray (8-bit luminance, replicated to RGB by decoders).
IMAGES = {
    "a_40x36.png": (101, 40, 36, "rgb"),
    "b_64x48.png": (102, 64, 48, "rgb"),
    "c_32x32.png": (103, 32, 32, "rgb"),
    "d_17x29.png": (104, 17, 29, "rgb"),
    "e_32x16.png": (105, 32, 16, "rgb"),
    "f_20x24.png": (106, 20, 24, "rgb"),
    "g_48x40_rgba.png": (107, 48, 40, "rgba"),
    "h_30x26_gray.png": (108, 30, 26, "gray"),
}


def write_images(out: Path) -> None:
    d = out / "images"
    d.mkdir(parents=True, exist_ok=True)
    for name, (seed, w, h, kind) in IMAGES.items():
        rgb = scene(seed, w, h)
        if kind == "rgba":
            yy, xx = np.mgrid[0:h, 0:w]
            alpha = (64 + (191 * (xx + yy) / (w + h - 2))).astype(np.uint8)
            px = np.concatenate([rgb, alpha[..., None]], axis=-1)
        elif kind == "gray":
            px = rgb[..., 1]
        else:
            px = rgb
        _png(d / name, px)
    # The one JPEG (of b_64x48.png's pixels): decoders differ by +-1 per value, so it is
    # not in reference.json; it is for "a JPEG is accepted and lands near the PNG" checks.
    try:
        from PIL import Image
    except ImportError:  # pragma: no cover - pillow missing
        print("make_tiny_models: pillow is not installed; images/b_64x48.jpg not written")
        return
    seed, w, h, _ = IMAGES["b_64x48.png"]
    Image.fromarray(scene(seed, w, h), "RGB").save(d / "b_64x48.jpg", quality=95, subsampling=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=REPO / "tests" / "models")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    models = {
        "tiny_tokens.onnx": token_model(seed=1, h=32, w=32, channels=8, patch=8),
        "tiny_rect_tokens.onnx": token_model(seed=2, h=16, w=32, channels=6, patch=8),
        "tiny_vector.onnx": vector_model(seed=3),
    }
    for name, m in models.items():
        path = args.out / name
        onnx.save_model(m, str(path))
        print(f"make_tiny_models: {path} ({path.stat().st_size} bytes)")
    write_images(args.out)
    print(f"make_tiny_models: {len(IMAGES) + 1} images in {args.out / 'images'}")


if __name__ == "__main__":
    main()
