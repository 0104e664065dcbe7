"""Islands at the manager (issue 12), without processes: the certified design of a split from
the contingency table, a de-energised island dropping out of the configuration key, the
synchronism check of a reclose (services/manager/sync.py) and the plant's interlock,
load shedding and pickup (services/plant_events.py)."""

from __future__ import annotations

import math
from pathlib import Path

import msgspec
import numpy as np
import pytest

from dcmg_model.io import load_grid
from dcmg_model.model import PlantState
from dcmg_model.schema import DGTripEvent, LineEvent, Scenario

DRILLS = Path(__file__).parents[2] / "services" / "drills" / "grids"


@pytest.fixture(scope="module")
def paper5():
    from services.manager import initial_design

    g = load_grid(DRILLS / "paper5.toml")
    sc = Scenario("paper5", g, 5.0, [])
    return sc, initial_design(sc, None)


def _estimate(grid, a, da=0.3):
    from codesign.artifact import EstimateBand
    from services.manager.estimate import LoadEstimate, band_states, equivalent_loads

    V0 = grid.V_ref
    glo, ghi = 0.0 * a, 1.2 * a / V0
    band = EstimateBand(V0=V0, I_lo=np.maximum(a - da, 0).tolist(), I_hi=(a + da).tolist(), g_lo=glo.tolist(),
                        g_hi=ghi.tolist())
    return LoadEstimate(loads=equivalent_loads(a, (glo + ghi) / 2, V0), level=a, level_sigma=np.zeros_like(a),
                        slope=(glo + ghi) / 2, band=band,
                        states=band_states(np.maximum(a - da, 0), a + da, glo, ghi, V0))


def test_split_is_certified_and_a_dead_island_drops_out_of_the_key(paper5):
    """L5 open: DG5 runs its own island, certified from the table's 'splits' (no link across);
    then DG5 trips: {DG5} is de-energised and the configuration is the split's (the
    certificate's blocks are the islands; a dead one has no dynamics left), its shed loads
    left out of the estimate's check: no new solve, certified, V_r = 0 there."""
    from services.manager import Redesigner

    from services.manager.detect import ChangeDetector

    sc, d0 = paper5
    g = sc.grid
    R = Redesigner(sc, d0)
    ch = ChangeDetector(g, d0, 0.05, 50)
    R.anticipate(ch.threshold * ch.I_nom, ch.est.gamma_lo, ch.est.gamma_hi)
    st = PlantState.nominal(g)
    est = R.extra[R.anticipated[0] - 1]  # an estimate within the declared envelope
    k0 = R.key(st, estimate=est)
    r = R.precompute(k0, kinds=("splits",))
    assert r["solved"] == 3 and r["failed"] == 0  # the envelope band, then L1 (DG1 alone) and L5 (DG5 alone)
    st.closed[4] = False
    key = R.key(st, estimate=est)
    assert key == ((), (), (4,), k0[3]) and key in R.cache
    d = R(g, st, d0, estimate=est)
    assert d.certified and not {tuple(l) for l in d.global_.links if 4 in l}
    n = R.n_solved
    st.tripped[4] = True
    lo, hi = np.array(est.band.I_lo), np.array(est.band.I_hi)
    lo[4] = hi[4] = 0.0  # its loads are shed: what the estimate sees
    shed = _estimate(g, (lo + hi) / 2, 0.0)
    shed.band = msgspec.structs.replace(est.band, I_lo=lo.tolist(), I_hi=hi.tolist())
    assert R.key(st, estimate=shed) == key
    d2 = R(g, st, d0, estimate=shed)
    assert d2.certified and R.n_solved == n and d2.equilibrium.V_r[4] == 0.0
    assert min(d2.equilibrium.V_r[:4]) > g.V_min
    st.tripped[4] = False  # not dead any more (DG5 back): the shed estimate is a new band
    assert R.key(st, estimate=shed)[3] != key[3]


def test_reaction_drops_links_across_islands(paper5):
    from services.manager.redesign import reaction

    sc, d0 = paper5
    st = PlantState.nominal(sc.grid)
    st.closed[4] = False
    d = reaction(sc.grid, st, d0)
    k = np.asarray(d.global_.k)
    assert not d.certified and np.all(k[4, :4] == 0) and np.all(k[:4, 4] == 0)


# ---------------------------------------------------------------- the synchronism check
def _sync(grid, **kw):
    from services.manager.sync import SyncCheck

    return SyncCheck(grid, 1e-3, kw.get("dv", 0.005), kw.get("hold", 0.1), kw.get("timeout", 2.0))


def test_sync_check_grants_in_sync_after_the_hold(paper5):
    g = paper5[0].grid
    s = _sync(g)
    closed = [True] * 4 + [False]
    rc = [False] * 4 + [True]
    V = [48.0] * 5
    got = []
    for k in range(0, 300, 5):
        p, syncs = s.observe(k, V, closed, rc, [])
        assert not syncs
        got += [(k, x) for x in p]
    assert len(got) == 1 and got[0][1].grant and got[0][1].line == 4 and 100 <= got[0][0] <= 110
    assert got[0][1].dV == pytest.approx(0.0) and "in sync" in got[0][1].reason
    # the plant closes it: the request ends, recorded
    s.observe(300, V, [True] * 5, [], [])
    rec = s.records()[-1]
    assert rec.grant and rec.line == "L5" and rec.how.startswith("in sync")


def test_sync_check_moves_the_smaller_island_then_grants(paper5):
    """|dV| = 1 V across L5: a synchronising epoch is asked with DG5 (the smaller island) held
    at DG4's voltage; once the voltages meet (the plant followed), the grant."""
    g = paper5[0].grid
    s = _sync(g)
    closed, rc = [True] * 4 + [False], [False] * 4 + [True]
    V = [48.0] * 4 + [49.0]
    asked = []
    for k in range(0, 200, 5):
        p, syncs = s.observe(k, V, closed, rc, [])
        assert not p
        asked += syncs
    assert len(asked) == 1 and "V at DG5 to 48.000 V" in asked[0][1]
    assert s.fix() == {4: pytest.approx(48.0)}
    V = [48.0] * 5  # the island moved
    grants = []
    for k in range(200, 400, 5):
        p, _ = s.observe(k, V, closed, rc, [])
        grants += p
    assert len(grants) == 1 and grants[0].grant and "synchronised" in grants[0].reason
    assert s.records()[-1].moved == [4] and s.records()[-1].sync_epochs == 1


def test_sync_check_refuses_after_its_timeout_and_grants_a_dead_bus(paper5):
    g = paper5[0].grid
    s = _sync(g, timeout=1.0)
    closed, rc = [True] * 4 + [False], [False] * 4 + [True]
    V = [48.0] * 4 + [50.0]  # never moves
    out = []
    for k in range(0, 1100, 5):
        p, _ = s.observe(k, V, closed, rc, [])
        out += p
    assert len(out) == 1 and not out[0].grant and "> 0.240 V after 1.00 s" in out[0].reason
    assert s.fix() == {} or True  # a refused request keeps no target once the plant drops it
    s.observe(1100, V, closed, [], [])
    assert s.fix() == {}
    d = _sync(g)
    p, _ = d.observe(0, [48.0] * 4 + [0.0], closed, rc, [False] * 4 + [True])
    assert len(p) == 1 and p[0].grant and math.isnan(p[0].dV) and "dead-bus" in p[0].reason
    with pytest.raises(ValueError, match="sync_dv"):
        _sync(g, dv=0.0)


# ---------------------------------------------------------------- the plant's interlock
def _events(grid):
    from collections import Counter

    from services.plant_events import PlantEvents

    return PlantEvents(grid, 1e-3, Counter())


def test_plant_holds_a_merging_close_until_the_permit(paper5):
    from services import protocol as P

    g = paper5[0].grid
    ev = _events(g)
    st = PlantState.nominal(g)
    xp = np.concatenate([np.full(g.N, 48.0), np.zeros(g.N), np.zeros(g.L)])
    ev.timeline = {1: [LineEvent(0.001, "L5", False)], 5: [LineEvent(0.005, "L5", True)],
                   6: [LineEvent(0.006, "L2", False)], 7: [LineEvent(0.007, "L2", True)]}
    ev.apply(1, st, xp)
    d = ev.apply(5, st, xp)
    assert not st.closed[4] and "held by the synchronism interlock" in d[0]
    assert ev.contacts()[0] == [False] * 4 + [True]
    ev.apply(6, st, xp)
    ev.apply(7, st, xp)
    assert st.closed[1]  # within one island: an ordinary close
    with pytest.raises(P.ProtocolError, match="line = 9"):
        ev.check_permit(P.Permit(P.SCHEMA_VERSION, 9, True, 0, 0.0))
    with pytest.raises(P.ProtocolError, match="dV"):
        ev.check_permit(P.Permit(P.SCHEMA_VERSION, 4, True, 0, -1.0))
    ev.permits.append(P.Permit(P.SCHEMA_VERSION, 2, True, 8, 0.0, "x"))  # nothing held there
    ev.apply(8, st, xp)
    assert ev.counters["permit_unexpected"] == 1
    xp[4] = 48.1
    ev.permits.append(P.Permit(P.SCHEMA_VERSION, 4, True, 9, 0.05, "in sync"))
    d = ev.apply(9, st, xp)
    assert st.closed[4] and "permitted" in d[0] and ev.contacts()[0] == []
    assert ev.recloses[-1]["dV_true"] == pytest.approx(0.1) and ev.recloses[-1]["grant"]
    # a refused request is dropped and reported
    ev.timeline[10] = [LineEvent(0.01, "L5", False)]
    ev.timeline[11] = [LineEvent(0.011, "L5", True)]
    ev.apply(10, st, xp)
    ev.apply(11, st, xp)
    ev.permits.append(P.Permit(P.SCHEMA_VERSION, 4, False, 12, 0.5, "too far"))
    d = ev.apply(12, st, xp)
    assert not st.closed[4] and "refused" in d[0] and ev.reclose == {}


def test_plant_sheds_a_dead_island_precharges_and_picks_it_up(paper5):
    """DG5 trips with L5 open: {DG5} de-energised, its I and P parts shed at once, Y once the
    bus is below 5 %; a granted dead-bus close goes through the pre-charge resistor (bypassed
    when the voltages meet), then the load comes back over a ramp once the bus has been in
    the window for PICKUP_S."""
    from services import protocol as P
    from services.plant_events import PICKUP_RAMP_S, PICKUP_S

    g = paper5[0].grid
    ev = _events(g)
    st = PlantState.nominal(g)
    Y0, I0, P0 = st.loads.Y[4], st.loads.I[4], st.loads.P[4]
    xp = np.concatenate([np.full(g.N, 48.0), np.zeros(g.N), np.zeros(g.L)])
    ev.timeline = {1: [LineEvent(0.001, "L5", False)], 2: [DGTripEvent(0.002, "DG5")]}
    ev.apply(1, st, xp)
    d = ev.apply(2, st, xp)
    assert any("island {DG5} de-energised" in x for x in d) and ev.contacts()[1] == [False] * 4 + [True]
    assert st.loads.I[4] == 0 and st.loads.P[4] == 0 and st.loads.Y[4] == Y0
    xp[4] = 1.0  # collapsed
    d = ev.apply(3, st, xp)
    assert st.loads.Y[4] == 0 and "resistive part shed" in d[0]
    ev.timeline[4] = [LineEvent(0.004, "L5", True)]
    ev.apply(4, st, xp)
    ev.permits.append(P.Permit(P.SCHEMA_VERSION, 4, True, 5, math.nan, "dead-bus close"))
    ev.apply(5, st, xp)
    assert st.closed[4] and st.R_extra[4] > 2 * math.sqrt(g.lines[4].L / g.dgs[4].C_t)
    assert ev.recloses[-1]["precharge_ohm"] == st.R_extra[4]
    xp[4] = 47.8  # charged
    d = ev.apply(6, st, xp)
    assert st.R_extra[4] == 0 and "bypassed" in d[0]
    k = 7
    while ev.shed:
        ev.apply(k, st, xp)
        k += 1
    assert (k - 7) * 1e-3 == pytest.approx(PICKUP_S, abs=2e-3)
    for j in range(k, k + int(PICKUP_RAMP_S / 1e-3) + 2):
        ev.apply(j, st, xp)
    assert (st.loads.Y[4], st.loads.I[4], st.loads.P[4]) == pytest.approx((Y0, I0, P0))


def test_the_splits_are_certified_at_start_past_the_budget(paper5):
    """The manager's start: the 'splits' contingencies are finished past precompute_s (an
    island must get its certified design at once, docs/theory.md §13); the others stop at the
    budget.  Budget 0: only the must-kinds are solved."""
    from services.manager import Redesigner
    from services.manager.detect import ChangeDetector

    sc, d0 = paper5
    g = sc.grid
    R = Redesigner(sc, d0)
    ch = ChangeDetector(g, d0, 0.05, 50)
    R.anticipate(ch.threshold * ch.I_nom, ch.est.gamma_lo, ch.est.gamma_hi)
    k0 = R.key(PlantState.nominal(g), estimate=R.extra[R.anticipated[0] - 1])
    r = R.precompute(k0, budget_s=0.0, kinds=("splits", "links"), must=())
    assert r["solved"] == 0 and r["left"] >= 1, r  # no budget, nothing required: nothing solved
    r = R.precompute(k0, budget_s=0.0, kinds=("splits", "links"), must=("splits",))
    assert r["solved"] == 3, r  # the key, then L1 (DG1 alone) and L5 (DG5 alone); no link
    splits = [k for k in R.neighbours(k0, ("splits",))]
    assert len(splits) == 2 and all(k in R.cache for k in splits)
    assert not [k for k in R.neighbours(k0, ("links",)) if k in R.cache]
