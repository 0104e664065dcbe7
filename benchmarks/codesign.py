"""Co-design timing for N = 4, 8, 16, 32, 64 (robust, soft graph): build, solver and total
time of the first solve and of a parameter-only re-solve (same Designer, CPL scaled by 1.2:
cvxpy re-uses its DPP canonicalisation and Clarabel solves the analysis LMI once more, the
gains kept), plus the medians of repeated full designs (a fresh Designer each repeat).

    .venv/bin/python benchmarks/codesign.py [--sizes 4 8 16 32 64] [--repeat 5]
                                            [--repeat-large 1] [--limit-large 900]

N = 4 is the paper's benchmark, the others `random` grids (seed 1).  Every design size runs in a
child process (so that one size's memory or a hung solver cannot affect the next); sizes > 32
run `--repeat-large` times under a wall-clock limit of `--limit-large` seconds per size: a size
that does not finish in it is recorded as such ("timed_out") with the limit, not as a crash.
Also recorded: `uptime` load averages before and after each size (2 shared cores: the absolute
times depend on what else runs; the re-solve ratio is measured within one run), and the
CPU time of the design process (time.process_time: what the design costs on a
core of its own, whatever else runs; the wall-clock medians are the figures of the targets), the
re-check of the previous storage without any solve (`Designer.redesign(force_solve=False)`,
which the ratio does NOT use).

Writes benchmarks/results/codesign.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import time
import traceback
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def load_average() -> list[float]:
    try:
        return [float(x) for x in Path("/proc/loadavg").read_text().split()[:3]]
    except OSError:
        return list(os.getloadavg())


def scaled_cpl(sc, f=1.2):
    import msgspec
    g = sc.grid
    g2 = msgspec.structs.replace(g, dgs=[msgspec.structs.replace(d, load=msgspec.structs.replace(d.load, P=d.load.P * f))
                                         for d in g.dgs])
    return msgspec.structs.replace(sc, grid=g2)


def scenario(N: int):
    from dcmg_model import scenarios
    return scenarios.paper() if N == 4 else scenarios.random(N, seed=1)


def one_run(N: int) -> dict:
    from codesign.pipeline import Designer
    sc = scenario(N)
    D = Designer("robust", "soft")
    t0, c0 = time.perf_counter(), time.process_time()
    d = D.design(sc)
    first, first_cpu = time.perf_counter() - t0, time.process_time() - c0
    tm = dict(D.last_solution.timing)
    sc2 = scaled_cpl(sc)
    t1, c1 = time.perf_counter(), time.process_time()
    d2 = D.redesign(sc2)  # parameter-only re-solve (same topology, gains kept, one solve at least)
    re, re_cpu = time.perf_counter() - t1, time.process_time() - c1
    tm2 = dict(D.last_solution.timing)
    D.redesign(sc)  # back to the first loads (re-certified), then the no-solve re-check of +20 % CPL
    t2 = time.perf_counter()
    d3 = D.redesign(sc2, force_solve=False)
    nosolve = time.perf_counter() - t2
    return {"first_total_s": first, "first_cpu_s": first_cpu, "resolve_cpu_s": re_cpu, "first_solver_s": tm.get("solver_s", 0.0), "first_build_s": tm.get("compile_s", 0.0),
            "first_local_s": tm.get("local_s", 0.0), "first_scan_s": tm.get("scan_s", 0.0),
            "n_solves": tm.get("n_solves"),
            "resolve_total_s": re, "resolve_solver_s": tm2.get("solver_s", 0.0), "resolve_build_s": tm2.get("compile_s", 0.0),
            "resolve_n_solves": tm2.get("n_solves"),
            "recheck_nosolve_s": nosolve, "recheck_nosolve_kind": str(D.last_solution.extra.get("recertified")),
            "certified": d.certificate.valid, "min_eig": d.certificate.min_eig, "status": d.certificate.status,
            "resolve_certified": d2.certificate.valid, "recheck_certified": d3.certificate.valid,
            "gamma": d.global_.gamma, "links": len(d.global_.links), "L": sc.grid.L, "grid": sc.grid.name}


def _child(N: int, repeat: int, q):
    warnings.filterwarnings("ignore")
    try:
        for r in range(repeat):
            q.put(("run", one_run(N)))
    except BaseException as e:  # a failed design is a result: the stage and the message
        q.put(("failed", f"{type(e).__name__}: {str(e)[:300]}", traceback.format_exc()[-1500:]))
    q.put(("done",))


def one_size(N: int, repeat: int, limit: float | None) -> dict:
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(N, repeat, q), daemon=True)
    load0 = load_average()
    t0 = time.perf_counter()
    p.start()
    runs, failed, timed_out = [], None, False
    while True:
        left = None if limit is None else limit - (time.perf_counter() - t0)
        if left is not None and left <= 0:
            timed_out = True
            break
        try:
            msg = q.get(timeout=left if left is not None else 3600)
        except Exception:  # queue.Empty: the limit passed
            if not p.is_alive():
                failed = failed or f"child exited with code {p.exitcode}"
                break
            continue
        if msg[0] == "run":
            runs.append(msg[1])
            print(N, len(runs) - 1, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in msg[1].items()},
                  flush=True)
        elif msg[0] == "failed":
            failed = msg[1]
            print(N, "FAILED", msg[1], flush=True)
        else:
            break
    if timed_out and p.is_alive():
        p.kill()  # our own child, by its handle
    p.join(10)
    out = {"N": N, "repeat_requested": repeat, "repeat": len(runs), "runs": runs,
           "elapsed_s": time.perf_counter() - t0, "loadavg_before": load0, "loadavg_after": load_average()}
    if runs:
        med = lambda k: statistics.median(x[k] for x in runs)
        out.update({"L": runs[0]["L"], "grid": runs[0]["grid"],
                    "median_first_total_s": med("first_total_s"), "median_resolve_total_s": med("resolve_total_s"),
                    "median_first_solver_s": med("first_solver_s"), "median_resolve_solver_s": med("resolve_solver_s"),
                    "median_first_build_s": med("first_build_s"), "median_resolve_build_s": med("resolve_build_s"),
                    "median_first_local_s": med("first_local_s"), "median_first_scan_s": med("first_scan_s"),
                    "median_recheck_nosolve_s": med("recheck_nosolve_s"),
                    "median_first_cpu_s": med("first_cpu_s"), "median_resolve_cpu_s": med("resolve_cpu_s"),
                    "speedup_resolve_cpu": med("first_cpu_s") / max(med("resolve_cpu_s"), 1e-9),
                    "speedup_resolve": med("first_total_s") / max(med("resolve_total_s"), 1e-9),
                    "all_certified": all(x["certified"] and x["resolve_certified"] for x in runs)})
    if failed:
        out["failed"] = True
        out["reason"] = failed
    if timed_out:
        out["timed_out"] = True
        out["time_limit_s"] = limit
        out["reason"] = (f"{len(runs)} of {repeat} designs finished within the {limit:.0f} s limit"
                         + ("" if runs else ": no design at this size in bounded time"))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--sizes", type=int, nargs="+", default=[4, 8, 16, 32, 64])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--repeat-large", type=int, default=3, help="repeats for N > 32")
    ap.add_argument("--limit-large", type=float, default=900.0, help="wall-clock limit [s] per size N > 32")
    ap.add_argument("--out", default=str(ROOT / "benchmarks/results/codesign.json"))
    a = ap.parse_args(argv)
    out = {"machine_note": "2 shared cores; wall-clock times; medians over the repeats of each size; "
                           "loadavg_* = /proc/loadavg (1, 5, 15 min) before/after each size",
           "command": "benchmarks/codesign.py " + " ".join(argv if argv is not None else sys.argv[1:]),
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "loadavg_start": load_average(), "results": []}
    for N in a.sizes:
        large = N > 32
        r = one_size(N, a.repeat_large if large else a.repeat, a.limit_large if large else None)
        out["results"].append(r)
        out["loadavg_end"] = load_average()
        Path(a.out).parent.mkdir(parents=True, exist_ok=True)
        Path(a.out).write_text(json.dumps(out, indent=1))
    print(f"{'N':>3s} {'L':>3s} {'rep':>3s} {'first [s]':>9s} {'solver':>7s} {'build':>6s} {'local':>6s} "
          f"{'re-solve':>8s} {'solver':>7s} {'build':>6s} {'ratio':>6s} {'no-solve':>8s} {'links':>5s} "
          f"{'cpu 1st':>7s} {'cpu re':>6s}  load(1m) / note")
    for r in out["results"]:
        note = r.get("reason", "")
        if not r.get("runs"):
            print(f"{r['N']:3d} {'':>3s} {0:3d} {'-':>9s}  {note} (after {r['elapsed_s']:.0f} s)")
            continue
        print(f"{r['N']:3d} {r['L']:3d} {r['repeat']:3d} {r['median_first_total_s']:9.2f} {r['median_first_solver_s']:7.2f} "
              f"{r['median_first_build_s']:6.2f} {r['median_first_local_s']:6.2f} {r['median_resolve_total_s']:8.2f} "
              f"{r['median_resolve_solver_s']:7.2f} {r['median_resolve_build_s']:6.3f} {r['speedup_resolve']:6.1f} "
              f"{r['median_recheck_nosolve_s']:8.3f} {r['runs'][0]['links']:5d} "
              f"{r['median_first_cpu_s']:7.2f} {r['median_resolve_cpu_s']:6.2f}  "
              f"{r['loadavg_before'][0]:.1f}->{r['loadavg_after'][0]:.1f} {note}")


if __name__ == "__main__":
    main()
