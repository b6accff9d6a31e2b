"""Real pose graphs from the gtsam wheel's Data/ folder, split into robots.

What the wheel (PyPI gtsam 4.3.0) really ships, and what this module makes of it:
- ``T1_city10000_04.txt`` + ``ISAM2_GT_city10000.txt``: a PLANAR (Pose2) graph, 10 000 poses
  about 1 m apart. Lines are ``EDGE2 from _ to _ modes x y theta [x y theta]`` with
  measurements inv(X_from) X_to; 9 999 odometry edges (200 of them with a second, wrong mode:
  the first mode is right, and is the one used) and 10 688 loop closures, ALL of them true
  (the largest error against the ground truth is 0.085 m / 0.041 rad): outliers are added.
  The ground truth is ``x y theta`` per pose. Poses are lifted to 3-D (z = 0, yaw only).
- ``sphere2500.txt`` + ``sphere2500_groundtruth.txt``: a 3-D graph, 2 500 poses, ``EDGE3``
  lines (4 949 edges: 2 499 odometry, 2 450 closures, all true). The ground-truth file has
  no poses, only the same edges without noise: the true poses are its odometry chained from
  the identity. The information matrices in the files do not describe the noise (gtsam
  reads them as rotation sigma 0.32 rad, translation sigma 0.1-0.2 m; the measured errors are
  about 0.018 rad and 0.09 m per axis): the covariances here are measured against the truth.

The first ``poses`` poses are split into ``robots`` consecutive parts; each robot's
odometry is the dataset's odometry edges chained from the identity at its first pose. A
dataset closure (from, to, z = inv(X_from) X_to) becomes our closure from ``to`` to ``from``
with transform z (our transform maps the from-place's frame into the to-place's). Closures
whose two poses are among the first ``poses`` are kept, then random outliers are added as
a share ``outliers`` of all closures.

``python realgraph.py --out DIR`` writes city10000 and sphere2500 cases as DIR/<name>.npz.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import lie
import world

CHI2_6_TAIL = 41.0  # chi2_6 at 1 - 1e-6: a dataset closure further than this from the truth is false


def data_dir() -> Path:
    import gtsam
    return Path(gtsam.__file__).resolve().parent / "Data"


def se2(x: float, y: float, th: float) -> np.ndarray:
    T = lie.rotz(th)
    T[:2, 3] = x, y
    return T


def load_city(n: int) -> tuple:
    """(true poses (n,4,4), odometry steps (n-1,4,4), closures [(from, to, z)])."""
    gt = np.loadtxt(data_dir() / "ISAM2_GT_city10000.txt")[:n]
    true = np.array([se2(*g) for g in gt])
    steps, closures = [None] * (n - 1), []
    for line in open(data_dir() / "T1_city10000_04.txt"):
        p = line.split()
        a, b = int(p[1]), int(p[3])
        if max(a, b) >= n:
            continue
        z = se2(*map(float, p[6:9]))  # the first mode
        if b == a + 1:
            steps[a] = z
        else:
            closures.append((a, b, z))
    return true, np.array(steps), closures


def load_sphere(n: int) -> tuple:
    import gtsam
    truth = {tuple(f.keys()): f.measured().matrix() for f in gtsam.parse3DFactors(str(data_dir() / "sphere2500_groundtruth.txt"))}
    true = [np.eye(4)]
    for i in range(n - 1):
        true.append(true[-1] @ truth[(i, i + 1)])
    steps, closures = [None] * (n - 1), []
    for f in gtsam.parse3DFactors(str(data_dir() / "sphere2500.txt")):
        a, b = f.keys()
        if max(a, b) >= n:
            continue
        if b == a + 1:
            steps[a] = f.measured().matrix()
        else:
            closures.append((a, b, f.measured().matrix()))
    return np.array(true), np.array(steps), closures


def noise_stats(true: np.ndarray, steps: np.ndarray, closures: list) -> dict:
    """Per-axis sigma (rotation first) of the odometry steps' and the closures' errors
    against the truth, and the mean step length."""
    g = lie.inv(true[:-1]) @ true[1:]
    e_odo = lie.se3_log(lie.inv(g) @ steps)  # right perturbation, as the generator's
    a, b = np.array([c[0] for c in closures]), np.array([c[1] for c in closures])
    z = np.array([c[2] for c in closures])
    e_cl = lie.se3_log(lie.inv(lie.inv(true[a]) @ true[b]) @ z)  # right, as a case's covariances
    return dict(odo_sigma=np.sqrt(np.mean(e_odo**2, 0)), closure_sigma=np.sqrt(np.mean(e_cl**2, 0)),
                closure_err=e_cl, step_m=float(np.mean(np.linalg.norm(g[:, :3, 3], axis=1))))


def make_case(dataset: str = "city10000", poses: int = 3000, robots: int = 3, outliers: float = 0.3,
              seed: int = 11, floor: float = 1e-3) -> world.Case:
    true, steps, closures = (load_city if dataset == "city10000" else load_sphere)(poses)
    planar = dataset == "city10000"
    st = noise_stats(true, steps, closures)
    cov = np.diag(np.maximum(st["closure_sigma"], floor) ** 2)
    d2 = np.einsum("ni,ij,nj->n", st["closure_err"], np.linalg.inv(cov), st["closure_err"])
    bounds = np.linspace(0, poses, robots + 1).astype(int)
    robot = np.searchsorted(bounds, np.arange(poses), side="right") - 1
    index = np.arange(poses) - bounds[robot]
    odo = np.tile(np.eye(4), (poses, 1, 1))
    for i in range(1, poses):
        if robot[i] == robot[i - 1]:
            odo[i] = odo[i - 1] @ steps[i - 1]
    cl = [(b, a, z, bool(d2[k] < CHI2_6_TAIL), "dataset") for k, (a, b, z) in enumerate(closures)]
    rng = np.random.default_rng([seed, int(round(outliers * 100))])
    n_out = int(round(len(cl) * outliers / (1 - outliers))) if outliers else 0
    cl += [(f, t, T, False, "random")
           for f, t, T in world.random_outliers(true, robot, index, n_out, rng, planar=planar,
                                                uniform_rotation=not planar)]
    cl = [cl[k] for k in np.random.default_rng([seed, 3]).permutation(len(cl))]
    starts = bounds[:-1]
    # Drift per sqrt(m): the largest per-axis step sigma of each part (rotation, translation);
    # the planar graph has none in z, roll, pitch.
    drift = (float(st["odo_sigma"][:3].max() / np.sqrt(st["step_m"])),
             float(st["odo_sigma"][3:].max() / np.sqrt(st["step_m"])))
    name = f"{dataset}_{poses}_out{int(round(outliers * 100)):02d}"
    return world.Case(
        name=name, robots=[f"r{r}" for r in range(robots)], place_robot=robot, place_index=index,
        stamp_ns=(1 + index).astype(np.int64) * 1_000_000_000, odo=odo, true=true,
        cl_from=np.array([c[0] for c in cl], dtype=int), cl_to=np.array([c[1] for c in cl], dtype=int),
        cl_T=np.array([c[2] for c in cl]), cl_cov=np.tile(cov, (len(cl), 1, 1)),
        cl_true=np.array([c[3] for c in cl]), cl_kind=np.array([c[4] for c in cl]),
        align_true=np.array([lie.inv(true[starts[0]]) @ true[s] for s in starts]), drift=drift,
        meta=dict(dataset=dataset, poses=poses, outliers=outliers, seed=seed, planar=planar,
                  step_m=st["step_m"], odo_sigma_per_step=st["odo_sigma"].tolist(),
                  closure_sigma=st["closure_sigma"].tolist(), covariance_floor=floor,
                  dataset_closures=len(closures), dataset_closures_false=int(np.sum(d2 >= CHI2_6_TAIL))))


def standard_cases(city_poses: int = 3000, sphere_poses: int = 2500, outliers=(0.3,)) -> list:
    return ([make_case("city10000", city_poses, outliers=f) for f in outliers] +
            [make_case("sphere2500", sphere_poses, outliers=f) for f in outliers])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--city-poses", type=int, default=3000)
    ap.add_argument("--sphere-poses", type=int, default=2500)
    ap.add_argument("--outliers", type=float, nargs="+", default=[0.3])
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for c in standard_cases(args.city_poses, args.sphere_poses, args.outliers):
        world.save_case(c, out / f"{c.name}.npz")
        print(c.summary(), f"drift {c.drift[0]:.4f} rad, {c.drift[1]:.4f} m per sqrt(m);",
              "closure sigma", np.round(c.meta["closure_sigma"], 4).tolist(),
              "false dataset closures", c.meta["dataset_closures_false"])


if __name__ == "__main__":
    main()
