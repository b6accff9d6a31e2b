#!/usr/bin/env python3
"""Exact global top-k: the placedb server(s) against FAISS IndexFlatIP, same vectors, one run.

Issue #13's yardstick: at 100k x 256-d, placedb's server p50 for an exact global query
should be <= 0.6 x FAISS IndexFlatIP on one thread, one query per call (like a robot).

For each data kind (clustered descriptors, and uniform random unit vectors for the old
figure), the same float32 L2-normalised vectors go into:
  * every server binary given with --bin (a COSINE channel, k = 25, global only, no
    filter), timed server-side (QueryResponse.timing.retrieve_ms / total_ms) and by the
    client (wall time of the gRPC call, request built beforehand);
  * FAISS IndexFlatIP with 1 and 2 OpenMP threads, nq = 1 per search call.
Each system is timed in its own block (nothing else of the benchmark runs meanwhile),
the blocks in rotating order for --rounds rounds, so slow drift of the machine hits
every system alike; p50/p99 pool the rounds. Before each block the script waits while
a compiler or another benchmark runs, and prints the load average and how much CPU other
processes used during the block.

Correctness: agreement = the fraction of each placedb answer's 25 ids that are in
FAISS's top-25 (1.0 up to exact ties); "misses" counts returned ids whose exact
(float64) score is below the true 25th score by more than 1e-5 (a real error, not a
tie); "max |d err|" is the largest difference between a returned global_distance and the
exact float64 1 - cos.

Run through scripts/bench-faiss, which makes the venv.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import signal
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Dict, List, Tuple

import numpy as np

import faiss  # noqa: E402  (after numpy, as FAISS expects)
from placedb import pb

from bench_common import ROOT, CpuWatch, Server, exact_topk, load_map, machine_notes, make_clustered, make_random, pct, wait_quiet

TIE_TOL = 1e-5


# -- timing ----------------------------------------------------------------------------


@dataclass
class Samples:
    wall_ms: List[float] = field(default_factory=list)
    retrieve_ms: List[float] = field(default_factory=list)
    total_ms: List[float] = field(default_factory=list)
    ids: Dict[int, List[int]] = field(default_factory=dict)  # query index -> ids (0-based)
    dists: Dict[int, List[float]] = field(default_factory=dict)
    plans: Dict[str, int] = field(default_factory=dict)
    others_cores: List[float] = field(default_factory=list)
    ours_cores: List[float] = field(default_factory=list)
    disturbed: int = 0  # blocks kept although other processes used the CPU
    block_p50: List[float] = field(default_factory=list)  # per round (server total_ms, or FAISS wall)


def query_requests(name: str, q: np.ndarray, k: int) -> List[pb.QueryRequest]:
    return [pb.QueryRequest(map=name, channel="g", k=k, global_descriptor=v.tolist()) for v in q]


def run_placedb_block(srv: Server, reqs, warm, s: Samples):
    stub = srv.client.stub
    for r in warm:
        stub.Query(r, timeout=120)
    for i, r in enumerate(reqs):
        t0 = time.perf_counter()
        resp = stub.Query(r, timeout=120)
        s.wall_ms.append((time.perf_counter() - t0) * 1e3)
        s.retrieve_ms.append(resp.timing.retrieve_ms)
        s.total_ms.append(resp.timing.total_ms)
        s.ids[i] = [h.place_id - 1 for h in resp.hits]
        s.dists[i] = [h.global_distance for h in resp.hits]
        s.plans[resp.plan] = s.plans.get(resp.plan, 0) + 1


def run_faiss_block(index, threads: int, q: np.ndarray, qwarm: np.ndarray, k: int, s: Samples):
    faiss.omp_set_num_threads(threads)
    for i in range(len(qwarm)):
        index.search(qwarm[i : i + 1], k)
    for i in range(len(q)):
        qi = q[i : i + 1]
        t0 = time.perf_counter()
        _, ids = index.search(qi, k)
        s.wall_ms.append((time.perf_counter() - t0) * 1e3)
        s.ids[i] = ids[0].tolist()


# -- one data kind ---------------------------------------------------------------------


def bench_kind(kind, x, q, qwarm, servers: List[Server], args, log) -> dict:
    n, dim = x.shape
    k = args.k
    name = f"{kind}-{n}"
    log(f"\n== {kind}: n={n} dim={dim} queries={len(q)} k={k}")
    truth_ids, s64 = exact_topk(x, q, k)
    top1 = s64[np.arange(len(q)), truth_ids[:, 0]]
    topk = s64[np.arange(len(q)), truth_ids[:, -1]]
    log(f"  structure: query's exact cos to its 1st neighbour p50 {np.median(top1):.3f}, "
        f"to its {k}th p50 {np.median(topk):.3f}; gap 25th-26th p50 "
        f"{np.median(topk - -np.partition(-s64, k, axis=1)[:, k]):.2e}")

    t0 = time.monotonic()
    for srv in servers:
        t1 = time.monotonic()
        load_map(srv, name, x, args.batch)
        log(f"  loaded {n} places into {srv.label} in {time.monotonic() - t1:.1f} s")
    index = faiss.IndexFlatIP(dim)
    index.add(x)
    log(f"  loading took {time.monotonic() - t0:.1f} s")

    reqs, warm = query_requests(name, q, k), query_requests(name, qwarm, k)
    systems = [(f"placedb[{s.label}]", s) for s in servers] + [("faiss flat 1 thread", 1), ("faiss flat 2 threads", 2)]
    samples = {lab: Samples() for lab, _ in systems}
    our_pids = [os.getpid()] + [s.proc.pid for s in servers]
    waited_total = 0.0
    for rnd in range(args.rounds):
        order = systems[rnd % len(systems):] + systems[: rnd % len(systems)]
        for lab, sys_ in order:
            for attempt in range(1, args.retries + 2):
                w, _ = wait_quiet(f"{kind} round {rnd + 1} {lab}", args.wait_max, our_pids, args.idle_cores, log=log)
                waited_total += w
                la = os.getloadavg()
                block = Samples()
                with CpuWatch(our_pids) as cw:
                    if isinstance(sys_, Server):
                        run_placedb_block(sys_, reqs, warm, block)
                    else:
                        run_faiss_block(index, sys_, q, qwarm, k, block)
                disturbed = cw.others_cores > args.disturbed_cores
                log(f"  round {rnd + 1} {lab:22s} load {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}  "
                    f"cpu ours {cw.ours_cores:.2f} others {cw.others_cores:.2f} cores  "
                    f"p50 {pct(block.total_ms or block.wall_ms, 50):.3f} ms"
                    + ("  DISTURBED" + (", retrying" if attempt <= args.retries else ", kept") if disturbed else ""))
                if not disturbed or attempt > args.retries:
                    break
            agg = samples[lab]
            agg.wall_ms += block.wall_ms
            agg.retrieve_ms += block.retrieve_ms
            agg.total_ms += block.total_ms
            agg.ids, agg.dists = block.ids, block.dists
            for p_, c_ in block.plans.items():
                agg.plans[p_] = agg.plans.get(p_, 0) + c_
            agg.others_cores.append(cw.others_cores)
            agg.ours_cores.append(cw.ours_cores)
            agg.disturbed += int(disturbed)
            agg.block_p50.append(pct(block.total_ms or block.wall_ms, 50))

    faiss_ids = samples["faiss flat 1 thread"].ids
    rows = []
    for lab, sys_ in systems:
        s = samples[lab]
        row = {
            "system": lab, "n": n, "dim": dim, "kind": kind, "queries": len(q), "rounds": args.rounds,
            "wall_p50": pct(s.wall_ms, 50), "wall_p99": pct(s.wall_ms, 99),
            "others_cores_max": max(s.others_cores), "ours_cores_mean": float(np.mean(s.ours_cores)),
            "disturbed_blocks": s.disturbed,
        }
        agree, misses, exact_agree, derr = [], 0, [], 0.0
        for i in range(len(q)):
            ids = s.ids[i]
            agree.append(len(set(ids) & set(faiss_ids[i])) / k)
            exact_agree.append(len(set(ids) & set(truth_ids[i].tolist())) / k)
            kth = s64[i, truth_ids[i, -1]]
            misses += int(sum(s64[i, j] < kth - TIE_TOL for j in ids)) + (k - len(ids))
            if i in s.dists:
                d = np.abs((1.0 - np.asarray(s.dists[i], dtype=np.float64)) - s64[i, ids])
                derr = max(derr, float(d.max()) if len(d) else 0.0)
        row.update(agree_faiss=float(np.mean(agree)), agree_exact=float(np.mean(exact_agree)), misses=misses)
        if isinstance(sys_, Server):
            row.update(
                total_p50=pct(s.total_ms, 50), total_p99=pct(s.total_ms, 99),
                retrieve_p50=pct(s.retrieve_ms, 50), retrieve_p99=pct(s.retrieve_ms, 99),
                max_dist_err=derr, plans=s.plans, binary=sys_.binary,
            )
        rows.append(row)
    f1 = next(r for r in rows if r["system"] == "faiss flat 1 thread")["wall_p50"]
    f1_rounds = np.asarray(samples["faiss flat 1 thread"].block_p50)
    for r in rows:
        r["block_p50"] = samples[r["system"]].block_p50
        if "total_p50" in r:
            # paired by round: drift of the machine (memory bandwidth shared with other
            # guests) moves both sides of a round alike
            r["ratio_rounds_vs_faiss1"] = float(np.median(np.asarray(r["block_p50"]) / f1_rounds))
            r["ratio_total_vs_faiss1"] = r["total_p50"] / f1
            r["ratio_retrieve_vs_faiss1"] = r["retrieve_p50"] / f1
            r["ratio_wall_vs_faiss1"] = r["wall_p50"] / f1
    for srv in servers:
        srv.client.delete_map(name)
    del index
    return {"kind": kind, "n": n, "dim": dim, "rows": rows, "waited_s": waited_total,
            "top1_cos_p50": float(np.median(top1)), "topk_cos_p50": float(np.median(topk))}


# -- report ----------------------------------------------------------------------------


def f(v, w=7, p=2):
    return f"{v:{w}.{p}f}" if v == v else " " * (w - 3) + "n/a"


def detail_table(res: dict) -> str:
    out = [f"n={res['n']} dim={res['dim']} {res['kind']}: {res['rows'][0]['queries']} queries x {res['rows'][0]['rounds']} rounds, k=25 "
           f"(query's cos to 1st/25th exact neighbour, p50: {res['top1_cos_p50']:.3f}/{res['topk_cos_p50']:.3f})",
           "| system | server total p50 | p99 | retrieve p50 | p99 | client wall p50 | p99 | total p50 / FAISS-1t p50 | same, median of per-round ratios "
           "| agreement w/ FAISS | misses beyond ties | max abs dist err | other procs' CPU (cores, max) | disturbed blocks kept |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        srv = "total_p50" in r
        out.append(
            f"| {r['system']} | {f(r['total_p50'], 0, 3) if srv else '-'} | {f(r['total_p99'], 0, 3) if srv else '-'} "
            f"| {f(r['retrieve_p50'], 0, 3) if srv else '-'} | {f(r['retrieve_p99'], 0, 3) if srv else '-'} "
            f"| {f(r['wall_p50'], 0, 3)} | {f(r['wall_p99'], 0, 3)} "
            f"| {f(r['ratio_total_vs_faiss1'], 0, 3) + 'x' if srv else '-'} "
            f"| {f(r['ratio_rounds_vs_faiss1'], 0, 3) + 'x' if srv else '-'} | {r['agree_faiss']:.4f} | {r['misses']} "
            f"| {('%.1e' % r['max_dist_err']) if srv else '-'} | {r['others_cores_max']:.2f} | {r['disturbed_blocks']} |")
    plans = {p for r in res["rows"] for p in r.get("plans", {}) if p}
    if plans:
        out.append("plans: " + " / ".join(sorted(plans)))
    out.append("per-round p50 (ms): " + "; ".join(
        f"{r['system']} " + " ".join(f"{v:.2f}" for v in r["block_p50"]) for r in res["rows"]))
    return "\n".join(out)


def summary_table(results: List[dict], labels: List[str]) -> str:
    head = ["n", "dim", "data"]
    for lab in labels:
        head += [f"placedb[{lab}] p50/p99 ms"]
    head += ["FAISS flat 1t p50/p99 ms", "FAISS flat 2t p50 ms"]
    head += [f"[{lab}] / FAISS-1t (pooled; per-round median)" for lab in labels]
    head += [f"[{lab}] / [{labels[0]}] per-round median" for lab in labels[1:]]
    head += [f"agreement [{lab}]" for lab in labels]
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for res in results:
        by = {r["system"]: r for r in res["rows"]}
        f1, f2 = by["faiss flat 1 thread"], by["faiss flat 2 threads"]
        cells = [str(res["n"]), str(res["dim"]), res["kind"]]
        cells += [f"{by[f'placedb[{lab}]']['total_p50']:.2f} / {by[f'placedb[{lab}]']['total_p99']:.2f}" for lab in labels]
        cells += [f"{f1['wall_p50']:.2f} / {f1['wall_p99']:.2f}", f"{f2['wall_p50']:.2f}"]
        cells += [f"{by[f'placedb[{lab}]']['ratio_total_vs_faiss1']:.2f}x; {by[f'placedb[{lab}]']['ratio_rounds_vs_faiss1']:.2f}x"
                  for lab in labels]
        b0 = np.asarray(by[f"placedb[{labels[0]}]"]["block_p50"])
        cells += [f"{float(np.median(np.asarray(by[f'placedb[{lab}]']['block_p50']) / b0)):.2f}x" for lab in labels[1:]]
        cells += [f"{by[f'placedb[{lab}]']['agree_faiss']:.4f}" for lab in labels]
        out.append("| " + " | ".join(cells) + " |")
    return "\n".join(out)


# -- main ------------------------------------------------------------------------------


def parse_bins(specs: List[str]) -> List[Tuple[str, str]]:
    out = []
    for spec in specs:
        if "=" in spec and not os.path.exists(spec):
            lab, path = spec.split("=", 1)
        else:
            path = spec
            base = os.path.basename(path)
            lab = base[len("placedb-"):] if base.startswith("placedb-") else ("release" if base == "placedb" else base)
        path = os.path.abspath(path)
        if not os.access(path, os.X_OK):
            raise SystemExit(f"--bin {spec}: {path} is not an executable (build it first; this script never builds)")
        out.append((lab, path))
    labels = [l for l, _ in out]
    if len(set(labels)) != len(labels):
        raise SystemExit(f"--bin: labels {labels} repeat; name them LABEL=PATH")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100_000)
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--queries", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30, help="untimed queries before each block")
    ap.add_argument("--rounds", type=int, default=5, help="timed blocks per system (rotating order)")
    ap.add_argument("--k", type=int, default=25)
    ap.add_argument("--bin", action="append", default=[],
                    help="server binary, PATH or LABEL=PATH (repeat); default: "
                         "before=target/bench-bin/placedb-before (if present) and after=target/release/placedb")
    ap.add_argument("--env", action="append", default=[], metavar="LABEL:VAR=VALUE",
                    help="environment for one server (repeat), e.g. f32:PLACEDB_EXACT_F16=0 with --bin f32=target/release/placedb")
    ap.add_argument("--data", default="clustered,random", help="comma list of: clustered, random")
    ap.add_argument("--clusters", type=int, default=2000)
    ap.add_argument("--spread", type=float, default=0.75,
                    help="noise norm relative to the unit centre (0.75: a point's cos to its centre ~0.8)")
    ap.add_argument("--seed", type=int, default=13)
    ap.add_argument("--batch", type=int, default=1000, help="places per AddPlaces")
    ap.add_argument("--wait-max", type=float, default=900, help="seconds to wait for a quiet machine per block")
    ap.add_argument("--idle-cores", type=float, default=0.15,
                    help="a block starts only when other processes use at most this many cores (3 s sample)")
    ap.add_argument("--disturbed-cores", type=float, default=0.25,
                    help="a block during which other processes used more is run again (--retries times)")
    ap.add_argument("--retries", type=int, default=3)
    ap.add_argument("--json", help="write all results here")
    ap.add_argument("--markdown", help="write the tables here")
    args = ap.parse_args()

    os.chdir(ROOT)
    specs = args.bin or (["before=target/bench-bin/placedb-before"] if os.path.exists("target/bench-bin/placedb-before") else []) \
        + ["after=target/release/placedb"]
    bins = parse_bins(specs)
    envs: Dict[str, Dict[str, str]] = {}
    for e in args.env:
        try:
            lab, kv = e.split(":", 1)
            k_, v_ = kv.split("=", 1)
        except ValueError:
            raise SystemExit(f"--env {e!r}: expected LABEL:VAR=VALUE")
        if lab not in [l for l, _ in bins]:
            raise SystemExit(f"--env {e!r}: no --bin labelled {lab!r}")
        envs.setdefault(lab, {})[k_] = v_
    lines: List[str] = []

    def log(s=""):
        print(s, flush=True)
        lines.append(s)

    notes = machine_notes()
    log(notes)
    for lab, path in bins:
        st = os.stat(path)
        with open(path, "rb") as fh:
            digest = hashlib.sha256(fh.read()).hexdigest()[:16]
        log(f"binary {lab}: {path} ({st.st_size} bytes, mtime {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(st.st_mtime))}, "
            f"sha256 {digest}…)" + "".join(f" {k}={v}" for k, v in envs.get(lab, {}).items()))
    log(f"load average at start: {' '.join('%.2f' % v for v in os.getloadavg())}")

    # SIGTERM / SIGHUP: stop the servers and remove their data (the finally below)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, lambda *_: sys.exit(128 + 15))
    workdir = tempfile.mkdtemp(prefix="placedb-faiss-", dir=os.environ.get("TMPDIR", "/var/tmp"))
    servers: List[Server] = []
    results = []
    try:
        for lab, path in bins:
            servers.append(Server(lab, path, workdir, envs.get(lab, {})))
            log(f"started {lab} on {servers[-1].addr}" + "".join(f" {k}={v}" for k, v in envs.get(lab, {}).items()))
        for kind in [d.strip() for d in args.data.split(",") if d.strip()]:
            t0 = time.monotonic()
            if kind == "clustered":
                x, qa = make_clustered(args.n, args.queries + args.warmup, args.dim, args.clusters, args.spread, args.seed)
            elif kind == "random":
                x, qa = make_random(args.n, args.queries + args.warmup, args.dim, args.seed)
            else:
                raise SystemExit(f"--data: unknown kind {kind!r}")
            log(f"\ngenerated {kind} data in {time.monotonic() - t0:.1f} s"
                + (f" ({args.clusters} centres, spread {args.spread}, seed {args.seed})" if kind == "clustered" else f" (seed {args.seed})"))
            q, qwarm = qa[: args.queries], qa[args.queries :]
            res = bench_kind(kind, x, q, qwarm, servers, args, log)
            results.append(res)
            log("")
            log(detail_table(res))
    finally:
        for s in servers:
            s.stop()
        shutil.rmtree(workdir, ignore_errors=True)

    labels = [lab for lab, _ in bins]
    summ = summary_table(results, labels)
    log("\nsummary (server p50/p99 = QueryResponse.timing.total_ms; FAISS = wall time of index.search, nq=1):")
    log(summ)
    log(f"load average at end: {' '.join('%.2f' % v for v in os.getloadavg())}")
    if args.markdown:
        with open(args.markdown, "w") as fh:
            fh.write("\n".join(lines) + "\n")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"notes": notes, "args": vars(args), "bins": bins, "results": results}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
