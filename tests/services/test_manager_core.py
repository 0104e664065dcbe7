"""The manager's state machine (services/manager/core.py) driven with plain messages:
no Zenoh, no processes; the published configs and status texts are captured.  The
telemetry holds only what the instruments give (V, I_t, I_load, I_l, breakers, u)."""

from __future__ import annotations

import ast
import collections
from pathlib import Path

import msgspec
import numpy as np
import pytest

from dcmg_model.equilibrium import Loads, operating_point
from dcmg_model.sensors import SensorModel
from services import protocol as P
from services.manager.core import ManagerCore
from services.manager.detect import LOST_AFTER_S, LOST_AFTER_TICKS
from services.options import ManagerOptions


@pytest.fixture(scope="module")
def paper():
    from dcmg_model import scenarios
    from services.manager import initial_design

    sc = scenarios.get("paper")
    return sc, initial_design(sc, None)


def _telemetry(sc, tick, u=None, V=None, I_load=None, closed=None, tripped=None):
    N, L = sc.grid.N, sc.grid.L
    return P.Telemetry(v=P.SCHEMA_VERSION, tick=tick, t=tick * 1e-3, V=list(V) if V is not None else [48.0] * N,
                       I_t=[10.0] * N, I_load=list(I_load) if I_load is not None else [10.0] * N, I_l=[0.0] * L,
                       closed=closed or [True] * L, tripped=tripped or [False] * N, stamp=0,
                       u=list(u) if u is not None else [])


def _core(sc, d0, **kw):
    kw = {"precompute_s": 30.0, "contingencies": "links", "background": "none", **kw}
    core = ManagerCore(sc, d0, ManagerOptions(**kw), collections.Counter())
    sent, said = [], []
    core.send = lambda cfgs: sent.append(dict(cfgs))
    core.say = said.append
    return core, sent, said


def _close(core):
    if core.solver is not None:
        core.solver.close()


def test_a_lost_link_gets_its_certified_design_from_the_table(paper):
    sc, d0 = paper
    core, sent, _ = _core(sc, d0)
    try:
        assert core.precomputed["solved"] >= 1 and core.precomputed["left"] == 0
        for i in range(sc.grid.N):
            core.handle(("alive", i, True, 0.0))
        t = 1000.0
        core.handle((_telemetry(sc, 200), t))
        core.lost.clock = lambda: t
        core.handle((P.Status(P.SCHEMA_VERSION, "controller", 1, 200, 1, {}, stale_peers=[0]), t))
        core.handle((_telemetry(sc, 200 + LOST_AFTER_TICKS), t))
        t += LOST_AFTER_S + 0.01
        core.handle((_telemetry(sc, 200 + LOST_AFTER_TICKS), t))
        assert not core.triggers  # telemetry confirms nothing: the listener's report does
        core.handle((P.Status(P.SCHEMA_VERSION, "controller", 1, 200 + LOST_AFTER_TICKS, 1, {}, stale_peers=[0]), t))
        assert [x.reason for x in core.triggers] == ["lost links [(1, 0)]"]
        core.redesign()
        assert core.epoch == 2 and len(sent) == 1
        rec = core.book.reconfigs[-1]
        assert rec.certified and rec.phase == "single" and "contingency table" in rec.method
        assert rec.activation_tick == 200 + LOST_AFTER_TICKS + core.opts.margin
        for i, c in sent[0].items():
            assert c.epoch == 2 and c.activation_tick == rec.activation_tick
            assert not {(i, j) for j in c.law.peer_js()} & {(0, 1), (1, 0)}
            assert c.law.lead is not None and c.law.lead.tick == rec.activation_tick  # from I_l = 0 measured
        # every DG acknowledges the switch: the record is complete
        for i in range(sc.grid.N):
            core.handle((P.ConfigAck(P.SCHEMA_VERSION, i, 2, rec.activation_tick, True, rec.activation_tick), t + 0.1))
        assert rec.all_active_s == pytest.approx(0.1, abs=0.05) and rec.ticks == rec.activation_tick
    finally:
        _close(core)


def _dg2_leaves(core, sc, d0):
    """Every controller alive, the first telemetry, then DG 2's controller leaves (not in the
    table: only links were precomputed) and the worker re-designs."""
    for i in range(sc.grid.N):
        core.handle(("alive", i, True, 0.0))
    core.handle(_telemetry(sc, 100, d0.equilibrium.u_s))
    core.handle(("alive", 2, False, 5.0))
    core.redesign()


def test_an_unknown_configuration_gets_a_reaction_then_its_certificate(paper):
    sc, d0 = paper
    core, sent, _ = _core(sc, d0)
    try:
        _dg2_leaves(core, sc, d0)
        rec = core.book.reconfigs[-1]
        assert rec.phase == "reaction" and not rec.certified and rec.absent == [2]
        assert all(2 not in c.law.peer_js() for c in sent[-1].values())
        req = core.table.request
        assert req is not None and req.key[1] == (2,)
        g = core.solver.solve(req.key)  # what the contingency thread does
        core.redesigner.cache[req.key] = g
        from services.manager.contingency import CertDone

        core.handle(CertDone(req, 0.5, True))
        core.redesign()
        rec2 = core.book.reconfigs[-1]
        assert rec2.phase == "certified" and rec2.certified and rec2.answers == [rec.trigger]
        assert rec2.reason == rec.reason and core.epoch == 3
    finally:
        _close(core)


def test_a_superseded_certificate_is_answered_by_the_certified_epoch_in_force(paper):
    """DG 2's controller leaves (a reaction, its certificate asked for) and comes back before
    that certificate is done: the return is certified at once (the start configuration);
    the late certificate, for a configuration no longer in force, is superseded - its trigger
    is answered by the certified epoch in force, so every trigger ends certified (chaos seeds
    islands8-3, -4: the judge saw the leave end on its uncertified reaction)."""
    from services.drill_judge import triggers
    from services.manager.contingency import CertDone

    sc, d0 = paper
    core, sent, _ = _core(sc, d0)
    try:
        _dg2_leaves(core, sc, d0)
        react = core.book.reconfigs[-1]
        req = core.table.request
        assert react.phase == "reaction" and req is not None
        core.handle(("alive", 2, True, 6.0))
        core.redesign()
        back = core.book.reconfigs[-1]
        assert back.certified and back.trigger != react.trigger and core.epoch == 3
        for i in range(sc.grid.N):
            core.handle((P.ConfigAck(P.SCHEMA_VERSION, i, 3, back.activation_tick, True, back.activation_tick), 6.2))
        core.handle(CertDone(req, 0.5, False))  # done, but DG 2 is back: superseded
        assert not core.orphans and react.trigger in back.answers
        assert back.all_active_s_by_trigger[str(react.trigger)] == pytest.approx(1.2, abs=0.05)
        tr = {t["reason"]: t for t in triggers(core.book.reconfigs)}
        assert all(t["certified"] for t in tr.values()) and len(tr) == 2, tr
        # ... but not by an uncertified epoch in force: then the next certified re-design does
        core.handle(("alive", 1, False, 7.0))
        core.redesign()
        assert not core.book.reconfigs[-1].certified
        core.handle(CertDone(msgspec.structs.replace(req, trigger=99), 0.5, False))
        assert core.orphans == {99: req.t_trig}
    finally:
        _close(core)


def test_bad_telemetry_is_counted_and_named_not_fatal(paper, capsys):
    sc, d0 = paper
    core, _, _ = _core(sc, d0, redesign=False)
    N, L = sc.grid.N, sc.grid.L
    bad = P.Telemetry(v=P.SCHEMA_VERSION, tick=1, t=0.0, V=[48.0], I_t=[1.0], I_load=[1.0], I_l=[0.0],
                      closed=[True], tripped=[False], stamp=0)
    core.handle(bad)
    assert core.counters["rejected.telemetry"] == 1 and core.tick == -1
    nan = _telemetry(sc, 2, V=[48.0, float("nan"), 48.0, 48.0])
    core.handle(nan)
    core.handle(_telemetry(sc, 2, I_load=[10.0, 10.0, float("inf"), 10.0]))
    core.handle(_telemetry(sc, 2, u=[1.0]))
    rc, dead = _telemetry(sc, 2), _telemetry(sc, 2)
    rc.reclose = [True]  # issue 12: the interlock's contacts per line, the dead PCCs per DG
    dead.dead = [True] * (N + 1)
    core.handle(rc)
    core.handle(dead)
    held = _telemetry(sc, 2)
    held.held = [True]  # the converters' hold contacts: per DG
    core.handle(held)
    assert core.counters["rejected.telemetry"] == 7 and core.tick == -1
    assert core.rejected == {"V": 1, "V[1]": 1, "I_load[2]": 1, "u": 1, "reclose": 1, "dead": 1, "held": 1}
    err = capsys.readouterr().err + capsys.readouterr().out
    assert f"held has 1 entries, expected 0 or {N}" in err
    assert "V has 1 entries, expected 4" in err and "V[1] = nan is not finite" in err, err
    assert "I_load[2] = inf" in err and "u has 1 entries" in err
    assert f"reclose has 1 entries, expected 0 or {L}" in err and f"dead has {N + 1} entries, expected 0 or {N}" in err
    # an unmetered line reads NaN: that is no error
    tel = _telemetry(sc, 3)
    tel.I_l = [0.0] * (L - 1) + [float("nan")]
    core.handle(tel)
    assert core.tick == 3 and core.counters["rejected.telemetry"] == 7 and N == 4


def _noisy_run(core, sc, loads_of, n, seed=0, t0=0.0):
    """n telemetry samples (every 5 ticks) of the true loads loads_of(tick) at their
    operating point, through the plant's instruments; returns the triggers' reasons."""
    g = sc.grid
    sens = SensorModel.default(g, seed)
    out, ops = [], {}
    for s in range(n):
        k = 5 * s
        ld = loads_of(k)
        V = ops[id(ld)] if id(ld) in ops else ops.setdefault(id(ld), operating_point(g, ld).V_r)
        tel = _telemetry(sc, k, V=sens.measure("V", k, V), I_load=sens.measure("I_load", k, ld.current(V)),
                         u=core.design.equilibrium.u_s)
        core.handle((tel, t0 + k * 1e-3))
        out += [x.reason for x in core.triggers]
        if core.triggers:
            core.redesign()
    return out


def test_the_manager_never_reads_the_scenarios_events(paper):
    """A manager given the scenario with its events replaced by garbage publishes the same
    configs for the same telemetry: initial, after a measured load step (the immediate
    reaction) and its certified re-design."""
    from dcmg_model.schema import DGTripEvent, LineEvent, LoadEvent
    from services.manager.contingency import CertDone

    sc, d0 = paper
    junk = msgspec.structs.replace(sc, events=[LoadEvent(0.0, "*", "ZIP", scale=7.0), LineEvent(0.0, "L1", False),
                                               DGTripEvent(0.0, "DG2"), LoadEvent(0.5, 1, "P", value=1e4)])
    base = Loads.nominal(sc.grid)
    step = base.copy()
    step.I[1] += 0.2 * base.current(np.full(4, 48.0))[1]
    runs = []
    for scen in (sc, junk):
        core, sent, _ = _core(scen, d0, precompute_s=0.0)
        sent.append(dict(core.book.configs))  # the first configs (the service's setup() sends them)
        try:
            for i in range(sc.grid.N):
                core.handle(("alive", i, True, 0.0))
            reasons = _noisy_run(core, sc, lambda k: base if k < 1000 else step, 400)
            req = core.table.request
            assert req is not None and req.key[3] >= 1  # the estimate's band is certified for
            core.redesigner.cache[req.key] = core.solver.solve(req.key)
            core.handle(CertDone(req, 0.5, True))
            core.redesign()
            runs.append((reasons, sent, [r.phase for r in core.book.reconfigs], core.design))
        finally:
            _close(core)
    (r1, s1, ph1, d1), (r2, s2, ph2, d2) = runs
    assert r1 == r2 and len(r1) == 1 and "load at DG2 changed by +2" in r1[0], r1
    assert ph1 == ph2 == ["reaction", "certified"]
    assert len(s1) == len(s2) == 3
    for a, b in zip(s1, s2):
        assert {i: c.law for i, c in a.items()} == {i: c.law for i, c in b.items()}
    assert all(c.v0 is None for c in s1[0].values())  # no integrator state known at the start
    cov = d1.certificate.covers
    assert d1.certified and cov.estimate is not None and cov.estimate.states == 4
    assert d1.equilibrium == d2.equilibrium and d1.global_.k == d2.global_.k


def test_the_manager_package_reads_no_ground_truth():
    """Structurally: no module of services/manager reads a scenario's events, builds the
    scenario's initial plant state or its declared load states, or a Telemetry's load
    fields (the estimate is all it has)."""
    root = Path(__file__).resolve().parents[2] / "services" / "manager"
    for f in sorted(root.glob("*.py")):
        tree = ast.parse(f.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute):
                base = node.value
                name = base.id if isinstance(base, ast.Name) else (base.attr if isinstance(base, ast.Attribute) else "")
                assert not (node.attr == "events" and "scenario" in name.lower()), (f.name, node.lineno)
                assert not (node.attr == "initial" and name == "PlantState"), (f.name, node.lineno)
                assert not (node.attr in ("Y", "I", "P") and name in ("msg", "tel", "telemetry")), (f.name, node.lineno)
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) == \
                    "declared_load_states":
                arg = node.args[0] if node.args else None
                assert not (isinstance(arg, ast.Name) and "scenario" in arg.id), (f.name, node.lineno)


def test_pure_noise_never_triggers_the_manager(paper):
    """5000 telemetry samples (25 s of plant time) of the nominal loads through the default
    instruments: no trigger, no re-design; the first estimate is made from the first window."""
    sc, d0 = paper
    core, sent, _ = _core(sc, d0, precompute_s=0.0)
    try:
        base = Loads.nominal(sc.grid)
        assert _noisy_run(core, sc, lambda k: base, 5000, seed=3) == []
        assert core.change.ready and core.epoch == 1 and sent == [] and core.counters["rejected.telemetry"] == 0
    finally:
        _close(core)


def test_a_restarted_manager_resumes_the_estimate(paper, tmp_path):
    """manager_state.json keeps the band of the estimate the design in force was made for
    (never a true load parameter); a manager restarted with --resume compares the loads
    it measures with it: the same loads give no trigger, a changed one does."""
    sc, d0 = paper
    base = Loads.nominal(sc.grid)
    core, _, _ = _core(sc, d0, precompute_s=0.0, redesign_initial=True, out=str(tmp_path))
    try:
        for i in range(sc.grid.N):
            core.handle(("alive", i, True, 0.0))
        assert _noisy_run(core, sc, lambda k: base, 60, seed=4) == ["initial load estimate"]
        band = core.change.estimate.band
    finally:
        _close(core)
    from services import records as R

    doc = R.load_state(tmp_path / "manager_state.json")
    assert doc.ref.estimate == band and doc.epoch == core.epoch
    core2, _, _ = _core(sc, d0, precompute_s=0.0, resume=True, out=str(tmp_path))
    try:
        assert core2.change.ready and core2.change.estimate.band == band and core2.epoch == core.epoch
        assert _noisy_run(core2, sc, lambda k: base, 200, seed=5) == []
        step = base.copy()
        step.I[3] += 0.3 * base.current(np.full(4, 48.0))[3]
        assert ["load at DG4" in r for r in _noisy_run(core2, sc, lambda k: step, 100, seed=6)] == [True]
    finally:
        _close(core2)


def test_a_manager_killed_before_its_first_estimate_redesigns_for_it_after_resume(paper, tmp_path):
    """Killed before any load estimate was designed for (the saved state has none): the
    restarted manager re-designs at its first estimate ("initial load estimate"), as at a
    start, instead of taking that estimate as the reference of the nominal design."""
    sc, d0 = paper
    base = Loads.nominal(sc.grid)
    core, _, _ = _core(sc, d0, precompute_s=0.0, redesign_initial=True, out=str(tmp_path))
    core._save_state()  # what Manager.setup does at the start; killed before any telemetry
    _close(core)
    from services import records as R

    assert R.load_state(tmp_path / "manager_state.json").ref.estimate is None
    step = base.copy()
    step.I[1] += 0.3 * base.current(np.full(4, 48.0))[1]
    core2, _, _ = _core(sc, d0, precompute_s=0.0, resume=True, redesign_initial=True, out=str(tmp_path))
    try:
        for i in range(sc.grid.N):
            core2.handle(("alive", i, True, 0.0))
        assert _noisy_run(core2, sc, lambda k: step, 60, seed=7) == ["initial load estimate"]
    finally:
        _close(core2)


def test_held_command_is_the_trailing_mean_of_the_commands(paper):
    """The manager models a silent controller's DG on the mean of its commands over HOLD_TAU
    (what the plant holds), not on the last, noisy, command: a command alternating +-5 V
    around 48.5 V every 10 ticks leaves u_mean within 1 V of 48.5 while u_last is 5 V off."""
    import math

    sc, d0 = paper
    core, _, _ = _core(sc, d0)
    N = sc.grid.N
    for n in range(60):
        u = [48.5 + (5.0 if n % 2 else -5.0)] * N
        core.on_telemetry(_telemetry(sc, 10 * (n + 1), u=u), 0.0)
    assert abs(core.u_last[0] - 48.5) == 5.0
    assert abs(core.u_mean[0] - 48.5) < 1.0
    # one step of the filter is 1 - exp(-dt / HOLD_TAU)
    m0 = core.u_mean[0]
    core.on_telemetry(_telemetry(sc, 10 * 60 + 20, u=[60.0] * N), 0.0)  # 20 ticks after the last
    a = 1.0 - math.exp(-20 * 1e-3 / P.HOLD_TAU)
    assert core.u_mean[0] == pytest.approx(m0 + a * (60.0 - m0), rel=1e-12)


def test_a_held_converter_is_modelled_on_the_value_it_holds(paper):
    """Once the telemetry says a converter holds (Telemetry.held), the manager's held command
    of that DG is the applied value itself, not its mean of the few noisy commands the
    telemetry carried (the plant's mean is over every command); until then a re-design for
    the absent controller waits for it (awaiting_hold), and a controller never seen (not
    started yet, nothing to hold) does not make it wait."""
    sc, d0 = paper
    core, _, _ = _core(sc, d0)
    N = sc.grid.N
    try:
        for i in range(N):
            core.handle(("alive", i, True, 0.0))
        for n in range(40):
            core.on_telemetry(_telemetry(sc, 5 * (n + 1), u=[48.5 + (3.0 if n % 2 else -3.0)] * N), 0.0)
        assert not core.awaiting_hold()
        core.handle(("alive", 1, False, 0.0))  # controller 1 gone: its converter's hold not reported yet
        assert core.absent() == {1} and core.awaiting_hold()
        far = core.u_mean[1]
        tel = _telemetry(sc, 205, u=[48.5, 48.731, 48.5, 48.5])
        tel.held = [False, True, False, False]
        core.on_telemetry(tel, 0.0)
        assert core.u_mean[1] == 48.731 and far != 48.731 and not core.awaiting_hold()
        assert core.u_mean[0] != 48.5  # the others: still the trailing mean
        core.on_telemetry(_telemetry(sc, 210, u=[48.5] * N), 0.0)  # the hold contact off again
        assert core.awaiting_hold()
        # DG 1's breaker open: a tripped DG has no converter in the grid to hold a command
        core.on_telemetry(_telemetry(sc, 215, u=[48.5] * N, tripped=[False, True, False, False]), 0.0)
        assert core.change.state.tripped[1] and not core.awaiting_hold()
    finally:
        _close(core)
    core2, _, _ = _core(sc, d0)
    try:
        core2.handle(("alive", 0, True, 0.0))  # controllers 1..3 never seen
        core2.on_telemetry(_telemetry(sc, 5, u=[48.5] * N), 0.0)
        assert core2.absent() == {1, 2, 3} and not core2.awaiting_hold()
    finally:
        _close(core2)


def test_activation_counts_from_the_newest_telemetry_tick(paper):
    """The subscriber notes the newest usable telemetry tick before the event queue
    (note_tick); a malformed sample does not move it."""
    sc, d0 = paper
    core, _, _ = _core(sc, d0)
    try:
        core.note_tick(_telemetry(sc, 120))
        bad = msgspec.structs.replace(_telemetry(sc, 5000), V=[48.0])
        core.note_tick(bad)
        core.note_tick(_telemetry(sc, 90))
        assert core.tick_seen == 120 and core.tick == -1  # the worker has not seen them yet
    finally:
        _close(core)
