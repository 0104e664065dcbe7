"""The link-drop drill across network namespaces (the compose deployment emulated: each
service on its own "host", Zenoh clients of one router over mutual TLS with the ACL;
tests/services/netns.py) next to the same drill on loopback (`dcmg drill link-drop
--mode realtime`: peers on 127.0.0.1, no TLS, no router hop), issue 16 item 9.

Per run: the verdict and criteria of the standard judge (services/drill_judge.py), the
detection time of the dropped link [plant ticks], the re-design times [s wall] (trigger ->
first epoch active at every DG; detection -> the certified re-design without the link
active), and the plant's measurement -> command latency (p50, p99, from its realtime
statistics, plant_stats.json), deadline misses and ticks per second; the machine's load
average before each run.  Both modes by default: realtime (wall-clock paced, as compose
runs it) and lockstep (the plant waits for every command: the detection and the latency
without the deadline misses of a loaded machine).  Writes benchmarks/results/netns_deploy.json
and prints the side-by-side table.  Needs root (ip netns); about two minutes.

Usage::

    sudo .venv/bin/python benchmarks/netns_deploy.py [--modes realtime,lockstep] [--rt-priority P]
                                                     [--out benchmarks/results/netns_deploy.json] [--keep DIR]

In realtime the figures measure the machine as much as the system: on the 2 shared cores
of CI the ten processes (and the router) cannot hold 1 kHz when other jobs run (see
docs/drills.md, "Realtime variants"); the load average is recorded with each run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from drills import figures as drill_figures  # noqa: E402  (benchmarks/drills.py)
from services.zsession import SMALL_RUNTIME, free_port  # noqa: E402
from tests.services import netns as N  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results" / "netns_deploy.json"
DRILL = "link-drop"


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def figures(out: Path, rc: int, wall: float, where: str) -> dict:
    """The figures of one drill run from its report.json and run/plant_stats.json."""
    rep_path = out / "report.json"
    row: dict = {"where": where, "rc": rc, "wall_s": round(wall, 2), "out": str(out)}
    if not rep_path.exists():
        row.update(passed=False, error=f"no report.json (exit {rc}); see {out}/drill.log")
        return row
    rep = json.loads(rep_path.read_text())
    f = drill_figures(rep)
    lost = [t for t in rep.get("triggers", []) if str(t.get("reason", "")).startswith("lost links")]
    row.update(passed=bool(rep.get("passed")), mode=rep.get("mode"),
               failed=[c["name"] for c in rep.get("criteria", []) if not c["pass"]],
               criteria=rep.get("criteria", []),
               detection_ticks=f["detection_ticks"],
               redesign_s=f["redesign_s"],  # every trigger -> its first epoch active at every DG
               lost_link_redesign_s=[t.get("react_s") for t in lost],  # the dropped link's trigger
               detect_to_certified_active_s=f["detect_to_certified_active_s"],
               band_during=f["band_during"], ticks=f["ticks"])
    ps = out / "run" / "plant_stats.json"
    if ps.exists():
        st = json.loads(ps.read_text())
        lat = st.get("latency_us") or {}
        row["plant"] = {"ticks": st.get("ticks"), "ticks_per_s": st.get("ticks_per_s"),
                        "deadline_misses": st.get("deadline_misses"), "late_commands": st.get("late_commands"),
                        "commands_expected": st.get("commands_expected"),
                        "latency_p50_us": lat.get("p50"), "latency_p99_us": lat.get("p99"),
                        "latency_max_us": lat.get("max")}
    return row


def run_loopback(work: Path, mode: str, rt_priority: int = 0) -> dict:
    """`dcmg drill link-drop --mode MODE` on loopback (a free port), in its own process."""
    out = work / f"loopback-{mode}"
    out.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, "-m", "services.drill", DRILL, "--mode", mode, "--out", str(out),
            "--listen", f"tcp/127.0.0.1:{free_port()}"]
    if rt_priority and mode == "realtime":
        argv += ["--rt-priority", str(rt_priority)]
    env = {k: v for k, v in os.environ.items() if not k.startswith(("DCMG_ZENOH", "DCMG_IDENTITY"))}
    env.update(PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    env.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)
    load = _load()
    t0 = time.monotonic()
    with open(out / "drill.log", "wb") as log:
        try:
            rc = subprocess.run(argv, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                                timeout=300).returncode
        except subprocess.TimeoutExpired:
            rc = -9
    row = figures(out, rc, time.monotonic() - t0, "loopback")
    row["loadavg_before"] = load
    row["command"] = "dcmg drill " + " ".join(argv[3:])
    return row


def run_netns(work: Path, mode: str, rt_priority: int = 0, dep: "N.Deployment | None" = None) -> dict:
    """The drill from the `launcher` host against the deployment in namespaces (its own lab
    and router unless `dep`, a running Deployment's, is given)."""
    extra = ["--rt-priority", str(rt_priority)] if rt_priority and mode == "realtime" else []
    if dep is not None:
        return _netns_drill(dep, work, mode, extra)
    with N.Lab() as lab:
        dep = N.Deployment(lab, work / "deployment")
        router = dep.start("router")
        dep.wait_healthy("router", proc=router)
        row = _netns_drill(dep, work, mode, extra)
        lab.stop(router)
    return row


def _netns_drill(dep: "N.Deployment", work: Path, mode: str, extra: list[str]) -> dict:
    out = work / f"netns-{mode}"
    load = _load()
    rc, wall = N.run_drill(dep, DRILL, out, mode, *extra)
    row = figures(out, rc, wall, "namespaces")
    row["loadavg_before"] = load
    row["command"] = ("ip netns exec <launcher> dcmg drill " + " ".join(
        a if not a.startswith(("controller/", "manager=", "plant=", "recorder=")) else a.split("=")[0] + "=..."
        for a in N.drill_argv(dep, DRILL, out, mode, *extra)[3:]))
    return row


def _v(x, nd=3):
    if x is None:
        return "-"
    if isinstance(x, list):
        return ",".join(_v(v, nd) for v in x) or "-"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def table(rows: list[dict]) -> str:
    """The side-by-side table (one column per run)."""
    def plant(r, k):
        return (r.get("plant") or {}).get(k)

    lines = [("", *[f"{r['where']} ({r.get('mode') or '?'})" for r in rows]),
             ("verdict", *["PASS" if r.get("passed") else "FAIL" for r in rows]),
             ("detection [ticks]", *[_v(r.get("detection_ticks")) for r in rows]),
             ("re-design, lost link [s]", *[_v(r.get("lost_link_redesign_s")) for r in rows]),
             ("detect -> certified active [s]", *[_v(r.get("detect_to_certified_active_s")) for r in rows]),
             ("loop latency p50 [us]", *[_v(plant(r, "latency_p50_us"), 4) for r in rows]),
             ("loop latency p99 [us]", *[_v(plant(r, "latency_p99_us"), 4) for r in rows]),
             ("deadline misses", *[f"{_v(plant(r, 'deadline_misses'))}/{_v(plant(r, 'commands_expected'))}"
                                   for r in rows]),
             ("ticks/s", *[_v(plant(r, "ticks_per_s"), 4) for r in rows]),
             ("load avg before", *[_v((r.get("loadavg_before") or [None])[0]) for r in rows]),
             ("wall [s]", *[_v(r.get("wall_s")) for r in rows])]
    w = [max(len(str(ln[i])) for ln in lines) for i in range(len(lines[0]))]
    return "\n".join("  ".join(str(c).ljust(w[i]) for i, c in enumerate(ln)).rstrip() for ln in lines)


def run(work: Path, modes=("realtime",), rt_priority: int = 0, dep=None) -> dict:
    """Per mode both runs, namespaces first; the result document (what the JSON file holds)."""
    t0 = time.strftime("%Y-%m-%d %H:%M:%S")
    rows = []
    for mode in modes:
        rows += [run_netns(work, mode, rt_priority, dep), run_loopback(work, mode, rt_priority)]
    return {"drill": DRILL, "modes": list(modes), "rt_priority": rt_priority, "started": t0,
            "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                        "loadavg_end": _load()},
            "namespaces": "every service in its own network namespace on a private bridge (10.231.0.0/24), "
                          "Zenoh clients of the router over mutual TLS with the ACL (docker/compose.yaml "
                          "emulated, tests/services/netns.py)",
            "loopback": "dcmg drill on 127.0.0.1: peers, no TLS, no router",
            "runs": rows, "table": table(rows).splitlines()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--modes", default="realtime,lockstep",
                   help="comma list of realtime, lockstep (default both: lockstep's figures do not "
                        "depend on the machine keeping up with 1 kHz)")
    p.add_argument("--rt-priority", type=int, default=0, help="SCHED_FIFO for plant and controllers (realtime)")
    p.add_argument("--out", default=str(RESULTS))
    p.add_argument("--keep", default=None, help="keep the runs' directories here")
    a = p.parse_args(argv)
    ok, why = N.available()
    if not ok:
        print(f"netns_deploy: {why}", file=sys.stderr)
        return 2
    N.remove_stale()
    work = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="dcmg-netns-bench-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        modes = [m.strip() for m in a.modes.split(",") if m.strip()]
        bad = [m for m in modes if m not in ("realtime", "lockstep")]
        if bad or not modes:
            print(f"netns_deploy: --modes {a.modes!r}: realtime and/or lockstep", file=sys.stderr)
            return 2
        doc = run(work, modes, a.rt_priority)
    finally:
        if not a.keep:
            shutil.rmtree(work, ignore_errors=True)
    if not a.keep:
        for r in doc["runs"]:
            r.pop("out", None)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(doc, indent=2) + "\n")
    print(table(doc["runs"]))
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
