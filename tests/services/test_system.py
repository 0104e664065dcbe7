"""The whole system as real OS processes over real zenoh sessions on 127.0.0.1.

(a) a lockstep run of `paper` equals the offline sample-and-hold simulation with the
    same design to 1e-6 relative on every state, with the sensors' noise on (the same
    counter-based noise, dcmg_model/sensors.py) and off;
(b) a load step makes the manager re-design, every DG switches within 1 s, and
    current sharing comes back;
(c) a reconfiguration changes a controller's subscriptions: it stops receiving a
    removed peer's shares;
(d) a killed controller is seen by the manager through liveliness;
(e) malformed payloads on every subscribed key are counted and dropped while the
    services keep running.

The gains are test fixtures (tests/services/conftest.py), not a product design."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import numpy as np
import pytest

from services import protocol as P
from services.manager import LOST_AFTER_S
from services.zsession import client_config, open_session

from .conftest import launcher, launcher_log, leftover, wait_for

V = P.SCHEMA_VERSION


class Watch:
    """A test-side session that keeps the latest Status of every process."""

    def __init__(self, session, grid="paper"):
        self.keys = P.Keys(grid)
        self.status: dict[str, P.Status] = {}
        self.lock = threading.Lock()
        self.sub = session.declare_subscriber(f"{self.keys.base}/status/**", self._on)

    def _on(self, sample):
        try:
            m = P.decode(sample.payload.to_bytes(), P.Status)
        except P.ProtocolError:
            return
        with self.lock:
            self.status[m.role if m.dg < 0 else f"{m.role}/{m.dg}"] = m

    def get(self, name):
        with self.lock:
            return self.status.get(name)


def _offline(design_path, duration, noise="on", execution="networked"):
    from dcmg_model import scenarios
    from dcmg_model.sensors import SensorModel
    from dcmg_model.simulate import simulate, trace_columns
    from codesign.artifact import load_design

    sc = scenarios.paper()
    sc.duration = duration
    sc.events = [e for e in sc.events if e.t <= duration]
    law = load_design(design_path).law(sc.grid)
    sens = SensorModel.for_grid(sc.grid, noise == "on", 0)  # the plant's default seed
    return trace_columns(simulate(sc, law, control_period=1e-3, sensors=sens, execution=execution,
                                  primary_steps=10 if execution == "converter" else 1))


@pytest.mark.parametrize("noise,execution", [("on", "networked"), ("off", "networked"), ("on", "converter")])
def test_a_lockstep_equals_offline_zoh(tmp_path, design_file, noise, execution):
    """Both executions (docs/theory.md "Two executions"): the converter one with its firmware
    at 10 primary periods per control period on the converters' own noisy readings."""
    dur = 1.5  # the constant-current loads are added at 1 s
    with launcher(tmp_path, "--scenario", "paper", "--design", str(design_file), "--duration", str(dur),
                  "--no-redesign", "--sensor-noise", noise, "--execution", execution) as (p, ep, out):
        rc = p.wait(90)
    assert rc == 0, launcher_log(tmp_path)
    import pandas as pd

    tr = pd.read_parquet(out / "trace.parquet")
    off = _offline(design_file, dur, noise, execution)
    if execution == "converter":  # the control: the networked execution is not what ran
        other = _offline(design_file, dur, noise, "networked")
        assert np.max(np.abs(tr["V_DG1"].to_numpy() - other["V_DG1"])) > 1e-4
    if noise == "on":  # the control: the noiseless offline run is not what the noisy plant did
        quiet = _offline(design_file, dur, "off")
        assert np.max(np.abs(tr["V_DG1"].to_numpy() - quiet["V_DG1"])) > 1e-4
    assert len(tr) == off["t"].size == 1501
    np.testing.assert_allclose(tr["t"].to_numpy(), off["t"], rtol=0, atol=1e-12)
    states = [c for c in off if c.split("_")[0] in ("V", "I", "v", "u") and c != "t"]
    assert len(states) == 3 * 4 + 4 + 4  # V, I_t, v per DG, I per line, u per DG
    worst = 0.0
    for c in states:
        a, b = tr[c].to_numpy(), off[c]
        scale = np.maximum(np.abs(b), 1e-6 * np.max(np.abs(b)))  # relative, per sample
        rel = np.max(np.abs(a - b) / scale)
        worst = max(worst, rel)
        assert rel <= 1e-6, f"{c}: relative difference {rel:.3g}"
    print(f"lockstep vs offline ({execution}), sensor noise {noise}: worst relative difference {worst:.3g}")
    # the run really moved: the load step changed the currents by more than the tolerance
    assert np.ptp(tr["I_t_DG1"]) > 1.0
    stats = json.loads((out / "plant_stats.json").read_text())
    assert stats["ticks"] == 1501 and stats["timeouts"] == 0 and stats["sensors"]["noise"] == noise
    run = json.loads((out / "run.json").read_text())
    assert all(rc == 0 for rc in run["children"].values()), run["children"]
    assert not leftover(ep)


def test_b_load_step_redesign(tmp_path, design_file):
    # sensor noise off: the instantaneous spread at the stage end is what is judged here (the
    # manager's re-design path from measured, noiseless currents); with the noise on, the
    # fixture gains put a ripple of several % on the instantaneous currents, and the drills
    # judge sharing on 100 ms means (tests/services/test_drills.py)
    dur = 2.9  # the constant-current load step at 1 s, then 1.9 s to restore sharing
    with launcher(tmp_path, "--scenario", "paper", "--design", str(design_file), "--duration", str(dur),
                  "--record", "essential", "--sensor-noise", "off") as (p, ep, out):
        rc = p.wait(120)
    assert rc == 0, launcher_log(tmp_path)
    man = json.loads((out / "manager.json").read_text())
    # the manager sees a change of the measured load current, never which ZIP part changed
    rcs = [r for r in man["reconfigs"] if r["reason"].startswith("load")]
    assert len(rcs) == 1, man["reconfigs"]
    r = rcs[0]
    assert r["all_active_s"] is not None and r["all_active_s"] < 1.0, r
    assert man["history"][-1]["V_r"] != man["history"][0]["V_r"]
    m = json.loads((out / "metrics.json").read_text())
    st = {s["event"]: s for s in m["stages"]}
    stage = next(s for k, s in st.items() if "load I" in k)
    # without a re-design the spread stays near 2.7 % (offline, same gains); with it, < 1 %
    assert stage["sharing_spread_end"] < 0.01, stage
    assert stage["end_error_rel"] < 0.01
    # every DG switched at the agreed tick: the commands' epochs in the trace
    import pandas as pd
    from services.recorder import load_streams

    acks = [a for a in load_streams(out / "raw" / "streams.parquet")["ack"] if a.epoch == r["epoch"]]
    act = [a for a in acks if a.active]
    assert sorted(a.dg for a in act) == [0, 1, 2, 3]
    assert all(a.tick == r["activation_tick"] for a in act), [(a.dg, a.tick) for a in act]


def test_c_reconfiguration_changes_subscriptions(tmp_path, design_file):
    """DG1 (index 0, a leaf) listens only to DG2 (index 1).  A lost link 0 <- 1 is reported
    (as controller 0 would after k stale ticks) while DG 1's shares actually arrive: the
    manager re-designs without it - controller 0's law no longer uses DG 1 (its config's
    peers leave it out) but its config watches it (Config.watch), so it keeps DG 1's
    subscriber and reports its shares fresh; the manager restores the link 200 ticks later
    and re-designs with it (docs/drills.md "Restored links").  The other listeners of DG 1
    receive its shares throughout; the system keeps running."""
    from services.recorder import load_streams

    with launcher(tmp_path, "--scenario", "paper", "--design", str(design_file), "--duration", "8",
                  "--record", "essential") as (p, ep, out):
        with open_session(client_config(ep)) as s:
            w = Watch(s)
            wait_for(lambda: (m := w.get("controller/0")) and m.counters.get("rx.share.1", 0) > 50,
                     30, "controller 0 receiving shares of DG 1")
            assert w.get("controller/0").text == "1"
            # report the link 0 <- 1 as lost, as controller 0 would after k stale ticks
            # (twice, LOST_AFTER_S apart: two reports at one tick that far apart, the ticks not
            # advancing, confirm it; services/manager/detect.py LostLinkDetector)
            for n in range(2):
                if n:
                    time.sleep(LOST_AFTER_S + 0.05)
                s.put(P.Keys("paper").status("controller", 0),
                      P.encode(P.Status(V, "controller", 0, 10**6, 1, {}, [1], {}, "injected")))
            m = wait_for(lambda: (m := w.get("controller/0")) and m.epoch >= 3 and m, 30,
                         "controller 0 on the epoch that restores the link")
            t1, n1 = m.tick, m.counters.get("rx.share.1", 0)
            time.sleep(1.0)
            m2 = w.get("controller/0")
            assert m2.tick > t1 + 100, "the system must still be running"
            assert m2.counters.get("rx.share.1", 0) > n1, "listening to DG 1 again"
            c2 = w.get("controller/2")
            assert c2.counters.get("rx.share.1", 0) > 0  # the others heard DG 1 throughout
        rc = p.wait(60)
    man = json.loads((out / "manager.json").read_text())
    rec = {r["reason"]: r for r in man["reconfigs"]}
    lost = next(r for k, r in rec.items() if "lost links [(0, 1)]" in k)
    back = next(r for k, r in rec.items() if "links restored [(0, 1)]" in k)
    assert lost["lost_links"] == [[0, 1]] and back["lost_links"] == [] and back["epoch"] > lost["epoch"]
    assert [0, 1] not in man["lost_links"]
    cfg0 = {c.epoch: c for c in load_streams(out / "raw" / "streams.parquet", ["config"])["config"] if c.dg == 0}
    assert 1 not in cfg0[lost["epoch"]].law.peer_js() and cfg0[lost["epoch"]].watch == [1]
    assert 1 in cfg0[back["epoch"]].law.peer_js() and cfg0[back["epoch"]].watch == []


def _pid_of(ep: str, *needles: str) -> int:
    from .conftest import _pids_with

    def cmd(p):
        return open(f"/proc/{p}/cmdline", "rb").read().replace(b"\0", b" ").decode()

    pids = [p for p in _pids_with(ep) if all(n in cmd(p) for n in needles)]
    assert len(pids) == 1, pids
    return pids[0]


def test_d_killed_controller_seen_through_liveliness(tmp_path, design_file):
    with launcher(tmp_path, "--scenario", "paper", "--design", str(design_file), "--duration", "6",
                  "--record", "essential") as (p, ep, out):
        with open_session(client_config(ep)) as s:
            w = Watch(s)
            wait_for(lambda: (m := w.get("plant")) and m.tick > 200, 60, "the run to be under way")  # noqa
            pid = _pid_of(ep, "services.controller", "--dg 2 ")
            os.kill(pid, signal.SIGKILL)
            m = wait_for(lambda: (m := w.get("manager")) and m.counters.get("controller_left", 0) >= 1
                         and m, 10, "the manager to see controller 2 leave")
            wait_for(lambda: (m := w.get("manager")) and m.epoch >= 2, 10, "a re-design without DG 3")
            t = w.get("plant").tick
            wait_for(lambda: w.get("plant").tick > t + 200, 20, "the plant to go on without it")
        rc = p.wait(90)
    assert rc == 1, "a killed child makes the launcher exit non-zero"
    man = json.loads((out / "manager.json").read_text())
    assert any("controller 2 left" in r["reason"] for r in man["reconfigs"])
    run = json.loads((out / "run.json").read_text())
    assert run["children"]["controller/2"] == -signal.SIGKILL
    assert all(v == 0 for k, v in run["children"].items() if k != "controller/2"), run["children"]
    assert not leftover(ep)


GARBAGE = [b"", b"\xc1", b"not msgpack at all", P.encode(P.Control(V, "start"))[:2]]


def test_e_malformed_payloads_counted_and_dropped(tmp_path, design_file):
    k = P.Keys("paper")
    with launcher(tmp_path, "--scenario", "paper", "--design", str(design_file), "--duration", "5",
                  "--record", "essential") as (p, ep, out):
        with open_session(client_config(ep)) as s:
            w = Watch(s)
            wait_for(lambda: (m := w.get("plant")) and m.tick > 200, 60, "the run to be under way")  # noqa
            keys = ([k.meas(i) for i in range(4)] + [k.cmd(i) for i in range(4)]
                    + [k.share(i) for i in range(4)] + [k.config(i) for i in range(4)]
                    + [k.ack(i) for i in range(4)] + [k.telemetry, k.events, k.ctl]
                    + [k.status("controller", i) for i in range(4)] + [k.status("plant")])
            for key in keys:
                for g in GARBAGE:
                    s.put(key, g)
                # a well-formed message of the wrong kind
                s.put(key, P.encode(P.Share(V, 1, 0, 1.0, 1)) if "/share/" not in key
                      else P.encode(P.Command(V, 1, 0, 1.0, 0.0, 1, 0)))
            # well-formed but invalid content
            s.put(k.cmd(0), P.encode(P.Command(V, 10**9, 9, 48.0, 0.0, 1, 0)))
            s.put(k.share(1), P.encode(P.Share(V, 10, 1, float("nan"), 1)))
            time.sleep(1.0)
            st = {n: w.get(n) for n in ("plant", "manager", "controller/0", "controller/1")}
            t = st["plant"].tick
            wait_for(lambda: w.get("plant").tick > t + 200, 20, "the plant to keep running")
            ctl = wait_for(lambda: (m := w.get("controller/1")) and m.counters.get("malformed.share", 0) >= 5
                           and m, 5, "controller 1 to count the bad shares of DG 2")
        rc = p.wait(90)
    assert rc == 0, launcher_log(tmp_path)
    n = len(GARBAGE) + 1
    plant = json.loads((out / "plant_stats.json").read_text())["counters"]
    for cat in ("cmd", "events", "config", "ack", "ctl"):
        # cmd: 4 keys; config/ack: the plant listens to config/* and ack/*
        per = 4 if cat in ("cmd", "config", "ack") else 1
        assert plant.get(f"malformed.{cat}", 0) >= n * per, (cat, plant)
    assert plant.get("stale_commands", 0) + plant.get("rejected.cmd", 0) >= 1
    man = json.loads((out / "manager.json").read_text())["counters"]
    for cat in ("telemetry", "ack", "ctl", "status"):
        assert man.get(f"malformed.{cat}", 0) >= n, (cat, man)
    c0 = st["controller/0"].counters
    for cat in ("meas", "config", "ctl"):
        assert c0.get(f"malformed.{cat}", 0) >= n, (cat, c0)
    assert c0.get("malformed.share", 0) >= n  # share/1: controller 0 listens to DG 2 (index 1)
    assert ctl.counters.get("malformed.share", 0) >= n + 1  # + the NaN share
    rec = json.loads((out / "raw" / "recorder.json").read_text())
    assert rec["ticks"] == 5001  # nothing lost: every plant tick recorded (the truth rows)
    assert rec["truth"]["rows"] == 5001 and rec["truth"]["contiguous"]
    assert sum(rec["malformed"].values()) >= n * 4
