"""The manager's certified re-design (services/manager/redesign.py, Redesigner; issue 5):
the configuration table keyed by lost links, gone DGs, open lines and the load state,
filled by codesign.pipeline.redesign_without; the epochs and configs it publishes
(services/manager/epochs.py).  No processes (the drills run the whole system)."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from dcmg_model.model import PlantState, apply_event
from dcmg_model.schema import LineEvent, LoadEvent
from services.options import ManagerOptions


@pytest.fixture(scope="module")
def paper():
    from dcmg_model import scenarios
    from services.manager import initial_design

    sc = scenarios.get("paper")
    return sc, initial_design(sc, None)


def _links(d):
    return {tuple(x) for x in d.global_.links}


def test_lost_link_certified_without_it_and_table(paper, tmp_path):
    from services.manager import Redesigner

    sc, d0 = paper
    assert d0.certified and (1, 0) in _links(d0)
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    key = R.key(st)
    assert key == ((), (), (), 0)  # the starting configuration: the starting design
    r = R.precompute(key, kinds=("links",))
    n_edges = len({(min(i, j), max(i, j)) for i, j in _links(d0)})
    assert r["solved"] == n_edges and r["left"] == 0, r
    d = R(sc.grid, st, d0, lost_links={(1, 0)})
    info = R.last_info
    assert d.certified and info.certified
    assert "contingency table" in info.method and info.solve_s == 0.0
    assert d.k[1, 0] == 0.0 and d.k[0, 1] == 0.0  # the edge goes in both directions
    assert _links(d) and not {(0, 1), (1, 0)} & _links(d)  # still a consensus, without it
    assert [e.K0 for e in d.local] == [e.K0 for e in d0.local]  # local gains kept
    assert d.certificate.covers.basis == "redesign" and d.certificate.covers.forbidden_edges == [[0, 1]]
    assert "edges [[0, 1]]" in info.covers
    assert info.actual.max_real_eig < 0  # the plant as it runs, linearised
    # the table survives a restart of the manager (same starting design), not another design
    assert R.save_table(tmp_path / "t.json") == n_edges
    R2 = Redesigner(sc, d0)
    assert R2.load_table(tmp_path / "t.json") == n_edges
    R2(sc.grid, st, d0, lost_links={(1, 0)})
    assert R2.n_solved == 0 and R2.last_info.certified
    k = d0.k
    k[0, 1] *= 2
    other = msgspec.structs.replace(d0, global_=msgspec.structs.replace(d0.global_, k=k.tolist()))
    assert Redesigner(sc, other).load_table(tmp_path / "t.json") == 0
    (tmp_path / "bad.json").write_text("{not json")
    assert R2.load_table(tmp_path / "bad.json") == 0  # a damaged table is ignored, not a crash


def test_gone_dg_and_open_line_certified(paper):
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    R.u_hold = list(d0.equilibrium.u_s)
    d = R(sc.grid, st, d0, absent={2})
    assert d.certified
    assert not d.k[2].any() and not d.k[:, 2].any()  # no link to or from the absent DG
    act = R.last_info.actual
    assert act.held == [2] and act.max_real_eig is not None  # its command held by the plant
    assert "DGs [2] without consensus" in R.last_info.covers and d.certificate.covers.gone_dgs == [2]
    s2 = st.copy()
    apply_event(sc.grid, s2, LineEvent(0.5, "L4", False))
    d = R(sc.grid, s2, d0)
    assert d.certified and "open lines ['L4']" in R.last_info.covers
    assert d.certificate.covers.open_lines == ["L4"]
    assert len(d.lines) == sc.grid.L and len(d.grid.lines) == sc.grid.L  # the full grid kept
    assert len(d.equilibrium.I_line) == sc.grid.L
    n = R.n_solved  # reclosed: the starting design's gains again, no solve
    d = R(sc.grid, st, d0)
    assert R.n_solved == n and d.global_.k == d0.global_.k


def test_undeclared_load_state_is_added_to_the_certificate(paper):
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    st = PlantState.initial(sc)
    apply_event(sc.grid, st, LoadEvent(0.5, "DG3", "I", scale=0.37))
    d = R(sc.grid, st, d0)
    assert R.last_info.key[3] == 1 and "+ 1 present" in R.last_info.covers
    assert d.certified and d.certificate.covers.extra_load_states == 1


def test_fixture_design_is_not_claimed_certified(paper):
    from codesign.artifact import fixture_design
    from dcmg_model.equilibrium import operating_point
    from services.manager import Redesigner

    from .conftest import fixture_gains

    sc, _ = paper
    K0, k = fixture_gains(sc.grid)
    fx = fixture_design(sc.grid, K0, k, operating_point(sc.grid))
    R = Redesigner(sc, fx)
    assert not R.enabled
    d = R(sc.grid, PlantState.initial(sc), fx, lost_links={(0, 1)})
    assert not d.certified and d.certificate.covers.basis == "reaction"
    assert "not re-certified" in R.last_info.covers
    assert d.k[0, 1] == 0.0 and d.k[1, 0] == 0.0


def test_reaction_leaves_a_leaving_dg_out(paper):
    """The path without a certificate (an immediate reaction) leaves a leaving DG out of
    the consensus, at zero current; the certified one too."""
    from services.manager import Redesigner, reaction

    sc, d0 = paper
    st = PlantState.initial(sc)
    st.leaving[3] = True
    r = reaction(sc.grid, st, d0)
    assert not r.k[3].any() and not r.k[:, 3].any() and not r.certified
    assert r.equilibrium.I_t[3] == 0.0
    d = Redesigner(sc, d0)(sc.grid, st, d0)
    assert d.certified and d.equilibrium.I_t[3] == 0.0 and d.equilibrium.u_s[3] == d.equilibrium.V_r[3]
    assert not d.k[3].any() and not d.k[:, 3].any()


def test_contingency_kinds_errors_name_the_value():
    from services.options import OptionsError, kinds

    assert kinds("links,dgs") == ("links", "dgs") and kinds("none") == ()
    with pytest.raises(OptionsError, match="'links,cables'"):
        kinds("links,cables")


def test_solver_process_solves_off_the_manager_process(paper):
    from dcmg_model.schema import GridError
    from services.manager import Redesigner, SolverProcess

    sc, d0 = paper
    R = Redesigner(sc, d0)
    sp = SolverProcess(R)
    try:
        key = (((0, 1),), (), (), 0)
        g, solve_s, how = sp.solve(key)
        assert g.certified and solve_s > 0 and "redesign_without" in how
        assert not {(0, 1), (1, 0)} & _links(g)
        assert R.cache == {}  # solved in the other process; the caller keeps it
        with pytest.raises(GridError, match="islands"):  # line L1 open islands DG1
            sp.solve(((), (), (0,), 0))
    finally:
        sp.close()
    assert not sp.proc.is_alive()


def test_epochs_configs_carry_the_law_and_the_lead(paper):
    """Each DG's Config carries Design.local_law(i) (less the links to absent DGs) with its
    part of the reference lead from the activation tick; a restarted controller's config
    has the v0 that continues the held command (LocalLaw.v_for)."""
    from dcmg_model.equilibrium import operating_point, reference_lead
    from services.manager import EpochBook

    sc, d0 = paper
    book = EpochBook(sc.grid, d0, 1e-3, 3)
    st = PlantState.initial(sc)
    I_now = (np.arange(sc.grid.L) - 1.5).tolist()
    lead = reference_lead(sc.grid, operating_point(sc.grid, st.loads, st.closed, ~st.gone), I_now, 0.2)
    cfg = book.make_configs(d0, 2, 100, "test", absent={2}, lead=lead)
    for i, c in cfg.items():
        assert c.law == d0.local_law(i, 1e-3, lead=c.law.lead, drop={2}) and c.activation_tick == 100
        assert c.law.lead.tick == 100 and c.law.lead.V == pytest.approx(lead.V[i]) and c.law.lead.tau == 0.2
        assert 2 not in c.law.peer_js()
        c.check(sc.grid.N)
    assert all(c.law.lead is None for c in book.make_configs(d0, 3, 200, "test").values())
    book.start(cfg)
    V, I_t = list(d0.equilibrium.V_r), list(d0.equilibrium.I_t)
    from dcmg_model.network import arrays

    P_n = arrays(sc.grid).P_n
    c = book.restart_config(1, 150, 30.0, V[1] + 0.1, I_t, P_n)
    s = [x / p for x, p in zip(I_t, P_n)]
    assert c.law.u(V[1] + 0.1, I_t[1], c.v0, s, (), 150) == pytest.approx(30.0)


def test_manager_lead_from_the_latest_telemetry(paper):
    """The lead starts from the latest telemetry's line currents; none with --lead-tau 0
    or before any telemetry; a bad --lead-tau names itself."""
    import collections

    from dcmg_model.equilibrium import operating_point, reference_lead
    from services import protocol as P
    from services.manager.core import ManagerCore

    sc, d0 = paper

    def core(**kw):
        return ManagerCore(sc, d0, ManagerOptions(precompute_s=0, redesign=False, **kw), collections.Counter())

    m = core()
    st = PlantState.initial(sc)
    d_st = m.redesign_fn(sc.grid, st, d0)
    assert m.reconf._lead(st, (), d_st) is None  # nothing measured yet
    N, L = sc.grid.N, sc.grid.L
    I_now = (np.arange(L) - 1.5).tolist()
    tel = P.Telemetry(v=P.SCHEMA_VERSION, tick=0, t=0.0, V=[48.0] * N, I_t=[10.0] * N, I_load=[10.0] * N,
                      I_l=I_now, closed=st.closed.tolist(), tripped=st.tripped.tolist(),
                      Y=st.loads.Y.tolist(), I=st.loads.I.tolist(), P=st.loads.P.tolist(), stamp=0)
    m.handle((tel, 0.0))
    lead = m.reconf._lead(st, {2}, d_st)
    want = reference_lead(sc.grid, operating_point(sc.grid, st.loads, st.closed, ~st.gone), I_now, 0.2)
    assert np.allclose(lead.V, want.V) and lead.I[2] == 0.0 and np.allclose(lead.I[[0, 1, 3]], want.I[[0, 1, 3]])
    m0 = core(lead_tau=0.0)
    m0.handle((tel, 0.0))
    assert m0.reconf._lead(st, (), d_st) is None
    with pytest.raises(ValueError, match="lead_tau = -1"):
        core(lead_tau=-1.0)


def test_the_table_reuses_one_designer(paper):
    """Every entry of the contingency table is solved by the Redesigner's one long-lived
    codesign Designer: after the first link entry, the other link and DG entries build no
    new cvxpy problem (DPP parameters re-used; benchmarks/redesign.py times it)."""
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    key = R.key(PlantState.initial(sc))
    first = R.neighbours(key, ("links",))[0]
    R.gains(first)
    nb = R.designer.form.n_builds()
    r = R.precompute(key, kinds=("links", "dgs"))
    assert r["solved"] >= 4 and R.designer.form.n_builds() == nb
