"""Compare the `paper` and `robust` formulations on the benchmark and on 50 random grids
(N = 4..10): certified rate, gamma, number of links, solve time.  Writes
benchmarks/results/compare_formulations.json and the table in docs/formulations.md.

    .venv/bin/python benchmarks/compare_formulations.py [--n-grids 50] [--no-docs]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from codesign.errormodel import DesignError  # noqa: E402
from codesign.pipeline import Designer  # noqa: E402
from dcmg_model import scenarios  # noqa: E402
from dcmg_model.schema import GridError  # noqa: E402


def grids(n_grids: int):
    out = [("paper", scenarios.paper())]
    for s in range(n_grids):
        N = 4 + s % 7  # N = 4..10
        out.append((f"random-N{N}-s{s}", scenarios.random(N, seed=s)))
    return out


def run_one(form: str, graph: str, sc):
    from codesign.formulations import Options
    t0 = time.perf_counter()
    try:
        name, _, structure = form.partition(":")
        d = Designer(name, graph, Options(structure=structure or None)).design(sc)
        ok = d.certificate.valid
        return {"certified": bool(ok), "gamma": d.global_.gamma, "links": len(d.global_.links),
                "min_eig": d.certificate.min_eig, "time_s": time.perf_counter() - t0,
                "max_abs_k": float(np.max(np.abs(d.k))) if d.k.size else 0.0, "reason": None if ok else "W not > 0"}
    except (DesignError, GridError) as e:
        return {"certified": False, "gamma": None, "links": None, "time_s": time.perf_counter() - t0,
                "reason": f"{getattr(e, 'stage', 'grid')}: {getattr(e, 'reason', str(e))}"[:300],
                "nearest": {k: v for k, v in getattr(e, "nearest", {}).items()
                            if k in ("t_max_of_DWD", "line_minor_ratio_max", "R_l_C_t_min", "nu_abs_max")}}


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-grids", type=int, default=50)
    ap.add_argument("--no-docs", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/compare_formulations.json"))
    ap.add_argument("--from-json", default=None, help="re-make the table from saved results (no solving)")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    res = {}
    if a.from_json:
        res = json.loads(Path(a.from_json).read_text())
    for name, sc in ([] if a.from_json else grids(a.n_grids)):
        for form in ("paper", "paper:full", "robust"):
            for graph in ("soft", "hard"):
                r = run_one(form, graph, sc)
                r.update({"grid": name, "N": sc.grid.N, "L": sc.grid.L})
                res.setdefault(f"{form}/{graph}", []).append(r)
                print(f"{name:18s} {form:6s} {graph:4s} cert={r['certified']!s:5s} gamma={r['gamma']} "
                      f"links={r['links']} t={r['time_s']:.2f}s {r.get('reason') or ''}", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(res, indent=1))
    rows = []
    for key, lst in res.items():
        bench = lst[0]
        rnd = lst[1:]
        cert = [r for r in rnd if r["certified"]]
        med = lambda xs: statistics.median(xs) if xs else float("nan")
        rows.append((key, bench, len(cert), len(rnd), med([r["gamma"] for r in cert]),
                     med([r["links"] for r in cert]), med([r["time_s"] for r in rnd])))
    table = ["| formulation/graph | benchmark certified | benchmark gamma | benchmark links | random certified "
             "| median gamma (certified) | median links | median solve time [s] |",
             "|---|---|---|---|---|---|---|---|"]
    for key, b, nc, nr, g, l, t in rows:
        table.append(f"| {key} | {b['certified']} | {b['gamma'] if b['gamma'] is None else round(b['gamma'], 1)} | "
                     f"{b['links']} | {nc}/{nr} ({100 * nc / max(nr, 1):.0f} %) | {g:.1f} | {l} | {t:.2f} |")
    import re
    reasons = {}
    for key, lst in res.items():
        for r in lst:
            if not r["certified"]:
                why = re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", (r.get("reason") or ""))[:140]
                reasons.setdefault(key, {}).setdefault(why, []).append(r["grid"])
    tstar = {k: [r.get("nearest", {}).get("t_max_of_DWD") for r in lst if r.get("nearest", {}).get("t_max_of_DWD") is not None]
             for k, lst in res.items()}
    txt = "\n".join(table)
    for k, v in tstar.items():
        if v:
            txt += f"\n\n{k}: phase-1 t* of D W D >= t I over its grids: {min(v):.4g} .. {max(v):.4g} (must be > 0)"
    print(txt)
    if not a.no_docs:
        doc = ROOT / "docs/formulations.md"
        body = doc.read_text() if doc.exists() else ""
        start, end = "<!-- table:start -->", "<!-- table:end -->"
        block = start + "\n" + txt + "\n\nFailure reasons (first 120 characters, grids):\n\n" + "\n".join(
            f"- {k}: {why} -- {len(g)} grid(s): {', '.join(g[:6])}{' ...' if len(g) > 6 else ''}"
            for k, d in reasons.items() for why, g in d.items()) + "\n" + end
        if start in body:
            body = body[: body.index(start)] + block + body[body.index(end) + len(end):]
        else:
            body = body + "\n" + block + "\n"
        doc.write_text(body)


if __name__ == "__main__":
    main()
