"""SE(3) helpers shared by the closure harness, batched over leading axes.

Conventions:
- a pose is a 4x4 body -> world (or body -> odometry-frame) matrix;
- a tangent vector is 6-d with the ROTATION FIRST: xi = (omega, v), as gtsam's Pose3;
- a closure's covariance (in a case, and as sent to the server: docs/closures.md,
  verify/src/pcm.rs) is a RIGHT perturbation: T_noisy = T @ Exp(xi), xi ~ N(0, S);
- inside PCM a covariance is carried as a LEFT perturbation, T_noisy = Exp(xi) @ T (in the
  frame T maps into): ``transport(T, S_right)`` gives it;
- Ad(X) moves a left perturbation through X: X @ Exp(xi) = Exp(Ad(X) @ xi) @ X, so
  Ad(X) = [[R, 0], [hat(t) R, R]] in this ordering.
"""

from __future__ import annotations

import numpy as np

CHI2_6 = {0.95: 12.591587243743977, 0.99: 16.811893829770927, 0.999: 22.457744484825326}


def hat(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def so3_exp(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float)
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = th < 1e-8
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th**2 / 6, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    return np.eye(3) + a * W + b * (W @ W)


def so3_log(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    tr = np.trace(R, axis1=-2, axis2=-1)
    c = np.clip((tr - 1) / 2, -1.0, 1.0)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    s = np.sin(th)
    k = np.where(th < 1e-6, 0.5 + th**2 / 12, th / (2 * np.where(s < 1e-12, 1.0, s)))
    w = k[..., None] * v
    near_pi = th > np.pi - 1e-3
    if np.any(near_pi):  # the axis from the symmetric part, sign from the skew part
        B = (R[near_pi] + np.eye(3)) / 2
        d = np.diagonal(B, axis1=-2, axis2=-1)
        i = np.argmax(d, axis=-1)
        col = B[np.arange(len(i)), :, i]
        axis = col / np.linalg.norm(col, axis=-1, keepdims=True)
        sgn = np.sign(np.sum(axis * v[near_pi], axis=-1))
        sgn[sgn == 0] = 1
        w[near_pi] = (sgn * th[near_pi])[..., None] * axis
    return w


def _v_coeffs(th):
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    b = np.where(small, 0.5 - th**2 / 24, (1 - np.cos(ths)) / ths**2)
    c = np.where(small, 1 / 6 - th**2 / 120, (ths - np.sin(ths)) / ths**3)
    return b, c


def se3_exp(xi: np.ndarray) -> np.ndarray:
    xi = np.asarray(xi, dtype=float)
    w, v = xi[..., :3], xi[..., 3:]
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    b, c = _v_coeffs(th)
    V = np.eye(3) + b * W + c * (W @ W)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = so3_exp(w)
    T[..., :3, 3] = (V @ v[..., None])[..., 0]
    T[..., 3, 3] = 1
    return T


def se3_log(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    w = so3_log(T[..., :3, :3])
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    W = hat(w)
    small = th < 1e-6
    ths = np.where(small, 1.0, th)
    denom = np.where(small, 1.0, 2 * (1 - np.cos(ths)))
    d = np.where(small, 1 / 12 + th**2 / 720, (1 - ths * np.sin(ths) / denom) / ths**2)
    Vinv = np.eye(3) - 0.5 * W + d * (W @ W)
    v = (Vinv @ T[..., :3, 3, None])[..., 0]
    return np.concatenate([w, v], axis=-1)


def inv(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1
    return out


def adjoint(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., 3:, 3:] = R
    A[..., 3:, :3] = hat(t) @ R
    return A


def transport(T: np.ndarray, S: np.ndarray) -> np.ndarray:
    """Ad(T) S Ad(T)^T."""
    A = adjoint(T)
    return A @ S @ np.swapaxes(A, -1, -2)


def invert_with_cov(T: np.ndarray, S: np.ndarray):
    """The inverse of a closure and its covariance in the new to-frame (the old from-frame)."""
    Ti = inv(T)
    return Ti, transport(Ti, S)


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """(qw, qx, qy, qz), qw >= 0."""
    R = np.asarray(R, dtype=float)
    q = np.zeros(R.shape[:-2] + (4,))
    tr = np.trace(R, axis1=-2, axis2=-1)
    q[..., 0] = np.sqrt(np.maximum(0, 1 + tr)) / 2
    q[..., 1] = np.sqrt(np.maximum(0, 1 + R[..., 0, 0] - R[..., 1, 1] - R[..., 2, 2])) / 2
    q[..., 2] = np.sqrt(np.maximum(0, 1 - R[..., 0, 0] + R[..., 1, 1] - R[..., 2, 2])) / 2
    q[..., 3] = np.sqrt(np.maximum(0, 1 - R[..., 0, 0] - R[..., 1, 1] + R[..., 2, 2])) / 2
    q[..., 1] = np.copysign(q[..., 1], R[..., 2, 1] - R[..., 1, 2])
    q[..., 2] = np.copysign(q[..., 2], R[..., 0, 2] - R[..., 2, 0])
    q[..., 3] = np.copysign(q[..., 3], R[..., 1, 0] - R[..., 0, 1])
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def R_from_quat(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)], -2)


def pose7(T: np.ndarray) -> np.ndarray:
    """(x, y, z, qw, qx, qy, qz)."""
    T = np.asarray(T, dtype=float)
    return np.concatenate([T[..., :3, 3], quat_from_R(T[..., :3, :3])], axis=-1)


def from_pose7(p: np.ndarray) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    T = np.zeros(p.shape[:-1] + (4, 4))
    T[..., :3, :3] = R_from_quat(p[..., 3:7])
    T[..., :3, 3] = p[..., :3]
    T[..., 3, 3] = 1
    return T


def rotz(yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(yaw), np.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    return T


def rot_err_deg(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    return np.degrees(np.linalg.norm(so3_log(np.swapaxes(Ta[..., :3, :3], -1, -2) @ Tb[..., :3, :3]), axis=-1))


def trans_err(Ta: np.ndarray, Tb: np.ndarray) -> np.ndarray:
    return np.linalg.norm(Ta[..., :3, 3] - Tb[..., :3, 3], axis=-1)


def nees(T_est: np.ndarray, T_true: np.ndarray, S: np.ndarray, frame: str = "right") -> float:
    """Squared Mahalanobis distance of the estimate's error against its covariance: "left"
    takes xi = Log(T_est T_true^-1) (in the output frame, as closures' covariances are),
    "right" xi = Log(T_true^-1 T_est) (gtsam's Pose3 convention)."""
    E = T_est @ inv(T_true) if frame == "left" else inv(T_true) @ T_est
    xi = se3_log(E)
    return float(xi @ np.linalg.solve(S, xi))
