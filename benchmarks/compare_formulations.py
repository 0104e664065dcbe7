"""Compare the `paper` and `robust` formulations on the benchmark and on 50 random grids
(N = 4..10): certified rate, gamma, number of links, solve time.  Writes
benchmarks/results/compare_formulations.json and the table in docs/formulations.md.

    .venv/bin/python benchmarks/compare_formulations.py [--n-grids 50] [--no-docs]

With --families (issue 14): the robust design (default options, local_method 'auto') on
--family-grids random grids per parameter family (dcmg_model.scenarios.FAMILIES; N = 4 + seed
mod 7), each certified and verified (codesign.verify with the nonlinear simulation: every
check); the certified-and-verified rate per family and the reason per failing grid; the
authors' 6-DG set; and the paper grid's figures with the scan (today's default) next to the
local synthesis (gamma, H-inf, transient deviation per event, sharing).  Writes
benchmarks/results/compare_families.json and the table in docs/formulations.md.

    .venv/bin/python benchmarks/compare_formulations.py --families [--family-grids 20] [--family lv24 ...]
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


def design_and_verify(sc, options=None) -> dict:
    """One robust design of sc and its verification (with the simulation): the figures."""
    from codesign.formulations import Options
    from codesign.verify import verify
    t0 = time.perf_counter()
    out = {"grid": sc.grid.name, "N": sc.grid.N, "L": sc.grid.L}
    try:
        D = Designer("robust", "soft", options or Options())
        d = D.design(sc)
        t1 = time.perf_counter()
        v, rep = verify(d, sc, simulate=True)
        loc = D.last_solution.extra["local"]
        st = rep.get("sim", {}).get("stages", [])
        out.update({
            "certified": bool(d.certificate.valid), "min_eig": d.certificate.min_eig,
            "verified": bool(rep["ok"]), "failed_checks": [k for k, ok in rep["checks"].items() if not ok],
            "local_method": loc.get("method"), "scan_failed": loc.get("scan_failed"),
            "sampled_radius": loc.get("sampled_radius"), "decay_local": loc.get("decay"),
            "K0_first": [float(x) for x in d.K0[0]], "gamma": d.global_.gamma, "hinf": v.hinf_norm,
            "max_real_eig": v.max_real_eig, "links": len(d.global_.links),
            "secondary": None if d.secondary is None else {"c": d.secondary.c, "reason": d.secondary.reason},
            "transient_dev_V": [s_["transient_dev_V"] for s_ in st[1:]],
            "max_dev_V": [s_["max_dev_V"] for s_ in st[1:]],
            "spread_integral": [s_["spread_integral"] for s_ in st[1:]],
            "spread_end": [s_["spread_end"] for s_ in st],
            "droop_inner_loop": rep.get("sim", {}).get("droop_inner_loop"),
            "design_s": t1 - t0, "time_s": time.perf_counter() - t0})
        out["reason"] = None if out["certified"] and out["verified"] else (
            "not certified" if not out["certified"] else "verify: " + ", ".join(out["failed_checks"]))
    except (DesignError, GridError) as e:
        out.update({"certified": False, "verified": False, "time_s": time.perf_counter() - t0,
                    "reason": f"{getattr(e, 'stage', 'grid')}: {getattr(e, 'reason', str(e))}"[:400],
                    "nearest": {k: v for k, v in getattr(e, "nearest", {}).items()
                                if isinstance(v, (int, float, str, type(None)))}})
    return out


def families_main(a) -> None:
    from codesign.formulations import Options
    if a.merge:  # combine the results of several runs (e.g. one process per family), then the table
        res = {"families": {}, "commit": None}
        for f in a.merge:
            r = json.loads(Path(f).read_text())
            res["families"].update(r.get("families", {}))
            for k in ("authors6", "paper", "commit"):
                if r.get(k) is not None:
                    res[k] = r[k]
        Path(a.out).with_name("compare_families.json").write_text(json.dumps(res, indent=1, default=float))
        return families_table(a, res)
    fams = a.family if a.family is not None else [f for f in scenarios.FAMILIES]
    fams = [f for f in fams if f != "none"]
    res = {"families": {}, "commit": None}
    try:
        import subprocess
        res["commit"] = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True,
                                       text=True).stdout.strip()
    except OSError:
        pass
    for fam in fams:
        lst = []
        for s_ in range(a.family_grids):
            N = 4 + s_ % 7
            r = design_and_verify(scenarios.random(N, seed=s_, family=fam))
            r["seed"] = s_
            lst.append(r)
            print(f"{fam:10s} seed {s_:2d} N {N:2d} certified={r['certified']!s:5s} verified={r['verified']!s:5s} "
                  f"local={r.get('local_method')} t={r['time_s']:.1f}s {r.get('reason') or ''}", flush=True)
        res["families"][fam] = lst
    if not a.no_extras:
        res["authors6"] = design_and_verify(scenarios.authors6())
        print("authors6", {k: res["authors6"].get(k) for k in ("certified", "verified", "local_method", "gamma",
                                                               "hinf", "reason")}, flush=True)
        res["paper"] = {"scan (today)": design_and_verify(scenarios.paper(), Options(local_method="scan")),
                        "synthesis": design_and_verify(scenarios.paper(), Options(local_method="synthesis"))}
    name = "compare_families.json" if a.family is None else f"compare_families-{'-'.join(a.family)}.json"
    out = Path(a.out).with_name(name)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1, default=float))
    if a.family is None:
        families_table(a, res)


def families_table(a, res) -> None:
    rows = ["| family | grids | certified | certified and verified | failing only consensus_earns_links_every_event "
            "| local stage (scan / synthesis) | median gamma | median design time [s] |",
            "|---|---|---|---|---|---|---|---|"]
    for fam, lst in res["families"].items():
        nc = sum(r["certified"] for r in lst)
        nv = sum(r["certified"] and r["verified"] for r in lst)
        n1 = sum(r["certified"] and r.get("failed_checks") == ["consensus_earns_links_every_event"] for r in lst)
        ns = sum(r.get("local_method") == "scan" for r in lst)
        ny = sum(r.get("local_method") == "synthesis" for r in lst)
        g = [r["gamma"] for r in lst if r["certified"]]
        t = [r.get("design_s", r["time_s"]) for r in lst]
        rows.append(f"| {fam} | {len(lst)} | {nc} | {nv} ({100 * nv / max(len(lst), 1):.0f} %) | {n1} | {ns} / {ny} | "
                    f"{statistics.median(g) if g else float('nan'):.4g} | {statistics.median(t):.2f} |")
    a6 = res.get("authors6") or {"certified": False, "verified": False, "time_s": float("nan")}
    rows.append(f"| authors6 (own load steps) | 1 | {int(a6['certified'])} | {int(a6['certified'] and a6['verified'])} | - | "
                f"{a6.get('local_method')} | {a6.get('gamma', float('nan')):.4g} | {a6.get('design_s', a6['time_s']):.2f} |")
    txt = "\n".join(rows)
    fails = [f"- {fam} seed {r['seed']} (N = {r['N']}): {r['reason']}" for fam, lst in res["families"].items()
             for r in lst if r["reason"]]
    txt += "\n\nFailing grids and their reasons:\n\n" + ("\n".join(fails) if fails else "- none")
    pr = ["", "Paper grid, today's scan next to the local synthesis (verify with the simulation):", "",
          "| local stage | certified | verified | gamma | H-inf | K0 (DG1) | transient dev. per event [V] | "
          "max dev. per event [V] | sharing spread at stage end [%] |", "|---|---|---|---|---|---|---|---|---|"]
    for k, r in (res.get("paper") or {}).items():
        if r.get("gamma") is None:
            pr.append(f"| {k} | {r['certified']} | {r['verified']} | - | - | - | - | - | {r.get('reason')} |")
            continue
        pr.append(f"| {k} | {r['certified']} | {r['verified']} | {r['gamma']:.4g} | {r['hinf']:.4g} | "
                  f"{[round(x, 3) for x in r['K0_first']]} | {[round(x, 3) for x in r['transient_dev_V']]} | "
                  f"{[round(x, 3) for x in r['max_dev_V']]} | {[round(100 * x, 3) for x in r['spread_end']]} |")
    txt += "\n" + "\n".join(pr)
    print(txt)
    if not a.no_docs:
        doc = ROOT / "docs/formulations.md"
        body = doc.read_text() if doc.exists() else ""
        start, end = "<!-- families:start -->", "<!-- families:end -->"
        block = start + f"\n(benchmarks/compare_formulations.py --families at {res['commit']})\n\n" + txt + "\n" + end
        if start in body:
            body = body[: body.index(start)] + block + body[body.index(end) + len(end):]
        else:
            body = body + "\n## Parameter families (issue 14)\n\n" + block + "\n"
        doc.write_text(body)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--n-grids", type=int, default=50)
    ap.add_argument("--families", action="store_true", help="the per-family certified-and-verified rate (issue 14)")
    ap.add_argument("--family-grids", type=int, default=20)
    ap.add_argument("--family", action="append", default=None, help="only this family (repeatable; 'none': no family)")
    ap.add_argument("--no-extras", action="store_true", help="--families without the authors' set and the paper grid")
    ap.add_argument("--merge", nargs="+", default=None, help="--families: combine these result files into the table")
    ap.add_argument("--no-docs", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/compare_formulations.json"))
    ap.add_argument("--from-json", default=None, help="re-make the table from saved results (no solving)")
    a = ap.parse_args(argv)
    warnings.filterwarnings("ignore")
    if a.families:
        families_main(a)
        return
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
