"""Reference closure checkers run on the same cases as placedb.

- ``pcm``: Pairwise Consistent Measurement set maximisation (Mangelson et al. 2018) with an
  EXACT maximum clique per trajectory pair (a 0-1 programme solved to optimality by HiGHS;
  networkx ``max_weight_clique`` and igraph ``largest_cliques`` give the same sizes, much
  slower: see ``max_clique``). Two closures z1: a_i -> b_j and z2: a_k -> b_l are consistent when the
  cycle E = inv(Pa_i) Pa_k . inv(z2) . inv(Pb_l) Pb_j . z1 (odometry poses P) has
  d^2 = Log(E)^T S_E^-1 Log(E) < chi2_6(confidence); S_E is the first-order covariance from
  both closures' covariances and both odometry segments. A segment's covariance is the
  random walk of its steps: sum over steps m of Ad(T_m) Q_m Ad(T_m)^T (T_m the step's pose
  in the segment's start frame, Q_m = diag(sr^2 d_m I3, st^2 d_m I3) for a d_m metre step),
  so heading drift grows the position error with the lever arm. A closure within one
  robot must also agree with that robot's odometry on its own. The accepted set is the
  union of the pairs' cliques; the same test per pair is what lets a consistent aliasing
  group outvote a smaller true set.
- ``gnc``: gtsam's GncLMOptimizer (TLS, inlier threshold chi2_6(confidence)) on the pose
  graph: odometry between consecutive keyframes and the priors as known inliers, each
  closure a BetweenFactorPose3 candidate; a closure is kept when its weight > 0.5. Every
  robot starts at its own odometry with the identity as its offset (no prior alignment).
- ``solve_alignments``: plain LM on odometry + a set of closures (for PCM's alignment),
  with gtsam Marginals for the covariance of each robot's frame.
"""

from __future__ import annotations

import time

import numpy as np

import lie

try:
    import gtsam
except ImportError:  # pragma: no cover - PCM alone still works
    gtsam = None


# ---------------------------------------------------------------- odometry drift model

def drift_prefix(odo: np.ndarray, rot_sigma: float, trans_sigma: float) -> np.ndarray:
    """C[k] = sum_{m<=k} Ad(P_m) Q_m Ad(P_m)^T for one robot's odometry poses (in order); a
    segment i..k has covariance Ad(P_i^-1) (C[k] - C[i]) Ad(P_i^-1)^T in keyframe i's frame."""
    d = np.r_[0.0, np.linalg.norm(np.diff(odo[:, :3, 3], axis=0), axis=1)]
    d = np.maximum(d, 1e-6)
    Q = np.zeros((len(odo), 6, 6))
    Q[:, [0, 1, 2], [0, 1, 2]] = (rot_sigma**2 * d)[:, None]
    Q[:, [3, 4, 5], [3, 4, 5]] = (trans_sigma**2 * d)[:, None]
    Q[0] = 0
    return np.cumsum(lie.transport(odo, Q), axis=0)


def segment_cov(P: np.ndarray, C: np.ndarray, i: np.ndarray, k: np.ndarray) -> np.ndarray:
    """Covariance of inv(P_i) P_k in keyframe i's frame (arrays of indices)."""
    sgn = np.sign(k - i)[:, None, None]
    return lie.transport(lie.inv(P[i]), sgn * (C[k] - C[i]))


class Trajectories:
    """Per-robot odometry (in keyframe order) and drift prefixes for a case."""

    def __init__(self, case, drift):
        self.case = case
        self.P, self.C, self.pos = {}, {}, np.zeros(case.n_places, dtype=int)
        for r in range(len(case.robots)):
            rows = case.rows_of(r)
            self.pos[rows] = np.arange(len(rows))
            self.P[r] = case.odo[rows]
            self.C[r] = drift_prefix(self.P[r], *drift)


# ---------------------------------------------------------------- PCM

def pair_d2(tr: Trajectories, a: int, b: int, ia, jb, Z, S, chunk: int = 200_000) -> np.ndarray:
    """n x n squared Mahalanobis distances of the pairwise cycles of closures Z: a_ia -> b_jb
    (S their covariances in b's frame)."""
    n = len(Z)
    D = np.zeros((n, n))
    if n < 2:
        return D
    Pa, Ca, Pb, Cb = tr.P[a], tr.C[a], tr.P[b], tr.C[b]
    iu, ju = np.triu_indices(n, 1)
    Zinv = lie.inv(Z)
    for s in range(0, len(iu), chunk):
        p, q = iu[s:s + chunk], ju[s:s + chunk]
        A = lie.inv(Pa[ia[p]]) @ Pa[ia[q]]
        B = lie.inv(Pb[jb[q]]) @ Pb[jb[p]]
        M1 = A @ Zinv[q]
        M2 = M1 @ B
        E = M2 @ Z[p]
        SA = segment_cov(Pa, Ca, ia[p], ia[q])
        SB = segment_cov(Pb, Cb, jb[q], jb[p])
        SE = SA + lie.transport(M1, S[q] + SB) + lie.transport(M2, S[p])
        xi = lie.se3_log(E)
        d2 = np.einsum("ni,ni->n", xi, np.linalg.solve(SE, xi[..., None])[..., 0])
        D[p, q] = D[q, p] = d2
    return D


def odometry_d2(tr: Trajectories, r: int, i, j, Z, S) -> np.ndarray:
    """A closure within robot r, Z: r_i -> r_j, against r's own odometry inv(P_j) P_i."""
    P, C = tr.P[r], tr.C[r]
    O = lie.inv(P[j]) @ P[i]
    E = Z @ lie.inv(O)
    SE = S + lie.transport(E, segment_cov(P, C, j, i))
    xi = lie.se3_log(E)
    return np.einsum("ni,ni->n", xi, np.linalg.solve(SE, xi[..., None])[..., 0])


def max_clique(adj: np.ndarray, solver: str = "milp", time_limit: float = 600.0) -> tuple:
    """One maximum clique of the graph ``adj`` (n x n bool) and whether it is proven maximum.

    "milp": the 0-1 programme max sum x s.t. x_i + x_j <= 1 for every non-adjacent pair,
    solved to optimality by HiGHS (scipy.optimize.milp); "networkx": ``max_weight_clique``
    (pure Python branch and bound, ~400 s on city10000's pairs); "igraph": ``largest_cliques``
    (enumerates EVERY maximum clique: it explodes when a few true-true edges are missing,
    >5 min on sphere2500's 381-closure pair where the MILP takes 0.03 s)."""
    n = len(adj)
    if n == 0:
        return [], True
    if solver == "milp":
        from scipy import sparse
        from scipy.optimize import Bounds, LinearConstraint, milp
        adj = adj | np.eye(n, dtype=bool)
        best = greedy_clique(adj)
        keep = kcore(adj, len(best) - 1)  # only these can be in a clique larger than best
        if len(keep) <= len(best):
            return sorted(best), True
        sub = adj[np.ix_(keep, keep)]
        iu, ju = np.nonzero(np.triu(~sub, 1))
        if not len(iu):
            return keep.tolist(), True
        m = len(iu)
        A = sparse.csr_matrix((np.ones(2 * m), (np.r_[np.arange(m), np.arange(m)], np.r_[iu, ju])),
                              shape=(m, len(keep)))
        r = milp(-np.ones(len(keep)), constraints=[LinearConstraint(A, -np.inf, 1)],
                 integrality=np.ones(len(keep)), bounds=Bounds(0, 1), options=dict(time_limit=time_limit))
        got = keep[r.x > 0.5].tolist() if r.x is not None else []
        return (sorted(got) if len(got) >= len(best) else sorted(best)), r.status == 0
    iu, ju = np.nonzero(np.triu(adj, 1))
    if solver == "igraph":
        import igraph
        g = igraph.Graph(n=n, edges=list(zip(iu.tolist(), ju.tolist())))
        cl = g.largest_cliques()
        return (sorted(cl[0]) if cl else []), True
    import networkx as nx
    g = nx.Graph()
    g.add_nodes_from(range(n))
    g.add_edges_from(zip(iu.tolist(), ju.tolist()))
    clique, _ = nx.max_weight_clique(g, weight=None)
    return sorted(clique), True


def greedy_clique(adj: np.ndarray, starts: int = 8) -> list:
    """A large clique (a lower bound): grown from each of the highest-degree nodes, adding
    the candidate with the most neighbours among the remaining candidates (adj has a true
    diagonal; the counts are updated by what each step removes)."""
    best = []
    for v in np.argsort(-adj.sum(1))[:starts]:
        clique, cand = [int(v)], np.flatnonzero(adj[v])
        cand = cand[cand != v]
        cnt = adj[np.ix_(cand, cand)].sum(1)
        while len(cand):
            k = int(np.argmax(cnt))
            u = cand[k]
            clique.append(int(u))
            stay = adj[u, cand]
            stay[k] = False
            gone = cand[~stay]
            cand, cnt = cand[stay], cnt[stay] - adj[np.ix_(cand[stay], gone)].sum(1)
        if len(clique) > len(best):
            best = clique
    return best


def kcore(adj: np.ndarray, k: int) -> np.ndarray:
    """Nodes of the k-core (every node keeps >= k neighbours; adj has a true diagonal)."""
    alive = np.ones(len(adj), dtype=bool)
    while True:
        deg = adj[:, alive][alive].sum(1) - 1
        drop = deg < k
        if not drop.any():
            return np.flatnonzero(alive)
        alive[np.flatnonzero(alive)[drop]] = False


def oriented(case, tr: Trajectories, rows: np.ndarray, a: int):
    """Closures in rows as a_i -> b_j (a the lower robot; within a robot, from the later
    keyframe to the earlier), with their covariances as left perturbations (in b's frame)."""
    Z = case.cl_T[rows].copy()
    S = lie.transport(Z, case.cl_cov[rows])  # right -> left
    f, t = case.cl_from[rows], case.cl_to[rows]
    rf, rt = case.place_robot[f], case.place_robot[t]
    flip = (rf != a) | ((rt == rf) & (tr.pos[f] < tr.pos[t]))
    if flip.any():
        Z[flip], S[flip] = lie.invert_with_cov(Z[flip], S[flip])
    src, dst = np.where(flip, t, f), np.where(flip, f, t)
    return tr.pos[src], tr.pos[dst], Z, S


def pcm(case, drift, confidence: float = 0.99, solver: str = "milp") -> dict:
    thr = lie.CHI2_6[confidence]
    t0 = time.perf_counter()
    tr = Trajectories(case, drift)
    rf, rt = case.place_robot[case.cl_from], case.place_robot[case.cl_to]
    lo, hi = np.minimum(rf, rt), np.maximum(rf, rt)
    accepted = np.zeros(len(rf), dtype=bool)
    pairs = {}
    clique_s = 0.0
    for a in range(len(case.robots)):
        for b in range(a, len(case.robots)):
            rows = np.flatnonzero((lo == a) & (hi == b))
            if not len(rows):
                continue
            ia, jb, Z, S = oriented(case, tr, rows, a)
            if a == b:
                ok = odometry_d2(tr, a, ia, jb, Z, S) < thr
                rows, ia, jb, Z, S = rows[ok], ia[ok], jb[ok], Z[ok], S[ok]
            D = pair_d2(tr, a, b, ia, jb, Z, S)
            tc = time.perf_counter()
            cl, exact = max_clique(D < thr, solver)
            clique_s += time.perf_counter() - tc
            accepted[rows[cl]] = True
            pairs[f"{case.robots[a]}-{case.robots[b]}"] = dict(candidates=len(rows), clique=len(cl), exact=exact)
    return dict(accepted=accepted, seconds=time.perf_counter() - t0, clique_seconds=clique_s, pairs=pairs)


# ---------------------------------------------------------------- gtsam pose graph

def _gauss(S: np.ndarray):
    return gtsam.noiseModel.Gaussian.Covariance(np.asarray(S, dtype=float))


def init_offsets(case, closures: np.ndarray) -> np.ndarray:
    """Each robot's frame in robot 0's frame from one closure of a maximum spanning tree of
    the robots (weighted by how many of ``closures`` link each pair); identity if unlinked."""
    R = len(case.robots)
    off = np.tile(np.eye(4), (R, 1, 1))
    rf, rt = case.place_robot[case.cl_from[closures]], case.place_robot[case.cl_to[closures]]
    done = {0}
    while True:
        best = None
        for a in done:
            for b in set(range(R)) - done:
                link = closures[((rf == a) & (rt == b)) | ((rf == b) & (rt == a))]
                if len(link) and (best is None or len(link) > len(best[2])):
                    best = (a, b, link)
        if best is None:
            return off
        a, b, link = best
        c = link[0]
        f, t = case.cl_from[c], case.cl_to[c]
        if case.place_robot[f] == b:  # W_f = W_t @ T
            off[b] = off[a] @ case.odo[t] @ case.cl_T[c] @ lie.inv(case.odo[f])
        else:  # W_t = W_f @ inv(T)
            off[b] = off[a] @ case.odo[f] @ lie.inv(case.cl_T[c]) @ lie.inv(case.odo[t])
        done.add(b)


def build_graph(case, drift, closures: np.ndarray, offsets=None):
    """Priors + odometry (known inliers, listed first) and then one BetweenFactorPose3 per
    closure row in ``closures``; initial values are the odometry moved by ``offsets`` (per
    robot; None: the identity). Returns graph, initial values, the number of inlier factors."""
    g = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    off = np.tile(np.eye(4), (len(case.robots), 1, 1)) if offsets is None else offsets
    for r in range(len(case.robots)):
        rows = case.rows_of(r)
        sig = np.array([1e-6] * 6) if r == 0 else np.array([1e2] * 6)  # r0 anchors; others free
        g.add(gtsam.PriorFactorPose3(int(rows[0]), gtsam.Pose3(off[r] @ case.odo[rows[0]]),
                                     gtsam.noiseModel.Diagonal.Sigmas(sig)))
        for k, row in enumerate(rows):
            init.insert(int(row), gtsam.Pose3(off[r] @ case.odo[row]))
            if k:
                step = lie.inv(case.odo[rows[k - 1]]) @ case.odo[row]
                d = max(np.linalg.norm(step[:3, 3]), 1e-6)
                sig = np.sqrt(d) * np.array([drift[0]] * 3 + [drift[1]] * 3)
                g.add(gtsam.BetweenFactorPose3(int(rows[k - 1]), int(row), gtsam.Pose3(step),
                                               gtsam.noiseModel.Diagonal.Sigmas(sig)))
    n_fixed = g.size()
    for c in closures:
        # Ours: T maps from-frame -> to-frame = inv(X_to) X_from, gtsam's BetweenFactor(i, j, z)
        # measures inv(X_i) X_j: so (to, from, T). Its error Log(z^-1 inv(X_i) X_j) is a right
        # perturbation of z, as our covariance is.
        g.add(gtsam.BetweenFactorPose3(int(case.cl_to[c]), int(case.cl_from[c]), gtsam.Pose3(case.cl_T[c]),
                                       _gauss(case.cl_cov[c])))
    return g, init, n_fixed


def poses_of(values, n: int) -> np.ndarray:
    return np.array([values.atPose3(k).matrix() for k in range(n)])


def connected_to_anchor(case, closures: np.ndarray) -> np.ndarray:
    """Per robot: does this set of closures link it (through any robots) to robot 0?"""
    R = len(case.robots)
    parent = list(range(R))

    def find(x):
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x
    for c in closures:
        parent[find(case.place_robot[case.cl_from[c]])] = find(case.place_robot[case.cl_to[c]])
    return np.array([find(r) == find(0) for r in range(R)])


def alignments(case, est: np.ndarray, linked: np.ndarray, marg=None) -> list:
    """Per robot (not the anchor): the estimated frame (its first keyframe's estimated pose in
    robot 0's frame) against the truth, with NEES (right, gtsam's tangent) when marginals are
    given."""
    out = []
    for r in range(1, len(case.robots)):
        row = case.rows_of(r)[0]
        T, G = est[row], case.align_true[r]
        a = dict(robot=case.robots[r], linked=bool(linked[r]), rot_deg=float(lie.rot_err_deg(T, G)),
                 trans_m=float(lie.trans_err(T, G)), transform=T.tolist())
        if marg is not None and linked[r]:
            S = marg.marginalCovariance(int(row))
            a["nees"] = lie.nees(T, G, S, "right")
            a["nees_ok"] = bool(a["nees"] < lie.CHI2_6[0.95])
        out.append(a)
    return out


def local_errors(case, est: np.ndarray, rows) -> dict:
    """Error of the estimated pose of each place row against the truth in robot 0's frame
    (what a local alignment near that place should reach)."""
    W0 = lie.inv(case.true[case.rows_of(0)[0]])
    return {int(p): dict(rot_deg=float(lie.rot_err_deg(est[p], W0 @ case.true[p])),
                         trans_m=float(lie.trans_err(est[p], W0 @ case.true[p]))) for p in rows}


def near_places(case) -> list:
    """The places bench.py asks local alignments for: the middle and the last keyframe of
    every robot but the anchor."""
    out = []
    for r in range(1, len(case.robots)):
        rows = case.rows_of(r)
        out += [int(rows[len(rows) // 2]), int(rows[-1])]
    return out


def gnc(case, drift, confidence: float = 0.99, loss: str = "TLS", marginals: bool = True,
        offsets=None) -> dict:
    """``offsets``: each robot's starting frame (None: the identity, i.e. nothing known;
    the case's true alignments give GNC's best case)."""
    closures = np.arange(len(case.cl_from))
    g, init, n_fixed = build_graph(case, drift, closures, offsets)
    t0 = time.perf_counter()
    lm = gtsam.LevenbergMarquardtParams()
    params = gtsam.GncLMParams(lm)
    params.setLossType(getattr(gtsam.GncLossType, loss))
    params.setKnownInliers(list(range(n_fixed)))
    opt = gtsam.GncLMOptimizer(g, init, params)
    opt.setInlierCostThresholdsAtProbability(confidence)
    res = opt.optimize()
    secs = time.perf_counter() - t0
    w = np.asarray(opt.getWeights())[n_fixed:]
    kept = w > 0.5
    est = poses_of(res, case.n_places)
    linked = connected_to_anchor(case, closures[kept])
    marg = None
    if marginals:
        gk, _, _ = build_graph(case, drift, closures[kept])
        try:
            marg = gtsam.Marginals(gk, res)
        except RuntimeError:
            marg = None
    return dict(accepted=kept, weights=w, seconds=secs, est=est,
                align=alignments(case, est, linked, marg), local=local_errors(case, est, near_places(case)))


def solve_alignments(case, drift, accepted: np.ndarray, marginals: bool = True) -> dict:
    """LM on odometry + the accepted closures: the alignment a checker's accepted set gives."""
    closures = np.flatnonzero(accepted)
    g, init, _ = build_graph(case, drift, closures, init_offsets(case, closures))
    res = gtsam.LevenbergMarquardtOptimizer(g, init, gtsam.LevenbergMarquardtParams()).optimize()
    est = poses_of(res, case.n_places)
    marg = gtsam.Marginals(g, res) if marginals else None
    return dict(est=est, align=alignments(case, est, connected_to_anchor(case, closures), marg),
                local=local_errors(case, est, near_places(case)))


def scores(case, accepted: np.ndarray) -> dict:
    tp = int(np.sum(accepted & case.cl_true))
    n_acc, n_true = int(accepted.sum()), int(case.cl_true.sum())
    by_kind = {str(k): int(np.sum(accepted & (case.cl_kind == k))) for k in np.unique(case.cl_kind)}
    return dict(precision=tp / n_acc if n_acc else float("nan"), recall=tp / n_true if n_true else float("nan"),
                accepted=n_acc, true_positives=tp, n_true=n_true, n_closures=len(accepted), accepted_by_kind=by_kind)


def run_all(case, drift, confidence: float = 0.99, skip_gnc: bool = False, solver: str = "milp",
            gnc_losses=("TLS",), gnc_oracle: bool = False) -> dict:
    """PCM (+ its LM alignment) and GNC on a case with drift model (rot, trans) per sqrt(m):
    "gnc" is TLS (gtsam's default loss), "gnc_gm" GM; with ``gnc_oracle`` also TLS started
    from the true alignments ("gnc_oracle")."""
    out = {}
    p = pcm(case, drift, confidence, solver)
    a = solve_alignments(case, drift, p["accepted"])
    out["pcm"] = dict(scores(case, p["accepted"]), seconds=p["seconds"], clique_seconds=p["clique_seconds"],
                      pairs=p["pairs"], align=a["align"], local=a["local"], accepted_mask=p["accepted"])
    runs = [] if skip_gnc else [("gnc" if loss == "TLS" else f"gnc_{loss.lower()}", loss, None) for loss in gnc_losses]
    if gnc_oracle and not skip_gnc:
        runs.append(("gnc_oracle", "TLS", case.align_true))
    for key, loss, offsets in runs:
        q = gnc(case, drift, confidence, loss, offsets=offsets)
        out[key] = dict(scores(case, q["accepted"]), seconds=q["seconds"], align=q["align"], local=q["local"],
                        accepted_mask=q["accepted"])
    return out
