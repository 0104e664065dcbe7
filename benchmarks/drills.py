"""Realtime variants of the built-in fault drills (issue 5: "realtime variants run from
the benchmark command").

Runs every built-in drill (`dcmg drill NAME --mode realtime`, each in its own process
with a wall-clock limit) and writes benchmarks/results/drills.json with, per drill, the
verdict, every criterion (value, limit, pass) and the figures of its report (worst
excursion during the run, worst band after each handled fault, sharing spread after
the re-designs, detection ticks, re-design times, certified flags), the plant's
realtime statistics (deadline misses, late commands, measurement-to-command latency)
and the wall time; then prints a table.  A drill that fails, crashes or runs out of
time is recorded as such; the benchmark goes on with the next one.

In realtime the plant time is wall time (`duration` s each, 81.5 s of plant time for the
nine drills) plus the start-up of about 5-10 s per drill: a few minutes in all.
On this 2-core machine seven Python processes cannot hold 1 kHz (benchmarks/loop.py:
most commands miss their deadline and the plant holds the previous one), so the
realtime verdicts measure the system under that load; CI judges the drills in lockstep
(tests/services/test_drills.py).

Usage::

    .venv/bin/python benchmarks/drills.py [--mode realtime|lockstep] [--only link-drop,...]
                                          [--keep DIR] [--out benchmarks/results/drills.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services import drill as D  # noqa: E402
from services.options import DrillOptions, to_argv  # noqa: E402
from services.runtime import pids_with  # noqa: E402
from services.zsession import SMALL_RUNTIME, free_port  # noqa: E402


def env() -> dict:
    e = dict(os.environ, PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    e.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)
    return e


def run_one(name: str, mode: str, out: Path, limit_s: float, period: float | None = None,
            rt_priority: int = 0, execution: str | None = None) -> dict:
    """One drill in its own process; its report's figures, or what went wrong."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    opts = DrillOptions(drill=name, mode=mode, out=str(out), listen=ep, period=period,
                        rt_priority=rt_priority if mode == "realtime" else 0, execution=execution)
    cmd = [sys.executable, "-m", "services.cli", "drill", *to_argv(opts)]
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with open(out / "drill.log", "wb") as logf:
        p = subprocess.Popen(cmd, cwd=ROOT, env=env(), stdout=logf, stderr=subprocess.STDOUT,
                             start_new_session=True)
        status = None
        try:
            rc = p.wait(limit_s)
        except subprocess.TimeoutExpired:
            status = f"timed out after {limit_s:.0f} s wall"
            p.send_signal(signal.SIGTERM)  # the launcher stops its children cleanly
            try:
                rc = p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                rc = p.wait()
        finally:
            for pid in pids_with(ep):  # processes of this run's endpoint left behind
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
    wall = time.monotonic() - t0
    res: dict = {"drill": name, "mode": mode, "period_s": period, "rc": rc, "wall_s": wall, "out": str(out)}
    rp = out / "report.json"
    if not rp.exists():
        res["status"] = status or f"no report (exit code {rc}; see {out / 'drill.log'})"
        res["passed"] = False
        try:
            res["log_tail"] = (out / "drill.log").read_text(errors="replace")[-2000:]
        except OSError:
            pass
        return res
    rep = json.loads(rp.read_text())
    res["status"] = status or ("pass" if rep.get("passed") else "fail")
    res["passed"] = bool(rep.get("passed")) and status is None
    res["criteria"] = rep.get("criteria", [])
    res["figures"] = figures(rep)
    run = out / "run" / "run.json"
    if run.exists():
        pl = json.loads(run.read_text()).get("plant") or {}
        res["plant"] = {k: pl.get(k) for k in ("ticks", "N", "deadline_misses", "late_commands", "command_timeouts",
                                               "ticks_per_s", "latency_us") if k in pl}
    return res


def figures(rep: dict) -> dict:
    """The report's headline figures (None where the drill has no such figure)."""
    faults = rep.get("faults", [])
    ba = [f["band_after"] for f in faults if f.get("band_after") is not None]
    sh = [f["sharing_spread"] for f in faults if f.get("sharing_spread") is not None]  # every fault's window
    det = rep.get("detection", [])
    trig = rep.get("triggers", [])
    return {
        "band_during": (rep.get("band_during") or {}).get("max"),
        "band_after": max(ba) if ba else None,
        "sharing_after": max(sh) if sh else None,
        "sensor_noise": (rep.get("sensor_noise") or {}).get("applied"),
        "detection_ticks": [x.get("ticks") for x in det],
        "detect_to_active_s": [x.get("detect_to_active_s") for x in det],
        "detect_to_certified_active_s": [x.get("detect_to_certified_active_s") for x in det],
        "redesign_s": rep.get("redesign_s", []),  # trigger -> its first epoch active at every DG
        "certified_s": [t.get("certified_s") for t in trig],  # trigger -> a certified design active
        "redesigns": len(trig),
        "certified": [bool(t.get("certified")) for t in trig],  # each trigger ends certified
        "ticks": rep.get("ticks"),
    }


def _f(x, pct=False, nd=3):
    if x is None:
        return "-"
    if isinstance(x, list):
        return ",".join(_f(v, pct, nd) for v in x) or "-"
    if isinstance(x, bool):
        return "y" if x else "n"
    if isinstance(x, (int,)) and not pct:
        return str(x)
    if pct:
        return f"{100 * x:.2f}%" if abs(x) < 10 else ">1000%"
    return f"{x:.{nd}g}"


def _max(v):
    v = [x for x in (v or []) if x is not None]
    return max(v) if v else None


def table(results: list[dict]) -> str:
    hdr = ["drill", "execution", "result", "noise", "band during", "band after", "sharing", "det. ticks", "max re-design s",
           "certified", "deadline misses (of commands)", "wall s"]
    rows = [hdr]
    for r in results:
        f = r.get("figures") or {}
        pl = r.get("plant") or {}
        miss = pl.get("deadline_misses")
        ncmd = (pl.get("ticks") or 0) * (pl.get("N") or 1)  # one command per DG and tick
        ms = "-" if miss is None else (f"{miss} ({100 * miss / ncmd:.1f}%)" if ncmd else str(miss))
        cert = f.get("certified")
        rows.append([r["drill"], r.get("execution", "networked"), r["status"], _f(f.get("sensor_noise")), _f(f.get("band_during"), True),
                     _f(f.get("band_after"), True),
                     _f(f.get("sharing_after"), True), _f(f.get("detection_ticks")),
                     _f(_max(f.get("redesign_s")), nd=2), f"{sum(cert)}/{len(cert)}" if cert is not None else "-",
                     ms, f"{r['wall_s']:.0f}"])
    w = [max(len(str(row[i])) for row in rows) for i in range(len(hdr))]
    return "\n".join("  ".join(str(c).ljust(w[i]) for i, c in enumerate(row)) for row in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--mode", choices=["realtime", "lockstep"], default="realtime")
    ap.add_argument("--period", type=float, default=None,
                    help="control period [s] (default: each drill's own, 1e-3)")
    ap.add_argument("--execution", default="networked",
                    help="networked, converter, or both (each drill in each; docs/theory.md §14)")
    ap.add_argument("--only", default=None, help="comma-separated drill names (default: every built-in)")
    ap.add_argument("--keep", default=None, help="keep each drill's output under this directory")
    ap.add_argument("--limit", type=float, default=150.0,
                    help="wall-clock limit per drill beyond its plant duration [s]")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="realtime: SCHED_FIFO priority (as benchmarks/loop.py; 0 = normal scheduling)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "drills.json"))
    ns = ap.parse_args(argv)
    names = ns.only.split(",") if ns.only else D.builtin_names()
    base = Path(ns.keep) if ns.keep else Path(tempfile.mkdtemp(prefix="dcmg-drills-"))
    la0 = os.getloadavg()
    t0 = time.monotonic()
    results = []
    execs = ["networked", "converter"] if ns.execution == "both" else [ns.execution]
    for n in names:
        for ex in execs:
            d = D.load_drill(n)
            limit = ns.limit + (d.duration if ns.mode == "realtime" else 3.0 * d.duration)
            print(f"drill {n} ({ns.mode}, {ex}, {d.duration:g} s plant time, limit {limit:.0f} s wall) ...", flush=True)
            try:
                r = run_one(n, ns.mode, base / f"{n}-{ex}", limit, ns.period, ns.rt_priority, ex)
            except Exception as e:  # noqa: BLE001 - record it and go on with the next drill
                r = {"drill": n, "mode": ns.mode, "status": f"benchmark error: {type(e).__name__}: {e}",
                     "passed": False, "wall_s": 0.0}
            r["execution"] = ex
            results.append(r)
            print(f"  {r['status']} ({r['wall_s']:.0f} s wall)", flush=True)
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "loadavg_start": la0, "loadavg_end": os.getloadavg()},
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "mode": ns.mode, "execution": ns.execution, "period_s": ns.period,
           "rt_priority": ns.rt_priority if ns.mode == "realtime" else 0,
           "wall_s": time.monotonic() - t0,
           "passed": sum(r["passed"] for r in results), "drills": results}
    Path(ns.out).parent.mkdir(parents=True, exist_ok=True)
    Path(ns.out).write_text(json.dumps(res, indent=2))
    print()
    print(table(results))
    print(f"\n{res['passed']}/{len(results)} drills pass ({ns.mode}); {res['wall_s']:.0f} s wall; "
          f"load average {la0[0]:.1f} at start; wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
