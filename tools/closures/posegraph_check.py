"""Checks the reduction behind placedb's near_place pose graph (verify/src/posegraph.rs) in
gtsam: a graph whose nodes are only the places closures touch (plus each robot's first
place and the places asked about), with the odometry between consecutive nodes as one
factor whose covariance is the per-step drift chained over every step in between, against
LM over every keyframe. Also shows the same reduction with the drift model's isotropic
lever arm instead (what the consistency check uses). Prints the error of each at
references.near_places, for the true closures of world.py's seeds.

Run: ``/tmp/cv/bin/python tools/closures/posegraph_check.py --seeds 7 8 9 10``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import lie  # noqa: E402
import references as ref  # noqa: E402
import world  # noqa: E402


def reduced(case, drift, closures, chained: bool, extra):
    rot, tr = drift[0] ** 2, drift[1] ** 2
    nodes = {r: {int(case.rows_of(r)[0])} for r in range(len(case.robots))}
    for c in closures:
        for p in (case.cl_from[c], case.cl_to[c]):
            nodes[case.place_robot[p]].add(int(p))
    for p in extra:
        nodes[case.place_robot[p]].add(int(p))
    g = gtsam.NonlinearFactorGraph()
    for r, ns in nodes.items():
        rows = list(case.rows_of(r))
        ns = sorted(ns, key=rows.index)
        sig = [1e-6] * 6 if r == 0 else [1e2] * 6
        g.add(gtsam.PriorFactorPose3(ns[0], gtsam.Pose3(case.odo[ns[0]]), gtsam.noiseModel.Diagonal.Sigmas(np.array(sig))))
        for q, p in zip(ns, ns[1:]):
            M = lie.inv(case.odo[q]) @ case.odo[p]
            S = np.zeros((6, 6))
            length = 0.0
            for k in range(rows.index(q) + 1, rows.index(p) + 1):
                step = lie.inv(case.odo[rows[k - 1]]) @ case.odo[rows[k]]
                d = max(np.linalg.norm(step[:3, 3]), 1e-6)
                length += d
                A = lie.adjoint(lie.inv(step))
                S = A @ S @ A.T + np.diag([rot * d] * 3 + [tr * d] * 3)
            if not chained:
                S = np.diag([1e-8 + rot * length] * 3 + [1e-6 + tr * length + rot * length ** 3 / 3] * 3)
            g.add(gtsam.BetweenFactorPose3(q, p, gtsam.Pose3(M), gtsam.noiseModel.Gaussian.Covariance(S + 1e-10 * np.eye(6))))
    for c in closures:
        g.add(gtsam.BetweenFactorPose3(int(case.cl_to[c]), int(case.cl_from[c]), gtsam.Pose3(case.cl_T[c]),
                                       ref._gauss(case.cl_cov[c])))
    return g, [p for ns in nodes.values() for p in ns]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[7, 8, 9, 10])
    args = ap.parse_args()
    drift = (0.002 / np.sqrt(2), 0.02 / np.sqrt(2))
    for seed in args.seeds:
        case = world.make_case("check", seed)
        closures = np.flatnonzero(case.cl_true)
        near = ref.near_places(case)
        g, init, _ = ref.build_graph(case, drift, closures)
        full = gtsam.LevenbergMarquardtOptimizer(g, init).optimize()
        W0 = lie.inv(case.true[case.rows_of(0)[0]])
        out = {"every keyframe": {p: full.atPose3(p).matrix() for p in near}}
        for name, chained in (("chained", True), ("isotropic lever arm", False)):
            g2, keys = reduced(case, drift, closures, chained, near)
            start = gtsam.Values()
            for k in keys:
                start.insert(k, full.atPose3(k))
            res = gtsam.LevenbergMarquardtOptimizer(g2, start).optimize()
            out[name] = {p: res.atPose3(p).matrix() for p in near}
        for name, est in out.items():
            errs = [f"{lie.rot_err_deg(est[p], W0 @ case.true[p]):.2f}°/{lie.trans_err(est[p], W0 @ case.true[p]):.2f} m"
                    for p in near]
            print(f"seed {seed} {name:20} " + "  ".join(errs))


if __name__ == "__main__":
    main()
