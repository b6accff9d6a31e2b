"""A seeded synthetic multi-robot world for loop-closure consistency checking.

R robots (default 3) drive parts of one shared, hilly, near-circular loop (radius 64 m, so
about 402 m a lap), a keyframe every 2 m. Each robot's odometry accumulates drift: every
step's true motion is composed with Exp(eta) on the right (in the new keyframe's body frame),
eta ~ N(0, diag(s_roll^2, s_pitch^2, s_yaw^2, s_t^2, s_t^2, s_t^2)) with s_yaw 0.002 rad,
s_roll = s_pitch 0.0007 rad and s_t 0.02 m per 2 m step. Each robot's trajectory is in its own
odometry frame: its first keyframe is the identity there.

Closures: a closure from place F to place T carries ``transform`` = inv(W_T) @ W_F (points in
F's body frame -> T's body frame, from the true world poses W) composed on the right with
Exp(xi), xi ~ N(0, diag(0.01^2 I3, 0.05^2 I3)) (rotation first: a right perturbation, as the
server's docs/closures.md and verify/src/pcm.rs define a closure's covariance), and that
6x6 as its covariance.
- true: for every keyframe of a robot, the nearest keyframe of each robot (itself included,
  at least 30 keyframes back) within 1.5 m, kept with probability ``detect`` (place
  recognition fires on a share of the revisits only);
- random outliers: random place pairs with a random transform (yaw uniform, roll/pitch
  N(0, 0.03 rad), translation uniform in a 10 m disc, z N(0, 0.5 m)), none within 2 m / 10 deg
  of the truth; ``outliers`` is their share of ALL closures;
- clustered aliasing: 30 closures between robots r0 and r1 that are mutually consistent
  because they come from one wrong hypothesis: r1's trajectory turned by 96 deg about the loop's
  centre (so it lies on another stretch of the same loop). The true r0-r1 set is cut to 20,
  smaller than the wrong group, so per-pair PCM picks the wrong one. ``robots=2`` drops r2.

Run ``python world.py --out DIR`` to write every standard case as DIR/<name>.npz.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import lie

STEP_M = 2.0
RADIUS_M = 64.0
LOOP_M = 2 * np.pi * RADIUS_M
STEP_ROT = np.array([0.0007, 0.0007, 0.002])  # roll, pitch, yaw sigma per step (rad)
STEP_TRANS = 0.02  # m per step, each axis
CLOSURE_ROT, CLOSURE_TRANS = 0.01, 0.05
ALIAS_YAW_DEG = 96.0

# (start along the loop m, direction, keyframes, lateral-offset phase): r0 drives 1.2 laps,
# r1 and r2 start elsewhere, r2 drives the other way round.
ROUTES = [(0.0, +1, 240, 0.0), (150.0, +1, 180, 1.3), (300.0, -1, 200, 2.6)]


@dataclass
class Case:
    """One benchmark input. Places are rows; poses are 4x4 (``pose7`` gives x,y,z,qw,qx,qy,qz)."""

    name: str
    robots: list
    place_robot: np.ndarray  # (N,) index into robots
    place_index: np.ndarray  # (N,) keyframe index within its robot
    stamp_ns: np.ndarray  # (N,) int64
    odo: np.ndarray  # (N,4,4) pose in the robot's odometry frame
    true: np.ndarray  # (N,4,4) true world pose
    cl_from: np.ndarray  # (M,) place row
    cl_to: np.ndarray  # (M,)
    cl_T: np.ndarray  # (M,4,4) from-frame -> to-frame
    cl_cov: np.ndarray  # (M,6,6) (rotation, translation), right perturbation: T Exp(xi)
    cl_true: np.ndarray  # (M,) bool
    cl_kind: np.ndarray  # (M,) "true" / "random" / "alias" / "dataset"
    align_true: np.ndarray  # (R,4,4) robot frame -> robot 0's frame
    drift: tuple = (STEP_ROT[2] / np.sqrt(STEP_M), STEP_TRANS / np.sqrt(STEP_M))  # per sqrt(m)
    meta: dict = field(default_factory=dict)

    @property
    def n_places(self) -> int:
        return len(self.place_robot)

    def rows_of(self, r: int) -> np.ndarray:
        rows = np.flatnonzero(self.place_robot == r)
        return rows[np.argsort(self.place_index[rows])]

    def summary(self) -> str:
        k = {s: int(np.sum(self.cl_kind == s)) for s in np.unique(self.cl_kind)}
        return (f"{self.name}: {len(self.robots)} robots, {self.n_places} places, "
                f"{len(self.cl_from)} closures {k}")


def save_case(case: Case, path: Path) -> None:
    np.savez_compressed(
        path, robots=np.array(case.robots), place_robot=case.place_robot, place_index=case.place_index,
        session=np.array([""] * case.n_places), stamp_ns=case.stamp_ns,
        pose_odo=lie.pose7(case.odo), pose_true=lie.pose7(case.true),
        cl_from=case.cl_from, cl_to=case.cl_to, cl_T=case.cl_T, cl_cov=case.cl_cov,
        cl_true=case.cl_true, cl_kind=case.cl_kind, align_true=case.align_true,
        meta=json.dumps(dict(case.meta, name=case.name, drift=list(case.drift))))


def load_case(path: Path) -> Case:
    z = np.load(path, allow_pickle=False)
    meta = json.loads(str(z["meta"]))
    return Case(name=meta["name"], robots=[str(r) for r in z["robots"]], place_robot=z["place_robot"],
                place_index=z["place_index"], stamp_ns=z["stamp_ns"], odo=lie.from_pose7(z["pose_odo"]),
                true=lie.from_pose7(z["pose_true"]), cl_from=z["cl_from"], cl_to=z["cl_to"], cl_T=z["cl_T"],
                cl_cov=z["cl_cov"], cl_true=z["cl_true"], cl_kind=z["cl_kind"], align_true=z["align_true"],
                drift=tuple(meta["drift"]), meta=meta)


def loop_pose(s: np.ndarray, lateral: np.ndarray, direction: int, rng) -> np.ndarray:
    """World poses along the loop at arc lengths s: a slightly wobbly circle with hills,
    body x along the direction of travel, z up, a little heading jitter."""
    th = s / RADIUS_M
    r = RADIUS_M + 0.5 * np.sin(3 * th) + lateral * direction
    p = np.stack([r * np.cos(th), r * np.sin(th), 2.0 * np.sin(2 * th) + 1.0 * np.sin(5 * th + 0.5)], -1)
    fwd = np.gradient(p, axis=0)
    fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
    T = np.tile(np.eye(4), (len(s), 1, 1))
    for k in range(len(s)):
        x = fwd[k]
        y = np.cross([0, 0, 1.0], x)
        y /= np.linalg.norm(y)
        T[k, :3, :3] = np.stack([x, y, np.cross(x, y)], 1) @ lie.rotz(np.radians(rng.normal(0, 2)))[:3, :3]
        T[k, :3, 3] = p[k]
    return T


def drive(true: np.ndarray, rng) -> np.ndarray:
    """Odometry poses from true poses with per-step right-multiplied noise, starting at I."""
    odo = np.tile(np.eye(4), (len(true), 1, 1))
    sig = np.concatenate([STEP_ROT, [STEP_TRANS] * 3])
    for k in range(1, len(true)):
        step = lie.inv(true[k - 1]) @ true[k]
        odo[k] = odo[k - 1] @ step @ lie.se3_exp(rng.normal(0, sig))
    return odo


def closure_cov() -> np.ndarray:
    return np.diag([CLOSURE_ROT**2] * 3 + [CLOSURE_TRANS**2] * 3)


def measure(T_true: np.ndarray, rng) -> np.ndarray:
    xi = np.concatenate([rng.normal(0, CLOSURE_ROT, 3), rng.normal(0, CLOSURE_TRANS, 3)])
    return T_true @ lie.se3_exp(xi)


def true_pairs(true: np.ndarray, robot: np.ndarray, index: np.ndarray, radius: float = 1.5,
               min_gap: int = 30) -> list:
    """(from, to) rows: each keyframe's nearest keyframe of each robot (earlier robot or the
    same robot min_gap keyframes back) within radius."""
    pos = true[:, :3, 3]
    out = []
    for f in range(len(pos)):
        for r in range(robot[f] + 1):
            cand = np.flatnonzero((robot == r) & ((r < robot[f]) | (index <= index[f] - min_gap)))
            if not len(cand):
                continue
            d = np.linalg.norm(pos[cand] - pos[f], axis=1)
            if d.min() < radius:
                out.append((f, int(cand[np.argmin(d)])))
    return out


def random_outliers(case_true: np.ndarray, robot: np.ndarray, index: np.ndarray, n: int, rng,
                    planar: bool = False, min_gap: int = 30, uniform_rotation: bool = False) -> list:
    """n (from, to, transform) with random transforms, none near the truth."""
    out = []
    N = len(robot)
    while len(out) < n:
        f, t = rng.integers(N, size=2)
        if robot[f] == robot[t] and abs(int(index[f]) - int(index[t])) < min_gap:
            continue
        T = np.eye(4)
        if uniform_rotation:
            T[:3, :3] = lie.so3_exp(lie.so3_log(lie.R_from_quat(rng.normal(size=4))[None]))[0]
        else:
            rp = np.zeros(2) if planar else rng.normal(0, 0.03, 2)
            T[:3, :3] = lie.so3_exp(np.array([rp[0], rp[1], 0.0])) @ lie.rotz(rng.uniform(-np.pi, np.pi))[:3, :3]
        rr, a = 10 * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi)
        T[:3, 3] = [rr * np.cos(a), rr * np.sin(a), 0.0 if planar else rng.normal(0, 0.5)]
        g = lie.inv(case_true[t]) @ case_true[f]
        if lie.rot_err_deg(T, g) < 10 and lie.trans_err(T, g) < 2:
            continue
        out.append((int(f), int(t), T))
    return out


def alias_group(true: np.ndarray, robot: np.ndarray, n: int, rng, a: int = 0, b: int = 1,
                yaw_deg: float = ALIAS_YAW_DEG, radius: float = 1.5) -> list:
    """n mutually consistent wrong closures (from b's place, to a's place): b placed at
    G @ W_b with G a turn by yaw_deg about the loop's centre, matched where that lands within
    radius (in the plane) of one of a's keyframes. Taken from one stretch of b's route."""
    G = lie.rotz(np.radians(yaw_deg))
    ra, rb = np.flatnonzero(robot == a), np.flatnonzero(robot == b)
    pa = true[ra, :2, 3]
    cands = []
    for j in rb:
        d = np.linalg.norm(pa - (G @ true[j])[:2, 3], axis=1)
        if d.min() < radius:
            cands.append((int(j), int(ra[np.argmin(d)])))
    if len(cands) < n:
        raise ValueError(f"only {len(cands)} aliasing candidates")
    start = int(rng.integers(0, len(cands) - n + 1)) if len(cands) < 2 * n else int(rng.integers(0, len(cands) - 2 * n + 1))
    window = cands[start:start + min(2 * n, len(cands))]
    pick = np.sort(rng.choice(len(window), n, replace=False))
    return [(j, i, lie.inv(true[i]) @ G @ true[j]) for j, i in (window[k] for k in pick)]


def make_case(name: str = "synth", seed: int = 7, robots: int = 3, outliers: float = 0.0,
              alias: int = 0, detect: float = 0.12, true_ab_max: int = 20) -> Case:
    rng = np.random.default_rng(seed)
    true, odo, pr, pi = [], [], [], []
    for r, (s0, direction, n, phase) in enumerate(ROUTES[:robots]):
        s = s0 + direction * STEP_M * np.arange(n)
        lateral = 0.5 + 0.4 * np.sin(2 * np.pi * s / 57 + phase)
        T = loop_pose(s, lateral, direction, rng)
        true.append(T)
        odo.append(drive(T, rng))
        pr.append(np.full(n, r))
        pi.append(np.arange(n))
    true, odo = np.concatenate(true), np.concatenate(odo)
    robot, index = np.concatenate(pr), np.concatenate(pi)
    pairs = [p for p in true_pairs(true, robot, index) if rng.uniform() < detect]
    if alias:  # the wrong group must outnumber the true r0-r1 set
        ab = [k for k, (f, t) in enumerate(pairs) if {robot[f], robot[t]} == {0, 1}]
        drop = set(rng.choice(ab, max(0, len(ab) - true_ab_max), replace=False).tolist())
        pairs = [p for k, p in enumerate(pairs) if k not in drop]
    cl = [(f, t, measure(lie.inv(true[t]) @ true[f], rng), True, "true") for f, t in pairs]
    orng = np.random.default_rng([seed, int(round(outliers * 100)), 1])
    n_out = int(round(len(cl) * outliers / (1 - outliers))) if outliers else 0
    cl += [(f, t, measure(T, orng), False, "random") for f, t, T in random_outliers(true, robot, index, n_out, orng)]
    if alias:
        arng = np.random.default_rng([seed, 96])
        cl += [(f, t, measure(T, arng), False, "alias") for f, t, T in alias_group(true, robot, alias, arng)]
    order = np.random.default_rng([seed, 3]).permutation(len(cl))
    cl = [cl[k] for k in order]
    starts = [np.flatnonzero((robot == r) & (index == 0))[0] for r in range(robots)]
    return Case(
        name=name, robots=[f"r{r}" for r in range(robots)], place_robot=robot, place_index=index,
        stamp_ns=(1 + index).astype(np.int64) * 1_000_000_000, odo=odo, true=true,
        cl_from=np.array([c[0] for c in cl], dtype=int), cl_to=np.array([c[1] for c in cl], dtype=int),
        cl_T=np.array([c[2] for c in cl]).reshape(-1, 4, 4), cl_cov=np.tile(closure_cov(), (len(cl), 1, 1)),
        cl_true=np.array([c[3] for c in cl], dtype=bool), cl_kind=np.array([c[4] for c in cl]),
        align_true=np.array([lie.inv(true[starts[0]]) @ true[s] for s in starts]),
        meta=dict(seed=seed, outliers=outliers, alias=alias, detect=detect, step_m=STEP_M,
                  step_rot_sigma=STEP_ROT.tolist(), step_trans_sigma=STEP_TRANS,
                  closure_sigma=[CLOSURE_ROT, CLOSURE_TRANS], planar=False))


def standard_cases(seed: int = 7) -> list:
    cases = [make_case(f"synth_out{int(f * 100):02d}", seed, outliers=f) for f in (0.0, 0.3, 0.5, 0.7, 0.9)]
    cases.append(make_case("synth_alias3", seed, alias=30))
    cases.append(make_case("synth_alias2", seed, robots=2, alias=30))
    return cases


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for c in standard_cases(args.seed):
        save_case(c, out / f"{c.name}.npz")
        print(c.summary())


if __name__ == "__main__":
    main()
