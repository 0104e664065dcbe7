"""Co-design timing for N = 4, 8, 16, 32, 64 (robust, soft graph): build, solver and total
time of the first solve and of a parameter-only re-solve (same Designer, loads changed:
cvxpy re-uses its DPP canonicalisation), plus the median of repeated full designs.

    .venv/bin/python benchmarks/codesign.py [--sizes 4 8 16 32 64] [--repeat 5]
Writes benchmarks/results/codesign.json.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import msgspec

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from codesign.pipeline import Designer  # noqa: E402
from dcmg_model import scenarios  # noqa: E402


def scaled_cpl(sc, f=1.2):
    g = sc.grid
    g2 = msgspec.structs.replace(g, dgs=[msgspec.structs.replace(d, load=msgspec.structs.replace(d.load, P=d.load.P * f))
                                         for d in g.dgs])
    return msgspec.structs.replace(sc, grid=g2)


def one(N: int, seed: int, repeat: int):
    sc = scenarios.paper() if N == 4 and seed < 0 else scenarios.random(N, seed=max(seed, 0))
    runs = []
    for r in range(repeat):
        D = Designer("robust", "soft")
        t0 = time.perf_counter()
        d = D.design(sc)
        first = time.perf_counter() - t0
        tm = D.last_solution.timing
        t1 = time.perf_counter()
        d2 = D.redesign(scaled_cpl(sc))  # parameter-only re-solve (same topology, gains kept)
        re = time.perf_counter() - t1
        tm2 = D.last_solution.timing
        runs.append({"first_total_s": first, "first_solver_s": tm["solver_s"], "first_build_s": tm["compile_s"],
                     "first_local_s": tm["local_s"], "n_solves": tm["n_solves"],
                     "resolve_total_s": re, "resolve_solver_s": tm2["solver_s"], "resolve_build_s": tm2["compile_s"],
                     "resolve_n_solves": tm2["n_solves"],
                     "certified": d.certificate.valid, "resolve_certified": d2.certificate.valid,
                     "gamma": d.global_.gamma, "links": len(d.global_.links)})
        print(N, r, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in runs[-1].items()}, flush=True)
    med = lambda k: statistics.median(x[k] for x in runs)
    return {"N": N, "L": sc.grid.L, "grid": sc.grid.name, "repeat": repeat, "runs": runs,
            "median_first_total_s": med("first_total_s"), "median_resolve_total_s": med("resolve_total_s"),
            "median_first_solver_s": med("first_solver_s"), "median_resolve_solver_s": med("resolve_solver_s"),
            "median_first_build_s": med("first_build_s"), "median_resolve_build_s": med("resolve_build_s"),
            "speedup_resolve": med("first_total_s") / max(med("resolve_total_s"), 1e-9)}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--repeat-large", type=int, default=1, help="repeats for N > 32")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/codesign.json"))
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    out = {"machine_note": "2 shared cores; times are wall-clock", "results": []}
    for N in a.sizes:
        t0 = time.perf_counter()
        try:
            out["results"].append(one(N, -1 if N == 4 else 1, a.repeat if N <= 32 else a.repeat_large))
        except Exception as e:  # a failed design is a result: record the stage and the time spent
            out["results"].append({"N": N, "failed": True, "reason": str(e)[:300],
                                   "elapsed_s": time.perf_counter() - t0})
            print(N, "FAILED", str(e)[:200], flush=True)
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=1))
    for r in out["results"]:
        if r.get("failed"):
            print(f"N={r['N']:3d} failed after {r['elapsed_s']:.0f} s: {r['reason']}")
            continue
        print(f"N={r['N']:3d} L={r['L']:3d} first {r['median_first_total_s']:.2f} s (solver {r['median_first_solver_s']:.2f}, "
              f"build {r['median_first_build_s']:.2f}); re-solve {r['median_resolve_total_s']:.2f} s "
              f"(solver {r['median_resolve_solver_s']:.2f}, build {r['median_resolve_build_s']:.2f}); "
              f"x{r['speedup_resolve']:.1f}")


if __name__ == "__main__":
    main()
