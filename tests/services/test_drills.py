"""Fault drills (issue 5): the fault filter on the share path, drill files, and every
built-in drill run as real processes in lockstep, each criterion asserted from its
report (docs/drills.md).

Drills with a criterion known to fail are strict xfails naming the measured figure:
when the cause is fixed they XPASS and the suite says so."""

from __future__ import annotations

import json

import msgspec
import pytest

from services import drill as D
from services import faults as F

from .conftest import kill_leftovers

SHARE = object()


# ---------------------------------------------------------------- the filter (no processes)
def _fs(*faults, rev=1):
    return F.FaultSet(F.SCHEMA_VERSION, list(faults), rev, "test")


def test_filter_drop_window_and_isolate():
    f = F.FaultFilter(dg=1, N=4)
    f.update(_fs(F.Fault("drop", dst=1, src=0, from_tick=10, until_tick=20)))
    assert f.on_share(0, 9, SHARE) == [SHARE]
    assert f.on_share(0, 10, SHARE) == [] and f.on_share(0, 19, SHARE) == []
    assert f.on_share(0, 20, SHARE) == [SHARE]
    assert f.on_share(2, 15, SHARE) == [SHARE]  # another link is untouched
    # isolate DG 2: controller 1 drops what comes from 2; controller 2 drops everything
    f.update(_fs(F.Fault("isolate", dst=2), rev=2))
    assert f.on_share(2, 5, SHARE) == [] and f.on_share(0, 5, SHARE) == [SHARE]
    g = F.FaultFilter(dg=2, N=4)
    g.update(_fs(F.Fault("isolate", dst=2)))
    assert all(g.on_share(j, 5, SHARE) == [] for j in (0, 1, 3))
    # an older revision does not replace the set in force
    assert not f.update(_fs(rev=1)) and f.faults


def test_filter_loss_rate_is_p_and_deterministic():
    a, b = F.FaultFilter(0, 4), F.FaultFilter(0, 4)
    for x in (a, b):
        x.update(_fs(F.Fault("loss", p=0.1, seed=3)))
    ra = [bool(a.on_share(1, k, SHARE)) for k in range(20000)]
    rb = [bool(b.on_share(1, k, SHARE)) for k in range(20000)]
    assert ra == rb
    lost = 1 - sum(ra) / len(ra)
    assert 0.09 < lost < 0.11, lost


def test_filter_delay_and_jitter():
    f = F.FaultFilter(0, 4)
    f.update(_fs(F.Fault("delay", src=1, delay_ticks=2, jitter_ticks=0)))
    assert f.on_share(1, 5, "s5") == []
    assert f.due(6) == [] and f.due(7) == ["s5"] and f.due(8) == []
    f.update(_fs(F.Fault("delay", src=1, delay_ticks=1, jitter_ticks=3, seed=1), rev=2))
    for k in range(100):
        f.on_share(1, k, k)
    got = []
    for k in range(200):
        for s in f.due(k):
            assert 1 <= k - s <= 4  # delay 1 + jitter 0..3
            got.append(s)
    assert sorted(got) == list(range(100))


def test_fault_errors_name_field_and_value():
    with pytest.raises(ValueError, match="p = 1.5"):
        F.check(F.Fault("loss", p=1.5), 4)
    with pytest.raises(ValueError, match="dst = 7"):
        F.check(F.Fault("drop", dst=7), 4)
    with pytest.raises(ValueError, match="kind = 'cut'"):
        F.check(F.Fault("cut"), 4)
    # the command path (issue 13): a stream that does not exist, a fault it cannot take
    with pytest.raises(ValueError, match="stream = 'setpoints'"):
        F.check(F.Fault("loss", p=0.1, stream="setpoints"), 4)
    with pytest.raises(ValueError, match="on stream cmd: kind and dst = 2"):
        F.check(F.Fault("drop", dst=2, stream="cmd"), 4)
    with pytest.raises(ValueError, match="on stream cmd"):
        F.check(F.Fault("isolate", dst=1, stream="cmd"), 4)


def test_a_filter_takes_its_own_stream_and_a_delay_with_p_delays_that_fraction():
    fs = _fs(F.Fault("drop", src=1), F.Fault("delay", delay_ticks=2, p=0.25, seed=3, stream="cmd"))
    shares, cmds = F.FaultFilter(0, 4), F.FaultFilter(-1, 4, "cmd")
    shares.update(fs)
    cmds.update(fs)
    assert [f.kind for f in shares.faults] == ["drop"] and [f.kind for f in cmds.faults] == ["delay"]
    held = sum(not cmds.on_share(2, k, k) for k in range(4000))
    assert 0.2 * 4000 <= held <= 0.3 * 4000 and cmds.due(10 ** 6)  # about p of them, all released


def test_drill_file_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\nprocess = "plant"\n')
    with pytest.raises(ValueError, match="process = 'plant'"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "link"\nt = 3.0\nkind = "drop"\n')
    with pytest.raises(ValueError, match="t = 3.0"):
        D.load_drill(str(p))
    with pytest.raises(ValueError, match="not a file nor a built-in"):
        D.load_drill("no-such-drill")
    p.write_text('name = "x"\nduration = 2.0\nexecution = "firmware"\n')
    with pytest.raises(ValueError, match="execution = 'firmware', expected networked or converter"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\nexecution = "converter"\nprimary_steps = 5000\n')
    with pytest.raises(ValueError, match="primary_steps = 5000: expected 1..1000"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\n'
                 'process = "controller/1"\nrestart_at = 3.0\n')
    with pytest.raises(ValueError, match="restart_at = 3.0"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\n'
                 'process = "controller/1"\nrestart = false\nrestart_at = 1.0\n')
    with pytest.raises(ValueError, match="needs restart = true"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[events]]\nkind = "load"\nt = 0.5\npart = "I"\n'
                 'scale = 1.0\nramp = -0.1\n')
    with pytest.raises(ValueError, match="ramp = -0.1"):
        D.scenario_for(D.load_drill(str(p)), tmp_path)


@pytest.mark.parametrize("body, match", [
    ('[[faults]]\ntype = "process"\nt = 0.5\nprocess = "controller/9"\n',
     r"faults\[0\]: process = 'controller/9': no such controller; the grid 'paper' has DGs 0..3"),
    ('[[faults]]\ntype = "process"\nt = 0.5\nprocess = "controller/x"\n', "process = 'controller/x'"),
    ('[[faults]]\ntype = "link"\nt = 0.5\nkind = "drop"\ndst = 4\n', r"faults\[0\]: fault drop: dst = 4 outside -1..3"),
    ('[[faults]]\ntype = "link"\nt = 0.5\nkind = "cut"\n', "kind = 'cut'"),
    ('[[faults]]\ntype = "process"\nt = 0.5\nprocess = "manager"\n[[deferred]]\nafter = "controller/1"\n'
     'delay = 0.2\nevent = { kind = "line", t = 0.0, line = "L2", closed = false }\n',
     r"deferred\[0\]: after = 'controller/1' is not a process this drill restarts \(restarted: \['manager'\]\)"),
    ('[[faults]]\ntype = "process"\nt = 0.5\nprocess = "manager"\n[[deferred]]\nafter = "manager"\n'
     'delay = 0.2\nevent = { kind = "line", t = 0.0, line = "L7", closed = false }\n',
     r"deferred\[0\]: event: unknown line 'L7'"),
    ('[[events]]\nkind = "dg_trip"\nt = 0.5\ndg = "DG9"\n', "unknown DG 'DG9'"),
])
def test_drill_naming_what_its_grid_lacks_fails_before_any_process(tmp_path, body, match):
    """Issue 17 item 3: a drill that names a process, DG, line or link its grid does not
    have is refused with the entry named, before any process starts (scenario_for runs
    before the launcher)."""
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\nduration = 2.0\n' + body)
    with pytest.raises(ValueError, match=match):
        D.scenario_for(D.load_drill(str(p)), tmp_path)
    assert not (tmp_path / "run").exists()


def test_example_drills_load():
    """docs/examples/*.toml are drill files (scenario and grid examples: docs/examples/scenarios/)."""
    from pathlib import Path

    files = sorted((Path(__file__).parents[2] / "docs" / "examples").glob("*.toml"))
    assert files
    for f in files:
        d = D.load_drill(str(f))
        assert d.name == f.stem


BUILTINS = ("plug-and-play", "paper-loads", "link-drop", "lossy-links", "controller-crash", "manager-crash",
            "line-outage", "manager-away-load", "unknown-loads", "islanding", "blackout-island")


def test_builtins_load():
    names = D.builtin_names()
    assert set(BUILTINS) <= set(names), names
    for n in names:
        d = D.load_drill(n)
        assert d.name == n and d.mode == "lockstep"
        msgspec.to_builtins(d)
        # issues 5 and 11: every built-in drill is judged on +/-5 % throughout, +/-1 % from one
        # second after each fault is over and handled, sharing within 2 % in every fault's
        # window, re-design active within 1 s; with sensor noise on
        c = d.criteria
        assert d.sensor_noise, n
        assert c.band_during is not None and c.band_during <= 0.05 and not c.ignore_during, (n, c)
        assert c.band_after is not None and c.band_after <= 0.01 and c.after_s <= 1.0, (n, c)
        assert c.sharing_after is not None and c.sharing_after <= 0.02, (n, c)
        assert c.redesign_s is not None and c.redesign_s <= 1.0, (n, c)
        if any(isinstance(f, D.LinkFault) and f.kind == "drop" for f in d.faults):
            assert c.detection_ticks is not None and c.detection_ticks <= 3 and c.certified, (n, c)
        # every fault has room for its window: the next one (or the end) comes at least
        # after_s + 0.2 s after it is over (a re-design takes ~0.1 s; the windows of the
        # deferred events, whose times depend on a restart, are judged in the runs)
        ends = D.fault_ends(d)
        times = sorted({t for t, _ in D.timeline(d) if t > 0}) + [d.duration]
        for a, b in zip(times, times[1:]):
            assert b - ends[a] >= c.after_s + 0.2 - 1e-9, (n, a, b)
        assert d.duration <= 20.0, n  # CI time: each drill costs its duration + ~10 s


def test_new_builtins_are_what_issue_11_asks():
    """manager-away-load: the manager away >= 5 s (killed, restarted later), a soft step of a
    constant-current load while it is away, with its whole window before the restart;
    unknown-loads: a Z part replaced by a CPL of the same power at V_ref, another load
    stepped; both short (<= 12 s)."""
    from dcmg_model.schema import LoadEvent

    d = D.load_drill("manager-away-load")
    (f,) = d.faults
    assert isinstance(f, D.ProcessFault) and f.process == "manager" and f.restart
    assert f.restart_at - f.t >= 5.0
    (e,) = d.events
    assert isinstance(e, LoadEvent) and e.part == "I" and e.ramp > 0 and f.t < e.t
    assert D.fault_ends(d)[e.t] + d.criteria.after_s < f.restart_at  # judged while the manager is away
    assert d.duration <= 12.0
    u = D.load_drill("unknown-loads")
    sc, _ = D.scenario_for(u, __import__("pathlib").Path(__import__("tempfile").mkdtemp()))
    g = sc.grid
    z = next(x for x in u.events if x.part == "Z")
    p = next(x for x in u.events if x.part == "P")
    dg = next(x for x in g.dgs if x.name == z.dg)
    assert z.t == p.t and z.dg == p.dg and z.scale == 0.0 and z.ramp == p.ramp
    assert abs(p.value - dg.load.Y * g.V_ref ** 2) < 0.05  # [W] the same power at V_ref
    assert any(x.dg != z.dg and x.t > z.t for x in u.events)
    assert u.duration <= 12.0


def test_new_builtins_are_what_issue_12_asks(tmp_path):
    """islanding: a grid of 8 or more DGs shipped with the drills, a line outage that splits it
    under load, the reclose of that line later; blackout-island: an outage that leaves an
    island without a DG in service, then the line that restores it."""
    import numpy as np

    from dcmg_model.islands import deenergised, islands
    from dcmg_model.model import PlantState, apply_event
    from dcmg_model.schema import LineEvent

    d = D.load_drill("islanding")
    (tmp_path / "a").mkdir()
    sc, _ = D.scenario_for(d, tmp_path / "a")
    g = sc.grid
    assert g.N >= 8 and "drills/grids/" in d.grid
    opens = [e for e in d.events if isinstance(e, LineEvent) and not e.closed]
    (op,) = opens
    closed = np.ones(g.L, bool)
    closed[g.line_index(op.line)] = False
    assert len(islands(g, closed)) == 2
    assert any(isinstance(e, LineEvent) and e.closed and e.line == op.line and e.t > op.t for e in d.events)
    assert d.criteria.certified
    b = D.load_drill("blackout-island")
    (tmp_path / "b").mkdir()
    sc, _ = D.scenario_for(b, tmp_path / "b")
    st = PlantState.initial(sc)
    dead_seen = False
    for e in sorted(sc.events, key=lambda e: e.t):
        apply_event(sc.grid, st, e)
        dead_seen |= bool(deenergised(sc.grid, st.closed, ~st.tripped).any())
    assert dead_seen and st.closed.all()  # a DG-less island, then restored by the line
    assert b.criteria.certified


def test_sensor_noise_setting(tmp_path):
    """A drill's sensor_noise goes to `dcmg up` (UpOptions.sensor_noise); a bad value is
    refused naming the field; without the option the report says the drill could not have
    it."""
    from services.drill_run import sensor_noise, up_options
    from services.options import UpOptions

    p = tmp_path / "x.toml"
    p.write_text('name = "x"\nsensor_noise = "loud"\n')
    with pytest.raises(ValueError, match="sensor_noise"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nsensor_noise = false\n')
    d = D.load_drill(str(p))
    assert d.sensor_noise is False
    kw, said = sensor_noise(False)
    assert said["requested"] is False
    if "sensor_noise" in UpOptions.__struct_fields__:
        o = up_options(d, tmp_path / "scenario.toml", tmp_path)
        assert o.sensor_noise in (False, "off") and kw
        on = up_options(D.load_drill("link-drop"), tmp_path / "scenario.toml", tmp_path)
        assert on.sensor_noise in (True, "on") and sensor_noise(True)[1]["applied"]
    else:
        assert not kw and sensor_noise(True)[1]["applied"] is False


# ---------------------------------------------------------------- the judge (synthetic records, no processes)
def _reconfig(epoch, reason, tick, **kw):
    from services import records as R

    return R.Reconfig(epoch=epoch, reason=reason, activation_tick=tick, **kw)


def test_judge_groups_triggers_from_typed_reconfigs():
    """A reaction then its certified epoch answer one trigger; a certified design that
    answers two triggers counts for both, with each one's own active time."""
    from services import records as R
    from services.drill_judge import triggers

    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], phase="reaction",
                      all_active_s=0.05, method="reaction"),
            _reconfig(3, "lost links [(1, 0)]", 900, trigger=1, answers=[1, 2], phase="certified",
                      certified=True, all_active_s=0.5, all_active_s_by_trigger={"1": 0.6, "2": 0.3},
                      certify_s=0.25, method="certified", covers="links",
                      actual=R.ActualCheck(max_real_eig=-0.4)),
            _reconfig(4, "load changed", None, trigger=5)]  # not activated: no answers list
    tr = triggers(recs)
    assert [t["reason"] for t in tr] == ["lost links [(1, 0)]", "lost links [(1, 0)]", "load changed"]
    t1, t2, t5 = tr
    assert t1["epochs"] == [2, 3] and t1["react_s"] == 0.05 and t1["certified"]
    assert t1["certified_s"] == 0.6 and t1["certify_s"] == 0.25 and t1["max_real_eig_actual"] == -0.4
    assert t1["method"] == "certified" and t1["covers"] == "links"
    assert t2["epochs"] == [3] and t2["certified_s"] == 0.3
    assert t5["epochs"] == [4] and not t5["certified"] and t5["certified_s"] is None
    assert t5["max_real_eig_actual"] is None


def test_judge_times_an_incomplete_record_from_the_acks():
    """A manager killed after publishing an epoch, before its acks came back, leaves the
    record without all_active_s (the restarted manager resumes it as saved): the judge times
    that trigger from the recorded 'active' acks and the plant's stamps (trigger tick -> the
    last expected DG's ack tick), and says so; a DG that never acked leaves it None."""
    from services import protocol as P
    from services.drill_judge import acked_active_s, triggers

    V = P.SCHEMA_VERSION
    stamp = {k: 1_000_000_000 + k * 2_000_000 for k in range(400)}  # 2 ms of wall time a tick
    rec = _reconfig(2, "initial load estimate", 160, trigger=1, answers=[1], tick_trigger=100, dgs=[0, 1, 2])
    acks = [P.ConfigAck(V, i, 2, 160, False, 110) for i in range(3)]
    acks += [P.ConfigAck(V, 0, 2, 160, True, 160), P.ConfigAck(V, 1, 2, 160, True, 161),
             P.ConfigAck(V, 2, 2, 160, True, 163), P.ConfigAck(V, 2, 2, 160, True, 170),
             P.ConfigAck(V, 1, 3, 300, True, 300)]
    assert acked_active_s(rec, acks, stamp) == pytest.approx(63 * 2e-3)
    (t,) = triggers([_reconfig(1, "initial", 0), rec], acks, stamp)
    assert t["react_s"] == pytest.approx(0.126) and t["react_from"] == "recorded acks and plant stamps"
    assert acked_active_s(rec, [a for a in acks if a.dg != 2], stamp) is None  # DG 2 never acked
    done = _reconfig(2, "x", 160, trigger=1, answers=[1], tick_trigger=100, dgs=[0, 1, 2], all_active_s=0.2)
    (t,) = triggers([done], acks, stamp)
    assert t["react_s"] == 0.2 and t["react_from"] == "manager record"


def _series(g, T, share, h=1e-3, gone=None):
    """A judge Series of grid `g` over [0, T] s: V at V_ref everywhere, shares
    `share(t)` [A/kW] per DG."""
    import numpy as np

    from services.drill_judge import Series

    n = int(round(T / h)) + 1
    ticks = np.arange(n)
    t = ticks * h
    V = np.full((n, g.N), g.V_ref)
    return Series(ticks, t, V, V.copy(), np.zeros(n), np.array([share(x) for x in t], float),
                  np.zeros((n, g.N), bool) if gone is None else gone)


def _step_drill(*events):
    from dcmg_model.schema import LoadEvent

    evs = events or (LoadEvent(t=1.0, dg="DG2", part="I", scale=0.5, ramp=0.1),)
    return msgspec.convert({"name": "synthetic-step", "duration": 3.0, "keep_scenario_events": False,
                            "events": [msgspec.to_builtins(e) for e in evs]}, D.Drill)


def _judge(d, ser, recs):
    from services.drill_judge import fault_criteria, judge_faults

    faults = judge_faults(d, ser, recs, D.timeline(d), D.fault_ends(d))
    return faults, {c["name"]: c for c in fault_criteria(d.criteria, faults)}


def _after(a_final):
    """Shares after a load step at DG2 at 1 s: a 30 % disagreement until 1.5 s, then
    DG2 `a_final` above the others (spread 0.75 a / (1 + a / 4))."""
    return lambda t: [1.0, 1.0 if t < 1.0 else (1.3 if t < 1.5 else 1.0 + a_final), 1.0, 1.0]


SHARING = "sharing spread 1 s after each fault is handled"


@pytest.mark.parametrize("a, ok", [(0.04, False), (0.01, True)])
def test_judge_sharing_after_a_fault_without_redesign(a, ok):
    """Issue 11 item 4: a load step that no re-design answers (the manager away) is judged
    on its window like any other - from 1 s after the soft step is over (1.1 s) to the end:
    a 2.97 % spread there fails the drill, 0.75 % passes; the 30 % before the window is
    not judged (the band during is)."""
    from dcmg_model import scenarios

    d = _step_drill()
    g = scenarios.paper_grid()
    faults, crit = _judge(d, _series(g, 3.0, _after(a)), [_reconfig(1, "initial", 0, certified=True)])
    (f,) = faults
    assert f["redesigns"] == 0 and f["over_t"] == pytest.approx(1.1) and f["window"][0] == pytest.approx(2.1)
    assert f["sharing_spread"] == pytest.approx(0.75 * a / (1 + a / 4), rel=1e-9)
    assert f["sharing_end"] == pytest.approx(f["sharing_spread"], rel=1e-9)
    assert crit[SHARING]["pass"] is ok and crit["band 1 s after each fault is handled"]["pass"]
    if not ok:
        assert "[1.0]" in crit[SHARING]["note"], crit[SHARING]
    # with a re-design (active at 1.3 s) the window starts 1 s after it and the rule is the same
    faults, crit = _judge(d, _series(g, 3.0, _after(a)), [_reconfig(1, "initial", 0, certified=True),
                                                          _reconfig(2, "load changed", 1300, trigger=1)])
    assert faults[0]["redesigns"] == 1 and faults[0]["window"][0] == pytest.approx(2.3)
    assert crit[SHARING]["pass"] is ok


def test_judge_handled_by_the_redesigns_triggered_after_the_fault():
    """A fault is handled by the last epoch activated before the next fault among those
    triggered after it (a reaction, then its certified epoch); a late certified epoch of
    an earlier trigger (the initial load estimate, triggered at tick 20) activated in its
    interval does not move its window: the band and the sharing are judged through it."""
    from dcmg_model import scenarios

    d = _step_drill()
    ser = _series(scenarios.paper_grid(), 3.0, _after(0.01))
    recs = [_reconfig(2, "initial load estimate", 75, tick_trigger=20),
            _reconfig(3, "initial load estimate", 1230, tick_trigger=20, phase="certified")]
    (f,), _ = _judge(d, ser, recs)
    assert f["redesigns"] == 0 and f["handled_t"] == 1.0 and f["window"][0] == pytest.approx(2.1)
    recs += [_reconfig(4, "load changed", 1250, tick_trigger=1200), _reconfig(5, "load changed", 1800, tick_trigger=1200)]
    (f,), _ = _judge(d, ser, recs)
    assert f["redesigns"] == 2 and f["handled_t"] == pytest.approx(1.8) and f["window"][0] == pytest.approx(2.8)


def test_judge_sharing_is_the_worst_in_the_window_over_the_dgs_under_control():
    """The spread is the worst of the window, not only its end; a DG whose controller is
    absent in the epoch in force (or tripped, or leaving) is not among those that share."""
    import numpy as np

    from dcmg_model import scenarios

    d = _step_drill()
    g = scenarios.paper_grid()
    bump = lambda t: [1.0, 1.05 if 2.4 <= t < 2.6 else 1.0, 1.0, 1.0]  # noqa: E731 - 5 % for 0.2 s mid-window
    faults, crit = _judge(d, _series(g, 3.0, bump), [_reconfig(1, "initial", 0)])
    assert faults[0]["sharing_spread"] > 0.03 and faults[0]["sharing_end"] < 1e-12
    assert 2.4 < faults[0]["t_sharing_max"] < 2.65 and not crit[SHARING]["pass"]
    off = lambda t: [1.0, 1.0 if t < 1.0 else 0.2, 1.0, 1.0]  # noqa: E731 - DG2 on a held command
    recs = [_reconfig(1, "initial", 0), _reconfig(2, "controller 1 left", 1050, trigger=1, absent=[1])]
    faults, crit = _judge(d, _series(g, 3.0, off), recs)
    assert faults[0]["sharing_spread"] < 1e-12 and crit[SHARING]["pass"]
    gone = np.zeros((3001, 4), bool)
    gone[1000:, 1] = True  # DG2 tripped at 1 s
    faults, crit = _judge(d, _series(g, 3.0, off, gone=gone), [_reconfig(1, "initial", 0)])
    assert faults[0]["sharing_spread"] < 1e-12 and crit[SHARING]["pass"]
    faults, crit = _judge(d, _series(g, 3.0, off), [_reconfig(1, "initial", 0)])
    assert not crit[SHARING]["pass"]


def _link_drill(*faults, duration=4.0):
    return msgspec.convert({"name": "synthetic-links", "duration": duration, "keep_scenario_events": False,
                            "faults": [{"type": "link", **f} for f in faults]}, D.Drill)


def test_judge_sharing_over_the_dgs_that_can_communicate():
    """Sharing is a consensus over the peer links: while a DG is isolated (every share to
    and from it removed) it is judged apart, as a group of its own, and with the others
    again once the isolation is over; a loss below 1 or a delay cuts nothing, a drop cuts
    the links it names.  Groups are per island of the closed lines too."""
    import numpy as np

    from dcmg_model import scenarios
    from services.drill_judge import comm_groups

    g = scenarios.paper_grid()
    t = np.arange(0, 4001) * 1e-3
    iso = _link_drill({"t": 1.0, "kind": "isolate", "dst": 1, "until": 2.5})
    grp = comm_groups(iso, 4, t, None)
    assert (grp[:1000] == grp[0, 0]).all() and (grp[2500:] == grp[2500, 0]).all()
    assert grp[1500, 1] != grp[1500, 0] and len(set(grp[1500, [0, 2, 3]])) == 1
    off = lambda x: [1.0, 1.05 if 1.0 <= x < 2.5 else 1.0, 1.0, 1.0]  # noqa: E731 - DG2 on its own while isolated
    ser = _series(g, 4.0, off)
    ser.groups = comm_groups(iso, 4, ser.t, None)
    faults, crit = _judge(iso, ser, [_reconfig(1, "initial", 0)])
    assert [f["sharing_spread"] for f in faults] == [0.0, 0.0] and crit[SHARING]["pass"]
    late = lambda x: [1.0, 1.05 if x >= 1.0 else 1.0, 1.0, 1.0]  # noqa: E731 - still apart after the isolation
    ser = _series(g, 4.0, late)
    ser.groups = comm_groups(iso, 4, ser.t, None)
    faults, crit = _judge(iso, ser, [_reconfig(1, "initial", 0)])
    assert faults[0]["sharing_spread"] == 0.0 and faults[1]["sharing_spread"] > 0.03 and not crit[SHARING]["pass"]
    # what cuts nothing: loss below 1, a delay; a drop of the links of DG 1 both ways cuts them
    for f in ({"kind": "loss", "p": 0.5}, {"kind": "delay", "delay_ticks": 3}):
        assert comm_groups(_link_drill({"t": 1.0, "until": 2.5, **f}), 4, t, None) is None
    both = _link_drill(*({"t": 1.0, "kind": "drop", "src": a, "dst": b, "until": 2.5}
                         for a, b in ((1, -1), (-1, 1))))
    assert (comm_groups(both, 4, t, None) == grp).all()
    one = _link_drill({"t": 1.0, "kind": "drop", "src": 0, "dst": 1, "until": 2.5})
    assert len(set(comm_groups(one, 4, t, None)[1500])) == 1  # DG 0 and DG 1 still reach each other
    # two islands of the lines: groups never span them
    isl = np.zeros((t.size, 4), int)
    isl[:, 2:] = 1
    grp = comm_groups(iso, 4, t, isl)
    assert grp[0, 0] == grp[0, 1] != grp[0, 2] == grp[0, 3]
    assert len({grp[1500, 0], grp[1500, 1], grp[1500, 2]}) == 3


def test_judge_band_after_on_the_mean_voltage_ripple_reported():
    """The band after a fault is judged on the voltages' SMOOTH_S trailing mean (a steady
    quantity); the instantaneous worst (the ripple the sensor noise puts on V) is reported
    beside it as ripple_after, and a steady offset fails the band."""
    import numpy as np

    from dcmg_model import scenarios
    from services.drill_judge import SMOOTH_S, _moving_mean

    d = _step_drill()
    g = scenarios.paper_grid()
    ser = _series(g, 3.0, lambda t: [1.0] * 4)
    jitter = np.where(np.arange(ser.t.size) % 2 == 0, 1.0, -1.0)[:, None] * 0.015 * g.V_ref  # +/-1.5 %, every tick
    for offset, ok in ((0.0, True), (0.012, False)):
        V = g.V_ref * (1 + offset * (ser.t >= 1.0))[:, None] + jitter * np.ones((1, 4))
        ser.V, ser.devmax = V, np.abs(V - g.V_ref).max(axis=1) / g.V_ref
        ser.devavg = np.abs(_moving_mean(V, int(round(SMOOTH_S / 1e-3))) - g.V_ref).max(axis=1) / g.V_ref
        (f,), crit = _judge(d, ser, [_reconfig(1, "initial", 0)])
        assert f["ripple_after"] == pytest.approx(0.015 + offset, rel=1e-9)
        assert f["band_after"] == pytest.approx(offset, abs=2e-4)
        assert crit["band 1 s after each fault is handled"]["pass"] is ok


def test_judge_fault_without_its_window_fails():
    """Two load steps 0.3 s apart: the first has no window (the next came before 1 s after
    it), so the band-after and the sharing criteria fail naming it, while the second is
    judged."""
    from dcmg_model import scenarios
    from dcmg_model.schema import LoadEvent

    d = _step_drill(LoadEvent(t=0.4, dg="DG2", part="I", scale=0.5), LoadEvent(t=0.7, dg="DG3", part="I", scale=0.5))
    faults, crit = _judge(d, _series(scenarios.paper_grid(), 3.0, lambda t: [1.0] * 4), [_reconfig(1, "initial", 0)])
    first, second = faults
    assert first["band_after"] is None and first["sharing_spread"] is None
    assert second["band_after"] == 0.0 and second["sharing_spread"] < 1e-12
    for name in ("band 1 s after each fault is handled", SHARING):
        assert not crit[name]["pass"] and "no window after the faults at [0.4]" in crit[name]["note"], crit[name]


def test_judge_restarted_process_must_be_back():
    from services.drill_judge import restart_criterion, restarts

    log = [{"what": "killed manager", "tick": 200, "restart_at": 5.3, "restarted": True, "back_tick": 7100},
           {"what": "killed controller/2", "tick": 500, "restart_at": 4.5}]
    rs = restarts(log)
    assert [(r["process"], r["back_tick"]) for r in rs] == [("manager", 7100), ("controller/2", None)]
    (c,) = restart_criterion(rs)
    assert not c["pass"] and "controller/2" in c["note"] and (c["value"], c["limit"]) == (1, 2)
    assert restart_criterion(restarts(log[:1]))[0]["pass"]
    assert restart_criterion(restarts([{"what": "killed manager", "tick": 3}])) == []  # killed for good


def _synthetic_run(tmp_path, reconfigs, *, name="synthetic", manager_json=None):
    """A recorded 1 s run of the paper grid in lockstep (every tick, V at V_r, equal
    sharing) with a drop of link 0->1 at 0.3 s that controller 1 reports stale at tick
    302; the manager's record is a records.ManagerReport of `reconfigs` (or the raw text
    `manager_json`).  Returns (drill, scenario, run dir)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dcmg_model.local_law import LocalLaw, Peer
    from services import protocol as P
    from services import records as R

    f = tmp_path / f"{name}.toml"
    f.write_text(f'name = "{name}"\nscenario = "paper"\nduration = 1.0\nkeep_scenario_events = false\n'
                 '[[faults]]\ntype = "link"\nt = 0.3\nkind = "drop"\ndst = 1\nsrc = 0\n'
                 '[criteria]\nafter_s = 0.3\ndetection_ticks = 3\nredesign_s = 1.0\n'
                 'min_redesigns = 2\ncertified = true\n')
    d = D.load_drill(str(f))
    sc, _ = D.scenario_for(d, tmp_path)
    g = sc.grid
    N, L, V_ = g.N, g.L, P.SCHEMA_VERSION
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    n = int(round(d.duration / d.period)) + 1
    I_t = [1.0 * x.P_n for x in g.dgs]  # s_i = 1 A/kW everywhere
    truth = [P.TruthRow(v=V_, tick=k, t=k * d.period, V=[g.V_ref] * N, I_t=I_t, I_load=I_t, I_l=[0.0] * L,
                        closed=[True] * L, tripped=[False] * N, Y=[0.0] * N, I=[0.0] * N, P=[0.0] * N,
                        stamp=k * 1_000_000) for k in range(n)]
    rows = [("truth", P.encode(P.TruthBatch(V_, b, truth[k:k + 50]))) for b, k in enumerate(range(0, n, 50))]
    # the readings the control side saw: noisy, never judged (a 10 % error here changes nothing)
    rows += [("telemetry", P.encode(P.Telemetry(v=V_, tick=k, t=k * d.period, V=[1.1 * g.V_ref] * N,
                                                I_t=[0.5 * x for x in I_t], I_load=I_t, I_l=[0.0] * L, closed=[True] * L,
                                                tripped=[False] * N, stamp=k * 1_000_000)))
             for k in range(0, n, 5)]
    for i, x in enumerate(g.dgs):
        law = LocalLaw(i, (-2.0, -5.0, -500.0), g.V_ref, 48.7, 13.5, x.P_n, d.period,
                       tuple(Peer(j, 1.0) for j in sorted({(i - 1) % N, (i + 1) % N})))
        rows.append(("config", P.encode(P.Config(V_, 1, i, law, 0, 3))))
    for k in (290, 302, 310):
        rows.append(("status", P.encode(P.Status(V_, "controller", 1, k, 1, {}, stale_peers=[0] if k >= 302 else []))))
    pq.write_table(pa.table({"category": [c for c, _ in rows], "payload": [b for _, b in rows]}),
                   str(run / "raw" / "streams.parquet"))
    pd.DataFrame({f"u_{x.name}": [48.0] * n for x in g.dgs}).to_parquet(run / "trace.parquet")
    if manager_json is not None:
        (run / "manager.json").write_text(manager_json)
    else:
        R.write_atomic(run / "manager.json", R.ManagerReport(
            epoch=reconfigs[-1].epoch, reconfigs=reconfigs, history=[], counters={"redesigns": len(reconfigs) - 1},
            lost_links=[[1, 0]]))
    return d, sc, run


def test_judge_reads_a_manager_report(tmp_path):
    """The judge decodes manager.json as a records.ManagerReport: the certified re-design
    without the dropped link, active 98 ticks after its detection, passes every criterion."""
    from services import records as R

    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], certified=True, lost_links=[[1, 0]],
                      all_active_s=0.12, all_active_s_by_trigger={"1": 0.12}, certify_s=0.0,
                      actual=R.ActualCheck(max_real_eig=-0.28))]
    d, sc, run = _synthetic_run(tmp_path, recs)
    rep = D.analyse(d, sc, run)
    failed = [c for c in rep["criteria"] if not c["pass"]]
    assert not failed and rep["passed"], failed
    assert rep["ticks"] == {"expected": 1001, "stream": "truth", "recorded": 1001, "trace_rows": 1001,
                            "contiguous": True, "missing_commands": 0}
    assert rep["band_during"]["max"] == 0.0  # the truth (at V_ref), not the readings (10 % off)
    (x,) = rep["detection"]
    assert x["link"] == [1, 0] and x["fault_tick"] == 300 and x["detected_tick"] == 302 and x["ticks"] == 2
    assert x["active_tick"] == x["certified_active_tick"] == 400 and x["certified"] is True
    assert x["detect_to_certified_active_ticks"] == 98
    assert abs(x["detect_to_certified_active_s"] - 0.098) < 1e-12
    (t,) = rep["triggers"]
    assert t["epochs"] == [2] and t["react_s"] == 0.12 and t["max_real_eig_actual"] == -0.28
    assert rep["redesign_s"] == [0.12]
    (f,) = rep["faults"]
    assert f["handled_t"] == 0.4 and f["redesigns"] == 1 and f["band_after"] == 0.0 and f["sharing_spread"] < 1e-12
    assert rep["manager"] == {"epoch": 2, "lost_links": [[1, 0]], "counters": {"redesigns": 1}}
    # the report keeps the reconfigs as plain JSON (every field of the Struct)
    assert rep["reconfigs"][1]["lost_links"] == [[1, 0]] and rep["reconfigs"][1]["actual"]["max_real_eig"] == -0.28
    D.write_report(rep, d, tmp_path)
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["passed"] and (tmp_path / "report.md").exists() and (tmp_path / "drill_voltages.png").exists()


def test_judge_uncertified_redesign_fails(tmp_path):
    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], lost_links=[[1, 0]], all_active_s=0.12)]
    d, sc, run = _synthetic_run(tmp_path, recs)
    rep = D.analyse(d, sc, run)
    bad = {c["name"]: c for c in rep["criteria"] if not c["pass"]}
    assert set(bad) == {"every re-design ends certified",
                        "detection -> certified re-design without the link active [s wall]"}, bad
    assert "not certified after ['lost links [(1, 0)]']" in bad["every re-design ends certified"]["note"]
    assert rep["detection"][0]["certified"] is False and "certified_active_tick" not in rep["detection"][0]


def test_judge_refuses_a_manager_record_it_cannot_read(tmp_path):
    """A manager.json that is not a ManagerReport (a renamed field) fails the drill with the
    file and the field named, instead of judging without the manager's record."""
    d, sc, run = _synthetic_run(tmp_path, [], manager_json='{"epoch": 1, "reconfigs": [], "history": [], '
                                                          '"counters": {}, "lost_link": []}')
    rep = D.analyse(d, sc, run)
    c = next(c for c in rep["criteria"] if c["name"] == "manager record readable")
    assert not c["pass"] and "manager.json" in c["note"] and "lost_link" in c["note"], c
    assert not rep["passed"] and rep["reconfigs"] == [] and rep["triggers"] == []


def test_drill_up_options(tmp_path):
    """A drill's `dcmg up` options (options.UpOptions): its scenario file, mode, period,
    duration, margin and design; the essential streams; a free loopback port."""
    from services.drill_run import up_options
    from services.options import to_argv, validate

    d = D.load_drill("link-drop")
    d.margin, d.period = 30, 2e-3
    o = validate(up_options(d, tmp_path / "scenario.toml", tmp_path, timeout=1.5, wall_timeout=60))
    assert o.scenario.name == str(tmp_path / "scenario.toml") and o.out == str(tmp_path / "run")
    assert (o.mode, o.period, o.duration, o.margin, o.timeout, o.wall_timeout) == ("lockstep", 2e-3, d.duration, 30,
                                                                                  1.5, 60)
    assert o.record == "essential" and o.listen.startswith("tcp/127.0.0.1:") and o.redesign_initial
    assert "--redesign-initial" in to_argv(o)
    with pytest.raises(ValueError, match="--rt-priority 5 is for --mode realtime only"):
        up_options(d, tmp_path / "scenario.toml", tmp_path, rt_priority=5)
    # the execution and its primary steps: from the file, or the command line's override
    from services.drill import with_overrides
    from services.options import DrillOptions

    d = with_overrides(D.load_drill("link-drop"), DrillOptions(execution="converter", period=5e-3, primary_steps=50))
    o = validate(up_options(d, tmp_path / "scenario.toml", tmp_path))
    assert (o.execution, o.period, o.primary_steps) == ("converter", 5e-3, 50)
    assert "--primary-steps" in to_argv(o) and to_argv(o)[to_argv(o).index("--primary-steps") + 1] == "50"
    with pytest.raises(ValueError, match="primary_steps = 0"):
        with_overrides(D.load_drill("link-drop"), msgspec.structs.replace(DrillOptions(), primary_steps=0))


# ---------------------------------------------------------------- the drills (real processes)
# criterion name prefix -> why it fails today (docs/drills.md)
KNOWN: dict[str, str] = {}


# the built-in drills that CI also runs in the converter execution (issue 13; every one of them
# in both executions: benchmarks/drills.py): a controller's crash and rejoin (its converter
# keeps its set-point; lost and late set-points and shares:
# test_lost_or_late_secondary_messages_never_destabilise_the_grid); the rest, islanding included,
# in the benchmark (suite time)
CONVERTER = ("controller-crash",)


def _params():
    out = []
    for n in D.builtin_names():
        marks = [pytest.mark.xfail(strict=True, reason=KNOWN[n])] if n in KNOWN else []
        out.append(pytest.param(n, "networked", marks=marks, id=n))
    out += [pytest.param(n, "converter", id=f"{n}-converter") for n in CONVERTER]
    return out


@pytest.mark.parametrize("name, execution", _params())
def test_builtin_drill(tmp_path, name, execution):
    from services.zsession import free_port

    d = D.load_drill(name)
    d.execution = execution
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, tmp_path / name, listen=ep, wall_timeout=120)
    finally:
        kill_leftovers(ep)
    saved = json.loads((tmp_path / name / "report.json").read_text())
    assert saved["passed"] == rep["passed"]
    assert (tmp_path / name / "report.md").exists() and (tmp_path / name / "drill_voltages.png").exists()
    # nothing lost: every plant tick in the recorder's trace, across every fault
    n_ticks = int(round(d.duration / d.period)) + 1
    assert rep["ticks"]["recorded"] == rep["ticks"]["trace_rows"] == n_ticks, rep["ticks"]
    assert rep["ticks"]["contiguous"]
    # issue 11: judged on the plant's ground truth, with the drill's sensor noise applied
    assert rep["ticks"]["stream"] == "truth", rep["ticks"]
    assert rep["sensor_noise"]["applied"] is d.sensor_noise is True, rep["sensor_noise"]
    if any(isinstance(f, D.LinkFault) and f.kind == "drop" for f in d.faults):
        assert rep["detection"] and all(x["ticks"] is not None and x["ticks"] <= 3 for x in rep["detection"])
    if d.criteria.certified:
        # issue 5: a certified re-design (without the lost link) active within 1 s of detection
        assert rep["triggers"] and all(t["certified"] for t in rep["triggers"]), rep["triggers"]
        for x in rep["detection"]:
            assert x.get("detect_to_certified_active_s") is not None, x
            assert x["detect_to_certified_active_s"] <= d.criteria.redesign_s, x
    if any(isinstance(f, D.ProcessFault) and f.process == "manager" and f.restart for f in d.faults):
        # the restarted manager took over the epoch from its saved state (and re-designed for
        # the step sent after it was back)
        assert rep["manager"]["counters"].get("resumed") == 1, rep["manager"]
        if any(de.after == "manager" for de in d.deferred):
            assert rep["manager"]["epoch"] >= 2
    if name == "manager-away-load":
        # the load step is judged while the manager is away: no re-design in its window
        (kill,) = d.faults
        (step,) = [f for f in rep["faults"] if any(w.startswith("load") for w in f["what"])]
        assert step["redesigns"] == 0 and kill.t < step["window"][0] and step["window"][1] <= kill.restart_at, step
        assert step["sharing_spread"] is not None and step["sharing_spread"] <= 0.02, step
    if any(isinstance(f, D.ProcessFault) and f.process.startswith("controller/") for f in d.faults):
        reasons = " ".join(r["reason"] for r in rep["reconfigs"])
        assert "left" in reasons and "joined" in reasons, reasons
    if name == "islanding":
        _islanding_figures(d, rep, tmp_path / name)
    if d.managers > 1:
        _failover_figures(d, rep, tmp_path / name)
    if name == "links-restored":
        # the delayed link lost, then restored once its shares are fresh again, certified
        recs = rep["reconfigs"]
        lost = [r for r in recs if r["lost_links"] == [[1, 0]]]
        back = [r for r in recs if "links restored" in r["reason"]]
        assert lost and back and back[0]["certified"] and back[0]["lost_links"] == [], [r["reason"] for r in recs]
        assert back[0]["epoch"] > lost[0]["epoch"]
    if name == "blackout-island":
        assert any(" de-energised:" in e["what"] for e in rep["islands"]), rep["islands"]
        assert any("dead-bus" in (r["how"] or "") for r in rep["recloses"]), rep["recloses"]
        trace_events = " ".join(e["what"] for e in rep["islands"])
        assert "re-energised" in trace_events, rep["islands"]
    failed = [c for c in rep["criteria"] if not c["pass"]]
    assert not failed, json.dumps(failed, indent=1)


def _islanding_figures(d, rep, out):
    """Issue 12, islanding: the split handled (every DG active on the island design) within
    1 s of the outage, each re-design certified, the reclose only after the synchronism check
    held (|dV| true at the close within the check's limit), and the live manager's per-island
    operating point after the split that of `dcmg simulate`'s (the theorem per island with the
    true loads) within 0.01 %."""
    import numpy as np

    from dcmg_model.equilibrium import operating_point
    from dcmg_model.io import load_scenario
    from dcmg_model.model import PlantState
    from dcmg_model.schema import LineEvent

    op_ev = next(e for e in d.events if isinstance(e, LineEvent) and not e.closed)
    (split,) = [f for f in rep["faults"] if f["t"] == op_ev.t]
    assert split["redesigns"] >= 1 and split["handled_t"] - op_ev.t <= 1.0, split
    (rc,) = rep["recloses"]
    assert rc["permitted"] and rc["dV_true"] <= 0.005 * 48.0 + 0.2, rc  # the limit plus the ripple
    sc = load_scenario(out / "scenario.toml")
    g = sc.grid
    st = PlantState.initial(sc)
    closed = np.ones(g.L, bool)
    closed[g.line_index(op_ev.line)] = False
    off = operating_point(g, st.loads, closed)
    man = json.loads((out / "run" / "manager.json").read_text())
    (ep,) = [h for h in man["history"] if "opened" in h["reason"]]
    assert off.n_islands == 2
    assert np.max(np.abs(np.array(ep["V_r"]) - off.V_r) / off.V_r) <= 1e-4, (ep["V_r"], off.V_r.tolist())


def _failover_figures(d, rep, out):
    """manager-failover (issue 17): the standby took the lease with a newer term, its
    re-design after the takeover and the one without the lost link are certified, every
    config the controllers took after the takeover is of the new term, nothing was lost."""
    from services.recorder import load_streams

    reasons = [r["reason"] for r in rep["reconfigs"]]
    took = [r for r in rep["reconfigs"] if "took over" in r["reason"]]
    assert took and all(r["certified"] for r in took), reasons
    assert any(r["lost_links"] and r["certified"] for r in rep["reconfigs"]), reasons
    st = load_streams(out / "run" / "raw" / "streams.parquet", ["config", "ack"])
    cfgs = st["config"]
    t_new = max(c.term for c in cfgs)
    assert t_new > 0 and {c.manager for c in cfgs if c.term == t_new} == {"manager-1"}
    first_new = min(c.epoch for c in cfgs if c.term == t_new)
    # every epoch a controller switched to from the takeover on is of the new term
    active = {(a.dg, a.epoch) for a in st["ack"] if a.active and a.epoch >= first_new}
    by = {(c.dg, c.epoch): c.term for c in cfgs}
    assert active and all(by[k] == t_new for k in active), sorted(active)


# ---------------------------------------------------------------- secondary messages lost or late (issue 13)
@pytest.mark.parametrize("name", ["lossy-setpoints", "late-commands"])
def test_lost_or_late_secondary_messages_never_destabilise_the_grid(tmp_path, name):
    """tests/services/drills/: the converter execution with ~20 % of the set-points and shares
    lost or late, the networked one with 10 % of its commands late (the plant's policy: the
    trailing mean for that tick), through the current and constant-power load steps: every
    criterion of the drill (voltages within +/-5 % throughout), and the faults really hit
    that share of the commands (the plant's counters)."""
    from pathlib import Path

    from services.zsession import free_port

    d = D.load_drill(str(Path(__file__).parent / "drills" / f"{name}.toml"))
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, tmp_path / name, listen=ep, wall_timeout=120)
    finally:
        kill_leftovers(ep)
    failed = [c for c in rep["criteria"] if not c["pass"]]
    assert not failed, json.dumps(failed, indent=1)
    assert rep["execution"] == d.execution
    run = json.loads((tmp_path / name / "run" / "run.json").read_text())
    assert run["execution"] == d.execution
    c = run["plant"]["counters"]
    hit = sum(v for k, v in c.items() if k.startswith("fault.cmd."))
    window_cmds = 4 * int(round((5.5 - 0.2) / d.period))
    frac = hit / window_cmds
    want = 0.2 if d.execution == "converter" else 0.1  # loss 0.1 + delay 0.11 of the rest; delay 0.1
    assert 0.6 * want <= frac <= 1.4 * want, (frac, {k: v for k, v in c.items() if "fault" in k})


def test_judge_a_fault_undone_before_it_was_handled_is_judged_with_its_recovery():
    """An isolation from 1 s to 2 s whose certified re-design came 0.5 s after it has no
    window of its own ([2.5, 2) is empty): it is judged with its end, whose window holds
    the state after both; a window left empty by a fault that is not its recovery (a load
    step 0.5 s after another) still fails, named."""
    from dcmg_model import scenarios
    from dcmg_model.schema import LoadEvent

    g = scenarios.paper_grid()
    ser = _series(g, 4.0, lambda t: [1.0, 1.0, 1.0, 1.0])
    d = msgspec.convert({"name": "iso", "duration": 4.0, "keep_scenario_events": False,
                         "faults": [{"type": "link", "t": 1.0, "kind": "isolate", "dst": 2, "until": 2.0}]}, D.Drill)
    recs = [_reconfig(1, "initial", 0), _reconfig(2, "lost links", 1500, trigger=1, tick_trigger=1010)]
    faults, crit = _judge(d, ser, recs)
    assert [f["t"] for f in faults] == [1.0, 2.0]
    assert faults[0]["band_after"] is None and faults[0]["judged_with"] == 2.0
    assert faults[1]["window"] == [pytest.approx(3.0), pytest.approx(4.001)]
    assert crit[SHARING]["pass"] and crit["band 1 s after each fault is handled"]["pass"]
    d2 = _step_drill(LoadEvent(t=1.0, dg="DG2", part="I", scale=0.5), LoadEvent(t=1.5, dg="DG3", part="I", scale=0.5))
    faults, crit = _judge(d2, ser, [_reconfig(1, "initial", 0)])
    assert faults[0]["band_after"] is None and "judged_with" not in faults[0]
    assert not crit[SHARING]["pass"] and "[1.0]" in crit[SHARING]["note"]
