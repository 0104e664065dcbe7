"""Islands (issue 12): the per-island operating point, de-energised islands, the fixed-node
point of the synchronism check, the law's links within islands (the certified designs and
the offline simulation of a split: tests/codesign/test_islands.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from dcmg_model.equilibrium import InfeasibleOperatingPoint, Loads, operating_point
from dcmg_model.io import load_grid
from dcmg_model.islands import deenergised, islands, labels, subgrid
from dcmg_model.laws import HierarchicalLaw, local_pi_gains
from dcmg_model.model import PlantState, eigenvalues, steady_state
from dcmg_model.network import arrays, laplacian
from dcmg_model.schema import GridError

GRID8 = Path(__file__).parents[2] / "services" / "drills" / "grids" / "islands8.toml"
BRIDGE = 8  # L9, the only line between {DG1..DG4} and {DG5..DG8}


@pytest.fixture(scope="module")
def g8():
    return load_grid(GRID8)


def _split(g):
    closed = np.ones(g.L, bool)
    closed[BRIDGE] = False
    return closed


def test_islands_of_open_lines_and_tripped_dgs(g8):
    parts = islands(g8, _split(g8))
    assert [p.dgs for p in parts] == [(0, 1, 2, 3), (4, 5, 6, 7)] and all(p.energised for p in parts)
    assert list(labels(g8, _split(g8))) == [0, 0, 0, 0, 1, 1, 1, 1]
    closed = np.ones(g8.L, bool)
    closed[4] = False  # L5: DG5 alone
    src = np.ones(8, bool)
    src[4] = False
    assert list(np.nonzero(deenergised(g8, closed, src))[0]) == [4]
    assert not deenergised(g8, closed).any()  # DG5 in service: its own island is energised
    sub = subgrid(g8, parts[1])
    assert sub.N == 4 and sub.L == 4 and sub.endpoints() == [(0, 1), (1, 2), (2, 3), (1, 3)]


def test_split_gives_each_island_its_own_theorem(g8):
    """Each island's point is the theorem on that island as a grid of its own: KCL holds per
    island, the open bridge carries nothing, sharing is exact within each island and the two
    islands' ratios differ (their loads per kW differ)."""
    closed = _split(g8)
    op = operating_point(g8, closed=closed)
    assert op.n_islands == 2 and list(op.island) == [0, 0, 0, 0, 1, 1, 1, 1] and not op.dead.any()
    a = arrays(g8)
    for n, isl in enumerate(islands(g8, closed)):
        ix = list(isl.dgs)
        own = operating_point(subgrid(g8, isl), Loads(*(getattr(Loads.nominal(g8), f)[ix] for f in "YIP")))
        assert np.allclose(op.V_r[ix], own.V_r, rtol=0, atol=1e-9)
        assert op.I_s_island[n] == pytest.approx(own.I_s, rel=1e-9)
        s = op.I_t[ix] / a.P_n[ix]
        assert np.ptp(s) / s.mean() < 1e-9
    assert abs(op.I_s_island[0] - op.I_s_island[1]) > 1.0
    # KCL at every PCC with the open bridge: I_t = I_load(V) + B I_line, I_line(L9) = 0
    kcl = op.I_t - Loads.nominal(g8).current(op.V_r) - (a.B * closed) @ op.I_line
    assert np.max(np.abs(kcl)) < 1e-9 * np.max(op.I_t) and op.I_line[BRIDGE] == 0.0
    assert np.allclose(op.I_line, closed * (a.B.T @ op.V_r) / a.R)
    assert np.allclose((laplacian(g8, closed) @ op.V_r), (a.B * closed) @ op.I_line)


def test_deenergised_island_is_reported_with_zero_references(g8):
    closed = np.ones(g8.L, bool)
    closed[4] = False
    active = np.ones(8, bool)
    active[4] = False  # DG5 tripped and L5 open: {DG5} has no source
    op = operating_point(g8, closed=closed, active=active)
    assert list(np.nonzero(op.dead)[0]) == [4] and op.V_r[4] == 0 and op.I_t[4] == 0 and op.u_s[4] == 0
    assert np.isnan(op.I_s_island[op.island[4]])
    st = PlantState(Loads.nominal(g8), closed, ~active)
    law = HierarchicalLaw.from_operating_point(g8, local_pi_gains(g8), None, op)
    law.set_active(active)
    x = steady_state(g8, st, law)
    assert x[4] == 0.0 and np.all(x[:8][active] > 45)
    assert eigenvalues(g8, st, law).real.max() < 0


def test_island_that_cannot_carry_its_load_names_it_and_its_scale(g8):
    loads = Loads.nominal(g8)
    loads.P[4:] *= 8
    loads.I[4:] *= 8
    with pytest.raises(InfeasibleOperatingPoint) as e:
        operating_point(g8, loads, closed=_split(g8))
    msg, s = str(e.value), e.value.max_load_scale
    assert "island {DG5, DG6, DG7, DG8} cannot carry its load" in msg and f"{s:.4g}" in msg and 0 < s < 1
    # that scale of the island's load is feasible for the island, slightly more is not
    ix = [4, 5, 6, 7]
    sub = subgrid(g8, islands(g8, _split(g8))[1])
    part = Loads(loads.Y[ix], loads.I[ix], loads.P[ix])
    operating_point(sub, part.scaled(s))
    with pytest.raises(InfeasibleOperatingPoint):
        operating_point(sub, part.scaled(min(1.0, s * 1.01)), _search_scale=False)
    # the merged grid still carries it (the other island helps)
    assert operating_point(g8, loads).residual < 1e-9


def test_fixed_node_point_for_the_synchronism_check(g8):
    closed = _split(g8)
    op = operating_point(g8, closed=closed)
    fix = operating_point(g8, closed=closed, V_fix={6: 48.5})
    assert fix.V_r[6] == pytest.approx(48.5, abs=1e-9) and fix.residual < 1e-9
    assert np.allclose(fix.V_r[:4], op.V_r[:4])  # the other island keeps its point
    s = fix.I_t[4:] / arrays(g8).P_n[4:]
    assert np.ptp(s) / s.mean() < 1e-9
    with pytest.raises(InfeasibleOperatingPoint, match=r"V = 52 V at DG7 within the window"):
        operating_point(g8, closed=closed, V_fix={6: 52.0})
    with pytest.raises(GridError, match="V_fix"):
        operating_point(g8, closed=closed, V_fix={6: -1.0})


def test_law_drops_links_across_islands(g8):
    k = np.ones((8, 8)) * 0.5
    law = HierarchicalLaw(g8, local_pi_gains(g8), k, kappa=np.ones((8, 8)))
    assert {p.j for p in law.local(2).peers} == {0, 1, 3, 4, 5, 6, 7}
    law.set_operating_point(operating_point(g8, closed=_split(g8)))
    assert {p.j for p in law.local(2).peers} == {0, 1, 3} and {p.j for p in law.local(6).sec} == {4, 5, 7}
    assert np.all(law.kappa_eff[:4, 4:] == 0) and np.all(law.Lk[:4, 4:] == 0)
    law.set_operating_point(operating_point(g8))
    assert {p.j for p in law.local(2).peers} == {0, 1, 3, 4, 5, 6, 7}
