"""The bandwidth budget (docs/budget.md, issue #25) through the real server beside the
reference selections, on the same keyframes and seeds in one run.

1. Selection (3 robots, tools/closures' world, keyframes.py): every robot's keyframes
   spread over ``--periods`` periods; ``--vpp`` verifications per robot per period.
   references.py's methods replay the candidates the server's budget run returned (and,
   with ``--no-placedb``, the same top-k computed here); placedb is the budget run.
   Measured: verified pairs, true closures per 100 verified, the period by which
   verified true closures join every robot (and, for placedb, accepted closures).
2. Uplink (``--uplink-robots`` robots at ``--uplink-rate`` Hz): the budget run against
   sending every keyframe whole (no budget), same keyframes: bytes (the server's
   /metrics and the client's count), closures found, bytes per accepted closure.

Writes ``--out`` (JSON) and, when placedb ran, ``--doc`` (docs/bench/budget.md).
Run: ``/tmp/bv/bin/python tools/budget/bench.py`` (see README.md).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import keyframes  # noqa: E402
import references as ref  # noqa: E402

ISSUE = {"greedy": 61.3, "mac": 18.3, "mac_cal": 30.3, "random": 35.3}


def fmt(x, spec=".1f") -> str:
    return "—" if x is None else format(x, spec)


def selection(args, server) -> dict:
    kf = keyframes.make(args.seed, args.robots)
    send_t = keyframes.schedule(kf, args.periods, args.period_s)
    offline = keyframes.candidates(kf, send_t, args.k)
    out = {"world": dict(keyframes=kf.n, robots=args.robots, features=float(np.mean([len(x) for x in kf.keypoints])),
                         local_bytes=float(np.mean([kf.local_bytes(i) for i in range(kf.n)])))}
    runs = {}
    if server is not None:
        budget = dict(verifications_per_period=args.vpp, period_s=args.period_s)
        raw = server.run(kf, send_t, "budget3", budget)
        runs["placedb"] = server.analyse(kf, raw, args.periods, args.period_s)
        raw_all = server.run(kf, send_t, "all3", None)
        runs["everything"] = server.analyse(kf, raw_all, args.periods, args.period_s)
        cands = sorted(runs["placedb"].pop("cand_list"))
        a = {(i, j) for _, i, j, _ in cands}
        b = {(i, j) for _, i, j, _ in offline}
        out["candidate_overlap"] = len(a & b) / max(1, len(a | b))
        out["ransac_agrees_with_truth"] = runs["everything"]["match_agrees"]
    else:
        cands = offline
    out["candidates"] = len(cands)
    out["first_possible"] = ref.first_possible(kf, cands, args.period_s)
    for m in args.methods:
        t0 = time.perf_counter()
        r = ref.run(m, kf, cands, send_t, args.periods, args.vpp, args.period_s, seed=args.seed)
        r["seconds"] = time.perf_counter() - t0
        runs[m] = r
        print(f"  {m}: {r['per100']:.1f} true per 100 of {r['verified']}, joined by period {r['connected1']}"
              f" ({r['seconds']:.1f} s)", flush=True)
    out["pool_true"] = runs[args.methods[0]]["pool_true"] if args.methods else None
    out["timing_5000_ms"] = ref.timing_5000(args.seed, args.robots, args.vpp)
    out["runs"] = runs
    return out


def covered(kf, found: set, wanted: set, w: int = 5) -> float:
    """Share of ``wanted`` true pairs with a ``found`` one between the same robots within
    ``w`` keyframes at both ends: revisits found, however many of their pairs."""
    if not wanted:
        return 0.0
    by = {}
    for i, j in found:
        by.setdefault((kf.robot[i], kf.robot[j]), []).append((kf.index[i], kf.index[j]))
    hit = 0
    for i, j in wanted:
        pts = np.array(by.get((kf.robot[i], kf.robot[j]), []) + [(x[1], x[0]) for x in by.get((kf.robot[j], kf.robot[i]), [])])
        if len(pts) and np.any((abs(pts[:, 0] - kf.index[i]) <= w) & (abs(pts[:, 1] - kf.index[j]) <= w)):
            hit += 1
    return hit / len(wanted)


def uplink(args, server) -> dict:
    """The no-budget run once, then one budget run per ``--uplink`` configuration."""
    kf = keyframes.make(args.seed, args.uplink_robots)
    send_t = keyframes.schedule(kf, args.periods, args.period_s, rate_hz=args.uplink_rate)
    local = float(np.mean([kf.local_bytes(i) for i in range(kf.n)]))
    a = server.analyse(kf, server.run(kf, send_t, f"all{args.uplink_robots}", None), 10**6, 1.0)
    a.pop("cand_list")

    def total(r):
        return r["bytes_server_total"] if r["bytes_server_total"] else r["bytes_client_total"]
    out = dict(keyframes=kf.n, local_bytes=local, everything=a, budgets=[])
    for conf in args.uplink:
        period_s, bps = (float(x) for x in conf.split(":"))
        budget = dict(verifications_per_period=args.vpp, period_s=period_s, uplink_bytes_per_s=int(bps))
        b = server.analyse(kf, server.run(kf, send_t, f"budget{args.uplink_robots}", budget), 10**6, period_s)
        b.pop("cand_list")
        out["budgets"].append(dict(
            budget=budget, run=b, bytes_ratio=total(b) / total(a),
            bytes_ratio_client=b["bytes_client_total"] / a["bytes_client_total"],
            accepted_ratio=b["accepted_true"] / max(1, a["accepted_true"]),
            verified_true_ratio=b["true"] / max(1, a["true"]),
            revisits_covered=covered(kf, b["true_pairs"], a["true_pairs"]),
            bytes_per_accepted_vs_both=total(b) / max(1, b["accepted_true"]) / (2 * local)))
    return out


class Server:
    def __init__(self, args):
        import placedb_run
        self.mod = placedb_run
        self.pb, self.pb_grpc = placedb_run.stubs()
        work = Path(tempfile.mkdtemp(prefix="placedb-budget-"))
        binary = Path(args.placedb_bin or os.environ.get("PLACEDB_BIN") or REPO / "target/debug/placedb")
        # A copy: a rebuild during the run changes neither the server nor the record of it.
        st = binary.stat()
        self.built = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(st.st_mtime))
        copy = work / "placedb"
        shutil.copy2(binary, copy)
        self.sha = hashlib.sha256(copy.read_bytes()).hexdigest()[:12]
        self.proc, self.grpc, self.http = placedb_run.start_server(copy, work / "data", work / "server.log")
        self.binary, self.log, self.k, self.n = binary, work / "server.log", args.k, 0
        print(f"placedb {binary} at {self.grpc} / {self.http} (log {self.log})", flush=True)

    def run(self, kf, send_t, name, budget):
        self.n += 1
        t0 = time.perf_counter()
        out = self.mod.run(self.pb, self.pb_grpc, self.grpc, self.http, kf, send_t, f"{name}_{self.n}", budget, k=self.k)
        print(f"  placedb {name}: {time.perf_counter() - t0:.1f} s", flush=True)
        return out

    def analyse(self, kf, raw, periods, period_s):
        return self.mod.analyse(kf, raw, periods, period_s, self.pb)

    def close(self):
        self.proc.terminate()
        self.proc.wait(10)


def table(sel: dict) -> list:
    rows = ["| method | verified | true | true per 100 | joined (verified) | joined (accepted) | selection ms (max) | issue's sim |",
            "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for m, r in sel["runs"].items():
        ms = r.get("select_ms_max")
        name = "everything (no budget: every candidate verified)" if m == "everything" else m
        rows.append(f"| {name} | {r['verified']} | {r['true']} | {r['per100']:.1f} | {fmt(r.get('connected1'), 'd')} | "
                    f"{fmt(r.get('connected_accepted_period'), 'd')} | {fmt(ms, '.1f')} | {fmt(ISSUE.get(m))} |")
    return rows


def uplink_rows(u: dict) -> list:
    a = u["everything"]
    head = "| | everything (no budget) | " + " | ".join(
        f"budget {b['budget']['period_s']:g} s, {b['budget']['uplink_bytes_per_s']} B/s" for b in u["budgets"]) + " |"
    rows = [head, "| --- |" + " ---: |" * (1 + len(u["budgets"]))]

    def row(name, f_all, f_b):
        rows.append(f"| {name} | {f_all} | " + " | ".join(f_b(b) for b in u["budgets"]) + " |")
    row("uplink bytes (server /metrics)", fmt(a["bytes_server_total"], ".0f"),
        lambda b: f"{fmt(b['run']['bytes_server_total'], '.0f')} ({b['bytes_ratio']:.3f})")
    row("uplink bytes (client count)", str(a["bytes_client_total"]),
        lambda b: f"{b['run']['bytes_client_total']} ({b['bytes_ratio_client']:.3f})")
    row("of which global descriptors (server)", fmt(a["bytes_server"].get("global"), ".0f"),
        lambda b: fmt(b["run"]["bytes_server"].get("global"), ".0f"))
    row("verified pairs", str(a["verified"]), lambda b: str(b["run"]["verified"]))
    row("verified true closures", str(a["true"]), lambda b: f"{b['run']['true']} ({b['verified_true_ratio']:.3f})")
    row("accepted closures (true of all)", f"{a['accepted_true']} of {a['accepted']}",
        lambda b: f"{b['run']['accepted_true']} of {b['run']['accepted']} ({b['accepted_ratio']:.3f})")
    row("revisits covered (a true pair within ±5 keyframes)", "1", lambda b: f"{b['revisits_covered']:.3f}")
    row("uplink per accepted closure / both endpoints' features", "", lambda b: f"{b['bytes_per_accepted_vs_both']:.2f}")
    row("wanted pushes / places uploaded", "", lambda b: f"{b['run']['wanted']} / {b['run']['uploads']}")
    row("last keyframe answered (s after the first sent)", f"{a['answered_s']:.0f}", lambda b: f"{b['run']['answered_s']:.0f}")
    return rows


def write_doc(path: Path, args, res: dict) -> None:
    sel, u = res["selection"], res.get("uplink")
    cmd = "/tmp/bv/bin/python tools/budget/bench.py " + " ".join(res.get("argv", sys.argv[1:]))
    lines = ["# Bandwidth budget: placedb beside the reference selections (#25)", "",
             f"Generated by `tools/budget/bench.py` on {time.strftime('%Y-%m-%d')}: "
             f"{platform.machine()}, {os.cpu_count()} cores, server `{res.get('binary')}`.", "",
             "```sh", cmd, "```", "",
             f"## Selection: {sel['world']['keyframes']} keyframes of {args.robots} robots over {args.periods} "
             f"periods of {args.period_s} s, {args.vpp} verifications per robot per period, top-{args.k}", "",
             f"Candidates: {sel['candidates']} ({100 * sel['pool_true']:.1f} % true); the first period by which true "
             f"candidates could join every robot: {sel['first_possible']}. Server's candidates vs this harness's "
             f"exact top-k: {fmt(sel.get('candidate_overlap'), '.3f')} overlap; RANSAC's verdict agrees with the world's "
             f"truth on {fmt(sel.get('ransac_agrees_with_truth'), '.3f')} of the no-budget run's pairs.", ""]
    lines += table(sel)
    per = {m: {p: (n, t, d) for p, n, t, d in sel["runs"][m].get("per_period", [])} for m in ("placedb", "greedy")
           if m in sel["runs"]}
    if per:
        lines += ["", "Per period (1-based: a reference's selection at the end of period n, placedb's results that "
                  "reached the robot during period n): true / verified (median global distance of those pairs)", "",
                  "| period | " + " | ".join(per) + " |", "| ---: |" + " --- |" * len(per)]
        for p in sorted(set().union(*[set(v) for v in per.values()])):
            cells = [f"{v[p][1]} / {v[p][0]} ({v[p][2]:.2f})" if p in v else "" for v in per.values()]
            lines.append(f"| {p + 1} | " + " | ".join(cells) + " |")
    lines += ["", "Targets: ≥ 70 true per 100 verified; every robot joined within 2 periods; selection ≤ 10 ms with "
              "5000 candidates. Reference selection on a random pool of 5000 (Python): " +
              ", ".join(f"{k} {v:.1f} ms" for k, v in sel["timing_5000_ms"].items()) + "."]
    if u:
        lines += ["", f"## Uplink: {args.uplink_robots} robots at {args.uplink_rate} Hz, {u['keyframes']} keyframes "
                  f"({u['local_bytes']:.0f} B of LiDAR features each), {args.vpp} verifications per robot per period", ""]
        lines += uplink_rows(u)
        a = u["everything"]
        srv = a["bytes_server"] or a["bytes_client"]
        room = 0.1 * sum(srv.values()) - srv.get("global", 0) - srv.get("other", 0)
        lines += ["", f"At 10 % of everything's bytes, after the global descriptors and the rest of every message, "
                  f"there is room for {room / u['local_bytes']:.0f} keyframes' features out of {u['keyframes']}, "
                  f"while sending everything found {a['accepted_true']} true accepted closures "
                  f"({a['accepted_true'] / u['keyframes']:.1f} per keyframe)."]
        lines += ["", "Both budgets give a robot at least 64 KB a period: below that the server never asks for "
                  "anything (its keyframe size estimate starts at 64 KB, and only uploads update it; seen with "
                  "20 000 B/s at 1 s: no request in 10 periods)."]
        lines += ["", "Targets: budget bytes ≤ 10 % of everything's; ≥ 90 % of everything's closures; uplink per "
                  "accepted closure ≤ 50 % of both endpoints' features."]
    path.write_text("\n".join(lines) + "\n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--robots", type=int, default=3)
    ap.add_argument("--periods", type=int, default=20)
    ap.add_argument("--period-s", type=float, default=1.0)
    ap.add_argument("--vpp", type=int, default=5)
    ap.add_argument("--k", type=int, default=5)
    ap.add_argument("--methods", nargs="*", default=list(ref.METHODS))
    ap.add_argument("--placedb-bin", default=None, help="default $PLACEDB_BIN or target/debug/placedb")
    ap.add_argument("--no-placedb", action="store_true")
    ap.add_argument("--no-uplink", action="store_true")
    ap.add_argument("--uplink-robots", type=int, default=8)
    ap.add_argument("--uplink-rate", type=float, default=10.0)
    ap.add_argument("--uplink", nargs="*", default=["2:32768", "4:16384"],
                    help="budget runs as PERIOD_S:UPLINK_BYTES_PER_S (one period's allowance must reach 64 KB)")
    ap.add_argument("--out", default=str(REPO / "target/budget-bench.json"))
    ap.add_argument("--doc", default=str(REPO / "docs/bench/budget.md"))
    ap.add_argument("--doc-from", default=None, help="only rewrite --doc from a JSON this script wrote")
    args = ap.parse_args()
    if args.doc_from:
        res = json.loads(Path(args.doc_from).read_text())
        write_doc(Path(args.doc), argparse.Namespace(**res["args"]), res)
        print(f"wrote {args.doc}")
        return
    server = None if args.no_placedb else Server(args)
    res = {"args": vars(args), "argv": sys.argv[1:], "binary": f"{server.binary} (built {server.built}, sha256 {server.sha})" if server else None}
    try:
        print("selection", flush=True)
        res["selection"] = selection(args, server)
        if server is not None and not args.no_uplink:
            print("uplink", flush=True)
            res["uplink"] = uplink(args, server)
    finally:
        if server is not None:
            server.close()
    print("\n".join(table(res["selection"])))
    if "uplink" in res:
        print("\n".join(uplink_rows(res["uplink"])))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)

    def clean(o):
        if isinstance(o, dict):
            return {str(k): clean(v) for k, v in o.items() if k not in ("pairs", "true_pairs")}
        if isinstance(o, (list, tuple)):
            return [clean(v) for v in o]
        if isinstance(o, (np.integer, np.bool_)):
            return o.item()
        if isinstance(o, np.floating):
            return float(o)
        return o
    out.write_text(json.dumps(clean(res), indent=1))
    print(f"wrote {out}")
    if server is not None:
        write_doc(Path(args.doc), args, res)
        print(f"wrote {args.doc}")


if __name__ == "__main__":
    main()
