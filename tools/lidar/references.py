"""Outside references for the server's LiDAR verification and retrieval.

Why: the server verifies a Scan Context match with FPFH features and a yaw-seeded SE(3)
RANSAC; these are the libraries a reader would compare it with, run on the same scans:

* Open3D (PyPI ``open3d``; on Debian it needs libusb-1.0-0 and libgomp1): FPFH + RANSAC over feature matches, the pipeline of Open3D's
  "Global registration" tutorial (Rusu et al. ICRA 2009 features), scaled to outdoor
  scans: voxel 1.0 m, normals from a 2 m radius (max_nn 30), FPFH from a 5 m radius
  (max_nn 100), inlier distance 1.5 voxels, mutual filter, edge-length (0.9) and
  distance checkers, at most 4 000 000 iterations with confidence 0.999 (RANSAC stops
  as soon as the confidence is reached; Open3D 0.20's own default is 100 000).
* MapClosures (PyPI ``map-closures``, PRBonn, Gupta et al. ICRA 2024), read from its
  installed API and source: each *local map* (odometry-aligned scans over ~100 m,
  voxelised at 0.5 m with at most a few points per voxel) is ground-aligned, projected
  into a bird's-eye density image (0.5 m pixels, normalised counts, <5 % zeroed), ORB
  features of that image go into an HBST binary tree, and every earlier map sharing
  features is verified with a 2-D RANSAC (3-pixel inliers). ``get_top_k_closures(id,
  map, k)`` inserts map ``id`` and verifies it against maps 0 .. id-4 only (it skips the
  3 most recent). Here each single scan, voxelised the same way (MapClosures' VoxelMap,
  0.5 m), stands in for a local map: database scans get ids 0..N-1, query j gets id
  N+3+j so that all N database scans are eligible; closures whose reference is another
  query are ignored. The closure pose maps reference (database) points into the query
  frame, so the query -> database estimate is its inverse. A 2-D method: its z
  translation comes only from the ground alignment.

Errors: rotation error = angle of R_est R_gt^T (degrees); translation error = |t_est -
t_gt| (metres; ``planar=True`` for x, y only).

CLI: ``python tools/lidar/references.py --data DIR [--pairs 40]`` runs both on the true
(query, nearest database scan within 5 m) pairs, database = robot A, queries = B and C.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """The angle (degrees) of R_est R_gt^T: how far the estimated rotation is from the truth."""
    R = np.asarray(T_est)[:3, :3] @ np.asarray(T_gt)[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1.0, 1.0))))


def translation_error_m(T_est: np.ndarray, T_gt: np.ndarray, planar: bool = False) -> float:
    """|t_est - t_gt| in metres (x, y only when ``planar``)."""
    d = np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]
    return float(np.linalg.norm(d[:2] if planar else d))


def _o3d():
    import open3d as o3d
    return o3d


def open3d_features(points: np.ndarray, voxel: float = 1.0, normal_radius: float = 2.0,
                    feature_radius: float = 5.0):
    """(downsampled cloud, FPFH) of N x 3 points, Open3D's tutorial recipe at outdoor scale."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
    fpfh = reg.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=feature_radius,
                                                                                 max_nn=100))
    return down, fpfh


def open3d_register_detail(src_points: np.ndarray, dst_points: np.ndarray, voxel: float = 1.0,
                           normal_radius: float = 2.0, feature_radius: float = 5.0,
                           max_iteration: int = 4_000_000, confidence: float = 0.999,
                           seed: int | None = 26, refine_icp: bool = False) -> dict:
    """FPFH + RANSAC: T (4 x 4) with dst ~ T @ src, seconds (features of both clouds +
    RANSAC, as a registration from raw scans costs), feature_s, ransac_s, fitness,
    inlier_rmse and the number of inlier correspondences. With ``refine_icp`` also
    T_icp and icp_s: point-to-plane ICP on the downsampled clouds from the RANSAC pose
    (1 voxel threshold), to show how much of the error is RANSAC's coarseness."""
    o3d = _o3d()
    reg = o3d.pipelines.registration
    if seed is not None:
        o3d.utility.random.seed(seed)
    t0 = time.perf_counter()
    src, f_src = open3d_features(src_points, voxel, normal_radius, feature_radius)
    dst, f_dst = open3d_features(dst_points, voxel, normal_radius, feature_radius)
    t1 = time.perf_counter()
    thr = 1.5 * voxel
    res = reg.registration_ransac_based_on_feature_matching(
        src, dst, f_src, f_dst, True, thr, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(thr)],
        reg.RANSACConvergenceCriteria(max_iteration, confidence))
    t2 = time.perf_counter()
    out = dict(T=np.asarray(res.transformation).copy(), seconds=t2 - t0, feature_s=t1 - t0,
               ransac_s=t2 - t1, fitness=res.fitness, inlier_rmse=res.inlier_rmse,
               inliers=len(res.correspondence_set))
    if refine_icp:
        icp = reg.registration_icp(src, dst, voxel, res.transformation,
                                   reg.TransformationEstimationPointToPlane())
        out.update(T_icp=np.asarray(icp.transformation).copy(), icp_s=time.perf_counter() - t2)
    return out


def open3d_register(src_points: np.ndarray, dst_points: np.ndarray, **kw) -> tuple[np.ndarray, float]:
    """(T, seconds): Open3D's FPFH + RANSAC estimate of dst ~ T @ src. Pass the query as
    ``src`` and the database scan as ``dst`` to get the query -> database transform."""
    r = open3d_register_detail(src_points, dst_points, **kw)
    return r["T"], r["seconds"]


def _local_map(points: np.ndarray, voxel: float):
    """A scan voxelised as MapClosures' pipeline voxelises a local map."""
    from map_closures.voxel_map import VoxelMap

    vm = VoxelMap(voxel_size=voxel, max_distance=100.0)
    vm.integrate_frame(np.asarray(points, dtype=np.float64), np.eye(4))
    return vm.point_cloud()


def map_closures_run(db_scans: list[np.ndarray], q_scans: list[np.ndarray], config=None,
                     voxelise: bool = True) -> dict:
    """MapClosures on single scans (see the module docstring for how they are fed).

    Returns per query: ``best`` (database index with the most 2-D RANSAC inliers, -1 when
    no database scan shared enough features), ``inliers``, ``T`` (query -> database, 4 x 4,
    inverse of the closure pose; identity where none), ``accepted`` (inliers above the
    config's inliers_threshold, 5 by default: the pipeline's rule) and ``seconds`` (per
    query, voxelising + density map + ORB + HBST + verification); ``db_seconds`` per
    database insertion; ``density_nonzero`` (mean fraction of non-zero pixels).
    """
    from map_closures.config import MapClosuresConfig
    from map_closures.map_closures import MapClosures

    cfg = config or MapClosuresConfig()
    mc = MapClosures(cfg)
    n = len(db_scans)
    t_db, nonzero = [], []
    for i, p in enumerate(db_scans):
        t = time.perf_counter()
        m = _local_map(p, cfg.density_map_resolution) if voxelise else np.asarray(p, np.float64)
        mc.get_top_k_closures(i, m, 1)
        t_db.append(time.perf_counter() - t)
        nonzero.append(float((np.asarray(mc.get_density_map_from_id(i)) > 0).mean()))
    best = np.full(len(q_scans), -1)
    inliers = np.zeros(len(q_scans), dtype=int)
    T = np.tile(np.eye(4), (len(q_scans), 1, 1))
    secs = np.zeros(len(q_scans))
    for j, p in enumerate(q_scans):
        qid = n + 3 + j
        t = time.perf_counter()
        m = _local_map(p, cfg.density_map_resolution) if voxelise else np.asarray(p, np.float64)
        closures = [c for c in mc.get_top_k_closures(qid, m, -1) if c.source_id < n]
        secs[j] = time.perf_counter() - t
        if closures:
            c = max(closures, key=lambda c: c.number_of_inliers)
            best[j], inliers[j] = c.source_id, c.number_of_inliers
            T[j] = np.linalg.inv(np.asarray(c.pose))
    return dict(best=best, inliers=inliers, T=T, accepted=inliers > cfg.inliers_threshold,
                seconds=secs, db_seconds=np.array(t_db), density_nonzero=float(np.mean(nonzero)))


def _summary(name: str, values) -> str:
    v = np.asarray(values, dtype=np.float64)
    if not len(v):
        return f"{name}: none"
    return f"{name}: median {np.median(v):.3f}, 95th {np.percentile(v, 95):.3f}, max {v.max():.3f}"


def main() -> None:
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import terrain
    from scancontext_ref import recall_at_k

    ap = argparse.ArgumentParser(description="Open3D and MapClosures on a terrain.py dataset")
    ap.add_argument("--data", required=True)
    ap.add_argument("--radius", type=float, default=5.0)
    ap.add_argument("--pairs", type=int, default=64, help="Open3D on at most this many true pairs")
    ap.add_argument("--skip-open3d", action="store_true")
    ap.add_argument("--skip-map-closures", action="store_true")
    args = ap.parse_args()
    scans, meta = terrain.load(args.data)
    db = [i for i, m in enumerate(meta) if m["robot"] == "A"]
    qs = [i for i, m in enumerate(meta) if m["robot"] != "A"]
    meta_db, meta_q = [meta[i] for i in db], [meta[i] for i in qs]
    pairs = terrain.true_pairs(meta_db, meta_q, args.radius)
    print(f"database {len(db)} scans (A), queries {len(qs)} (B, C), true pairs within {args.radius:g} m: {len(pairs)}")

    if not args.skip_open3d:
        step = max(1, len(pairs) // args.pairs)
        chosen = pairs[::step][:args.pairs]
        rot, tra, secs, ok, rot_icp, tra_icp, icp_s = [], [], [], 0, [], [], []
        for qi, di in chosen:
            r = open3d_register_detail(scans[qs[qi]], scans[db[di]], refine_icp=True)
            T_gt = terrain.relative_transform(meta_db[di], meta_q[qi])
            rot.append(rotation_error_deg(r["T"], T_gt))
            tra.append(translation_error_m(r["T"], T_gt))
            secs.append(r["seconds"])
            ok += rot[-1] < 5 and tra[-1] < 2
            rot_icp.append(rotation_error_deg(r["T_icp"], T_gt))
            tra_icp.append(translation_error_m(r["T_icp"], T_gt))
            icp_s.append(r["icp_s"])
        print(f"Open3D FPFH+RANSAC on {len(chosen)} true pairs (query -> database):")
        print("  " + _summary("rotation error (deg)", rot))
        print("  " + _summary("translation error (m)", tra))
        print("  " + _summary("seconds per pair", secs))
        print(f"  success (rot < 5 deg and trans < 2 m): {ok} of {len(chosen)}")
        print("  then point-to-plane ICP from the RANSAC pose (not part of the reference timing):")
        print("    " + _summary("rotation error (deg)", rot_icp))
        print("    " + _summary("translation error (m)", tra_icp))
        print("    " + _summary("ICP seconds", icp_s))

    if not args.skip_map_closures:
        try:
            r = map_closures_run([scans[i] for i in db], [scans[i] for i in qs])
        except ImportError as e:
            print(f"map_closures not available: {e}")
            return
        print(f"MapClosures on single scans: density images {100 * r['density_nonzero']:.1f} % non-zero; "
              f"{np.mean(r['db_seconds']) * 1e3:.0f} ms per database insert, "
              f"{np.mean(r['seconds']) * 1e3:.0f} ms per query")
        for radius in (args.radius, 2 * args.radius):
            m = terrain.truth(meta_db, meta_q, radius)
            claimed = np.where(r["accepted"], r["best"], -1)[:, None]
            any_best = r["best"][:, None]
            n_acc = int(r["accepted"].sum())
            correct = sum(int(claimed[i, 0]) in set(m[i].tolist()) for i in range(len(m)))
            print(f"  within {radius:g} m: Recall@1 (best closure, any inliers) {recall_at_k(any_best, m, 1):.3f}; "
                  f"accepted (> {5} inliers) {n_acc}, of them correct {correct}, "
                  f"recall of accepted {recall_at_k(claimed, m, 1):.3f}")
        m = terrain.truth(meta_db, meta_q, args.radius)
        rot, tra, trp = [], [], []
        for qi in range(len(meta_q)):
            if r["best"][qi] >= 0 and r["best"][qi] in m[qi]:
                T_gt = terrain.relative_transform(meta_db[r["best"][qi]], meta_q[qi])
                rot.append(rotation_error_deg(r["T"][qi], T_gt))
                tra.append(translation_error_m(r["T"][qi], T_gt))
                trp.append(translation_error_m(r["T"][qi], T_gt, planar=True))
        print(f"  closure transform errors on correct best closures (n={len(rot)}):")
        print("    " + _summary("rotation error (deg)", rot))
        print("    " + _summary("translation error (m)", tra))
        print("    " + _summary("planar translation error (m)", trp))


if __name__ == "__main__":
    main()
