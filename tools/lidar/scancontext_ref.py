"""A reference Scan Context in NumPy, written from the paper, to check the server against.

Scan Context (G. Kim and A. Kim, "Scan Context: Egocentric Spatial Descriptor for Place
Recognition within 3D Point Cloud Map", IROS 2018). It is written here from the paper,
not from the server's Rust, so that a shared misreading would have to happen twice:

* descriptor: the points binned in polar coordinates around the sensor, N_r = 20 rings
  (equal radial width out to L_max = 80 m; ring 0 nearest) by N_s = 60 sectors (6 deg;
  sector 0 begins at azimuth -pi, counter-clockwise); a bin holds the largest z of its
  points and an empty bin is 0. As in the server (and the authors' code, which adds the
  LiDAR height), z is raised by 2 m first so that the ground below a 1.8 m sensor counts
  as above zero; heights below -2 m clamp to 0. Layout: rings x sectors, row-major.
* ring key: rotation invariant, one value per ring. The paper's eq. (psi(r) = ||r||_0 /
  N_s) is the ring's occupancy; the authors' released code (and the server) use the
  ring's mean height. ``ring_key(kind=...)`` offers both; "mean" is the default.
* distance: eq. (5)/(6): over every column shift n of the candidate, the mean over
  columns j of 1 - cos(c_j^q, c_j^c shifted); the minimum, and the shift that attains it.
  As the authors' code does, only column pairs where both columns hold points count.
  The shift k pairs query column j with candidate column j - k (mod N_s): the query
  looks like the candidate turned by +2 pi k / N_s, so the query -> database rotation
  estimated from it is Rz(-yaw_of_shift(k)).
* search: the paper's two phases. A k-d tree over the database's ring keys gives the 25
  nearest (exact, L2; scipy's cKDTree, NumPy brute force without scipy); the shift
  distance ranks those 25.

Evaluation protocol (the usual one for LiDAR place recognition, e.g. Kim & Kim; Uy & Lee
PointNetVLAD): a database (robot A's scans) and queries (robots B and C). A query is a
*positive* when some database scan lies within R = 5 m of it (10 m as a looser figure);
a retrieved database scan is *correct* when it lies within R. Recall@K is the fraction
of positive queries with a correct scan among their top K. The precision-recall curve
sweeps a threshold tau over the top-1 distance: a query with top-1 distance <= tau
claims a match; it is a true positive when its top-1 is correct and a false positive
otherwise (queries with no true match included); recall = TP / #positive queries.

CLI: ``python tools/lidar/scancontext_ref.py --data DIR`` prints Recall@1/@5, PR
figures and timings, with database = robot A and queries = robots B and C.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

RINGS, SECTORS, MAX_RANGE_M, HEIGHT_OFFSET_M = 20, 60, 80.0, 2.0


def descriptor(points: np.ndarray, rings: int = RINGS, sectors: int = SECTORS,
               max_range_m: float = MAX_RANGE_M, height_offset_m: float = HEIGHT_OFFSET_M) -> np.ndarray:
    """The Scan Context (rings x sectors, float32) of N x 3 points in the sensor frame.
    Points at or beyond the range, on the sensor's axis, or not finite are left out."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    r = np.hypot(p[:, 0], p[:, 1])
    keep = (r < max_range_m) & (r > 1e-9)
    p, r = p[keep], r[keep]
    ring = np.minimum((r / max_range_m * rings).astype(np.int64), rings - 1)
    sector = ((np.arctan2(p[:, 1], p[:, 0]) + np.pi) / (2 * np.pi) * sectors).astype(np.int64) % sectors
    h = np.maximum(p[:, 2] + height_offset_m, 0.0)
    sc = np.zeros(rings * sectors)
    np.maximum.at(sc, ring * sectors + sector, h)
    return sc.reshape(rings, sectors).astype(np.float32)


def ring_key(sc: np.ndarray, kind: str = "mean") -> np.ndarray:
    """Each ring's mean height ("mean", the authors' code and the server) or occupied
    fraction ("occupancy", the paper's eq. psi); works on one descriptor or a stack."""
    sc = np.asarray(sc, dtype=np.float32)
    if kind == "mean":
        return sc.mean(axis=-1)
    if kind == "occupancy":
        return (sc > 0).mean(axis=-1).astype(np.float32)
    raise ValueError(f"unknown ring key kind {kind!r}")


def yaw_of_shift(shift, sectors: int = SECTORS):
    """The yaw (radians, in (-pi, pi]) that a column shift stands for."""
    yaw = 2 * np.pi * np.asarray(shift, dtype=np.float64) / sectors
    return np.where(yaw > np.pi, yaw - 2 * np.pi, yaw)


def distances(query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shift distance of one query (R x S) to K candidates (K x R x S): (distance (K,),
    shift (K,)). Every shift at once: the K x S x S cosines between every query column
    and every candidate column, read along the shifted diagonals."""
    q = np.asarray(query, dtype=np.float64)
    c = np.asarray(candidates, dtype=np.float64).reshape(-1, *q.shape)
    s = q.shape[1]
    qn, cn = np.linalg.norm(q, axis=0), np.linalg.norm(c, axis=1)  # (S,), (K, S)
    qh = q / np.where(qn > 0, qn, 1.0)
    ch = c / np.where(cn > 0, cn, 1.0)[:, None, :]
    cos = np.einsum("rj,krt->kjt", qh, ch)  # query column j vs candidate column t
    j = np.arange(s)[None, :]
    t = (j - np.arange(s)[:, None]) % s  # [shift k, column j] -> candidate column j - k
    valid = (qn[j] > 0) & (cn[:, t] > 0)  # K x shift x j
    per = np.where(valid, 1.0 - cos[:, j, t], 0.0)
    pairs = valid.sum(axis=2)
    d = np.where(pairs > 0, per.sum(axis=2) / np.maximum(pairs, 1), np.inf)
    shift = d.argmin(axis=1)
    best = d[np.arange(len(c)), shift]
    empty = ~np.isfinite(best)
    return np.where(empty, 1.0, np.maximum(best, 0.0)), np.where(empty, 0, shift)


def distance(query: np.ndarray, candidate: np.ndarray) -> tuple[float, int]:
    """(distance, shift) between two Scan Contexts; (1.0, 0) when no shift pairs columns."""
    d, k = distances(query, candidate[None])
    return float(d[0]), int(k[0])


class Index:
    """The two-phase search over a database of Scan Contexts (N x R x S)."""

    def __init__(self, db: np.ndarray, ring_key_kind: str = "mean"):
        self.sc = np.asarray(db, dtype=np.float32)
        self.kind = ring_key_kind
        self.keys = ring_key(self.sc, ring_key_kind)
        try:
            from scipy.spatial import cKDTree
            self.tree = cKDTree(self.keys) if len(self.keys) else None
        except ImportError:
            self.tree = None

    def candidates(self, key: np.ndarray, k: int) -> np.ndarray:
        """The k database indices whose ring keys are nearest (L2, exact), nearest first."""
        k = min(k, len(self.keys))
        if self.tree is not None:
            _, idx = self.tree.query(key, k=k)
            return np.atleast_1d(idx)
        d = np.linalg.norm(self.keys - key, axis=1)
        idx = np.argpartition(d, k - 1)[:k]
        return idx[np.argsort(d[idx], kind="stable")]

    def query(self, sc: np.ndarray, candidates: int = 25, top: int = 5):
        """(indices, distances, shifts) of the best ``top`` of the ``candidates`` that the
        ring key proposes, ranked by shift distance."""
        if len(self.sc) == 0:
            return np.zeros(0, int), np.zeros(0), np.zeros(0, int)
        cand = self.candidates(ring_key(sc, self.kind), candidates)
        d, k = distances(sc, self.sc[cand])
        order = np.argsort(d, kind="stable")[:top]
        return cand[order], d[order], k[order]


def search(db: np.ndarray, queries: np.ndarray, candidates: int = 25, top: int = 5,
           ring_key_kind: str = "mean"):
    """Each query's best ``top`` database matches: (idx Q x top, dist Q x top, shift Q x top),
    padded with -1 / inf when the database holds fewer than ``top`` scans."""
    index = Index(db, ring_key_kind)
    nq = len(queries)
    idx = np.full((nq, top), -1, dtype=np.int64)
    dist = np.full((nq, top), np.inf)
    shift = np.zeros((nq, top), dtype=np.int64)
    for i, q in enumerate(queries):
        a, b, c = index.query(q, candidates, top)
        idx[i, :len(a)], dist[i, :len(a)], shift[i, :len(a)] = a, b, c
    return idx, dist, shift


def recall_at_k(retrieved, matches: list[np.ndarray], k: int) -> float:
    """Fraction of positive queries (any true match) with a true match in their top k.
    ``retrieved``: per query, database indices best first (rows of an array or lists)."""
    pos = [i for i, m in enumerate(matches) if len(m)]
    if not pos:
        return float("nan")
    hit = sum(bool(np.isin(np.asarray(retrieved[i])[:k], matches[i]).any()) for i in pos)
    return hit / len(pos)


def pr_curve(top1_idx, top1_dist, matches: list[np.ndarray]) -> dict:
    """Precision-recall over a threshold on the top-1 distance (protocol: module docstring).
    Returns thresholds, precision, recall (arrays, one point per distinct threshold, rising),
    and f1_max, ap (area under the step curve) and recall_at_p1 (largest recall at 100 %
    precision; 0 when the first claim is already wrong)."""
    top1_idx, top1_dist = np.asarray(top1_idx), np.asarray(top1_dist, dtype=np.float64)
    correct = np.array([len(m) > 0 and int(i) in set(np.asarray(m).tolist())
                        for i, m in zip(top1_idx, matches)])
    n_pos = sum(len(m) > 0 for m in matches)
    order = np.argsort(top1_dist, kind="stable")
    d, ok = top1_dist[order], correct[order]
    tp, fp = np.cumsum(ok), np.cumsum(~ok)
    last = np.r_[d[1:] != d[:-1], True]  # one point per distinct threshold
    tp, fp, thr = tp[last], fp[last], d[last]
    precision = tp / np.maximum(tp + fp, 1)
    recall = tp / max(n_pos, 1)
    f1 = np.where(precision + recall > 0, 2 * precision * recall / np.maximum(precision + recall, 1e-12), 0)
    ap = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    perfect = recall[precision >= 1.0]
    return dict(thresholds=thr, precision=precision, recall=recall, f1_max=float(f1.max(initial=0)),
                ap=ap, recall_at_p1=float(perfect.max(initial=0.0)))


def evaluate(scans: list[np.ndarray], meta: list[dict], radius_m: float = 5.0, candidates: int = 25,
             ring_key_kind: str = "mean", db_robots=("A",)) -> dict:
    """Descriptors, search and figures for one dataset: database = ``db_robots``, queries
    = the rest. Returns a dict of figures, timings and the raw search results."""
    terrain = _terrain()
    t = time.perf_counter()
    descs = np.stack([descriptor(p) for p in scans])
    t_desc = (time.perf_counter() - t) / len(scans)
    is_db = np.array([m["robot"] in db_robots for m in meta])
    meta_db = [m for m, b in zip(meta, is_db) if b]
    meta_q = [m for m, b in zip(meta, is_db) if not b]
    t = time.perf_counter()
    idx, dist, shift = search(descs[is_db], descs[~is_db], candidates, 5, ring_key_kind)
    t_query = (time.perf_counter() - t) / max(len(meta_q), 1)
    out = dict(n_db=len(meta_db), n_q=len(meta_q), desc_s=t_desc, query_s=t_query,
               idx=idx, dist=dist, shift=shift)
    for r in (radius_m, 2 * radius_m):
        m = terrain.truth(meta_db, meta_q, r)
        out[f"positives@{r:g}m"] = sum(len(x) > 0 for x in m)
        out[f"R@1@{r:g}m"] = recall_at_k(idx, m, 1)
        out[f"R@5@{r:g}m"] = recall_at_k(idx, m, 5)
        out[f"pr@{r:g}m"] = pr_curve(idx[:, 0], dist[:, 0], m)
    # The yaw that the shift gives, against the truth, where the top-1 is correct.
    m = terrain.truth(meta_db, meta_q, radius_m)
    errs = []
    for qi, (mq, row) in enumerate(zip(meta_q, m)):
        if len(row) and idx[qi, 0] in row:
            true_yaw = mq["yaw"] - meta_db[idx[qi, 0]]["yaw"]  # query -> database rotation
            e = -yaw_of_shift(shift[qi, 0]) - true_yaw
            errs.append(abs(np.degrees(np.arctan2(np.sin(e), np.cos(e)))))
    out["yaw_err_deg"] = np.array(errs)
    return out


def _terrain():
    """terrain.py from this folder, whether this file runs as a script or is imported."""
    import sys
    from pathlib import Path

    here = str(Path(__file__).resolve().parent)
    if here not in sys.path:
        sys.path.insert(0, here)
    import terrain
    return terrain


def main() -> None:
    from pathlib import Path

    terrain = _terrain()
    ap = argparse.ArgumentParser(description="Reference Scan Context on a terrain.py dataset")
    ap.add_argument("--data", required=True)
    ap.add_argument("--radius", type=float, default=5.0)
    ap.add_argument("--candidates", type=int, default=25)
    args = ap.parse_args()
    scans, meta = terrain.load(args.data)
    for kind in ("mean", "occupancy"):
        e = evaluate(scans, meta, args.radius, args.candidates, kind)
        print(f"ring key = {kind}: database {e['n_db']} scans (A), queries {e['n_q']} (B, C)")
        print(f"  descriptor {e['desc_s'] * 1e3:.1f} ms/scan, search {e['query_s'] * 1e3:.2f} ms/query")
        for r in (args.radius, 2 * args.radius):
            pr = e[f"pr@{r:g}m"]
            print(f"  within {r:g} m: {e[f'positives@{r:g}m']} positive queries; "
                  f"Recall@1 {e[f'R@1@{r:g}m']:.3f}  Recall@5 {e[f'R@5@{r:g}m']:.3f}  "
                  f"max F1 {pr['f1_max']:.3f}  AP {pr['ap']:.3f}  R@P=1 {pr['recall_at_p1']:.3f}")
        y = e["yaw_err_deg"]
        if len(y):
            print(f"  yaw from the shift (correct top-1, n={len(y)}): median error {np.median(y):.1f} deg, "
                  f"95th {np.percentile(y, 95):.1f} deg")
        if kind == "mean":
            _plot_pr(Path(args.data) / "pr_scancontext_ref.png", e, args.radius)


def _plot_pr(path, e: dict, radius: float) -> None:
    """A PR curve PNG next to the data, when matplotlib is there."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(5, 4))
    for r in (radius, 2 * radius):
        pr = e[f"pr@{r:g}m"]
        ax.plot(pr["recall"], pr["precision"], label=f"{r:g} m (AP {pr['ap']:.2f})")
    ax.set(xlabel="recall", ylabel="precision", xlim=(0, 1), ylim=(0, 1.02),
           title="reference Scan Context, top-1 threshold sweep")
    ax.legend()
    fig.savefig(path, dpi=90, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
