"""The secondary layer on random grids (issue 11, acceptance): 50 grids N = 4..10, each

1. designed (robust, soft graph) with the secondary stage (codesign.secondary: kappa per grid,
   the certificate of the extended loop);
2. the extended-loop checks of dcmg verify: the stored certificate, a fresh one (numpy
   re-check), max Re(eig) < 0 of the physical Jacobian with the delta states on the invariant
   subspace at every declared and held-reference state, its H-inf norm beside gamma;
3. an offline simulation of the scenario's load events WITHOUT any re-design (references held
   at the design's nominal operating point: the secondary layer alone, sensor noise off;
   continuous solver) and the sharing spread 1 s after each event.

Acceptance: >= 90 % of the grids within 2 % 1 s after every event, >= 90 % with the
extended-loop checks green.

    .venv/bin/python benchmarks/secondary.py [--grids 50] [--procs 2] [--out benchmarks/results/secondary.json]

Grid g (0-based) is random(N = 4 + g % 7, seed = g // 7 + 1).  Prints the table and writes the JSON.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def grid_spec(g: int) -> tuple[int, int]:
    return 4 + g % 7, g // 7 + 1


def one(g: int) -> dict:
    warnings.filterwarnings("ignore")
    import numpy as np

    from codesign.errormodel import declared_load_states
    from codesign.pipeline import Designer
    from codesign.secondary import certify_kappa
    from codesign.solve import blas_threads
    from codesign.verify import held_run_figures, secondary_linear_checks
    from dcmg_model import scenarios
    from dcmg_model.simulate import simulate
    N, seed = grid_spec(g)
    row = {"grid": g, "N": N, "seed": seed}
    t0 = time.perf_counter()
    try:
        with blas_threads(1):
            sc = scenarios.get("random", N=N, seed=seed)
            d = Designer("robust", "soft").design(sc)
            row["design_s"] = time.perf_counter() - t0
            sec = d.secondary
            row.update(L=sc.grid.L, links=len(d.global_.links), gamma=d.global_.gamma, c=sec.c, T_p=sec.T_p,
                       certified=bool(sec.certified), reason=sec.reason,
                       stage_s=sec.figures.get("time_s"),
                       predicted_worst=(sec.figures.get("chosen") or {}).get("worst"))
            if sec.c > 0:
                t1 = time.perf_counter()
                lin = secondary_linear_checks(d, sc)
                rc = certify_kappa(d.grid, declared_load_states(sc), d.K0, d.k, np.asarray(sec.kappa), sec.T_p)
                row.update(max_real_eig=lin["max_real_eig"], hinf=lin["hinf_norm"], recertified=bool(rc["valid"]),
                           checks_s=time.perf_counter() - t1)
                row["checks_green"] = bool(sec.certified and rc["valid"] and lin["max_real_eig"] < 0)
            else:
                row["checks_green"] = False
            t2 = time.perf_counter()
            res = simulate(sc, d.law())  # references held: no redesign hook, sensors off
            fig = held_run_figures(res, d.grid, 1.0)
            row.update(spread_after=[s.get("spread_after") for s in fig["stages"][1:]],
                       max_spread_after=fig["max_spread_after"], max_spread_end=fig["max_spread_end"],
                       max_V_end_dev_rel=fig["max_V_end_dev_rel"], sim_s=time.perf_counter() - t2)
            row["within_2pct"] = bool(fig["max_spread_after"] <= 0.02)
    except Exception as e:  # a grid that fails is a row that says so (counted as not passing)
        row.update(error=f"{type(e).__name__}: {e}", trace=traceback.format_exc()[-800:], within_2pct=False,
                   checks_green=False)
    row["total_s"] = time.perf_counter() - t0
    return row


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", type=int, default=50)
    ap.add_argument("--procs", type=int, default=2)
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/secondary.json"))
    a = ap.parse_args(argv)
    if a.grids < 1 or a.procs < 1:
        ap.error(f"--grids {a.grids} and --procs {a.procs} must be positive")
    t0 = time.perf_counter()
    with mp.get_context("fork").Pool(a.procs) as pool:
        rows = pool.map(one, range(a.grids), chunksize=1)
    wall = time.perf_counter() - t0
    print(f"{'g':>3s} {'N':>3s} {'seed':>4s} {'c':>9s} {'cert':>5s} {'maxRe':>7s} {'H-inf':>7s} {'gamma':>7s} "
          f"{'spread 1 s after each event [%]':>36s} {'ok':>3s} {'t [s]':>6s}")
    for r in rows:
        sp = " ".join("-" if x is None else f"{100 * x:5.2f}" for x in r.get("spread_after", []))
        print(f"{r['grid']:3d} {r['N']:3d} {r['seed']:4d} {r.get('c', 0):9.4g} {str(r.get('certified', '-')):>5s} "
              f"{r.get('max_real_eig', float('nan')):7.3f} {r.get('hinf', float('nan')):7.2f} "
              f"{r.get('gamma', float('nan')):7.2f} {sp:>36s} {'yes' if r['within_2pct'] else 'no':>3s} "
              f"{r['total_s']:6.1f}" + (f"  ERROR {r['error']}" if "error" in r else "")
              + (f"  ({r['reason']})" if r.get("reason") else ""))
    n = len(rows)
    share = sum(r["within_2pct"] for r in rows) / n
    green = sum(r["checks_green"] for r in rows) / n
    summary = {"grids": n, "within_2pct_1s_after_every_event": share, "extended_checks_green": green,
               "accept_sharing": share >= 0.9, "accept_checks": green >= 0.9, "wall_s": wall, "procs": a.procs}
    print(f"within 2 % 1 s after every event: {100 * share:.0f} % of {n} grids (>= 90 %: "
          f"{'met' if summary['accept_sharing'] else 'NOT met'}); extended-loop checks green: {100 * green:.0f} % "
          f"(>= 90 %: {'met' if summary['accept_checks'] else 'NOT met'}); wall {wall:.0f} s on {a.procs} processes")
    out = {"command": "benchmarks/secondary.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "summary": summary, "rows": rows}
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
