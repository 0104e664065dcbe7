"""The streaming recorder (issue 16 item 6): its samples reach disk every half second as whole
Parquet parts, so a SIGKILL 5 s into a 10 s lockstep run loses at most the last flush, and
the launcher recovers the trace from the parts."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from .conftest import kill_leftovers


def _recorder_pid(raw: Path) -> int | None:
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"services.recorder" in cmd and str(raw).encode() in cmd:
            return int(d.name)
    return None


def _max_tick(raw: Path) -> int:
    from services import protocol as P
    from services.recorder import read_parts

    best = -1
    for _, key, data in read_parts(raw)[-400:]:
        if key.endswith("/telemetry"):
            best = max(best, P.decode(data, P.Telemetry).tick)
    return best


def test_a_killed_recorder_keeps_what_it_flushed(tmp_path):
    from services import protocol as P
    from services.recorder import PARTS, load_streams
    from services.zsession import free_port

    out = tmp_path / "up"
    raw = out / "raw"
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.launcher", "--scenario", "paper", "--duration", "10", "--out", str(out),
           "--record", "all", "--listen", ep, "--sensor-noise", "off", "--wall-timeout", "150"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    killed_at = None
    try:
        t_end = time.monotonic() + 240
        while time.monotonic() < t_end and proc.poll() is None:
            if (raw / PARTS).is_dir():
                k = _max_tick(raw)
                if k >= 5000:
                    pid = _recorder_pid(raw)
                    assert pid is not None
                    os.kill(pid, signal.SIGKILL)
                    killed_at = k
                    break
            time.sleep(0.2)
        assert killed_at is not None, "the run never reached 5 s of plant time"
        proc.wait(timeout=200)
    finally:
        if proc.poll() is None:
            proc.kill()
        kill_leftovers(ep)
    st = load_streams(raw / "streams.parquet")  # the launcher combined the parts after the kill
    ticks = sorted({m.tick for m in st["telemetry"] if not m.final})
    assert ticks[0] == 0 and ticks[-1] >= 4000, (ticks[:3], ticks[-3:], killed_at)
    # every telemetry sample of the first 4 s is there (one every 5 ticks)
    assert set(range(0, 4001, 5)) <= set(ticks)
    assert (raw / "recorder.json").exists() and not (raw / PARTS).exists()
    assert isinstance(st["truth"][0], P.TruthRow)
