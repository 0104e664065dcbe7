"""The manager's certified re-design (services/manager.py, Redesigner; issue 5): the
configuration table keyed by lost links, gone DGs, open lines and the load state, filled
by codesign.pipeline.redesign_without; no processes (the drills run the whole system)."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from dcmg_model.model import PlantState, apply_event
from dcmg_model.schema import LineEvent, LoadEvent


@pytest.fixture(scope="module")
def paper():
    from dcmg_model import scenarios
    from services.manager import initial_design

    sc = scenarios.get("paper")
    return sc, initial_design(sc, None)


def _links(d):
    return {tuple(x) for x in d["global"]["links"]}


def test_lost_link_certified_without_it_and_table(paper, tmp_path):
    from services.manager import Redesigner

    sc, d0 = paper
    assert d0["certificate"]["valid"] and (1, 0) in _links(d0)
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    key = R.key_locked(st)
    assert key == ((), (), (), 0)  # the starting configuration: the starting design
    r = R.precompute(key, kinds=("links",))
    n_edges = len({(min(i, j), max(i, j)) for i, j in _links(d0)})
    assert r["solved"] == n_edges and r["left"] == 0, r
    d = R(sc.grid, st, d0, lost_links={(1, 0)})
    info = R.last_info
    assert d["certificate"]["valid"] and info["certified"]
    assert "contingency table" in info["method"] and info["solve_s"] == 0.0
    k = np.asarray(d["global"]["k"])
    assert k[1, 0] == 0.0 and k[0, 1] == 0.0  # the edge goes in both directions
    assert _links(d) and not {(0, 1), (1, 0)} & _links(d)  # still a consensus, without it
    assert [e["K0"] for e in d["local"]] == [e["K0"] for e in d0["local"]]  # local gains kept
    assert "edges [[0, 1]]" in info["covers"]
    assert info["actual"]["max_real_eig"] < 0  # the plant as it runs, linearised
    # the table survives a restart of the manager (same starting design), not another design
    assert R.save_table(tmp_path / "t.json") == n_edges
    R2 = Redesigner(sc, d0)
    assert R2.load_table(tmp_path / "t.json") == n_edges
    R2(sc.grid, st, d0, lost_links={(1, 0)})
    assert R2.n_solved == 0 and R2.last_info["certified"]
    other = json.loads(json.dumps(d0))
    other["global"]["k"][0][1] *= 2
    assert Redesigner(sc, other).load_table(tmp_path / "t.json") == 0


def test_gone_dg_and_open_line_certified(paper):
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    R.u_hold = list(d0["equilibrium"]["u_s"])
    d = R(sc.grid, st, d0, absent={2})
    assert d["certificate"]["valid"]
    k = np.asarray(d["global"]["k"])
    assert not k[2].any() and not k[:, 2].any()  # no link to or from the absent DG
    act = R.last_info["actual"]
    assert act["held"] == [2] and act["max_real_eig"] is not None  # its command held by the plant
    assert "DGs [2] without consensus" in R.last_info["covers"]
    s2 = st.copy()
    apply_event(sc.grid, s2, LineEvent(0.5, "L4", False))
    d = R(sc.grid, s2, d0)
    assert d["certificate"]["valid"] and "open lines ['L4']" in R.last_info["covers"]
    assert len(d["lines"]) == sc.grid.L and len(d["grid"]["lines"]) == sc.grid.L  # the full grid kept
    assert len(d["equilibrium"]["I_line"]) == sc.grid.L
    # reclosed: the starting design's gains again, no solve
    n = R.n_solved
    d = R(sc.grid, st, d0)
    assert R.n_solved == n and d["global"]["k"] == d0["global"]["k"]


def test_undeclared_load_state_is_added_to_the_certificate(paper):
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    apply_event(sc.grid, st, LoadEvent(0.5, "DG3", "I", scale=0.37))
    d = R(sc.grid, st, d0)
    assert R.last_info["key"][3] == 1 and "+ 1 present" in R.last_info["covers"]
    assert d["certificate"]["valid"]


def test_fixture_design_is_not_claimed_certified(paper):
    from dcmg_model.equilibrium import operating_point
    from services.manager import Redesigner, design_doc

    from .conftest import fixture_gains

    sc, _ = paper
    K0, k = fixture_gains(sc.grid)
    fx = design_doc(sc.grid, K0, k, operating_point(sc.grid))
    R = Redesigner(sc, fx)
    assert not R.enabled
    d = R(sc.grid, PlantState.initial(sc), fx, lost_links={(0, 1)})
    assert not d["certificate"]["valid"] and "not re-certified" in d["certificate"]["status"]
    assert np.asarray(d["global"]["k"])[0, 1] == 0.0


def test_contingency_kinds_errors_name_the_value():
    from services.manager import _kinds

    assert _kinds("links,dgs") == ("links", "dgs") and _kinds("none") == ()
    with pytest.raises(SystemExit, match="'links,cables'"):
        _kinds("links,cables")


def test_solver_process_solves_off_the_manager_process(paper):
    from dcmg_model.schema import GridError
    from services.manager import Redesigner, SolverProcess

    sc, d0 = paper
    R = Redesigner(sc, d0)
    sp = SolverProcess(R)
    try:
        key = (((0, 1),), (), (), 0)
        g, solve_s, how = sp.solve(key)
        assert g["certificate"]["valid"] and solve_s > 0 and "redesign_without" in how
        assert not {(0, 1), (1, 0)} & {tuple(x) for x in g["global"]["links"]}
        assert R.cache == {}  # solved in the other process; the caller keeps it
        with pytest.raises(GridError, match="islands"):  # line L1 open islands DG1
            sp.solve(((), (), (0,), 0))
    finally:
        sp.close()
    assert not sp.proc.is_alive()


def _telemetry(sc, st, tick):
    from services import protocol as P

    N, L = sc.grid.N, sc.grid.L
    return P.Telemetry(v=P.SCHEMA_VERSION, tick=tick, t=tick * 1e-3, V=[48.0] * N, I_t=[10.0] * N,
                       I_load=[10.0] * N, I_l=[0.0] * L, closed=st.closed.tolist(),
                       tripped=st.tripped.tolist(), Y=st.loads.Y.tolist(), I=st.loads.I.tolist(),
                       P=st.loads.P.tolist(), stamp=0)


def test_ramped_load_is_designed_for_once_steady(paper):
    """A load ramped in over 20 ticks (a soft start) triggers one re-design, after the
    loads have been steady LOAD_SETTLE_TICKS ticks, for the end state; a line switched
    meanwhile triggers at once; a load that never settles triggers after
    LOAD_SETTLE_MAX_TICKS."""
    from services.manager import LOAD_SETTLE_MAX_TICKS, LOAD_SETTLE_TICKS, Manager

    sc, d0 = paper
    m = Manager(sc, d0)
    st = PlantState.initial(sc)
    m.on_telemetry(_telemetry(sc, st, 0), None)
    assert not m.trigger.is_set()
    I_end = np.array([d.load.I for d in sc.grid.dgs]) * 1.0
    I0 = st.loads.I.copy()
    for k in range(1, 21):  # the ramp: one step per tick, telemetry every tick
        st.loads.I[:] = I0 + (I_end - I0) * k / 20
        m.on_telemetry(_telemetry(sc, st, k), None)
        assert not m.trigger.is_set(), k
    for k in range(21, 20 + LOAD_SETTLE_TICKS):  # steady, not long enough yet
        m.on_telemetry(_telemetry(sc, st, k), None)
        assert not m.trigger.is_set(), k
    m.on_telemetry(_telemetry(sc, st, 20 + LOAD_SETTLE_TICKS), None)
    assert m.trigger.is_set() and len(m.reasons) == 1 and "load I" in m.reasons[0], m.reasons
    assert np.allclose(m.ref_state.loads.I, I_end)  # designed for the end of the ramp
    m.trigger.clear()
    # a line opened during a load ramp: at once
    k0 = 100
    st.loads.I[:] = I_end * 0.5
    m.on_telemetry(_telemetry(sc, st, k0), None)
    assert not m.trigger.is_set()
    st.closed[3] = False
    m.on_telemetry(_telemetry(sc, st, k0 + 1), None)
    assert m.trigger.is_set() and "line" in m.reasons[-1], m.reasons
    m.trigger.clear()
    # a load moving every tick never settles: designed for after LOAD_SETTLE_MAX_TICKS
    k0 = 200
    for k in range(k0, k0 + LOAD_SETTLE_MAX_TICKS + 3):
        st.loads.I[:] = I_end * (0.5 + 0.5 * (k - k0) / LOAD_SETTLE_MAX_TICKS)
        m.on_telemetry(_telemetry(sc, st, k), None)
        if m.trigger.is_set():
            break
    assert m.trigger.is_set() and k - k0 == LOAD_SETTLE_MAX_TICKS + 1, k - k0  # first move at k0 + 1
    # settle 0: the former behaviour, a load change beyond the threshold at once
    m0 = Manager(sc, d0, load_settle_ticks=0)
    st0 = PlantState.initial(sc)
    m0.on_telemetry(_telemetry(sc, st0, 0), None)
    st0.loads.I[:] = I_end
    m0.on_telemetry(_telemetry(sc, st0, 1), None)
    assert m0.trigger.is_set()
    with pytest.raises(ValueError, match="load_settle_ticks = -1"):
        Manager(sc, d0, load_settle_ticks=-1)


def test_leaving_dg_is_designed_out_once_and_gets_zero_current(paper):
    """A DG announced as leaving (Telemetry.leaving, dg_leave) triggers a re-design at
    once; the design leaves it out (certified, its current reference 0, its links gone);
    its breaker opening later (leaving -> tripped) triggers nothing more."""
    from services.manager import Manager

    sc, d0 = paper
    m = Manager(sc, d0)
    st = PlantState.initial(sc)
    m.on_telemetry(_telemetry(sc, st, 0), None)
    st.leaving[3] = True
    msg = msgspec.structs.replace(_telemetry(sc, st, 5), leaving=st.leaving.tolist())
    m.on_telemetry(msg, None)
    assert m.trigger.is_set() and m.reasons[-1] == "DG DG4 leaving", m.reasons
    m.trigger.clear()
    d = m.redesigner(sc.grid, m.plant_state, d0)
    assert d["certificate"]["valid"] and m.redesigner.last_info["certified"]
    assert d["equilibrium"]["I_t"][3] == 0.0 and d["equilibrium"]["u_s"][3] == d["equilibrium"]["V_r"][3]
    k = np.asarray(d["global"]["k"])
    assert not k[3].any() and not k[:, 3].any()
    # the path without a certificate (an immediate reaction) leaves it out of the consensus too
    from services.manager import redesign

    r = redesign(sc.grid, m.plant_state, d0)
    kr = np.asarray(r["global"]["k"])
    assert not kr[3].any() and not kr[:, 3].any() and not r["certificate"]["valid"]
    assert r["equilibrium"]["I_t"][3] == 0.0
    st.leaving[3] = False
    st.tripped[3] = True  # the breaker opens once the current is shed
    m.on_telemetry(_telemetry(sc, st, 400), None)
    assert not m.trigger.is_set(), m.reasons
    bad = msgspec.structs.replace(_telemetry(sc, st, 401), leaving=[True])
    with pytest.raises(Exception, match="leaving 1"):
        m.on_telemetry(bad, None)


def test_reference_lead_in_the_configs(paper):
    """The manager's configs carry the reference lead of the new operating point from the
    latest telemetry's line currents (dcmg_model.equilibrium.reference_lead); none with
    --lead-tau 0 or before any telemetry; a bad --lead-tau names itself."""
    from dcmg_model.equilibrium import operating_point, reference_lead
    from services.manager import Manager

    sc, d0 = paper
    m = Manager(sc, d0)
    st = PlantState.initial(sc)
    d_st = m.redesigner(sc.grid, st, d0)  # a design made for st (its equilibrium: no second solve)
    assert m._lead(st, (), d_st) is None  # nothing measured yet
    I_now = (np.arange(sc.grid.L) - 1.5).tolist()
    tel = msgspec.structs.replace(_telemetry(sc, st, 0), I_l=I_now)
    m.on_telemetry(tel, None)
    lead = m._lead(st, {2}, d_st)
    want = reference_lead(sc.grid, operating_point(sc.grid, st.loads, st.closed, ~st.gone), I_now, m.lead_tau)
    assert np.allclose(lead.V, want.V) and lead.I[2] == 0.0 and np.allclose(lead.I[[0, 1, 3]], want.I[[0, 1, 3]])
    cfg = m._configs(d0, 2, 100, "test", lead=lead)
    assert [c.lead_V for c in cfg.values()] == pytest.approx(lead.V.tolist())
    assert all(c.lead_tau == m.lead_tau == 0.2 for c in cfg.values())
    assert all(c.lead_tau == 0.0 for c in m._configs(d0, 3, 200, "test").values())
    assert Manager(sc, d0, lead_tau=0.0)._lead(st, (), d_st) is None
    with pytest.raises(ValueError, match="lead_tau = -1"):
        Manager(sc, d0, lead_tau=-1.0)


def test_lost_link_needs_ten_stale_ticks_or_a_stalled_plant(paper):
    """A link reported stale is lost only once stale for LOST_AFTER_TICKS plant ticks
    (and LOST_AFTER_S of wall time); two reports at the same tick confirm it only when
    they are LOST_AFTER_S apart (a stalled plant), not a periodic status sent in the same
    millisecond as the stale-change report (seen in realtime lossy-links)."""
    import time

    from services import protocol as P
    from services.manager import LOST_AFTER_S, LOST_AFTER_TICKS, Manager

    sc, d0 = paper
    m = Manager(sc, d0)
    m.live = {0, 1, 2, 3}
    m.link_since[(1, 0)] = -1000

    def status(tick, stale):
        return P.Status(P.SCHEMA_VERSION, "controller", 1, tick, 1, {}, stale_peers=stale)

    m.on_status(status(500, [0]), None)
    m.on_status(status(500, [0]), None)  # the periodic status, same tick, same moment
    assert not m.trigger.is_set() and not m.lost_links
    m.on_status(status(503, []), None)  # the burst ends: cleared
    assert not m.stale_since
    m.on_status(status(600, [0]), None)
    time.sleep(LOST_AFTER_S + 0.01)
    m.on_status(status(600, [0]), None)  # the ticks have not moved for LOST_AFTER_S: stalled
    assert m.trigger.is_set() and (1, 0) in m.lost_links, m.reasons
    m2 = Manager(sc, d0)
    m2.live = {0, 1, 2, 3}
    m2.link_since[(1, 0)] = -1000
    st = PlantState.initial(sc)
    m2.on_status(status(700, [0]), None)
    m2.on_telemetry(_telemetry(sc, st, 700 + LOST_AFTER_TICKS - 1), None)
    time.sleep(LOST_AFTER_S + 0.01)
    m2.on_telemetry(_telemetry(sc, st, 700 + LOST_AFTER_TICKS - 1), None)
    assert not m2.lost_links  # 9 ticks: not yet
    m2.on_telemetry(_telemetry(sc, st, 700 + LOST_AFTER_TICKS), None)
    assert (1, 0) in m2.lost_links and "lost links" in m2.reasons[-1]
