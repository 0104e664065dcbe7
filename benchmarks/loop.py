"""Benchmark of the control loop over Zenoh (issue 4).

In one run, on this machine:

1. raw zenoh-python ping-pong: two processes in the services' own topology (a router
   in this process, two peers linked directly as `dcmg up` links its children, the
   services' zenoh runtime settings), 64-byte payloads, one round trip per millisecond
   for `--pingpong` seconds; p50/p99/max round-trip time; once at normal priority and
   once with both processes under SCHED_FIFO `--rt-priority` (as the realtime run);
2. lockstep ticks per second of `dcmg up` for the `paper` scenario (N = 4) and a
   random grid with N = 16 (the whole system: plant, N controllers, manager,
   recorder), with the time from a load step to the new configs being active at
   every DG (the manager's trigger-to-last-ack time);
3. realtime at 1 kHz for `--duration` seconds (default 60) of the `paper` grid with
   its load sequence, plant and controllers under SCHED_FIFO priority `--rt-priority`
   (`dcmg up --rt-priority`; 0: normal scheduling): measurement-to-command latency
   p50/p99/max (plant clock, publication of a measurement to the arrival of the command
   of that tick), deadline misses (commands not in by the next tick), and the ratio of
   the p99 latency to the ping-pong p99 under the same scheduling; then the same at
   normal priority (`--normal-duration` s) and at 500 Hz (`--slow-duration` s).

Every figure is stored with the load average of the machine before and after its run
(the machine is shared: compare within one run).

Writes benchmarks/results/loop.json.  Usage::

    .venv/bin/python benchmarks/loop.py [--duration 60] [--quick]

Designs: the co-design (`codesign.pipeline.design`) when it certifies the grid,
else the test fixture gains of tests/services/conftest.py (stated in the output).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.zsession import SMALL_RUNTIME, free_port  # noqa: E402

# the two ends of a 1 kHz ping-pong after the session is open (as `s`, the peer linked): the
# echo answers every ping; the pinger times `seconds` of them (benchmarks/mesh.py uses it too)
PING_ENDS = """
if role == "echo":
    pub = s.declare_publisher("bench/pong", express=True)
    sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload))
    print("ready", flush=True)
    sys.stdin.readline()
else:
    pub = s.declare_publisher("bench/ping", express=True)
    ev = threading.Event()
    sub = s.declare_subscriber("bench/pong", lambda smp: ev.set())
    for _ in range(400):  # until the echo answers
        ev.clear(); pub.put(b"x" * 64)
        if ev.wait(0.05):
            break
    rtt = []
    n = int(float(seconds) * 1000)
    t0 = time.monotonic()
    for k in range(n):
        target = t0 + k * 1e-3
        d = target - time.monotonic()
        if d > 0:
            time.sleep(d)
        ev.clear()
        a = time.monotonic_ns()
        pub.put(b"x" * 64)
        if ev.wait(1.0):
            rtt.append(time.monotonic_ns() - a)
    r = np.array(rtt) / 1e3
    print(json.dumps({"n": int(r.size), "lost": n - int(r.size), "p50": float(np.percentile(r, 50)),
                      "p99": float(np.percentile(r, 99)), "max": float(r.max()),
                      "mean": float(r.mean())}), flush=True)
"""


def ping_script(head: str) -> str:
    """A ping-pong process: `head` opens the session `s` (its lines at the top level, ending
    in the `with open_session(...) as s:` line), then PING_ENDS inside it."""
    return textwrap.dedent(head) + textwrap.indent(PING_ENDS, "    ")


PING = ping_script("""
    import sys, time, threading, json
    import numpy as np
    from services.zsession import open_session, peer_config
    import os
    role, router, me, other, seconds = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4], float(sys.argv[5])
    prio = int(sys.argv[6]) if len(sys.argv) > 6 else 0
    if prio:  # before the session: zenoh's threads inherit it (as the services do)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    with open_session(peer_config(router, me, [other])) as s:
        t_end = time.monotonic() + 30
        while len(list(s.info.peers_zid())) < 1 and time.monotonic() < t_end:
            time.sleep(0.01)
""")



def env() -> dict:
    e = dict(os.environ, PYTHONUNBUFFERED="1")
    e.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)
    return e


def load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def pingpong(seconds: float, prio: int = 0) -> dict:
    from services.zsession import open_session, router_config

    router = f"tcp/127.0.0.1:{free_port()}"
    a, b = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    load0 = load()
    with open_session(router_config(router)):
        echo = subprocess.Popen([sys.executable, "-c", PING, "echo", router, a, b, "0", str(prio)], cwd=ROOT,
                                env=env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert echo.stdout.readline().strip() == "ready"
            out = subprocess.run([sys.executable, "-c", PING, "ping", router, b, a, str(seconds), str(prio)],
                                 cwd=ROOT, env=env(), capture_output=True, text=True,
                                 timeout=seconds + 60)
            res = json.loads(out.stdout.strip().splitlines()[-1])
            res.update({"rt_priority": prio, "load_before": load0, "load_after": load()})
        finally:
            try:
                echo.stdin.write("\n")
                echo.stdin.flush()
                echo.wait(10)
            except Exception:  # noqa: BLE001
                echo.kill()
    return res


def design_for(scenario_args: list[str], path: Path) -> str:
    """A design.json for the grid: the co-design if it certifies, else fixture gains."""
    from dcmg_model import scenarios

    if scenario_args[1] == "random":
        sc = scenarios.get("random", N=int(scenario_args[3]), seed=int(scenario_args[5]))
    else:
        sc = scenarios.get(scenario_args[1])
    try:
        import msgspec

        from codesign.pipeline import design

        d = design(sc)
        if d.certificate.valid:
            path.write_bytes(msgspec.json.encode(d))
            return "codesign (robust, soft), certified"
        why = f"co-design not certified ({d.certificate.status})"
    except Exception as e:  # noqa: BLE001
        why = f"co-design failed ({type(e).__name__}: {str(e).splitlines()[0][:120]})"
    from tests.services.conftest import write_fixture_design  # test fixture gains

    write_fixture_design(path, sc)
    return f"fixture gains (tests/services/conftest.py); {why}"


def up(tmp: Path, name: str, scenario_args: list[str], mode: str, duration: float,
       extra: list[str] = ()) -> dict:
    out = tmp / name
    design = tmp / f"{name}.design.json"
    src = design_for(scenario_args, design)
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.launcher", *scenario_args, "--design", str(design),
           "--mode", mode, "--duration", str(duration), "--out", str(out), "--listen", ep,
           "--record", "essential", *extra]
    t0 = time.perf_counter()
    load0 = load()
    p = subprocess.run(cmd, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=duration * 20 + 300)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"{name}: dcmg up exited {p.returncode}:\n{p.stderr[-3000:]}")
    run = json.loads((out / "run.json").read_text())
    plant = run["plant"]
    man = run.get("manager", {})
    rec = json.loads((out / "raw" / "recorder.json").read_text())
    reconf = [r["all_active_s"] for r in man.get("reconfigs", []) if r.get("all_active_s") is not None]
    load_reconf = [r["all_active_s"] for r in man.get("reconfigs", [])
                   if "load" in r["reason"] and r.get("all_active_s") is not None]
    return {
        "command": " ".join(["dcmg up", *scenario_args, "--mode", mode, "--duration", str(duration),
                             "--record", "essential", *extra]),
        "design": src, "N": plant["N"], "ticks": plant["ticks"], "wall_s": plant["wall_s"],
        "ticks_per_s": plant["ticks_per_s"], "deadline_misses": plant["deadline_misses"],
        "deadline_miss_rate": plant["deadline_misses"] / max(1, plant["commands_expected"]),
        "late_commands": plant["late_commands"], "step_overruns": plant["step_overruns"],
        "timeouts": plant["timeouts"], "latency_us": plant["latency_us"],
        "slip_s": plant.get("slip_s"), "period_s": plant["period_s"],
        "rt_priority": plant.get("rt_priority", 0),
        "recorded_ticks": rec["ticks"],
        # the recorder's completeness checks of the batched streams (docs/protocol.md)
        "recorded": {"truth": rec.get("truth"),
                     "logs": {d: {k: v for k, v in lg.items() if k in ("commands", "shares", "missing_logs", "final")}
                              for d, lg in (rec.get("logs") or {}).items()}},
        "reconfigs": len(man.get("reconfigs", [])),
        "reconfig_active_s": {"max": max(reconf) if reconf else None,
                              "load_steps_max": max(load_reconf) if load_reconf else None,
                              "all": reconf},
        "launcher_wall_s": wall,
        "load_before": load0, "load_after": load(),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0, help="realtime run [s] (default 60)")
    ap.add_argument("--lockstep-duration", type=float, default=10.0, help="lockstep N = 4 [s] of plant time")
    ap.add_argument("--lockstep-duration-16", type=float, default=3.0, help="lockstep N = 16 [s] of plant time")
    ap.add_argument("--rt-priority", type=int, default=10,
                    help="SCHED_FIFO priority of plant and controllers in the realtime runs and of the "
                         "ping-pong it is compared with (0: normal scheduling)")
    ap.add_argument("--normal-duration", type=float, default=20.0,
                    help="an extra realtime run at normal priority [s]; 0 to skip")
    ap.add_argument("--slow-duration", type=float, default=20.0,
                    help="an extra realtime run at 500 Hz (2 ms period) [s]; 0 to skip")
    ap.add_argument("--pingpong", type=float, default=20.0, help="ping-pong [s] at 1 kHz")
    ap.add_argument("--quick", action="store_true", help="short runs (smoke test)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "loop.json"))
    ns = ap.parse_args(argv)
    if ns.quick:
        ns.duration, ns.lockstep_duration, ns.pingpong = 3.0, 2.0, 3.0
        ns.lockstep_duration_16, ns.slow_duration, ns.normal_duration = 1.0, 0.0, 0.0
    prio = ns.rt_priority
    rt = ["--rt-priority", str(prio)] if prio else []
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "platform": platform.platform()},
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "load_at_start": load()}
    with tempfile.TemporaryDirectory(prefix="dcmg-loop-") as d:
        tmp = Path(d)
        print("ping-pong ...", flush=True)
        res["pingpong_rtt_us"] = pp = pingpong(ns.pingpong)
        print(f"  RTT p50 {pp['p50']:.0f} us, p99 {pp['p99']:.0f} us, max {pp['max']:.0f} us "
              f"(load {pp['load_before']})", flush=True)
        pp_rt = pp
        if prio:
            res["pingpong_rtt_us_rt"] = pp_rt = pingpong(ns.pingpong, prio)
            print(f"  SCHED_FIFO {prio}: RTT p50 {pp_rt['p50']:.0f} us, p99 {pp_rt['p99']:.0f} us, "
                  f"max {pp_rt['max']:.0f} us", flush=True)
        res["lockstep"] = {}
        for name, sargs, dur in (("N4", ["--scenario", "paper"], ns.lockstep_duration),
                                 ("N16", ["--scenario", "random", "--n", "16", "--seed", "0"],
                                  ns.lockstep_duration_16)):
            print(f"lockstep {name} ...", flush=True)
            r = up(tmp, f"lockstep-{name}", sargs, "lockstep", dur)
            res["lockstep"][name] = r
            print(f"  {r['ticks_per_s']:.0f} ticks/s ({r['ticks']} ticks), load-step reconfig "
                  f"active at all DGs in {r['reconfig_active_s']['load_steps_max']} s "
                  f"(load {r['load_before']})", flush=True)

        def realtime(key, label, dur, extra, ref):
            print(f"realtime {label}, {dur:g} s ...", flush=True)
            r = up(tmp, f"realtime-{key}", ["--scenario", "paper"], "realtime", dur, extra)
            r["pingpong_p99_us"] = ref["p99"]
            r["p99_over_pingpong_p99"] = r["latency_us"]["p99"] / ref["p99"]
            res[key] = r
            print(f"  latency p50 {r['latency_us']['p50']:.0f} us, p99 {r['latency_us']['p99']:.0f} us, "
                  f"max {r['latency_us']['max']:.0f} us; misses {r['deadline_misses']} "
                  f"({100 * r['deadline_miss_rate']:.3f} %); p99 / ping-pong p99 = "
                  f"{r['p99_over_pingpong_p99']:.2f}; plant overruns {r['step_overruns']} "
                  f"(load {r['load_before']})", flush=True)

        realtime("realtime", f"1 kHz (SCHED_FIFO {prio})" if prio else "1 kHz", ns.duration, rt, pp_rt)
        if prio and ns.normal_duration > 0:
            realtime("realtime_normal_priority", "1 kHz, normal priority", ns.normal_duration, [], pp)
        if ns.slow_duration > 0:
            realtime("realtime_500Hz", "500 Hz (2 ms)", ns.slow_duration, ["--period", "0.002", *rt], pp_rt)
    acc = {
        "lockstep_N4_ticks_per_s >= 1000": res["lockstep"]["N4"]["ticks_per_s"] >= 1000,
        "realtime_deadline_misses <= 0.1 %": res["realtime"]["deadline_miss_rate"] <= 1e-3,
        "realtime_p99 <= 3 x pingpong_p99": res["realtime"]["p99_over_pingpong_p99"] <= 3.0,
        "load-step configs active at all DGs within 1 s (N=4)": all(
            (x["reconfig_active_s"]["load_steps_max"] or 99) <= 1.0
            for x in (res["lockstep"]["N4"], res["realtime"])),
    }
    res["acceptance"] = acc
    res["load_at_end"] = load()
    Path(ns.out).parent.mkdir(parents=True, exist_ok=True)
    Path(ns.out).write_text(json.dumps(res, indent=2))
    print(json.dumps(acc, indent=2))
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
