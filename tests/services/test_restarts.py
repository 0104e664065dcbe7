"""Simultaneous restarts (issue 17 item 1): two controllers killed at the same tick and started
again at the same tick, several runs in a row in lockstep (DCMG_RESTART_RUNS, default 3; the
issue's acceptance run sets 10): every run completes with every tick recorded, both
processes back, and no tick after their return slower than the controllers' peer timeout."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from services import drill as D
from services.drill_files import Criteria, Drill, ProcessFault
from dcmg_model.schema import LoadEvent

from .conftest import kill_leftovers

PEER_TIMEOUT = 0.5  # [s] the controllers' default (ControllerOptions.peer_timeout)


def _drill() -> Drill:
    return Drill(name="two-kill", scenario="paper", duration=6.0, keep_scenario_events=False,
                 faults=[ProcessFault(t=0.5, process="controller/0", restart_at=2.0),
                         ProcessFault(t=0.5, process="controller/2", restart_at=2.0)],
                 events=[LoadEvent(t=1.2, dg="DG2", part="I", scale=0.5)],
                 criteria=Criteria(band_during=None, band_after=None, sharing_after=None, redesign_s=None))


def test_two_controllers_killed_and_restarted_at_once(tmp_path):
    from services.zsession import free_port

    runs = int(os.environ.get("DCMG_RESTART_RUNS", "3"))
    d = _drill()
    n_ticks = int(round(d.duration / d.period)) + 1
    figures = []
    for n in range(runs):
        ep = f"tcp/127.0.0.1:{free_port()}"
        out = tmp_path / f"run{n}"
        try:
            rep = D.run_drill(d, out, listen=ep, wall_timeout=120)
        finally:
            kill_leftovers(ep)
        assert rep["launcher_rc"] == 0, (n, rep.get("criteria"))
        assert rep["ticks"]["recorded"] == rep["ticks"]["trace_rows"] == n_ticks and rep["ticks"]["contiguous"], n
        backs = [r["back_tick"] for r in rep["restarts"]]
        assert len(backs) == 2 and None not in backs, rep["restarts"]
        stamps = np.load(out / "run" / "plant_stats.stamp_ns.npy")
        after = np.diff(stamps[max(backs):]) * 1e-9
        figures.append({"run": n, "back_ticks": backs, "slowest_tick_after_s": float(after.max())})
        assert after.max() < PEER_TIMEOUT, (n, float(after.max()))
    (tmp_path / "restarts.json").write_text(json.dumps(figures, indent=1))
    print(json.dumps(figures))
