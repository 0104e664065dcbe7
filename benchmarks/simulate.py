"""Benchmark: simulated seconds per wall-clock second of `dcmg_model.simulate`.

Cases: the 10 s `paper` scenario (continuous, and sample-and-hold at 1 ms) and random
grids with N = 16 and 64 (continuous), all under the droop baseline; plus `paper`
under the hierarchical law with TEST FIXTURE gains (labelled: not a product design).
Each case is timed `--repeat` times (default 3, the median is reported); the
machine is shared and noisy, so the best time is reported as well.

    .venv/bin/python benchmarks/simulate.py [--repeat 3] [--out benchmarks/results/simulate.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dcmg_model import scenarios  # noqa: E402
from dcmg_model.equilibrium import operating_point  # noqa: E402
from dcmg_model.model import DroopLaw, HierarchicalLaw  # noqa: E402
from dcmg_model.network import laplacian  # noqa: E402
from dcmg_model.simulate import simulate  # noqa: E402

FIXTURE_K0 = (-2.5, -6.0, -600.0)  # TEST FIXTURE gains (not a product design)


def fixture_law(grid):
    k = -1.0 * (laplacian(grid) != 0).astype(float)
    np.fill_diagonal(k, 0.0)
    return HierarchicalLaw(grid, FIXTURE_K0, k)


def redesign(g, st):
    return operating_point(g, st.loads, st.closed, ~st.tripped)


def cases():
    paper = scenarios.paper()
    r16 = scenarios.random(N=16, seed=0)
    r64 = scenarios.random(N=64, seed=0)
    return [
        ("paper/droop/continuous", paper, lambda: DroopLaw(paper.grid), {}),
        ("paper/droop/zoh-1ms", paper, lambda: DroopLaw(paper.grid), {"control_period": 1e-3}),
        ("paper/hierarchical-TEST-FIXTURE-gains/continuous", paper, lambda: fixture_law(paper.grid),
         {"redesign": redesign}),
        ("random-N16/droop/continuous", r16, lambda: DroopLaw(r16.grid), {}),
        ("random-N64/droop/continuous", r64, lambda: DroopLaw(r64.grid), {}),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "simulate.json"))
    ns = ap.parse_args(argv)
    rows = []
    for name, sc, make_law, kw in cases():
        walls = []
        for _ in range(ns.repeat):
            law = make_law()
            t0 = time.perf_counter()
            r = simulate(sc, law, **kw)
            walls.append(time.perf_counter() - t0)
        med = statistics.median(walls)
        row = {"case": name, "N": sc.grid.N, "L": sc.grid.L, "simulated_s": sc.duration,
               "wall_s_median": med, "wall_s_best": min(walls), "walls_s": walls,
               "speed_ratio_median": sc.duration / med, "speed_ratio_best": sc.duration / min(walls),
               "mode": r.meta["mode"], "method": r.meta["method"], "n_rhs": r.meta["n_rhs"],
               "n_jac": r.meta["n_jac"], "samples": int(r.t.size)}
        rows.append(row)
        print(f"{name:52s} N={sc.grid.N:3d} L={sc.grid.L:4d}  wall {med:7.3f} s (best {min(walls):.3f})"
              f"  -> {row['speed_ratio_median']:8.1f}x real time", flush=True)
    res = {"benchmark": "simulate", "unit": "simulated seconds per wall-clock second",
           "target": "paper continuous >= 20x real time", "repeat": ns.repeat,
           "python": platform.python_version(), "machine": platform.machine(),
           "cpu_count": __import__("os").cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "results": rows}
    out = Path(ns.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
