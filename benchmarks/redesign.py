"""The manager's contingency table, solved (a) as the manager did -- a fresh Designer per entry,
``codesign.pipeline.redesign_without(None, ...)`` -- and (b) by one long-lived Designer whose
cached problems (DPP parameters) serve every entry, side by side in one run.

The table (services/manager Redesigner.neighbours of the starting configuration): for the
starting design (robust formulation, soft graph) every designed link lost (edge {i, j}), each
DG gone (absent_dgs) and each line open (the grid without it), on the `paper` scenario and on
a `random` grid (N = 8, seed 0).  Each entry's source is built as the manager builds it (the
scenario's load events on the grid as it is).  (a) and (b) alternate entry by entry, so the
load of the shared machine falls on both alike; each repeat uses a new long-lived Designer
(its first entries pay its builds).  Per entry: kind, key, certified, wall and CPU time of
(a) and (b) (medians over the repeats), the ratio a/b, the cvxpy problems (b) built, and the
largest |k_a - k_b| (the results must be the same).

    .venv/bin/python benchmarks/redesign.py [--repeat 3] [--out benchmarks/results/redesign.json]
"""

from __future__ import annotations

import argparse
import os
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load_average() -> list[float]:
    """The 1, 5 and 15 min load averages (the machine is shared)."""
    return [float(x) for x in os.getloadavg()]


def source(sc, open_line=None):
    """The scenario as the manager passes it: its load events, the grid without the open line."""
    from dcmg_model.schema import LoadEvent, Scenario
    g = sc.grid
    if open_line is not None:
        g = msgspec.structs.replace(g, lines=[ln for n, ln in enumerate(g.lines) if n != open_line])
    ev = [e for e in sc.events if isinstance(e, LoadEvent)]
    t = max([float(sc.duration), *(e.t for e in ev)]) + 1.0
    return Scenario(sc.name, g, t, ev, "manager re-design")


def table(sc, d0) -> list[tuple[str, object, dict]]:
    und = sorted({(min(i, j), max(i, j)) for i, j in d0.global_.links})
    out = [("link", list(e), {"src": source(sc), "lost_links": [e]}) for e in und]
    out += [("dg", j, {"src": source(sc), "absent_dgs": [j]}) for j in range(sc.grid.N)]
    out += [("line", sc.grid.lines[l].name, {"src": source(sc, l)}) for l in range(sc.grid.L)]
    return out


def run(designer, d0, kw) -> dict:
    from codesign.pipeline import redesign_without
    from dcmg_model.schema import GridError
    kw = dict(kw)
    src = kw.pop("src")
    nb = designer.form.n_builds() if designer is not None else None
    t, c = time.perf_counter(), time.process_time()
    try:
        d = redesign_without(designer, src, previous=d0, **kw)
        res = {"certified": bool(d.certificate.valid), "k": d.k, "gamma": d.global_.gamma}
    except GridError as e:  # DesignError is one: no certified design for this entry
        res = {"certified": False, "error": f"{type(e).__name__}: {str(e)[:120]}", "k": None}
    res["wall_s"], res["cpu_s"] = time.perf_counter() - t, time.process_time() - c
    if designer is not None:
        res["builds"] = designer.form.n_builds() - nb
    return res


def bench(name: str, sc, repeat: int) -> dict:
    from codesign.pipeline import Designer
    d0 = Designer("robust", "soft").design(sc)
    entries = table(sc, d0)
    runs = [[] for _ in entries]
    for _ in range(repeat):
        D = Designer("robust", "soft")  # (b): one Designer for the whole table
        for n, (kind, key, kw) in enumerate(entries):
            runs[n].append((run(None, d0, kw), run(D, d0, kw)))
    rows = []
    for (kind, key, _), rs in zip(entries, runs):
        a, b = rs[0]
        same = a["certified"] == b["certified"] and all(x[0]["certified"] == a["certified"] and
                                                       x[1]["certified"] == a["certified"] for x in rs)
        dk = None
        if a["k"] is not None and b["k"] is not None:
            dk = max(float(np.max(np.abs(x[0]["k"] - x[1]["k"]))) for x in rs)
        med = lambda w, f: statistics.median(x[w][f] for x in rs)
        rows.append({"kind": kind, "key": key, "certified": a["certified"], "same_outcome": same,
                     "max_abs_dk": dk, "error": a.get("error"),
                     "fresh_wall_s": med(0, "wall_s"), "long_wall_s": med(1, "wall_s"),
                     "fresh_cpu_s": med(0, "cpu_s"), "long_cpu_s": med(1, "cpu_s"),
                     "long_builds_first_repeat": rs[0][1]["builds"]})
        r = rows[-1]
        r["ratio_wall"] = r["fresh_wall_s"] / r["long_wall_s"] if r["long_wall_s"] > 0 else None
    tot = {}
    for kind in ("link", "dg", "line", "all"):
        sel = [r for r in rows if kind == "all" or r["kind"] == kind]
        fa, fb = sum(r["fresh_wall_s"] for r in sel), sum(r["long_wall_s"] for r in sel)
        ca, cb = sum(r["fresh_cpu_s"] for r in sel), sum(r["long_cpu_s"] for r in sel)
        tot[kind] = {"n": len(sel), "fresh_wall_s": fa, "long_wall_s": fb, "ratio_wall": fa / fb if fb else None,
                     "fresh_cpu_s": ca, "long_cpu_s": cb, "ratio_cpu": ca / cb if cb else None}
    return {"scenario": name, "N": sc.grid.N, "L": sc.grid.L, "links_designed": len(d0.global_.links),
            "repeat": repeat, "entries": rows, "totals": tot}


def print_result(r: dict) -> None:
    print(f"\n{r['scenario']} (N = {r['N']}, L = {r['L']}): {len(r['entries'])} entries, medians of {r['repeat']}")
    print(f"{'kind':5} {'key':8} {'cert':5} {'fresh [s]':>9} {'long [s]':>9} {'ratio':>6} {'builds':>6} {'max|dk|':>8}")
    for e in r["entries"]:
        dk = "-" if e["max_abs_dk"] is None else f"{e['max_abs_dk']:.1e}"
        rat = "-" if e["ratio_wall"] is None else f"{e['ratio_wall']:.2f}"
        print(f"{e['kind']:5} {str(e['key']):8} {str(e['certified']):5} {e['fresh_wall_s']:9.3f} "
              f"{e['long_wall_s']:9.3f} {rat:>6} {e['long_builds_first_repeat']:6d} {dk:>8}"
              + ("" if e["same_outcome"] else "  OUTCOME DIFFERS"))
    for kind, t in r["totals"].items():
        print(f"  {kind:5} n = {t['n']:2d}: fresh {t['fresh_wall_s']:6.2f} s, long-lived {t['long_wall_s']:6.2f} s, "
              f"ratio {t['ratio_wall']:.2f} (CPU {t['fresh_cpu_s']:.2f} / {t['long_cpu_s']:.2f} s = {t['ratio_cpu']:.2f})")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/redesign.json"))
    args = ap.parse_args(argv)
    warnings.filterwarnings("ignore", module="cvxpy")
    warnings.filterwarnings("ignore", message="Solution may be inaccurate")
    from codesign.solve import blas_threads
    from dcmg_model import scenarios
    t0 = time.perf_counter()
    res = {"machine_note": "2 shared cores; wall-clock and CPU (process_time) seconds; medians over the repeats; "
                           "(a) fresh Designer per entry and (b) one long-lived Designer alternate entry by entry",
           "command": "benchmarks/redesign.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "python": platform.python_version(), "started": time.strftime("%Y-%m-%d %H:%M:%S"),
           "loadavg_start": load_average(), "results": []}
    with blas_threads(1):
        for name, sc in (("paper", scenarios.get("paper")), ("random N=8 seed 0", scenarios.get("random", N=8, seed=0))):
            r = bench(name, sc, args.repeat)
            print_result(r)
            res["results"].append(r)
    res["loadavg_end"] = load_average()
    res["total_s"] = time.perf_counter() - t0
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(res, indent=1) + "\n")
    print(f"\nwrote {args.out} ({res['total_s']:.0f} s; load {res['loadavg_start']} -> {res['loadavg_end']})")
    ok = all(e["same_outcome"] and (e["max_abs_dk"] is None or e["max_abs_dk"] <= 1e-9)
             for r in res["results"] for e in r["entries"])
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
