"""Synthetic keyframes for the loop-closure world (tools/closures/world.py): what a robot
would send placedb, with a known truth for every pair.

- Trajectories: world.py's routes (3 robots: 240, 180, 200 keyframes every 2 m on the
  ~402 m hilly loop, r2 the other way round) and its drifting odometry; robots past the
  third get routes of 200 keyframes starting elsewhere on the loop, alternate ones
  reversed. Poses sent are odometry-frame poses; stamps are world.py's (1 s a keyframe),
  so the server's own-robot exclusion (30 s) leaves revisits at least 30 keyframes back.
- LiDAR landmarks: ``N_LANDMARKS`` points in a 50 m band around the loop (none on the
  road), each with a random unit 32-d descriptor. A keyframe sees those within
  ``RANGE_M`` (each with probability ``SEEN``), as keypoints in its sensor frame (its true
  pose's inverse, 3 cm noise) with the descriptor plus noise, and a few clutter points;
  at most ``MAX_FEATURES``, the nearest. Two keyframes that share landmarks verify
  under rigid RANSAC; two that share none do not, however alike their globals.
- Global descriptors (256-d, cosine): the loop is cut into ``BIN_M`` bins, each with a
  random code; a keyframe's code interpolates its two nearest bins along the loop,
  plus per-keyframe noise (view, clutter). Aliasing: ``ALIAS_SHARE`` of the bins come in
  groups of ``ALIAS_GROUP`` far-apart bins whose codes are near-identical (repetitive
  structure), so a keyframe there finds the other stretches about as close as its own.
- Truth: a pair is a true closure when the two keyframes share at least ``MIN_SHARED``
  landmarks (what RANSAC can verify); ``shared`` gives the count.

One seeded RNG (``numpy.random.default_rng(seed)``) draws everything after world.py's own.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.append(str(Path(__file__).resolve().parents[1] / "closures"))  # after ours: both have references.py
import lie  # noqa: E402
import world  # noqa: E402

RANGE_M = 20.0
SEEN = 0.85
N_LANDMARKS = 3800
BAND_M = 25.0
ROAD_M = 3.0
MAX_FEATURES = 200
CLUTTER = 12
LOCAL_DIM = 32
KP_NOISE_M = 0.03
DESC_NOISE = 0.05  # per component of a unit 32-d descriptor
GLOBAL_DIM = 256
BIN_M = 4.0
ALIAS_SHARE = 0.3
ALIAS_GROUP = 3
ALIAS_SIGMA = 0.15  # how far apart an alias group's codes are (norm)
VIEW_SIGMA = (0.25, 0.55)  # per-keyframe global noise norm, uniform in this range
MIN_SHARED = 20


@dataclass
class Keyframes:
    robots: list  # names r0, r1, ...
    robot: np.ndarray  # (N,) robot index
    index: np.ndarray  # (N,) keyframe index within its robot
    stamp_ns: np.ndarray  # (N,)
    odo: np.ndarray  # (N,4,4) odometry-frame pose (sent)
    true: np.ndarray  # (N,4,4) world pose
    globals: np.ndarray  # (N,256) float32 unit rows
    seen: list  # per keyframe: landmark ids seen (sorted, -1 for clutter)
    keypoints: list  # per keyframe: (n,3) float32 sensor frame
    descriptors: list  # per keyframe: (n,32) float32
    alias_bin: np.ndarray  # (N,) alias group of the keyframe's bin, -1 if none
    seed: int

    @property
    def n(self) -> int:
        return len(self.robot)

    def rows_of(self, r: int) -> np.ndarray:
        rows = np.flatnonzero(self.robot == r)
        return rows[np.argsort(self.index[rows])]

    def shared(self, a: int, b: int) -> int:
        sa, sb = self.seen[a], self.seen[b]
        return int(np.intersect1d(sa[sa >= 0], sb[sb >= 0], assume_unique=True).size)

    def is_true(self, a: int, b: int) -> bool:
        return self.shared(a, b) >= MIN_SHARED

    def local_bytes(self, i: int) -> int:
        return 4 * (self.keypoints[i].size + self.descriptors[i].size)


def routes(n_robots: int) -> list:
    out = list(world.ROUTES[:n_robots])
    for r in range(len(out), n_robots):  # more robots: spread round the loop, alternate ways
        out.append(((r * 0.37 * world.LOOP_M) % world.LOOP_M, 1 if r % 2 else -1, 200, 0.7 * r))
    return out


def _unit(a: np.ndarray) -> np.ndarray:
    return a / np.linalg.norm(a, axis=-1, keepdims=True)


def _landmarks(rng) -> np.ndarray:
    th = rng.uniform(0, 2 * np.pi, N_LANDMARKS)
    off = rng.uniform(ROAD_M, BAND_M, N_LANDMARKS) * rng.choice([-1.0, 1.0], N_LANDMARKS)
    r = world.RADIUS_M + off
    z = 2.0 * np.sin(2 * th) + 1.0 * np.sin(5 * th + 0.5) + rng.uniform(-1.0, 6.0, N_LANDMARKS)
    return np.stack([r * np.cos(th), r * np.sin(th), z], -1)


def _bin_codes(rng, n_bins: int) -> tuple:
    """Per bin a unit code; alias groups of far-apart bins share a base code."""
    codes = _unit(rng.normal(size=(n_bins, GLOBAL_DIM)))
    group = np.full(n_bins, -1)
    n_groups = int(round(ALIAS_SHARE * n_bins / ALIAS_GROUP))
    free = list(rng.permutation(n_bins))
    for g in range(n_groups):
        first = free.pop(0)
        members = [first]
        for b in list(free):  # far apart along the loop: >= 1/(group+1) of a lap
            if all(min(abs(b - m), n_bins - abs(b - m)) >= n_bins // (ALIAS_GROUP + 1) for m in members):
                members.append(b)
                free.remove(b)
            if len(members) == ALIAS_GROUP:
                break
        base = codes[first]
        for m in members:
            codes[m] = _unit(base + ALIAS_SIGMA * _unit(rng.normal(size=GLOBAL_DIM)))
            group[m] = g
    return codes, group


def make(seed: int = 7, n_robots: int = 3) -> Keyframes:
    rng = np.random.default_rng([seed, 25])
    wrng = np.random.default_rng(seed)  # world.py's draws: the trajectories
    true, odo, pr, pi = [], [], [], []
    for r, (s0, direction, n, phase) in enumerate(routes(n_robots)):
        s = s0 + direction * world.STEP_M * np.arange(n)
        lateral = 0.5 + 0.4 * np.sin(2 * np.pi * s / 57 + phase)
        T = world.loop_pose(s, lateral, direction, wrng)
        true.append(T)
        odo.append(world.drive(T, wrng))
        pr.append(np.full(n, r))
        pi.append(np.arange(n))
    true, odo = np.concatenate(true), np.concatenate(odo)
    robot, index = np.concatenate(pr), np.concatenate(pi)

    lm = _landmarks(rng)
    lm_desc = _unit(rng.normal(size=(N_LANDMARKS, LOCAL_DIM)))
    n_bins = int(round(world.LOOP_M / BIN_M))
    codes, group = _bin_codes(rng, n_bins)

    pos = true[:, :3, 3]
    s_loop = (np.arctan2(pos[:, 1], pos[:, 0]) % (2 * np.pi)) * world.RADIUS_M
    u = s_loop / BIN_M - 0.5  # bin centres at (b + 0.5) * BIN_M
    b0 = np.floor(u).astype(int) % n_bins
    a = (u - np.floor(u))[:, None]
    code = _unit((1 - a) * codes[b0] + a * codes[(b0 + 1) % n_bins])
    sig = rng.uniform(*VIEW_SIGMA, len(pos))[:, None]
    glob = _unit(code + sig * _unit(rng.normal(size=code.shape))).astype(np.float32)
    nearest_bin = np.where(a[:, 0] < 0.5, b0, (b0 + 1) % n_bins)

    seen, kps, descs = [], [], []
    for i in range(len(pos)):
        d = np.linalg.norm(lm - pos[i], axis=1)
        ids = np.flatnonzero((d < RANGE_M) & (rng.uniform(size=N_LANDMARKS) < SEEN))
        ids = ids[np.argsort(d[ids])][:MAX_FEATURES - CLUTTER]
        Tinv = lie.inv(true[i])
        kp = lm[ids] @ Tinv[:3, :3].T + Tinv[:3, 3] + rng.normal(0, KP_NOISE_M, (len(ids), 3))
        de = _unit(lm_desc[ids] + rng.normal(0, DESC_NOISE, (len(ids), LOCAL_DIM)))
        # Clutter: points that are nowhere else (people, cars), random descriptors.
        ck = rng.uniform(-RANGE_M, RANGE_M, (CLUTTER, 3)) * [1, 1, 0.2]
        cd = _unit(rng.normal(size=(CLUTTER, LOCAL_DIM)))
        order = rng.permutation(len(ids) + CLUTTER)  # no order to give the matches away
        seen.append(np.sort(ids))
        kps.append(np.concatenate([kp, ck])[order].astype(np.float32))
        descs.append(np.concatenate([de, cd])[order].astype(np.float32))
    return Keyframes(robots=[f"r{r}" for r in range(n_robots)], robot=robot, index=index,
                     stamp_ns=(1 + index).astype(np.int64) * 1_000_000_000, odo=odo, true=true, globals=glob,
                     seen=seen, keypoints=kps, descriptors=descs, alias_bin=group[nearest_bin], seed=seed)


def schedule(kf: Keyframes, periods: int, period_s: float, rate_hz: float | None = None) -> np.ndarray:
    """Send time (s from the start) of every keyframe: each robot at ``rate_hz``, or, with
    None, each robot's keyframes spread evenly over ``periods`` periods."""
    t = np.zeros(kf.n)
    for r in range(len(kf.robots)):
        rows = kf.rows_of(r)
        dt = 1.0 / rate_hz if rate_hz else periods * period_s / len(rows)
        t[rows] = dt * np.arange(len(rows))
    return t


def candidates(kf: Keyframes, send_t: np.ndarray, k: int = 5, exclude_recent_s: float = 30.0) -> list:
    """What the server's exact cosine top-k gives each keyframe against the places sent
    before it (its own robot's of the last ``exclude_recent_s`` of stamps left out):
    (send time, keyframe row, place row, cosine distance), in send order."""
    order = np.lexsort((kf.robot, send_t))
    out = []
    stored = np.zeros(kf.n, dtype=bool)
    for i in order:
        ok = stored & ~((kf.robot == kf.robot[i]) & (kf.stamp_ns > kf.stamp_ns[i] - int(exclude_recent_s * 1e9)))
        rows = np.flatnonzero(ok)
        if len(rows):
            d = 1.0 - kf.globals[rows] @ kf.globals[i]
            top = np.argsort(d, kind="stable")[:k]
            out += [(float(send_t[i]), int(i), int(rows[j]), float(d[j])) for j in top]
        stored[i] = True
    return out


def oracle_inliers(kf: Keyframes, a: int, b: int, thr: float = 0.3) -> int:
    """Mutual-nearest descriptor matches of a -> b consistent with the true transform within
    ``thr`` m: about what RANSAC finds when it finds the truth."""
    da, db = kf.descriptors[a], kf.descriptors[b]
    dist = ((da[:, None, :] - db[None, :, :]) ** 2).sum(-1)
    ab, ba = dist.argmin(1), dist.argmin(0)
    mutual = np.flatnonzero(ba[ab] == np.arange(len(da)))
    T = lie.inv(kf.true[b]) @ kf.true[a]
    pa = kf.keypoints[a][mutual] @ T[:3, :3].T + T[:3, 3]
    return int(np.sum(np.linalg.norm(pa - kf.keypoints[b][ab[mutual]], axis=1) < thr))


if __name__ == "__main__":
    import time
    t0 = time.time()
    kf = make(7, 3)
    print(f"{kf.n} keyframes in {time.time() - t0:.1f} s; features per keyframe "
          f"{np.mean([len(k) for k in kf.keypoints]):.0f}, {kf.local_bytes(0)} B; aliased share "
          f"{np.mean(kf.alias_bin >= 0):.2f}")
    t = schedule(kf, 20, 1.0)
    c = candidates(kf, t)
    tr = np.array([kf.is_true(i, j) for _, i, j, _ in c])
    d = np.array([x[3] for x in c])
    print(f"{len(c)} candidates, {tr.mean():.3f} true; distance true {np.median(d[tr]):.3f} "
          f"false {np.median(d[~tr]):.3f}")
