"""Soak run (issue 17 item 5) and the recorder's memory over a long realtime run (issue 16).

`dcmg drill` of a generated drill file runs the whole system in realtime for `--minutes`
(default 30), in the converter execution by default (`--execution`: the local law in the
emulated converters at 10 kHz, the network part - shares, consensus, secondary layer,
set-points - at the control period `--period`, default 5 ms; networked: the whole law per
1 ms tick) with, every `--every` seconds (default 60), a load change (half of one
DG's constant-current load switched on or off through a 100 ms soft start, the DG rotating)
and, shifted by half a period, a link fault of 20 s (10 % loss on every link, or a delay of
2 ms + up to 3 ms of jitter on every link - at least one control period each - alternating); the control path under SCHED_FIFO
`--rt-priority` (default 10; 0 = normal scheduling).  While it runs, the resident set size
(RSS, /proc/<pid>/status VmRSS) of every process of the run is sampled every `--sample`
seconds.  Reported (printed and written to `--out`, default benchmarks/results/soak.json, or
soak_<minutes>min.json when --minutes is not 30):

* missed deadlines: commands not in by the next tick / commands expected (the plant's count);
* every process's RSS over time while the plant runs and its growth after the first minute,
  (max RSS after 60 s - RSS at 60 s) / RSS at 60 s; apart, each process's peak after the
  plant's end (the recorder combining its parts, the launcher's trace, the drill's judge);
* re-designs (the manager's reconfigurations) and the drill's verdict per criterion;
* every tick in the trace: the recorder's distinct ticks against the plant's ticks, and the
  truth batches' completeness (recorder.json).

    .venv/bin/python benchmarks/soak.py [--minutes 30] [--every 60] [--rt-priority 10] [--execution converter]
    .venv/bin/python benchmarks/soak.py --minutes 5 --faults off   # the recorder's memory, quiet grid

The drill file is written next to the results (`<out>.drill.toml`), so a run can be replayed
with `dcmg drill FILE --mode realtime`.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAGE = os.sysconf("SC_PAGE_SIZE")


DELAY_S, JITTER_S = 2e-3, 3e-3  # the link delay fault: 2 ms + up to 3 ms of jitter (plant time)


def delay_ticks(period: float) -> tuple[int, int]:
    """(delay, jitter) of the link delay fault in control periods: DELAY_S and JITTER_S, at least one
    period each (a fault is stated in plant time, not in ticks: 2 + 3 ticks at the converter's
    5 ms were 10-25 ms, beyond the paper design's delay margin of 15.3 ms, docs/theory.md section 14)."""
    return max(1, int(round(DELAY_S / period))), max(1, int(round(JITTER_S / period)))


def drill_toml(minutes: float, every: float, faults: bool, grid: str = "paper", n_dg: int = 4,
               period: float = 1e-3) -> str:
    """The soak drill: periodic load changes and (with `faults`) periodic link faults."""
    T = 60.0 * minutes
    dt, jt = delay_ticks(period)
    lines = [f'name = "soak-{minutes:g}min"',
             f'description = "Soak: {minutes:g} min realtime, a load change every {every:g} s'
             + (', a 20 s link fault (loss / delay, alternating) half a period later"' if faults else '"'),
             f'scenario = "{grid}"', f"duration = {T:g}", "keep_scenario_events = false", "sensor_noise = true", ""]
    k, t = 0, every
    while t < T - every / 2:
        dg = k % n_dg
        on = (k // n_dg) % 2 == 0  # half of each DG's nominal I load on, then (next round) off again
        lines += ["[[events]]", 'kind = "load"', f"t = {t:g}", f'dg = "DG{dg + 1}"', 'part = "I"',
                  f"scale = {0.5 if on else 0.0}", "ramp = 0.1", ""]
        tf = t + every / 2
        if faults and tf + 20.0 < T:
            if k % 2 == 0:
                lines += ["[[faults]]", 'type = "link"', f"t = {tf:g}", 'kind = "loss"', "dst = -1", "src = -1",
                          "p = 0.1", f"until = {tf + 20.0:g}", f"seed = {k}", ""]
            else:
                lines += ["[[faults]]", 'type = "link"', f"t = {tf:g}", 'kind = "delay"', "dst = -1", "src = -1",
                          f"delay_ticks = {dt}", f"jitter_ticks = {jt}", f"until = {tf + 20.0:g}", f"seed = {k}", ""]
        k += 1
        t += every
    lines += ["[criteria]", "band_during = 0.05", "band_after = 0.01", "after_s = 1.0", "sharing_after = 0.02",
              "certified = true", ""]
    return "\n".join(lines)


def _children(root: int) -> dict[int, str]:
    """{pid: role} of the processes below `root` (the drill's children), by their command line."""
    kids: dict[int, list[int]] = {}
    cmd: dict[int, list[str]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat[stat.rindex(")") + 2:].split()[1])
            cmd[int(d.name)] = (d / "cmdline").read_bytes().decode(errors="replace").split("\0")
        except (OSError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = {}, [root]
    while todo:
        p = todo.pop()
        for c in kids.get(p, []):
            todo.append(c)
            out[c] = _role(cmd.get(c, []))
    out[root] = "launcher"
    return {p: r for p, r in out.items() if r}


def _role(argv: list[str]) -> str:
    for i, a in enumerate(argv):
        if a.startswith("services."):
            name = a.split(".", 1)[1]
            if name == "controller" and "--dg" in argv:
                return f"controller/{argv[argv.index('--dg') + 1]}"
            return name
    return ""


def _rss_mb(pid: int) -> float | None:
    try:
        for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
            if ln.startswith("VmRSS:"):
                return int(ln.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def growth(series: list[tuple[float, float]], after: float = 60.0) -> dict:
    """RSS at `after` s, its max later, and the growth (max later - at) / at."""
    later = [(t, m) for t, m in series if t >= after]
    if not later:
        return {"at_1min_mb": None, "max_after_mb": None, "growth": None}
    base = later[0][1]
    top = max(m for _, m in later)
    return {"at_1min_mb": round(base, 1), "max_after_mb": round(top, 1), "end_mb": round(later[-1][1], 1),
            "growth": (top - base) / base}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--every", type=float, default=60.0, help="[s] between load changes (default 60)")
    ap.add_argument("--faults", choices=["on", "off"], default="on", help="periodic link faults (default on)")
    ap.add_argument("--rt-priority", type=int, default=10, help="SCHED_FIFO priority of the control path (default 10)")
    ap.add_argument("--execution", choices=["converter", "networked"], default="converter",
                    help="where the law runs (default converter: the local law in the converters at "
                         "--primary-period, the network part at --period)")
    ap.add_argument("--period", type=float, default=None,
                    help="[s] the control period (default 5 ms converter - the secondary period of "
                         "benchmarks/executions.py -, 1 ms networked)")
    ap.add_argument("--primary-period", type=float, default=1e-4,
                    help="[s] converter: the firmware's period (default 0.1 ms: 10 kHz)")
    ap.add_argument("--sample", type=float, default=5.0, help="[s] between RSS samples (default 5)")
    ap.add_argument("--out", default=None)
    ns = ap.parse_args(argv)
    default = "soak.json" if ns.minutes == 30 and ns.faults == "on" else f"soak_{ns.minutes:g}min" + (
        "" if ns.faults == "on" else "_quiet") + ".json"
    out = Path(ns.out) if ns.out else ROOT / "benchmarks" / "results" / default
    out.parent.mkdir(parents=True, exist_ok=True)
    drill = out.with_suffix(".drill.toml")
    period = ns.period if ns.period is not None else (5e-3 if ns.execution == "converter" else 1e-3)
    drill.write_text(drill_toml(ns.minutes, ns.every, ns.faults == "on", period=period))
    run_dir = Path(os.environ.get("DCMG_SOAK_DIR", "/tmp")) / f"dcmg-soak-{os.getpid()}"
    M = max(1, int(round(period / ns.primary_period))) if ns.execution == "converter" else 1
    cmd = [sys.executable, "-m", "services.drill", str(drill), "--mode", "realtime", "--out", str(run_dir),
           "--rt-priority", str(ns.rt_priority), "--execution", ns.execution, "--period", f"{period:g}",
           "--primary-steps", str(M)]
    print("$", " ".join(cmd), flush=True)
    t0 = time.monotonic()
    load0 = os.getloadavg()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    rss: dict[str, list[tuple[float, float]]] = {}  # while the plant runs
    rss_stop: dict[str, float] = {}  # the peak of each process after the plant's end (combine, trace, judge)
    next_print = 0.0
    plant_seen = plant_done = False
    try:
        while proc.poll() is None:
            t = time.monotonic() - t0
            kids = _children(proc.pid)
            if "plant" in kids.values():
                plant_seen = True
            elif plant_seen:
                plant_done = True
            for pid, role in kids.items():
                m = _rss_mb(pid)
                if m is None:
                    continue
                if plant_done:
                    rss_stop[role] = max(rss_stop.get(role, 0.0), round(m, 2))
                else:
                    rss.setdefault(role, []).append((round(t, 1), round(m, 2)))
            if t >= next_print:
                print(f"  {t:7.0f} s  " + "  ".join(f"{r} {s[-1][1]:.0f}" for r, s in sorted(rss.items()) if s)
                      + " MB", flush=True)
                next_print = t + 60.0
            time.sleep(ns.sample)
        log = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
    wall = time.monotonic() - t0
    print(log[-2000:])
    runj = json.loads((run_dir / "run" / "run.json").read_text())
    plant = runj.get("plant") or {}  # missing when the run was aborted (wall-clock limit)
    if not plant:
        print("the plant's statistics are missing (run aborted?): see", run_dir / "run" / "logs")
        plant = {"ticks": 0, "deadline_misses": None, "commands_expected": 0, "latency_us": {}, "step_overruns": None}
    rec = json.loads((run_dir / "run" / "raw" / "recorder.json").read_text())
    rep = json.loads((run_dir / "report.json").read_text())
    man = runj.get("manager", {})
    grow = {r: growth(s) for r, s in sorted(rss.items())}
    res = {
        "command": " ".join(["benchmarks/soak.py", *(argv if argv is not None else sys.argv[1:])]),
        "drill_file": str(drill.relative_to(ROOT)) if drill.is_relative_to(ROOT) else str(drill),
        "minutes": ns.minutes, "rt_priority": ns.rt_priority, "faults": ns.faults, "wall_s": round(wall, 1),
        "execution": ns.execution, "period_s": period, "primary_steps": M,
        "load_before": load0, "load_after": os.getloadavg(), "drill_rc": proc.returncode,
        "ticks": plant["ticks"], "deadline_misses": plant["deadline_misses"],
        "commands_expected": plant["commands_expected"],
        "deadline_miss_rate": (plant["deadline_misses"] / max(1, plant["commands_expected"])
                               if plant["deadline_misses"] is not None else None),
        "latency_us": plant["latency_us"], "step_overruns": plant["step_overruns"],
        "recorded_ticks": rec["ticks"], "truth": rec.get("truth"),
        "every_tick_recorded": bool(rec.get("truth", {}).get("contiguous")) and rec["ticks"] >= plant["ticks"],
        "redesigns": len(man.get("reconfigs", [])),
        "drill_passed": rep.get("passed"),
        "criteria": [{k: c.get(k) for k in ("name", "pass", "value")} for c in rep.get("criteria", [])],
        "rss_growth_after_1min": grow,  # while the plant runs
        "rss_peak_after_run_mb": rss_stop,  # the launcher's trace and the judge, the recorder's combine
        "rss_mb": rss,
    }
    acc = {"deadline misses <= 0.1 %": res["deadline_miss_rate"] is not None and res["deadline_miss_rate"] <= 1e-3,
           "RSS growth < 10 % after the first minute (every process)":
               all(g["growth"] is not None and g["growth"] < 0.10 for r, g in grow.items() if r != "launcher"),
           "every tick recorded": res["every_tick_recorded"]}
    res["acceptance"] = acc
    out.write_text(json.dumps(res, indent=1))
    print(f"soak {ns.minutes:g} min, {ns.execution} at {period * 1e3:g} ms (M = {M}), SCHED_FIFO {ns.rt_priority}: "
          f"{plant['ticks']} ticks, deadline misses "
          f"{plant['deadline_misses']} of {plant['commands_expected']} ({100 * (res['deadline_miss_rate'] or 0):.4f} %), "
          f"p99 latency {plant['latency_us'].get('p99', float('nan')):.0f} us, re-designs {res['redesigns']}, "
          f"recorded ticks {rec['ticks']}, drill {'PASS' if res['drill_passed'] else 'FAIL'}")
    for r, g in grow.items():
        if g["growth"] is not None:
            print(f"  {r:<14} RSS at 1 min {g['at_1min_mb']:7.1f} MB, max after {g['max_after_mb']:7.1f} MB, "
                  f"growth {100 * g['growth']:5.1f} %; peak after the run {rss_stop.get(r, float('nan')):7.1f} MB")
    print(json.dumps(acc, indent=1))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
