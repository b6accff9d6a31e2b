"""Seeded synthetic scenes with a known geometry, in the spirit of the Rust bench's
``client/src/synth.rs``: a query view and a place view of the same landmarks, related
by a ground-truth homography (a planar scene seen by two cameras, pixels on a 224 × 224
image) or rigid transform (a LiDAR scan from two poses), with pixel / centimetre noise,
descriptor noise and a share of outliers (matched descriptors at the wrong position).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: Ground truth: query pixels → place pixels (a mild perspective change of a plane).
H_TRUE = np.array(
    [
        [0.94, -0.07, 14.0],
        [0.05, 1.03, -9.0],
        [2.0e-4, -1.5e-4, 1.0],
    ]
)


def unit_rows(a: np.ndarray) -> np.ndarray:
    return (a / np.linalg.norm(a, axis=-1, keepdims=True)).astype(np.float32)


def apply_homography(h: np.ndarray, pts: np.ndarray) -> np.ndarray:
    x = np.c_[pts, np.ones(len(pts))] @ h.T
    return x[:, :2] / x[:, 2:]


def rigid(yaw: float, roll: float, t: tuple) -> np.ndarray:
    """4 × 4 transform: rotation about z by ``yaw`` after x by ``roll``, then ``t``."""
    cz, sz, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(roll), np.sin(roll)
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    m = np.eye(4)
    m[:3, :3] = rz @ rx
    m[:3, 3] = t
    return m


#: Ground truth: query LiDAR frame → place LiDAR frame.
T_TRUE = rigid(0.3, 0.05, (2.0, -1.0, 0.3))


@dataclass
class View:
    keypoints: np.ndarray
    descriptors: np.ndarray


@dataclass
class Scene:
    query_vision: View
    place_vision: View
    query_lidar: View
    place_lidar: View
    outliers_vision: int
    outliers_lidar: int


def scene(
    rng: np.random.Generator,
    n_vision: int = 60,
    n_lidar: int = 40,
    vision_dim: int = 32,
    lidar_dim: int = 16,
    outlier_share: float = 0.2,
) -> Scene:
    # Vision: landmarks of a plane at pixels q in the query image, H_TRUE·q in the place's.
    q = rng.uniform(16.0, 208.0, size=(n_vision, 2))
    d = unit_rows(rng.normal(size=(n_vision, vision_dim)))
    p = apply_homography(H_TRUE, q) + rng.normal(scale=0.3, size=q.shape)
    ov = int(outlier_share * n_vision)
    p[:ov] = rng.uniform(0.0, 224.0, size=(ov, 2))  # same descriptor, wrong position
    dp = unit_rows(d + 0.02 * rng.normal(size=d.shape))
    # LiDAR: 3-D points in the query frame, T_TRUE·x in the place's (3 cm noise).
    x = rng.uniform(-20.0, 20.0, size=(n_lidar, 3)) * np.array([1.0, 1.0, 0.1])
    dl = unit_rows(rng.normal(size=(n_lidar, lidar_dim)))
    y = x @ T_TRUE[:3, :3].T + T_TRUE[:3, 3] + rng.normal(scale=0.03, size=x.shape)
    ol = int(outlier_share * n_lidar)
    y[:ol] = rng.uniform(-20.0, 20.0, size=(ol, 3))
    dlp = unit_rows(dl + 0.02 * rng.normal(size=dl.shape))
    return Scene(
        query_vision=View(q.astype(np.float32), d),
        place_vision=View(p.astype(np.float32), dp),
        query_lidar=View(x.astype(np.float32), dl),
        place_lidar=View(y.astype(np.float32), dlp),
        outliers_vision=ov,
        outliers_lidar=ol,
    )


def unrelated_view(rng: np.random.Generator, n: int, keypoint_dim: int, dim: int) -> View:
    """Local features of a place that shares nothing with the query."""
    if keypoint_dim == 2:
        kp = rng.uniform(0.0, 224.0, size=(n, 2))
    else:
        kp = rng.uniform(-20.0, 20.0, size=(n, 3))
    return View(kp.astype(np.float32), unit_rows(rng.normal(size=(n, dim))))
