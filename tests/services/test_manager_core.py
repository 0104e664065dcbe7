"""The manager's state machine (services/manager/core.py) driven with plain messages:
no Zenoh, no processes; the published configs and status texts are captured."""

from __future__ import annotations

import collections

import pytest

from dcmg_model.model import PlantState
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


def _telemetry(sc, st, tick, u=None):
    N, L = sc.grid.N, sc.grid.L
    return P.Telemetry(v=P.SCHEMA_VERSION, tick=tick, t=tick * 1e-3, V=[48.0] * N, I_t=[10.0] * N,
                       I_load=[10.0] * N, I_l=[0.0] * L, closed=st.closed.tolist(), tripped=st.tripped.tolist(),
                       Y=st.loads.Y.tolist(), I=st.loads.I.tolist(), P=st.loads.P.tolist(), stamp=0,
                       u=list(u) if u is not None else [])


def _core(sc, d0, **kw):
    core = ManagerCore(sc, d0, ManagerOptions(precompute_s=30.0, contingencies="links", background="none", **kw),
                       collections.Counter())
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
        st = PlantState.initial(sc)
        for i in range(sc.grid.N):
            core.handle(("alive", i, True, 0.0))
        t = 1000.0
        core.handle((_telemetry(sc, st, 200), t))
        core.lost.clock = lambda: t
        core.handle((P.Status(P.SCHEMA_VERSION, "controller", 1, 200, 1, {}, stale_peers=[0]), t))
        core.handle((_telemetry(sc, st, 200 + LOST_AFTER_TICKS - 1), t))
        assert not core.triggers
        t += LOST_AFTER_S + 0.01
        core.handle((_telemetry(sc, st, 200 + LOST_AFTER_TICKS), t))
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


def test_an_unknown_configuration_gets_a_reaction_then_its_certificate(paper):
    sc, d0 = paper
    core, sent, _ = _core(sc, d0)
    try:
        st = PlantState.initial(sc)
        for i in range(sc.grid.N):
            core.handle(("alive", i, True, 0.0))
        core.handle(_telemetry(sc, st, 100, d0.equilibrium.u_s))
        core.handle(("alive", 2, False, 5.0))  # not in the table: only links were precomputed
        core.redesign()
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


def test_bad_telemetry_is_counted_not_fatal(paper):
    sc, d0 = paper
    core, _, _ = _core(sc, d0, redesign=False)
    st = PlantState.initial(sc)
    bad = P.Telemetry(v=P.SCHEMA_VERSION, tick=1, t=0.0, V=[48.0], I_t=[1.0], I_load=[1.0], I_l=[0.0],
                      closed=[True], tripped=[False], Y=[0.0], I=[0.0], P=[0.0], stamp=0)
    core.handle(bad)
    assert core.counters["rejected.telemetry"] == 1 and core.tick == -1
    core.handle(_telemetry(sc, st, 3))
    assert core.tick == 3
