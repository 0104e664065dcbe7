"""Benchmark of the connectivity options of `dcmg up` (issue 17 item 1): what a restart-safe
topology costs in latency and lockstep speed, side by side in one run on this machine.

Options compared:

* ``peer-tcp``: two peers linked directly over TCP on 127.0.0.1 (the hand-built mesh of
  `dcmg up` before issue 17: one hop, no recovery when a peer and the endpoint it was given
  die together);
* ``peer-unix``: the same direct link over a unix socket with a stable name
  (``unixsock-stream/<path>``, the name the launcher would keep across restarts);
* ``client-router``: both processes zenoh *clients* of a router in this process (as the
  launcher's router): two hops, and a restarted process needs nothing but the router.

1. raw zenoh-python ping-pong between two processes (64-byte payloads, one round trip per
   millisecond for `--pingpong` s; the services' zenoh runtime and transport settings):
   p50/p99/max round-trip time per option;
2. lockstep ticks per second of `dcmg up --scenario paper` for `--lockstep-duration` s of
   plant time, once per `--links` option of the launcher (unix: the peer mesh over unix
   sockets, the default; tcp: the peer mesh over loopback ports; router: every child a
   client of the launcher's router), the plant's ticks/s and measurement-to-command latency.

Every figure is stored with the load average before and after it (the machine is shared:
compare within one run).  Writes benchmarks/results/mesh.json.  Usage::

    .venv/bin/python benchmarks/mesh.py [--pingpong 3] [--lockstep-duration 3]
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

from loop import env, load, ping_script  # noqa: E402
from services.zsession import free_port  # noqa: E402

PING = ping_script("""
    import sys, time, threading, json
    import numpy as np
    from services.zsession import open_session, make_config
    role, mode, listen, connect, seconds = sys.argv[1:6]
    listen = [listen] if listen != "-" else []
    cfg = make_config(mode=mode, listen=listen, connect=[connect], gossip=False)
    with open_session(cfg) as s:
        t_end = time.monotonic() + 30
        if mode == "peer":
            while len(list(s.info.peers_zid())) < 1 and time.monotonic() < t_end:
                time.sleep(0.01)
""")


def pingpong(option: str, seconds: float, tmp: Path) -> dict:
    """One ping-pong of `option` (peer-tcp, peer-unix, client-router)."""
    from contextlib import nullcontext

    from services.zsession import open_session, router_config

    if option == "client-router":
        router = f"tcp/127.0.0.1:{free_port()}"
        ctx = open_session(router_config(router))
        echo_args = ["client", "-", router]
        ping_args = ["client", "-", router]
    else:
        a = (f"tcp/127.0.0.1:{free_port()}" if option == "peer-tcp" else f"unixsock-stream/{tmp / 'echo.sock'}")
        b = (f"tcp/127.0.0.1:{free_port()}" if option == "peer-tcp" else f"unixsock-stream/{tmp / 'ping.sock'}")
        ctx = nullcontext()
        echo_args = ["peer", a, b]
        ping_args = ["peer", b, a]
    load0 = load()
    with ctx:
        echo = subprocess.Popen([sys.executable, "-c", PING, "echo", *echo_args, "0"], cwd=ROOT,
                                env=env(), stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        try:
            assert echo.stdout.readline().strip() == "ready"
            out = subprocess.run([sys.executable, "-c", PING, "ping", *ping_args, str(seconds)],
                                 cwd=ROOT, env=env(), capture_output=True, text=True, timeout=seconds + 60)
            res = json.loads(out.stdout.strip().splitlines()[-1])
            res.update({"load_before": load0, "load_after": load()})
        finally:
            try:
                echo.stdin.write("\n")
                echo.stdin.flush()
                echo.wait(10)
            except Exception:  # noqa: BLE001
                echo.kill()
    return res


def lockstep(links: str, duration: float, tmp: Path) -> dict:
    """`dcmg up --scenario paper --mode lockstep --links LINKS` for `duration` s of plant time."""
    from tests.services.conftest import write_fixture_design  # the test fixture's gains

    from dcmg_model import scenarios

    out = tmp / f"up-{links}"
    design = tmp / "design.json"
    if not design.exists():
        write_fixture_design(design, scenarios.get("paper"))
    cmd = [sys.executable, "-m", "services.launcher", "--scenario", "paper", "--design", str(design),
           "--mode", "lockstep", "--duration", str(duration), "--out", str(out),
           "--listen", f"tcp/127.0.0.1:{free_port()}", "--record", "essential", "--links", links, "-q"]
    load0 = load()
    t0 = time.perf_counter()
    p = subprocess.run(cmd, cwd=ROOT, env=env(), capture_output=True, text=True, timeout=duration * 30 + 120)
    wall = time.perf_counter() - t0
    if p.returncode != 0:
        raise RuntimeError(f"--links {links}: dcmg up exited {p.returncode}:\n{p.stderr[-3000:]}")
    run = json.loads((out / "run.json").read_text())
    plant = run["plant"]
    return {"command": f"dcmg up --scenario paper --mode lockstep --duration {duration:g} --record essential "
                       f"--links {links}",
            "ticks": plant["ticks"], "wall_s": plant["wall_s"], "ticks_per_s": plant["ticks_per_s"],
            "latency_us": plant.get("latency_us"), "launcher_wall_s": wall,
            "load_before": load0, "load_after": load()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--pingpong", type=float, default=3.0, help="ping-pong [s] at 1 kHz per option")
    ap.add_argument("--lockstep-duration", type=float, default=3.0, help="lockstep run [s] of plant time per option")
    ap.add_argument("--rounds", type=int, default=2, help="alternate the options this many times")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "mesh.json"))
    ns = ap.parse_args(argv)
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "platform": platform.platform()},
           "started": time.strftime("%Y-%m-%d %H:%M:%S"), "load_at_start": load(),
           "pingpong_rtt_us": {}, "lockstep": {}}
    with tempfile.TemporaryDirectory(prefix="dcmg-mesh-") as d:
        tmp = Path(d)
        for r in range(ns.rounds):  # alternated: a change of the machine's load hits every option
            for opt in ("peer-tcp", "peer-unix", "client-router"):
                pp = pingpong(opt, ns.pingpong, tmp)
                res["pingpong_rtt_us"].setdefault(opt, []).append(pp)
                print(f"ping-pong {opt:14s} RTT p50 {pp['p50']:5.0f} us, p99 {pp['p99']:5.0f} us, "
                      f"max {pp['max']:6.0f} us (load {pp['load_before']})", flush=True)
            if ns.lockstep_duration > 0:
                for links in ("unix", "tcp", "router"):
                    ls = lockstep(links, ns.lockstep_duration, tmp)
                    res["lockstep"].setdefault(links, []).append(ls)
                    lat = (ls["latency_us"] or {}).get("p50")
                    print(f"lockstep --links {links:6s} {ls['ticks_per_s']:6.0f} ticks/s ({ls['ticks']} ticks, "
                          f"meas-to-cmd p50 {lat} us, load {ls['load_before']})", flush=True)
    res["finished"] = time.strftime("%Y-%m-%d %H:%M:%S")
    Path(ns.out).parent.mkdir(parents=True, exist_ok=True)
    Path(ns.out).write_text(json.dumps(res, indent=2))
    print(f"wrote {ns.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
