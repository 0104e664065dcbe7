"""Fixtures of the service tests: real OS processes and real zenoh sessions on 127.0.0.1.

Every test gets its own free port; every process started is stopped in a finally
block (SIGINT to the launcher, then SIGKILL of anything left whose command line
names the test's endpoint)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from services.runtime import pids_with
from services.zsession import free_port

ROOT = Path(__file__).resolve().parents[2]


def fixture_gains(grid):
    """TEST FIXTURE gains, not a product design: pole-placed local PI (omega = 600 rad/s)
    and consensus k_ij = +1 V per A/kW on the physical lines (both directions);
    the closed loop of the paper grid is stable with them (slowest mode about -1.1 1/s)."""
    from dcmg_model.model import local_pi_gains

    K0 = local_pi_gains(grid, omega=600.0)
    k = np.zeros((grid.N, grid.N))
    for a, b in grid.endpoints():
        k[a, b] = k[b, a] = 1.0
    return K0, k


def write_fixture_design(path: Path, scenario=None) -> Path:
    from dcmg_model import scenarios
    from dcmg_model.equilibrium import operating_point
    from codesign.artifact import fixture_design, save_design

    sc = scenario or scenarios.paper()
    K0, k = fixture_gains(sc.grid)
    save_design(fixture_design(sc.grid, K0, k, operating_point(sc.grid)), path)
    return path


@pytest.fixture
def design_file(tmp_path) -> Path:
    return write_fixture_design(tmp_path / "design.json")


_pids_with = pids_with  # services.runtime.pids_with (the name the tests use)


def leftover(endpoint: str) -> list[int]:
    """PIDs of live processes whose command line names `endpoint` (zombies excluded)."""
    pids = []
    for pid in _pids_with(endpoint):
        try:
            state = Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0]
        except OSError:
            continue
        if state != "Z":
            pids.append(pid)
    return pids


def kill_pids(pids) -> list[int]:
    """SIGKILL each pid (one already gone is skipped); the pids."""
    pids = list(pids)
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return pids


def kill_leftovers(endpoint: str) -> list[int]:
    return kill_pids(leftover(endpoint))


ENV = dict(os.environ, PYTHONUNBUFFERED="1")


@contextmanager
def launcher(tmp_path: Path, *args: str, name: str = "run"):
    """Start `python -m services.launcher` on a free port; yield (proc, endpoint, out)."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    out = tmp_path / name
    log = open(tmp_path / f"{name}.launcher.log", "wb")
    p = subprocess.Popen([sys.executable, "-m", "services.launcher", "--listen", ep, "--out", str(out),
                          "--start-timeout", "40", *args], stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=ENV)
    try:
        yield p, ep, out
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        log.close()
        kill_leftovers(ep)


def launcher_log(tmp_path: Path, name: str = "run") -> str:
    return (tmp_path / f"{name}.launcher.log").read_text(errors="replace")


def wait_for(pred, timeout: float, what: str, step: float = 0.02):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
