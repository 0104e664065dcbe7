"""The plant emulator on its own (issue 15): `python -m services.plant` in lockstep against
fake controllers and a fake manager in the test process (no manager, no controller
process), and its event queue and config acks as plain objects.  The instruments and the
truth stream (issue 11): tests/services/test_observation.py."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from services import protocol as P

from .conftest import ENV, ROOT, kill_leftovers

V = P.SCHEMA_VERSION


# ---------------------------------------------------------------- parts (no processes)
def test_config_acks_wait_for_live_controllers_of_the_epoch():
    from dcmg_model.local_law import LocalLaw
    from services.plant_events import ConfigAcks

    a = ConfigAcks()
    law = lambda i: LocalLaw(i, (-1.0, -1.0, -1.0), 48.0, 48.0, 1.0, 1.0, 1e-3)  # noqa: E731
    for i in range(3):
        a.config(P.Config(V, 2, i, law(i), 300, 3))  # the v3 envelope: only epoch, dg, tick read
    assert a.missing(300, {0, 1, 2}) == [2] and a.missing(299, {0, 1, 2}) == []
    a.ack(P.ConfigAck(V, 0, 2, 300, True, 10))
    a.ack(P.ConfigAck(V, 1, 2, 300, True, 10))
    assert a.missing(300, {0, 1, 2}) == [2]
    assert a.missing(300, {0, 1}) == []  # DG 2's controller gone: not waited for
    a.ack(P.ConfigAck(V, 5, 3, 400, True, 10))  # an ack before its config
    assert a.missing(400, {5}) == []


def test_plant_events_ramps_live_events_and_leaving_breaker():
    from collections import Counter

    from dcmg_model import scenarios
    from dcmg_model.model import PlantState
    from dcmg_model.schema import DGLeaveEvent, LoadEvent
    from services.plant_events import PlantEvents

    sc = scenarios.get("paper")
    g, h = sc.grid, 1e-3
    sc.events = [e for e in sc.events if e.t == 0] + [LoadEvent(t=0.0105, dg="DG2", part="I", scale=1.5, ramp=0.003)]
    c = Counter()
    ev = PlantEvents(g, h, c)
    ev.load_scenario(sc, 0.1, 100)
    st = PlantState.initial(sc)
    xp = np.zeros(3 * g.N + g.L)
    xp[g.N:2 * g.N] = 5.0  # every DG carries 5 A
    assert sorted(ev.timeline) == [11]  # at the first tick at or after t = 10.5 ms (t = 0: the initial state)
    assert ev.apply(0, st, xp) is None and ev.apply(10, st, xp) is None
    # the ramp: expanded when it starts, one step per tick over 3 ticks, to 1.5 x nominal
    assert ev.apply(11, st, xp) == ["load I x1.5 at DG2 (ramp 3 ms, 3 steps)"]
    assert ev.apply(12, st, xp) == [] and ev.apply(13, st, xp) == [] and ev.apply(14, st, xp) is None
    assert abs(st.loads.I[1] - 1.5 * PlantState.nominal(g).loads.I[1]) < 1e-12
    # a live event waits for its tick; a leaving DG's breaker opens at its timeout (current not shed)
    ev.pending.append(P.EventMsg(V, DGLeaveEvent(t=0.0, dg="DG4", timeout=0.005), 20))
    assert ev.apply(19, st, xp) is None and ev.pending
    assert ev.apply(20, st, xp) and st.leaving[3] and not st.tripped[3] and not ev.pending
    assert all(ev.apply(k, st, xp) is None for k in range(21, 25))
    assert ev.apply(25, st, xp) and st.tripped[3] and c["leave_opened_at_timeout"] == 1
    assert c["events_applied"] == len(ev.applied) and ev.applied[-1].startswith("t=0.0250s: ")


# ---------------------------------------------------------------- the plant process
def _design(g):
    """TEST FIXTURE: decentralised PI (omega = 600 rad/s, no consensus: no shares needed)."""
    from codesign.artifact import fixture_design
    from dcmg_model.equilibrium import operating_point
    from dcmg_model.model import local_pi_gains

    return fixture_design(g, local_pi_gains(g, omega=600.0), np.zeros((g.N, g.N)), operating_point(g))


@pytest.mark.timeout(120)
def test_plant_lockstep_against_fake_controllers(tmp_path):
    """Lockstep over 0.6 s of the paper grid: every tick published once and batched in
    order; a lost measurement re-sent; a command that never comes held after --timeout; the
    activation tick of epoch 2 waits for its acks (one never comes: after --timeout); a
    controller whose liveliness ends held; a live ramp, a leaving DG, and the scenario's
    ramp and line event at their ticks.  The plant takes its design from the `design`
    queryable and starts from the equilibrium of its initial loads (plant.initial_state);
    the fake controllers read its (noisy) measurements."""
    import zenoh

    from codesign.artifact import dumps as design_dumps
    from dcmg_model import scenarios
    from dcmg_model.io import dumps_toml
    from dcmg_model.local_law import LocalLaw
    from dcmg_model.schema import DGLeaveEvent, LineEvent, LoadEvent
    from services.plant import initial_state
    from services.zsession import free_port, peer_config

    sc = scenarios.get("paper")
    g, N, h, T, timeout = sc.grid, sc.grid.N, 1e-3, 0.6, 0.3
    sc.events = sorted([*[e for e in sc.events if e.t == 0],
                        LoadEvent(t=0.1015, dg="DG2", part="I", scale=1.5, ramp=0.03),
                        LineEvent(t=0.35, line=g.lines[0].name, closed=False)], key=lambda e: e.t)
    sc.duration = T
    (tmp_path / "sc.toml").write_text(dumps_toml(sc))
    design = _design(g)
    law = design.law(g)
    x0, _ = initial_state(sc, design)
    queried = []
    epP, epH = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(peer_config(epP, epH))
    keys = P.Keys(g.name)
    lock = threading.Lock()
    rows, batches, tel, resent = [], [], [], []
    tel_held: dict[int, tuple] = {}  # Telemetry.held per telemetry tick
    v = [float(x) for x in x0[2 * N:3 * N]]
    last = [-1] * N
    tokens: list = []
    skip_once, silent = {(1, 100)}, {(2, 150)}

    def on_meas(sample):
        m = P.decode(sample.payload.to_bytes(), P.Measurement)
        i, k = m.dg, m.tick
        with lock:
            if m.resend:
                resent.append((i, k))
            if (i, k) in skip_once:  # DG 1 misses the first measurement of tick 100
                skip_once.discard((i, k))
                return
            if (i, k) in silent or k <= last[i] or (i == 3 and k >= 450):
                return
            last[i] = k
            u, xi = law.u_local(i, m.V, m.I_t, v[i], None), v[i]
            v[i] += h * law.dv_local(i, m.V, m.I_t, v[i], None)
            if i == 3 and k == 449:  # controller 3 goes away
                threading.Timer(0.01, tokens[3].undeclare).start()
            if k == 250 and i != 0:  # epoch 2 (activating at tick 300) acknowledged, not by DG 0
                s.put(f"{keys.base}/ack/{i}", P.encode(P.ConfigAck(V, i, 2, 300, True, k)))
        s.put(keys.cmd(i), P.encode(P.Command(V, k, i, float(u), float(xi), 1, m.stamp)))

    def on_batch(sample):
        b = P.decode(sample.payload.to_bytes(), P.TruthBatch)
        with lock:
            batches.append(b.seq)
            rows.extend(b.rows)

    def on_tel(sample):
        with lock:
            m = P.decode(sample.payload.to_bytes(), P.Telemetry)
            tel.append(m.tick)
            tel_held[m.tick] = tuple(m.held)

    alive = threading.Event()
    def on_design(q):
        queried.append(str(q.key_expr))
        q.reply(keys.design, design_dumps(design))

    subs = [s.declare_queryable(keys.design, on_design),
            s.declare_subscriber(f"{keys.base}/meas/*", on_meas),
            s.declare_subscriber(keys.truth, on_batch), s.declare_subscriber(keys.telemetry, on_tel),
            s.liveliness().declare_subscriber(keys.alive("plant"), lambda smp: alive.set(), history=True)]
    stats = tmp_path / "stats.json"
    cmd = [sys.executable, "-m", "services.plant", "--scenario", str(tmp_path / "sc.toml"), "--listen", epP,
           "--connect", epH, "--no-wait-start", "--timeout", str(timeout), "--stats-out", str(stats)]
    p = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert alive.wait(60), "the plant did not declare itself alive"
        for i in range(N):  # epoch 2 from tick 300 (only the envelope matters to the plant)
            lw = LocalLaw(i, (-1.0, -1.0, -1.0), 48.0, 48.0, 1.0, g.dgs[i].P_n, h)
            s.put(f"{keys.base}/config/{i}", P.encode(P.Config(V, 2, i, lw, 300, 3)))
        s.put(keys.events, P.encode(P.EventMsg(V, LoadEvent(t=0.0, dg="DG1", part="P", scale=2.0, ramp=0.02),
                                               200, "test")))
        s.put(keys.events, P.encode(P.EventMsg(V, DGLeaveEvent(t=0.0, dg="DG4", timeout=0.02), 500, "test")))
        time.sleep(0.3)
        tokens.extend(s.liveliness().declare_token(keys.alive("controller", i)) for i in range(N))
        out, _ = p.communicate(timeout=90)
        assert p.returncode == 0, out.decode(errors="replace")[-3000:]
        time.sleep(0.3)
    finally:
        if p.poll() is None:
            p.kill()
        kill_leftovers(epP)
        for x in subs:
            x.undeclare()
        s.close()
    st = json.loads(stats.read_text())
    c = st["counters"]
    # DG 2's tick 150 (and, were its liveliness end slower than --timeout, DG 3's tick 450)
    assert st["ticks"] == 601 and st["timeouts"] == c["command_timeouts"] in (1, 2), st
    assert c["ack_timeouts"] == 1 and c["controller_lost.3"] == 1 and c["events_received"] == 2, c
    assert c["leave_opened_at_timeout"] + c.get("leave_opened_shed", 0) == 1, c
    # every tick once, in order, in contiguous batches; then the closing row
    with lock:
        R, seqs, tel_ticks = list(rows), list(batches), sorted(tel)
    assert sorted(q for q in seqs if q >= 0) == list(range(len(seqs) - 1)) and seqs.count(-1) == 1  # -1: the warm-up
    ticks = [r.tick for r in R if not r.final]
    assert ticks == list(range(601)) and R[-1].final and R[-1].cmd_tick == 600
    by = {r.tick: r for r in R if not r.final}
    stamp = {k: r.stamp for k, r in by.items()}
    # re-send of DG 1's tick 100, answered; DG 2's tick 150 never answered: its converter holds
    # the trailing mean of its commands (services.plant.HOLD_TAU, an EWMA of weight h / HOLD_TAU
    # over the commands of ticks 0..149, i.e. rows 1..150), not the last (noisy) sample
    from services.plant import HOLD_TAU
    assert (1, 100) in resent
    a, ua = min(1.0, h / HOLD_TAU), None
    for kk in range(1, 151):
        x = by[kk].u[2]
        ua = x if ua is None else ua + a * (x - ua)
    assert by[151].cmd_tick == 150 and by[151].u[1] != by[150].u[1] and c["held.2"] >= 1
    assert by[151].u[2] == pytest.approx(ua, rel=1e-12) and by[151].u[2] != by[150].u[2]
    assert (stamp[151] - stamp[150]) * 1e-9 >= timeout
    # epoch 2 activates at tick 300: its publication waited for the acks, DG 0's until the timeout
    assert (stamp[300] - stamp[299]) * 1e-9 >= timeout
    # controller 3 gone after tick 449: its command held from then on
    assert len({r.u[3] for k, r in by.items() if k > 452}) == 1
    # the live ramp of DG 1's P (x2 over 20 ticks from tick 200), the scenario's ramp and line
    P0 = [by[k].P[0] for k in range(195, 226)]
    assert P0[0] == P0[4] < P0[6] < P0[20] and P0[25] == P0[30] and P0[-1] > P0[0]
    assert by[101].I[1] < by[110].I[1] < by[131].I[1] == by[140].I[1]  # from tick 102 (t = 0.1015 s)
    assert by[349].closed[0] and not by[350].closed[0]
    # DG 4 leaves at tick 500: announced, then its breaker opens within 20 ticks
    assert by[500].leaving[3] and not by[500].tripped[3] and by[520].tripped[3]
    assert any(by[k].events for k in (200, 350, 500))
    # the initial state: the equilibrium of the initial loads under the served design
    assert queried == [keys.design]
    np.testing.assert_allclose(by[0].V, x0[:N], rtol=0, atol=1e-12)
    np.testing.assert_allclose(by[0].I_t, x0[N:2 * N], rtol=0, atol=1e-12)
    # the telemetry key: every 5th tick, the ticks where a breaker (status contact) changed,
    # and the closing row - never at a load event (tick 102: the scenario's ramp starts)
    every5 = set(range(0, 601, 5))
    contacts = {k for k in range(1, 601) if (by[k].closed, by[k].tripped, by[k].leaving)
                != (by[k - 1].closed, by[k - 1].tripped, by[k - 1].leaving)}
    assert {350, 500} <= contacts and len(contacts) == 3, contacts  # the line, leaving, its breaker
    # a converter's hold (Telemetry.held) is a status contact too: DG 2's command late at tick 150
    # (held for that tick, its next command takes it back), DG 4's controller gone at 451
    hk = sorted(tel_held)
    held_changes = {k for a, k in zip(hk, hk[1:]) if tel_held[k] != tel_held[a]}
    assert {151, 152, 451} <= held_changes and tel_held[151][2] and not tel_held[152] and tel_held[451][3], held_changes
    assert every5 | contacts <= set(tel_ticks) and set(tel_ticks) - every5 <= contacts | held_changes | {600}
    assert by[102].events and 102 not in tel_ticks
