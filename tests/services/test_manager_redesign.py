"""The manager's certified re-design (services/manager/redesign.py, Redesigner; issue 5):
the configuration table keyed by lost links, gone DGs, open lines and the load estimate's
band, filled by codesign.pipeline.redesign_without; the epochs and configs it publishes
(services/manager/epochs.py).  No processes (the drills run the whole system).  The
tests hand the Redesigner plant states as the manager's view of the plant."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from dcmg_model.model import PlantState, apply_event
from dcmg_model.schema import LineEvent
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


def _estimate(grid, a, glo, ghi, da):
    from codesign.artifact import EstimateBand
    from services.manager.estimate import LoadEstimate, band_states, equivalent_loads

    V0 = grid.V_ref
    band = EstimateBand(V0=V0, I_lo=(a - da).tolist(), I_hi=(a + da).tolist(), g_lo=glo.tolist(), g_hi=ghi.tolist())
    return LoadEstimate(loads=equivalent_loads(a, (glo + ghi) / 2, V0), level=a, level_sigma=np.zeros_like(a),
                        slope=(glo + ghi) / 2, band=band, states=band_states(a - da, a + da, glo, ghi, V0))


def test_the_certificate_covers_the_load_estimate(paper):
    """A load estimate whose band leaves the declared states' sector is certified with its
    four band states (covers.estimate.states == 4, the key's n = 1); one inside it keeps
    the starting design's gains, no solve (states == 0); the operating point is the
    estimate's point.  A band whose CPL part the kept local gains cannot certify fails
    plainly (GridError naming the stage)."""
    from dcmg_model.equilibrium import operating_point
    from dcmg_model.schema import GridError
    from services.manager import Redesigner

    sc, d0 = paper
    R = Redesigner(sc, d0)
    g = sc.grid
    st = PlantState.nominal(g)
    a = st.loads.current(np.full(g.N, g.V_ref))
    big = _estimate(g, 1.2 * a, 0.0 * a, 1.2 * a / g.V_ref, 0.05 * a)  # 20 % more, any composition Z..I
    st.loads = big.loads.copy()
    d = R(g, st, d0, estimate=big)
    info = R.last_info
    assert d.certified and info.key[3] == 1 and d.certificate.covers.estimate.states == 4
    assert "4 band states added" in info.covers and "+/-" in info.covers
    assert d.equilibrium.V_r == pytest.approx(operating_point(g, big.loads).V_r.tolist())
    assert len(d.load_states) == len(d0.load_states) + 4  # what it is certified for
    assert d.certificate.covers.estimate.I_hi == pytest.approx((1.3 * a).tolist())  # certified twice as wide
    # a later estimate within that band (the load switched back, noise) gets it: no solve
    n = R.n_solved
    near = _estimate(g, 1.25 * a, 0.0 * a, 1.2 * a / g.V_ref, 0.05 * a)
    st.loads = near.loads.copy()
    dn = R(g, st, d0, estimate=near)
    assert R.n_solved == n and R.last_info.key[3] == 1 and dn.global_.k == d.global_.k
    assert dn.equilibrium.V_r == pytest.approx(operating_point(g, near.loads).V_r.tolist())
    far = _estimate(g, 1.35 * a, 0.0 * a, 1.2 * a / g.V_ref, 0.05 * a)
    assert R.key(st, estimate=far)[3] == 2
    # the paper declares an I-only state (sector bound 0): any band (which holds Z + P mixes,
    # their curvature) leaves it; the design just made declares the band: one inside it keeps
    # that design's gains, no solve (states == 0)
    inner = _estimate(g, 1.2 * a, 0.1 * a / g.V_ref, 1.0 * a / g.V_ref, 0.02 * a)
    assert not R.inside(inner)
    R2 = Redesigner(sc, d)
    assert R2.inside(inner)
    st.loads = inner.loads.copy()
    d2 = R2(g, st, d, estimate=inner)
    assert R2.n_solved == 0 and R2.last_info.key[3] == 0 and d2.global_.k == d.global_.k
    assert d2.certificate.covers.estimate.states == 0 and "inside the declared states' sector" in R2.last_info.covers
    # a heavy CPL (slope -0.6 a / V0) is beyond the kept K0: no certified design, said so
    cpl = _estimate(g, a, -0.6 * a / g.V_ref, -0.5 * a / g.V_ref, 0.05 * a)
    st.loads = cpl.loads.copy()
    with pytest.raises(GridError, match="certificate|local"):
        R(g, st, d0, estimate=cpl)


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
        g1, _, _ = sp.solve(((), (), (0,), 0))  # line L1 open islands DG1: a design per island
        assert g1.certified and not {l for l in _links(g1) if 0 in l}
        with pytest.raises(GridError, match=r"\(0, 9\)"):  # the solver's error comes back named
            sp.solve((((0, 9),), (), (), 0))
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
                      I_l=I_now, closed=st.closed.tolist(), tripped=st.tripped.tolist(), stamp=0)
    m.handle((tel, 0.0))
    lead = m.reconf._lead(st, {2}, d_st)
    want = reference_lead(sc.grid, operating_point(sc.grid, st.loads, st.closed, ~st.gone), I_now, 0.2)
    assert np.allclose(lead.V, want.V) and lead.I[2] == 0.0 and np.allclose(lead.I[[0, 1, 3]], want.I[[0, 1, 3]])
    # a line without a meter reads NaN: the lead takes it at the equilibrium of the design in force
    tel2 = msgspec.structs.replace(tel, tick=5, I_l=I_now[:-1] + [float("nan")])
    m.handle((tel2, 0.0))
    lead2 = m.reconf._lead(st, set(), d_st)
    want2 = reference_lead(sc.grid, operating_point(sc.grid, st.loads, st.closed, ~st.gone),
                           I_now[:-1] + [m.design.equilibrium.I_line[-1]], 0.2)
    assert np.all(np.isfinite(lead2.V)) and np.allclose(lead2.V, want2.V)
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


def test_the_declared_states_bands_are_certified_ahead(paper, tmp_path):
    """The "loads" contingencies: the bands around the declared load states (what an estimate
    holds before the voltage has moved, twice as wide in current) are certified ahead, as
    their union (on `paper` one band holds them all); the estimate the detector makes of
    a declared state is held by it: certified from the table.  The entries are saved with
    the table and taken back by a restarted manager."""
    from codesign.errormodel import declared_load_states
    from services.manager import Redesigner
    from services.manager.detect import ChangeDetector

    from .test_manager_estimate import Plant

    sc, d0 = paper
    g = sc.grid
    R = Redesigner(sc, d0)
    det = ChangeDetector(g, d0)
    assert R.anticipate(det.threshold * det.I_nom, det.est.gamma_lo, det.est.gamma_hi) == 1
    assert R.anticipate(det.threshold * det.I_nom, det.est.gamma_lo, det.est.gamma_hi) == 0  # once
    u = R.extra[0].band
    for s in declared_load_states(sc):  # the union holds every declared state's current
        a = s.loads.current(np.full(g.N, g.V_ref))
        assert np.all(np.array(u.I_lo) < a) and np.all(a < np.array(u.I_hi))
    key0 = R.key(PlantState.nominal(g))
    assert [k[3] for k in R.neighbours(key0, ("loads",))] == R.anticipated == [1]
    r = R.precompute(key0, kinds=("loads",))
    assert r["solved"] == 1 and r["failed"] == 0, r
    zi = declared_load_states(sc)[2]  # Z + I (the paper's 1 s .. 3 s state)
    plant = Plant(g, zi.loads, seed=31)
    plant.feed(det, 200, stop_at_trigger=False)
    det.rebase()
    st = det.state.copy()
    n = R.n_solved
    d = R(g, st, d0, estimate=det.estimate)
    assert R.n_solved == n and R.last_info.key[3] in R.anticipated and "contingency table" in R.last_info.method
    assert d.certified and d.certificate.covers.estimate.states == 4
    assert R.save_table(tmp_path / "t.json") == 1
    R2 = Redesigner(sc, d0)
    R2.anticipate(det.threshold * det.I_nom, det.est.gamma_lo, det.est.gamma_hi)
    assert R2.load_table(tmp_path / "t.json") == 1 and set(R2.cache) == set(R.cache)
    # a band known to fail is not used: the estimate gets a band of its own
    R.failed[((), (), (), 1)] = "test"
    assert R.key(st, estimate=det.estimate)[3] == 2


def test_a_controller_leaving_before_it_switched_completes_the_record(paper):
    """Issue 17 (two controllers killed at once): an epoch published while controller 2 was
    still live never gets its ack; when 2 leaves, the record completes at the last ack of
    the DGs still live (the judge's 'active at every DG' is not None)."""
    from services import protocol as P
    from services import records as R
    from services.manager import EpochBook

    sc, d0 = paper
    book = EpochBook(sc.grid, d0, 1e-3, 3)
    book.start(book.make_configs(d0, 1, 0, "initial"))
    rec = R.Reconfig(epoch=0, reason="controller 0 left", activation_tick=None, dgs=[1, 2, 3])
    book.publish(d0, 100, "controller 0 left", {0}, None, rec, 10.0, {1: 10.0})
    for dg, t in ((1, 10.2), (3, 10.3)):
        rc, _ = book.ack(P.ConfigAck(P.SCHEMA_VERSION, dg, 2, 100, True, 100), {1, 2, 3}, t)
        assert rc is None  # 2 is live and has not switched
    assert book.recheck({1, 2, 3}) == [] and rec.all_active_s is None
    (done,) = book.recheck({1, 3})  # controller 2 left
    assert done is rec and rec.all_active_s == pytest.approx(0.3) and rec.ticks == 100
    assert book.recheck({1, 3}) == []  # once
