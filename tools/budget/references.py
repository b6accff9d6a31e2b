"""Reference selections of candidate pairs under a verification budget, in pure
Python over one candidate list, replayed period by period as the server's pool would be.

A candidate is (send time, keyframe row, place row, cosine distance); the outcome of
verifying it is the world's truth (keyframes.Keyframes.is_true: shared landmarks), which
the no-budget server run checks against its RANSAC (bench.py reports the agreement).

Each period: the candidates of the keyframes sent in it join the pool (newest 20 000
kept); ``vpp`` × (robots with a keyframe in the pool) pairs are chosen, verified and
leave it. Methods:
- ``random``: uniform.
- ``greedy``: Swarm-SLAM's connection-biased greedy. Robots are joined once a verified
  closure links them; pairs between robots not yet joined come first, by similarity
  (1 − d), then the rest by similarity.
- ``mac``: Swarm-SLAM's MAC (Doherty et al., "Spectral measurement sparsification for
  pose-graph SLAM", 2022): maximise λ₂ of the weighted Laplacian of the pose graph
  (every stored keyframe; odometry chains and verified closures fixed at weight 1;
  candidates weighted by similarity) over the relaxation 0 ≤ x ≤ 1, Σx = B by
  Frank–Wolfe (20 iterations, step 2/(k+2), started from the top-B by weight), then
  rounded to the top B of x (ties by weight).
- ``mac_cal``: MAC with weights = calibrated P(success | d), the isotonic model below
  fitted to its own verified history.
- ``budget_rs``: server/src/engine/budget.rs + verify/src/budget.rs in Python (gain
  p × (1 + 4 × unjoined), diminishing per component pair; p from the isotonic model with
  the prior 1 − d / (2 × the pool's median d), or, next to a verified pair of the same
  robots (stamps within 5 s at both ends), the rate such pairs verified at; pairs under
  p 0.05 skipped): what the server should do, without the server. Robots count as
  joined after 3 verified closures (min_group's proxy).
- ``oracle``: true pairs first (by similarity): the most any selection can find.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

POOL_MAX = 20_000
WEIGHT = 4.0  # budget.rs: the bonus for joining two unjoined robot components
PRIOR_WEIGHT = 2.0
MIN_P = 0.05  # engine/budget.rs: pairs less likely than this are not chosen
NEAR_NS = 5_000_000_000  # engine/budget.rs: "next to a verified pair" in stamps
METHODS = ("random", "greedy", "mac", "mac_cal", "budget_rs", "oracle")


class SuccessModel:
    """verify/src/budget.rs's SuccessModel: pool-adjacent-violators on (d, ok), each
    block shrunk towards the prior 1 − d/2 by two pseudo-outcomes."""

    def __init__(self, history=(), scale: float = 2.0):
        self.scale = scale if scale > 0 and np.isfinite(scale) else 2.0
        self.blocks = []  # (largest d, successes, outcomes)
        for d, ok in sorted(history):
            self.blocks.append([d, float(ok), 1.0])
            while len(self.blocks) > 1:
                d1, s1, n1 = self.blocks[-1]
                _, s0, n0 = self.blocks[-2]
                if s1 / n1 <= s0 / n0:
                    break
                self.blocks.pop()
                self.blocks[-1] = [d1, s0 + s1, n0 + n1]

    def prior(self, d):
        return np.clip(1.0 - np.asarray(d) / self.scale, 0.01, 0.99)

    def p(self, d: np.ndarray) -> np.ndarray:
        d = np.asarray(d, dtype=float)
        if not self.blocks:
            return self.prior(d)
        ends = np.array([b[0] for b in self.blocks])
        i = np.minimum(np.searchsorted(ends, d, side="left"), len(ends) - 1)
        s = np.array([b[1] for b in self.blocks])[i]
        n = np.array([b[2] for b in self.blocks])[i]
        return (s + PRIOR_WEIGHT * self.prior(d)) / (n + PRIOR_WEIGHT)


class Components:
    """Robots joined by verified closures: union-find over robot pairs with >= need."""

    def __init__(self, n: int, need: int = 1):
        self.n, self.need, self.count = n, need, {}
        self.parent = list(range(n))

    def find(self, r: int) -> int:
        while self.parent[r] != r:
            self.parent[r] = self.parent[self.parent[r]]
            r = self.parent[r]
        return r

    def add(self, ra: int, rb: int) -> None:
        if ra == rb:
            return
        k = (min(ra, rb), max(ra, rb))
        self.count[k] = self.count.get(k, 0) + 1
        if self.count[k] >= self.need:
            self.parent[self.find(ra)] = self.find(rb)

    def comp(self, robots: np.ndarray) -> np.ndarray:
        return np.array([self.find(int(r)) for r in robots])

    def all_joined(self) -> bool:
        return len({self.find(r) for r in range(self.n)}) == 1


@dataclass
class Pool:
    """The unverified candidates, as arrays (rows into the candidate list)."""
    idx: np.ndarray
    a: np.ndarray
    b: np.ndarray
    d: np.ndarray
    ra: np.ndarray
    rb: np.ndarray
    truth: np.ndarray
    comp_a: np.ndarray = field(default=None)
    comp_b: np.ndarray = field(default=None)


def select_random(pool: Pool, B: int, st) -> np.ndarray:
    return st["rng"].choice(len(pool.idx), min(B, len(pool.idx)), replace=False)


def select_greedy(pool: Pool, B: int, st) -> np.ndarray:
    joining = pool.comp_a != pool.comp_b
    return np.lexsort((pool.d, ~joining))[:B]  # joining first, then by similarity


def select_oracle(pool: Pool, B: int, st) -> np.ndarray:
    return np.lexsort((pool.d, ~pool.truth))[:B]


def _near(st, pool: Pool) -> np.ndarray:
    kf, wins = st["kf"], st["wins"]
    out = np.zeros(len(pool.a), dtype=bool)
    for q, (a, b) in enumerate(zip(pool.a, pool.b)):
        (ra, sa), (rb, sb) = sorted([(kf.robot[a], kf.stamp_ns[a]), (kf.robot[b], kf.stamp_ns[b])], key=lambda x: x[0])
        w = wins.get((ra, rb))
        out[q] = w is not None and bool(np.any((np.abs(w[:, 0] - sa) <= NEAR_NS) & (np.abs(w[:, 1] - sb) <= NEAR_NS)))
    return out


def select_budget_rs(pool: Pool, B: int, st) -> np.ndarray:
    st["model"] = SuccessModel(st["cold"], 2.0 * float(np.median(pool.d)))
    near = _near(st, pool)
    s_, n_ = st["rate"]
    p = np.where(near, (s_ + PRIOR_WEIGHT * st["model"].p(pool.d)) / (n_ + PRIOR_WEIGHT), st["model"].p(pool.d))
    keep = p >= MIN_P
    if not keep.any():
        return np.array([], dtype=int)
    sub = np.flatnonzero(keep)
    B = min(B, st["vpp"] * len(np.unique(pool.ra[sub])))  # only robots with a pair left count
    st["near_of"] = {int(pool.idx[q]): bool(near[q]) for q in sub}
    chosen = _budget_greedy(p[sub], pool.comp_a[sub], pool.comp_b[sub], B)
    return sub[chosen]


def _budget_greedy(p: np.ndarray, comp_a: np.ndarray, comp_b: np.ndarray, B: int) -> np.ndarray:
    """verify/src/budget.rs's greedy by marginal gain (no byte limits)."""
    key = np.where(comp_a != comp_b, np.minimum(comp_a, comp_b) * 10_000 + np.maximum(comp_a, comp_b), -1)
    miss: dict = {}
    taken = np.zeros(len(p), dtype=bool)
    chosen = []
    for _ in range(min(B, len(p))):
        m = np.array([miss.get(k, 1.0) for k in key]) if miss else np.ones(len(p))
        g = p + WEIGHT * np.where(key >= 0, m * p, 0.0)
        g[taken] = -1.0
        i = int(np.argmax(g))  # ties: the lower index, as budget.rs
        if g[i] <= 0:
            break
        taken[i] = True
        chosen.append(i)
        if key[i] >= 0:
            miss[key[i]] = miss.get(key[i], 1.0) * (1.0 - p[i])
    return np.array(chosen, dtype=int)


def _laplacian(n: int, i: np.ndarray, j: np.ndarray, w: np.ndarray) -> np.ndarray:
    L = np.zeros((n, n))
    np.add.at(L, (i, j), -w)
    np.add.at(L, (j, i), -w)
    np.add.at(L, (i, i), w)
    np.add.at(L, (j, j), w)
    return L


def mac_select(n: int, fixed: tuple, cand_i: np.ndarray, cand_j: np.ndarray, weight: np.ndarray, B: int,
               iters: int = 20) -> np.ndarray:
    """MAC: Frank–Wolfe on λ₂(L_fixed + Σ x_e w_e L_e), |x| = B, then rounding."""
    m = len(weight)
    if B >= m:
        return np.arange(m)
    L0 = _laplacian(n, *fixed)
    x = np.zeros(m)
    x[np.argsort(-weight, kind="stable")[:B]] = 1.0
    for it in range(iters):
        L = L0 + _laplacian(n, cand_i, cand_j, x * weight)
        _, vec = scipy.linalg.eigh(L, subset_by_index=[0, 1])
        f = vec[:, 1]
        grad = weight * (f[cand_i] - f[cand_j]) ** 2
        s = np.zeros(m)
        s[np.argsort(-grad, kind="stable")[:B]] = 1.0
        x += 2.0 / (it + 2.0) * (s - x)
    return np.lexsort((-weight, -np.round(x, 10)))[:B]


def select_mac(pool: Pool, B: int, st, calibrated: bool = False) -> np.ndarray:
    nodes = st["stored"]  # keyframe rows stored so far, in a fixed order
    pos = st["node_pos"]
    w = st["model"].p(pool.d) if calibrated else np.clip(1.0 - pool.d, 0.01, 1.0)
    if not st["every_robot_linked"]:
        return np.argsort(-w, kind="stable")[:B]
    return mac_select(len(nodes), st["fixed"](), pos[pool.a], pos[pool.b], w, B)


SELECT = {"random": select_random, "greedy": select_greedy, "oracle": select_oracle,
          "budget_rs": select_budget_rs, "mac": select_mac,
          "mac_cal": lambda p, B, st: select_mac(p, B, st, calibrated=True)}


def run(method: str, kf, cands: list, send_t: np.ndarray, periods: int, vpp: int = 5, period_s: float = 1.0,
        seed: int = 0) -> dict:
    """One method over the candidate list; per-period verified pairs and outcomes."""
    c_t = np.array([c[0] for c in cands])
    c_a = np.array([c[1] for c in cands], dtype=int)
    c_b = np.array([c[2] for c in cands], dtype=int)
    c_d = np.array([c[3] for c in cands])
    truth = np.array([kf.is_true(a, b) for a, b in zip(c_a, c_b)])
    per = np.floor(c_t / period_s).astype(int)
    R = len(kf.robots)
    joined1 = Components(R, 1)  # verified closures joining robots (greedy's notion; reported)
    joined3 = Components(R, 3)  # budget.rs's proxy for accepted
    history, closures = [], []
    st = {"rng": np.random.default_rng([seed, 11]), "model": SuccessModel(), "kf": kf, "vpp": vpp,
          "wins": {}, "rate": (0.0, 0.0), "cold": [], "near_of": {}}
    in_pool = np.zeros(len(cands), dtype=bool)
    verified, per_ms, connected1, connected3 = [], [], None, None
    send_order = np.argsort(send_t, kind="stable")
    for p in range(periods):
        in_pool |= per == p
        live = np.flatnonzero(in_pool)[-POOL_MAX:]
        in_pool[:] = False
        in_pool[live] = True
        stored = send_order[send_t[send_order] < (p + 1) * period_s]
        if not len(live):
            continue
        B = vpp * len(np.unique(kf.robot[c_a[live]]))
        ra, rb = kf.robot[c_a[live]], kf.robot[c_b[live]]
        comps = joined3 if method == "budget_rs" else joined1
        pool = Pool(live, c_a[live], c_b[live], c_d[live], ra, rb, truth[live], comps.comp(ra), comps.comp(rb))
        if method.startswith("mac"):
            st["stored"] = stored
            node_pos = np.full(kf.n, -1)
            node_pos[stored] = np.arange(len(stored))
            st["node_pos"] = node_pos

            def fixed(stored=stored, node_pos=node_pos):
                i, j = [], []
                for r in range(R):
                    rows = stored[kf.robot[stored] == r]
                    rows = rows[np.argsort(kf.index[rows])]
                    i += list(node_pos[rows[:-1]])
                    j += list(node_pos[rows[1:]])
                for a, b in closures:
                    i.append(node_pos[a])
                    j.append(node_pos[b])
                return np.array(i, dtype=int), np.array(j, dtype=int), np.ones(len(i))
            st["fixed"] = fixed
            linked = {int(kf.robot[x]) for a, b in closures if kf.robot[a] != kf.robot[b] for x in (a, b)}
            st["every_robot_linked"] = len(linked) == R
        t0 = time.perf_counter()
        pick = np.asarray(SELECT[method](pool, B, st), dtype=int)
        per_ms.append(1e3 * (time.perf_counter() - t0))
        for q in pick:
            k = live[q]
            ok = bool(truth[k])
            verified.append((p, int(k), ok))
            history.append((c_d[k], ok))
            if method == "budget_rs":  # near pairs feed the run rate, the rest the distance model
                if st["near_of"].get(int(k)):
                    st["rate"] = (st["rate"][0] + ok, st["rate"][1] + 1)
                else:
                    st["cold"].append((c_d[k], ok))
                if ok:
                    (ra_, sa), (rb_, sb) = sorted([(kf.robot[c_a[k]], kf.stamp_ns[c_a[k]]),
                                                   (kf.robot[c_b[k]], kf.stamp_ns[c_b[k]])], key=lambda x: x[0])
                    w = st["wins"].get((ra_, rb_), np.zeros((0, 2), dtype=np.int64))
                    st["wins"][(ra_, rb_)] = np.vstack([w, [[sa, sb]]])[-256:]
            if ok:
                closures.append((c_a[k], c_b[k]))
                joined1.add(int(kf.robot[c_a[k]]), int(kf.robot[c_b[k]]))
                joined3.add(int(kf.robot[c_a[k]]), int(kf.robot[c_b[k]]))
        in_pool[live[pick]] = False
        if method != "budget_rs":
            st["model"] = SuccessModel(history)
        if connected1 is None and joined1.all_joined():
            connected1 = p + 1
        if connected3 is None and joined3.all_joined():
            connected3 = p + 1
    n_ok = sum(v[2] for v in verified)
    per = [(p, sum(1 for v in verified if v[0] == p), sum(v[2] for v in verified if v[0] == p),
            float(np.median([c_d[v[1]] for v in verified if v[0] == p]))) for p in sorted({v[0] for v in verified})]
    return dict(per_period=per,method=method, verified=len(verified), true=int(n_ok),
                per100=100.0 * n_ok / max(1, len(verified)), connected1=connected1, connected3=connected3,
                select_ms_max=max(per_ms) if per_ms else 0.0, select_ms_mean=float(np.mean(per_ms)) if per_ms else 0.0,
                pairs=[(int(c_a[k]), int(c_b[k]), ok) for _, k, ok in verified], pool_true=float(truth.mean()))


def first_possible(kf, cands: list, period_s: float = 1.0) -> int | None:
    """The first period after which the candidates so far could join every robot (true
    candidates only): where any method's count of periods to connect starts."""
    comps = Components(len(kf.robots), 1)
    for t, a, b, _ in sorted(cands):
        if kf.is_true(a, b):
            comps.add(int(kf.robot[a]), int(kf.robot[b]))
            if comps.all_joined():
                return int(np.floor(t / period_s)) + 1
    return None


def timing_5000(seed: int = 0, robots: int = 3, vpp: int = 5) -> dict:
    """Selection time of each pool-only method on a random pool of 5000 candidates."""
    rng = np.random.default_rng(seed)
    n = 5000
    ra, rb = rng.integers(robots, size=n), rng.integers(robots, size=n)
    pool = Pool(np.arange(n), rng.integers(600, size=n), rng.integers(600, size=n), rng.uniform(0, 1, n), ra, rb,
                rng.uniform(size=n) < 0.5, ra, rb)
    st = {"rng": rng, "model": SuccessModel([(float(d), bool(d < 0.5)) for d in rng.uniform(0, 1, 300)])}
    out = {}
    for m in ("random", "greedy"):
        t0 = time.perf_counter()
        SELECT[m](pool, vpp * robots, st)
        out[m] = 1e3 * (time.perf_counter() - t0)
    t0 = time.perf_counter()
    _budget_greedy(st["model"].p(pool.d), pool.comp_a, pool.comp_b, vpp * robots)
    out["budget_rs (greedy only)"] = 1e3 * (time.perf_counter() - t0)
    return out
