"""Honest overload (issue 13 item 3): a run that cannot keep up, or whose trace misses ticks,
says so and exits non-zero with its figures; a run never lasts beyond its limit; run.json's
figures of every run (execution, N, deadline_miss_rate, primary_overruns, trace_complete,
trace_ticks_missing)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from services import launcher as L
from services.runtime import pids_with
from services.zsession import free_port

from .conftest import ENV, ROOT, kill_leftovers, write_fixture_design


def test_trace_gaps_named():
    assert L.trace_gaps(np.arange(10), 10) == []
    assert L.trace_gaps(np.array([0, 1, 2, 5, 6, 9]), 12) == [(3, 4), (7, 8), (10, 11)]
    assert L.trace_gaps(np.array([], np.int64), 3) == [(0, 2)]
    assert L.gaps_text([(3, 4), (7, 7)], 1e-3) == "ticks 3..4 (t = 0.003..0.004 s), tick 7 (t = 0.007 s)"
    assert L.gaps_text([(a, a) for a in range(0, 10, 2)], 1e-3, limit=2).endswith("and 3 more gaps")


def test_run_limits():
    loop, hard = L.run_limit("realtime", 10.0, None)
    assert hard <= 10.0 + L.OVERRUN_S and loop < hard  # the stop fits in what is left
    assert L.run_limit("realtime", 10.0, 1000.0) == (loop, hard)  # a drill's long limit never lengthens it
    loop2, hard2 = L.run_limit("realtime", 10.0, 5.0)
    assert loop2 == 5.0 and hard2 < hard
    assert L.run_limit("lockstep", 4.0, None)[0] == L.lockstep_wall_limit(4.0) == 102.0


def test_behind_judged_on_slip_and_misses():
    assert not L.Behind.judge(0.1, 10, 40000)[0]
    assert L.Behind.judge(0.6, 0, 40000)[0]  # the schedule slipped
    bad, fig = L.Behind.judge(0.0, 4000, 40000)  # 10 % of the commands late
    assert bad and fig["deadline_miss_rate"] == pytest.approx(0.1)
    b = L.Behind()
    assert b.update({"t": 1.0, "slip_s": 0.0, "deadline_misses": 0, "commands_expected": 4000}, 0.0, 1.0) is None
    line = b.update({"t": 1.0, "slip_s": 2.5, "deadline_misses": 900, "commands_expected": 4000}, 1.0, 3.5)
    assert b.behind and "falling behind" in line and "slipped 2.50 s" in line and "(22.5 %)" in line
    assert b.update({"t": 1.1, "slip_s": 2.6}, 1.5, 3.6) is None  # at most every BEHIND_EVERY_S


def _up(tmp_path, *args, timeout=240):
    design = write_fixture_design(tmp_path / "design.json")
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "up"
    cmd = [sys.executable, "-m", "services.launcher", "--scenario", "paper", "--design", str(design),
           "--out", str(out), "--listen", ep, "--record", "essential", "--sensor-noise", "off", *args]
    return cmd, ep, out


def test_realtime_run_that_falls_behind_says_so_and_exits_non_zero(tmp_path):
    """A realtime run at 10 kHz (0.1 ms period) cannot keep up on this machine: it says so while
    it runs, exits non-zero with the figures, and ends within duration + start-up + 30 s."""
    cmd, ep, out = _up(tmp_path, "--mode", "realtime", "--period", "1e-4", "--duration", "1.5")
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=240)
    finally:
        kill_leftovers(ep)
    wall = time.monotonic() - t0
    assert (out / "run.json").exists(), (p.returncode, p.stderr[-4000:])
    run = json.loads((out / "run.json").read_text())
    assert p.returncode == 1, p.stderr[-3000:]
    assert "realtime run falling behind" in p.stderr  # while it ran
    assert "realtime run fell behind" in p.stderr and "deadline misses" in p.stderr  # the figures at the end
    assert run["behind"]["behind"] and run["execution"] == "networked" and run["N"] == 4
    assert run["primary_overruns"] == 0 and 0.0 <= run["deadline_miss_rate"] <= 1.0
    assert run["behind"]["slip_s"] > L.BEHIND_SLIP_S or run["deadline_miss_rate"] > L.BEHIND_MISS_RATE
    assert wall < run["startup_s"] + 1.5 + L.OVERRUN_S + 5.0, (wall, run["startup_s"])  # + the design, python


def test_recorder_killed_mid_run_exits_non_zero_and_names_the_gap(tmp_path):
    cmd, ep, out = _up(tmp_path, "--mode", "lockstep", "--duration", "4")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        parts = out / "raw" / "streams.parts"
        t_end = time.monotonic() + 180
        while time.monotonic() < t_end and len(list(parts.glob("part-*.parquet"))) < 3 and proc.poll() is None:
            time.sleep(0.05)  # the recorder has flushed ~1 s of the run
        rec = [pid for pid in pids_with(ep) if "services.recorder" in open(f"/proc/{pid}/cmdline").read()]
        assert len(rec) == 1 and proc.poll() is None, (rec, proc.poll())
        import os

        os.kill(rec[0], signal.SIGKILL)
        stdout, stderr = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_leftovers(ep)
    run = json.loads((out / "run.json").read_text())
    assert proc.returncode == 1, stderr[-3000:]
    n = 4001
    assert run["trace_complete"] is False and 0 < run["trace_ticks_missing"] < n, run.get("trace_gaps")
    (a, b), *_ = run["trace_gaps"]
    assert b == n - 1 and a == n - run["trace_ticks_missing"] and a == run["trace_ticks"]  # the tail after the kill
    assert f"the trace misses {run['trace_ticks_missing']} of {n} ticks: ticks {a}..{b}" in stderr, stderr[-3000:]
    assert run["execution"] == "networked" and run["deadline_miss_rate"] == 0.0  # lockstep misses nothing
