"""Simultaneous restarts (issue 17 item 1): processes killed at the same tick and started again
at the same tick, in lockstep, over real zenoh sessions between real processes on loopback.

* two controllers, ten runs in a row (DCMG_RESTART_RUNS, default 10; short drills): every run
  completes, every tick is recorded, both processes are back (their commands reach the plant
  again), and no tick after their return is as slow as the controllers' peer timeout;
* the manager and two controllers together (the manager with --resume): the same checks.

What makes it hold by construction (docs/protocol.md "Sessions"): every child keeps its
endpoint for the run (a unix socket the launcher owns), each pair of children is linked by
the later one, which zenoh keeps reconnecting, and a lockstep wait waits only for a peer whose
liveliness token it sees over that link."""

from __future__ import annotations

import json
import os

import numpy as np

from services import drill as D
from services.drill_files import Criteria, Drill, ProcessFault
from dcmg_model.schema import LoadEvent

from .conftest import kill_leftovers

PEER_TIMEOUT = 0.5  # [s] the controllers' default (ControllerOptions.peer_timeout)
NO_CRITERIA = Criteria(band_during=None, band_after=None, sharing_after=None, redesign_s=None)


def _drill(name: str, procs: list[str], duration: float = 2.5, kill: float = 0.3,
           back: float = 0.6) -> Drill:
    """`procs` killed at `kill` and started again at `back` [s], a load step while they are away."""
    return Drill(name=name, scenario="paper", duration=duration, keep_scenario_events=False,
                 faults=[ProcessFault(t=kill, process=p, restart_at=back) for p in procs],
                 events=[LoadEvent(t=0.5 * (kill + back), dg="DG2", part="I", scale=0.5)],
                 criteria=NO_CRITERIA)


def _run_and_check(d: Drill, out, procs: list[str]) -> dict:
    """One run of drill `d`; asserts what the issue's acceptance asks; returns its figures."""
    from services.zsession import free_port

    n_ticks = int(round(d.duration / d.period)) + 1
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, out, listen=ep, wall_timeout=60)
    finally:
        kill_leftovers(ep)
    run = out / "run"
    assert rep["launcher_rc"] == 0, (out, [c for c in rep.get("criteria", []) if not c["pass"]])
    assert rep["ticks"]["recorded"] == rep["ticks"]["trace_rows"] == n_ticks and rep["ticks"]["contiguous"], \
        (out, rep["ticks"])
    kills = [e for e in rep["injector"] if str(e.get("what", "")).startswith("killed ")]
    assert sorted(e["what"] for e in kills) == sorted(f"killed {p}" for p in procs), kills
    # killed at the same tick, started again at the same tick (the Injector's plant tick)
    assert len({e["tick"] for e in kills}) == 1 and len({e.get("restart_tick") for e in kills}) == 1, kills
    backs = [e.get("back_tick") for e in kills]
    assert None not in backs, kills  # every restarted process declared its token again
    stamps = np.load(run / "plant_stats.stamp_ns.npy")
    back = max(backs)
    after = np.diff(stamps[back:]) * 1e-9
    assert after.size > 100, (back, after.size)  # the run went on well after the return
    slowest = float(after.max())
    assert slowest < PEER_TIMEOUT, (out, back, slowest)
    # the restarted controllers control their DGs again: each answered the ticks after its
    # return (the plant waited for none of them in vain: no command timeout)
    plant = json.loads((run / "plant_stats.json").read_text())
    assert plant["timeouts"] == 0, plant.get("counters")
    rec = json.loads((run / "raw" / "recorder.json").read_text())
    for p in procs:
        if p.startswith("controller/"):
            got = rec["logs"][p.split("/")[1]]["command_ticks"]
            assert got >= n_ticks - back, (p, got, n_ticks - back)
    return {"back_ticks": backs, "kill_tick": kills[0]["tick"], "restart_tick": kills[0]["restart_tick"],
            "slowest_tick_after_s": slowest, "ticks": n_ticks, "wall_s": rep["wall_s"]}


def test_two_controllers_killed_and_restarted_at_once(tmp_path):
    runs = int(os.environ.get("DCMG_RESTART_RUNS", "10"))
    procs = ["controller/0", "controller/2"]
    d = _drill("two-kill", procs)
    figures = [{"run": n, **_run_and_check(d, tmp_path / f"run{n}", procs)} for n in range(runs)]
    (tmp_path / "restarts.json").write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures))


def test_manager_and_controllers_restarted_together(tmp_path):
    procs = ["manager", "controller/1", "controller/3"]
    d = _drill("manager-and-two", procs, duration=3.0)
    fig = _run_and_check(d, tmp_path / "run", procs)
    print(json.dumps(fig))
