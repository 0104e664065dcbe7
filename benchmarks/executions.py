"""Benchmark of the two executions of the law (issue 13 item 4): networked and converter.

In one run, on this machine, side by side (the machine is shared: compare within a run):

1. the raw zenoh ping-pong of the services' topology (benchmarks/loop.py `pingpong`), at
   normal priority and under SCHED_FIFO `--rt-priority`;
2. lockstep `dcmg up` of random grids N = 4, 16, 64 (seed 0) in both executions: plant
   seconds per wall second and ticks per second;
3. realtime `dcmg up` of the same grids in both executions at normal priority and under
   `--rt-priority`: `deadline_miss_rate` (commands not in by the next tick / expected),
   step overruns (the plant itself late), the measurement-to-command latency, whether the
   trace is complete (the recorder's ticks against the plant's), and every process's peak
   RSS (sampled from /proc every second; the largest of each role).

The converter execution runs at the secondary period `--secondary-period` (default 5 ms:
within the `paper` design's margins of `dcmg verify --execution converter`, 10.7 ms for
the period and 15.3 ms for the delay; docs/theory.md §14) with a 10 kHz primary rate
(`--primary-steps` = period / 0.1 ms); the networked one at 1 ms (its law is designed for
it: at 3 ms its sampled loop is unstable).

Writes benchmarks/results/executions.json.  Usage::

    .venv/bin/python benchmarks/executions.py [--duration 60] [--short 15] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from loop import design_for, env, load, pingpong  # noqa: E402
from soak import _children, _rss_mb  # noqa: E402

from services.zsession import free_port  # noqa: E402


def run_up(tmp: Path, name: str, N: int, execution: str, mode: str, duration: float, period: float,
           primary_steps: int, prio: int) -> dict:
    out = tmp / name
    sargs = ["--scenario", "paper"] if N == 4 else ["--scenario", "random", "--n", str(N), "--seed", "0"]
    design = tmp / f"design-N{N}.json"
    if not design.exists():
        if N == 4:  # the paper grid: its co-design
            (tmp / f"design-N{N}.src").write_text(design_for(sargs, design))
        else:  # random grids: the test fixture gains (the co-design's secondary stage takes minutes
            # and gigabytes at N = 16: an open point of issue 14); the loop's timing is what is measured
            from dcmg_model import scenarios
            from tests.services.conftest import write_fixture_design

            write_fixture_design(design, scenarios.get("random", N=N, seed=0))
            (tmp / f"design-N{N}.src").write_text("fixture gains (tests/services/conftest.py)")
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.launcher", *sargs, "--design", str(design), "--mode", mode,
           "--duration", str(duration), "--out", str(out), "--listen", ep, "--record", "essential",
           "--execution", execution, "--period", str(period), "--primary-steps", str(primary_steps), "-q",
           *(["--rt-priority", str(prio)] if prio else [])]
    load0 = load()
    t0 = time.perf_counter()
    p = subprocess.Popen(cmd, cwd=ROOT, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak: dict[str, float] = {}
    deadline = t0 + duration * 30 + 300
    while p.poll() is None and time.perf_counter() < deadline:
        for pid, role in _children(p.pid).items():
            m = _rss_mb(pid)
            if m is not None:
                r = role.split("/")[0]  # the largest controller stands for them all
                peak[r] = max(peak.get(r, 0.0), round(m, 1))
        time.sleep(1.0)
    if p.poll() is None:
        p.kill()
    so, se = p.communicate()
    wall = time.perf_counter() - t0
    res = {"command": " ".join(["dcmg up", *cmd[3:]]), "N": N, "execution": execution, "mode": mode,
           "period_s": period, "primary_steps": primary_steps, "rt_priority": prio, "exit": p.returncode,
           "launcher_wall_s": round(wall, 1), "design": (tmp / f"design-N{N}.src").read_text(),
           "load_before": load0, "load_after": load(), "peak_rss_mb": peak}
    try:
        run = json.loads((out / "run.json").read_text())
        pl = run["plant"]
        rec = json.loads((out / "raw" / "recorder.json").read_text())
    except (OSError, ValueError, KeyError) as e:
        res["error"] = f"{type(e).__name__}: {e}; stderr: {se[-1500:]}"
        return res
    n_exp = int(round(duration / period)) + 1
    res.update({
        "ticks": pl["ticks"], "wall_s": pl["wall_s"], "ticks_per_s": pl["ticks_per_s"],
        "plant_s_per_wall_s": (pl["ticks"] - 1) * period / pl["wall_s"] if pl["wall_s"] else None,
        "deadline_misses": pl["deadline_misses"],
        "deadline_miss_rate": pl["deadline_misses"] / max(1, pl["commands_expected"]),
        "late_commands": pl["late_commands"], "step_overruns": pl["step_overruns"], "slip_s": pl.get("slip_s"),
        "latency_us": pl["latency_us"], "recorded_ticks": rec.get("ticks"),
        "trace_complete": rec.get("ticks") == n_exp == pl["ticks"], "expected_ticks": n_exp,
    })
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="[s] realtime runs judged by the acceptance "
                    "(converter N = 16 and 64 at normal priority)")
    ap.add_argument("--short", type=float, default=15.0, help="[s] the other realtime runs")
    ap.add_argument("--lockstep", type=float, default=5.0, help="[s] plant time of the lockstep runs")
    ap.add_argument("--secondary-period", type=float, default=0.005, help="[s] the converter execution's period")
    ap.add_argument("--primary-period", type=float, default=1e-4, help="[s] the converters' primary period")
    ap.add_argument("--rt-priority", type=int, default=10, help="SCHED_FIFO priority of the rt runs (0: none)")
    ap.add_argument("--sizes", default="4,16,64", help="grid sizes N")
    ap.add_argument("--pingpong", type=float, default=10.0, help="[s] of ping-pong")
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "executions.json"))
    ns = ap.parse_args(argv)
    if ns.quick:
        ns.duration, ns.short, ns.lockstep, ns.pingpong, ns.sizes = 3.0, 2.0, 1.0, 2.0, "4"
    sizes = [int(x) for x in ns.sizes.split(",")]
    M = max(1, int(round(ns.secondary_period / ns.primary_period)))
    cfg = {"networked": (1e-3, 1), "converter": (ns.secondary_period, M)}
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "platform": platform.platform()},
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "load_at_start": load(), "config": {
               k: {"period_s": v[0], "primary_steps": v[1]} for k, v in cfg.items()}, "runs": {}}
    with tempfile.TemporaryDirectory(prefix="dcmg-exec-") as d:
        tmp = Path(d)
        print("ping-pong ...", flush=True)
        res["pingpong_rtt_us"] = pingpong(ns.pingpong)
        if ns.rt_priority:
            res["pingpong_rtt_us_rt"] = pingpong(ns.pingpong, ns.rt_priority)
        for N in sizes:
            for ex, (period, m) in cfg.items():
                cells = [("lockstep", 0, ns.lockstep), ("realtime", 0, ns.duration if ex == "converter" and N >= 16
                                                         else ns.short)]
                if ns.rt_priority:
                    cells.append(("realtime", ns.rt_priority, ns.short))
                for mode, prio, dur in cells:
                    key = f"{ex}-N{N}-{mode}" + (f"-rt{prio}" if prio else "")
                    print(f"{key} ({dur:g} s) ...", flush=True)
                    r = run_up(tmp, key, N, ex, mode, dur, period, m, prio)
                    res["runs"][key] = r
                    if "error" in r:
                        print(f"  error: {r['error'][:300]}", flush=True)
                        continue
                    print(f"  exit {r['exit']}: {r['ticks_per_s']:.0f} ticks/s ({r['plant_s_per_wall_s']:.2f} x real "
                          f"time), misses {100 * r['deadline_miss_rate']:.3f} %, overruns {r['step_overruns']}, "
                          f"trace complete {r['trace_complete']}, latency p99 {r['latency_us'].get('p99', 0):.0f} us, "
                          f"peak RSS {max(r['peak_rss_mb'].values(), default=0):.0f} MB (load {r['load_before']})",
                          flush=True)
    runs = res["runs"]

    def fig(key, f):
        r = runs.get(key)
        return None if r is None or "error" in r else r.get(f)

    acc = {}
    if 16 in sizes:
        acc["converter N=16 realtime normal priority: deadline_miss_rate <= 0.1 % and trace complete"] = (
            (fig("converter-N16-realtime", "deadline_miss_rate") or 1) <= 1e-3
            and bool(fig("converter-N16-realtime", "trace_complete")))
    if 64 in sizes:
        acc["converter N=64 realtime normal priority: deadline_miss_rate <= 1 %"] = (
            (fig("converter-N64-realtime", "deadline_miss_rate") or 1) <= 1e-2)
        acc["converter N=64 lockstep >= 1x real time"] = (fig("converter-N64-lockstep", "plant_s_per_wall_s") or 0) >= 1.0
    res["acceptance"] = acc
    res["load_at_end"] = load()
    Path(ns.out).parent.mkdir(parents=True, exist_ok=True)
    Path(ns.out).write_text(json.dumps(res, indent=2))
    print(json.dumps(acc, indent=2))
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
