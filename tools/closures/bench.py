"""Loop-closure consistency checking: placedb beside exact-clique PCM and gtsam's GNC, on
the same inputs in one run.

Runs (each a case and the drift model every method is given, per sqrt(m)):
- synth_outNN: the 3-robot world (world.py) with random outliers as NN % of all closures
  (0, 30, 50, 70, 90), the true drift model;
- synth_out30 and synth_out90 with the drift VARIANCE 4x too small (sigma / 2) and 16x too
  large (sigma x 4);
- synth_alias3 / synth_alias2: 30 mutually consistent wrong r0-r1 closures, 3 and 2 robots;
- city10000 / sphere2500 (realgraph.py): the gtsam wheel's graphs split into 3 robots, 30 %
  random outliers added (``--no-real`` leaves them out);
- ``--trials N``: N more seeds of synth_out30 for the alignment NEES share.

Methods: PCM (exact max clique per trajectory pair) and its LM alignment; GNC from the
odometry with every robot's offset unknown (identity), with gtsam's default TLS loss ("gnc")
and, on synthetic runs, GM ("gnc_gm") and TLS started from the TRUE alignments
("gnc_oracle": a best case no back end has); and
placedb through its server (``--server ADDR``, or ``--placedb-bin PATH`` to start
``PATH serve`` on a fresh data directory; ``--no-placedb`` runs the references only).
Prints one table and writes ``--out`` (JSON). Asserts nothing.

Run: ``/tmp/cv/bin/python tools/closures/bench.py --no-placedb`` (see README.md).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
sys.path.insert(0, str(HERE))

import lie  # noqa: E402
import realgraph  # noqa: E402
import references as ref  # noqa: E402
import world  # noqa: E402

VARIANTS = {"true": 1.0, "var/4": 0.25, "varx16": 16.0}
CHI2_95 = lie.CHI2_6[0.95]
METHODS = ("placedb", "pcm", "gnc", "gnc_gm", "gnc_oracle")


def build_runs(args) -> list:
    """[(run name, case, variance scale, group)]."""
    runs = []
    if args.cases_dir:
        cases = [world.load_case(p) for p in sorted(Path(args.cases_dir).glob("*.npz"))]
    else:
        cases = world.standard_cases(args.seed)
        if not args.no_real:
            cases += realgraph.standard_cases(args.city_poses, args.sphere_poses)
    for c in cases:
        runs.append((c.name, c, 1.0, "main"))
        if c.name in ("synth_out30", "synth_out90"):
            runs += [(f"{c.name}@{v}", c, s, "drift") for v, s in VARIANTS.items() if v != "true"]
    for k in range(args.trials):
        c = world.make_case(f"trial{k + 1}", args.seed + 1 + k, outliers=0.3)
        runs.append((c.name, c, 1.0, "trial"))
    if args.only:
        runs = [r for r in runs if any(s in r[0] for s in args.only)]
    return runs


class Placedb:
    """The server (started here or given) and a client; ``run`` one case on a fresh map."""

    def __init__(self, args):
        import placedb
        import placedb_run
        self.mod, self.proc = placedb_run, None
        addr = args.server
        if addr is None:
            work = Path(tempfile.mkdtemp(prefix="placedb-closures-"))
            self.proc, addr = placedb_run.start_server(Path(args.placedb_bin), work / "data", work / "server.log")
            print(f"placedb server at {addr} (log {work / 'server.log'})")
        self.client = placedb.Client(addr)
        self.client.wait_ready()
        self.args, self.n = args, 0

    def run(self, case, drift) -> dict:
        self.n += 1
        return self.mod.run_case(self.client, case, drift, f"closures{self.n}_{int(time.time())}",
                                 batch=self.args.batch, seed=self.args.seed, fixed_drift=self.args.fixed_drift)

    def close(self):
        self.client.close()
        if self.proc is not None:
            self.proc.terminate()
            self.proc.wait(10)


def worst(align: list, key: str) -> float:
    v = [a[key] for a in align if a.get(key) is not None]
    return max(v) if v else float("nan")


def fmt(x, spec=".3f", width=0) -> str:
    s = "—" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, spec)
    return s.rjust(width)


def report(results: list) -> None:
    print(f"\n{'run':26} {'method':10} {'P':>6} {'R':>6} {'acc':>5} {'alias':>5} {'time s':>7} "
          f"{'rot°':>7} {'trans m':>8} {'states':>22} {'NEES<12.59':>10}")
    for r in results:
        if r["group"] == "trial":
            continue
        for m in METHODS:
            v = r.get(m)
            if v is None:
                continue
            al = v["align"]
            st = ",".join(a.get("state", "linked" if a.get("linked") else "unlinked") for a in al)
            ok = [a["nees_ok"] for a in al if "nees_ok" in a]
            print(f"{r['run']:26} {m:10} {fmt(v['precision'], '.3f', 6)} {fmt(v['recall'], '.3f', 6)} "
                  f"{v['accepted']:5d} {v['accepted_by_kind'].get('alias', 0):5d} {v['seconds']:7.2f} "
                  f"{fmt(worst(al, 'rot_deg'), '.2f', 7)} {fmt(worst(al, 'trans_m'), '.2f', 8)} {st:>22} "
                  f"{f'{sum(ok)}/{len(ok)}':>10}")
    nees = {}
    for r in results:
        if r["group"] in ("trial", "main") and r["run"].startswith(("trial", "synth_out")):
            for m in METHODS:
                for a in (r.get(m) or {}).get("align", []):
                    if "nees_ok" in a:
                        nees.setdefault(m, []).append(a["nees_ok"])
    if nees:
        print("\nalignment NEES under chi2_6 95 % (12.59), synth_out* and trials, all robots: " +
              ", ".join(f"{m} {sum(v)}/{len(v)} ({np.mean(v):.0%})" for m, v in nees.items()))
    for r in results:
        if "placedb" in r and "gnc" in r:
            pl, gn = r["placedb"]["local"], r["gnc"]["local"]
            rows = [f"{p}: placedb {fmt(pl[p].get('rot_deg'), '.2f')}°/{fmt(pl[p].get('trans_m'), '.2f')} m, "
                    f"GNC {gn[p]['rot_deg']:.2f}°/{gn[p]['trans_m']:.2f} m" for p in pl if p in gn]
            print(f"near_place {r['run']}: " + "; ".join(rows))


def targets(results: list) -> list:
    """The issue's targets for placedb, where this run measured them."""
    out = []
    by = {r["run"]: r for r in results}

    def add(what, ok):
        out.append((what, bool(ok)))
    for f in ("00", "30", "50", "70", "90"):
        v = by.get(f"synth_out{f}", {}).get("placedb")
        if v:
            add(f"synth_out{f}: P >= 0.999, R >= 0.97", v["precision"] >= 0.999 and v["recall"] >= 0.97)
    v = by.get("synth_out90", {}).get("placedb")
    if v:
        add("synth_out90: whole case <= 2 s", v["seconds"] <= 2.0)
    v = by.get("synth_alias3", {}).get("placedb")
    if v:
        add("synth_alias3: P >= 0.99, R >= 0.90, rotation error < 5°",
            v["precision"] >= 0.99 and v["recall"] >= 0.90 and worst(v["align"], "rot_deg") < 5)
    v = by.get("synth_alias2", {}).get("placedb")
    if v:
        add("synth_alias2: AMBIGUOUS, never ALIGNED", all(a["state"] == "ambiguous" for a in v["align"]))
    for name in ("synth_out30@var/4", "synth_out90@var/4"):
        v = by.get(name, {}).get("placedb")
        if v:
            add(f"{name}: R >= 0.85 at P >= 0.999", v["precision"] >= 0.999 and v["recall"] >= 0.85)
    loc = [(r["placedb"]["local"][p], r["gnc"]["local"][p]) for r in results if "placedb" in r and "gnc" in r
           and r["group"] == "main" for p in r["placedb"]["local"] if p in r["gnc"]["local"]]
    if loc:
        add("near_place alignment no worse than GNC's error at that place",
            all(a.get("rot_deg", np.inf) <= g["rot_deg"] + 1e-9 and a.get("trans_m", np.inf) <= g["trans_m"] + 1e-9
                for a, g in loc))
    ok = [a["nees_ok"] for r in results if "placedb" in r and r["run"].startswith(("trial", "synth_out"))
          for a in r["placedb"]["align"] if "nees_ok" in a]
    if ok:
        add(f"NEES within chi2_6 95 % in >= 90 % of trials ({np.mean(ok):.0%} of {len(ok)})", np.mean(ok) >= 0.9)
    return out


def clean(v):
    if isinstance(v, dict):
        return {str(k): clean(x) for k, x in v.items() if k not in ("accepted_mask", "est", "weights")}
    if isinstance(v, (list, tuple)):
        return [clean(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--no-placedb", action="store_true", help="the references only")
    src.add_argument("--server", help="a running placedb server's gRPC address")
    src.add_argument("--placedb-bin", help="start this placedb binary (serve) for the run")
    ap.add_argument("--out", default=str(REPO / "target/closures-bench.json"))
    ap.add_argument("--cases-dir", help="load DIR/*.npz (world.py/realgraph.py --out) instead of generating")
    ap.add_argument("--only", nargs="+", help="runs whose name contains one of these")
    ap.add_argument("--no-real", action="store_true", help="leave out city10000 and sphere2500")
    ap.add_argument("--city-poses", type=int, default=3000)
    ap.add_argument("--sphere-poses", type=int, default=2500)
    ap.add_argument("--trials", type=int, default=0, help="extra seeds of synth_out30 for the NEES share")
    ap.add_argument("--skip-gnc", action="store_true")
    ap.add_argument("--gnc-loss", nargs="+", default=["TLS", "GM"], choices=["TLS", "GM"],
                    help="GNC losses on the synthetic runs (the real graphs get the first only)")
    ap.add_argument("--no-gnc-oracle", action="store_true", help="no GNC from the true alignments")
    ap.add_argument("--solver", default="milp", choices=["milp", "igraph", "networkx"], help="PCM's max clique")
    ap.add_argument("--batch", type=int, default=50, help="closures per AddClosures call")
    ap.add_argument("--fixed-drift", action="store_true", help="placedb: no drift self-calibration")
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    if not (args.no_placedb or args.server or args.placedb_bin):
        ap.error("give --server ADDR, --placedb-bin PATH or --no-placedb")

    pdb = None if args.no_placedb else Placedb(args)
    results = []
    t_all = time.perf_counter()
    try:
        for name, case, scale, group in build_runs(args):
            drift = tuple(float(np.sqrt(scale) * d) for d in case.drift)
            synth = name.startswith(("synth", "trial"))
            t = time.perf_counter()
            r = dict(run=name, group=group, case=case.summary(), drift=drift, variance_scale=scale,
                     meta=case.meta, **ref.run_all(case, drift, skip_gnc=args.skip_gnc, solver=args.solver,
                                  gnc_losses=args.gnc_loss if synth else args.gnc_loss[:1],
                                  gnc_oracle=synth and not args.no_gnc_oracle))
            if pdb is not None:
                r["placedb"] = pdb.run(case, drift)
            results.append(r)
            dump(args, results, [], t_all)  # after every run, so an interrupted one leaves its figures
            print(f"{name}: done in {time.perf_counter() - t:.1f}s  " + "  ".join(
                f"{m} P {fmt(r[m]['precision'])} R {fmt(r[m]['recall'])} {r[m]['seconds']:.2f}s"
                for m in METHODS if m in r), flush=True)
    finally:
        if pdb is not None:
            pdb.close()
    report(results)
    tg = targets(results)
    if tg:
        print("\nplacedb targets:")
        for what, ok in tg:
            print(f"  [{'pass' if ok else 'FAIL'}] {what}")
    print(f"wrote {args.out} ({dump(args, results, tg, t_all):.0f} s)")


def dump(args, results: list, tg: list, t_all: float) -> float:
    out = dict(runs=clean(results), targets=tg, seconds=time.perf_counter() - t_all,
               versions=versions(), args=vars(args))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=lambda x: np.asarray(x).tolist()))
    return out["seconds"]


def versions() -> dict:
    import importlib.metadata as md
    v = {}
    for p in ("numpy", "scipy", "gtsam", "networkx", "igraph", "placedb"):
        try:
            v[p] = md.version(p)
        except md.PackageNotFoundError:
            pass
    return v


if __name__ == "__main__":
    main()
