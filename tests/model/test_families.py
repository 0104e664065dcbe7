"""Parameter families of random grids and the authors' 6-DG draw (issue 14, item 2)."""

import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import Loads, operating_point
from dcmg_model.schema import GridError, validate_scenario


@pytest.mark.parametrize("family", sorted(scenarios.FAMILIES))
def test_family_grids_are_valid_and_in_range(family):
    fam = scenarios.FAMILIES[family]
    for seed, N in ((0, 4), (3, 7), (6, 10)):
        sc = scenarios.random(N, seed=seed, family=family)
        validate_scenario(sc)
        g = sc.grid
        assert g.N == N and g.V_ref == fam.V_ref and all(d.V_dc == fam.V_dc for d in g.dgs)
        for key, attr in (("R_t", "R_t"), ("L_t", "L_t"), ("C_t", "C_t"), ("P_n", "P_n")):
            nom, var = fam.ranges[key]
            vals = np.array([getattr(d, attr) for d in g.dgs])
            assert np.all(vals >= nom * (1 - var) - 1e-15) and np.all(vals <= nom * (1 + var) + 1e-15), key
        for key, attr in (("R_l", "R"), ("L_l", "L")):
            nom, var = fam.ranges[key]
            vals = np.array([getattr(l, attr) for l in g.lines])
            assert np.all(vals >= nom * (1 - var) - 1e-15) and np.all(vals <= nom * (1 + var) + 1e-15), key
        op = operating_point(g, Loads.nominal(g))  # raises if the nominal load has none
        assert np.all(op.V_r >= g.V_min - 1e-9) and np.all(op.V_r <= g.V_max + 1e-9)


def test_per_unit_loads_scale_with_rating():
    sc = scenarios.random(6, seed=1, family="dc380")
    for d in sc.grid.dgs:
        I_n = 1000 * d.P_n / 380.0
        load_pu = d.load.current(380.0) / I_n
        assert 0.5 < load_pu < 1.6


def test_paper_family_is_the_grid_of_before():
    a, b = scenarios.random(5, seed=3), scenarios.random(5, seed=3, family="paper")
    assert a.grid == b.grid and a.grid.name == "random-N5-s3"
    assert scenarios.random(5, seed=3, family="lv24").grid.name == "random-lv24-N5-s3"


def test_bad_family_names_the_value():
    with pytest.raises(GridError, match=r"family = 'lv12'.*paper, lv24, telecom48, dc380"):
        scenarios.random(4, seed=0, family="lv12")
    with pytest.raises(GridError, match="family = 'LV24'"):
        scenarios.get("random", N=4, seed=0, family="LV24")


def test_authors6_reproduces_main_mlx():
    """The values main.mlx (c69e445) printed: DG1 and line 1, and its 9 lines (B_il)."""
    g = scenarios.authors6_grid()
    d = g.dgs[0]
    assert (round(d.R_t, 4), round(d.L_t, 4), round(d.C_t, 4), round(d.load.Y, 4), round(d.load.I, 4)) == \
        (0.0440, 0.0083, 0.4364, 1.5064, 0.4140)
    assert (round(g.lines[0].R, 4), round(g.lines[0].L, 4)) == (51.574, 0.0095)
    ends = [(int(l.from_[2:]), int(l.to[2:])) for l in g.lines]
    assert ends == [(1, 3), (1, 6), (2, 3), (2, 4), (3, 4), (3, 6), (4, 5), (4, 6), (5, 6)]
    assert all(0.35 < x.C_t < 0.65 for x in g.dgs)
    assert all(45 < l.R < 55 for l in g.lines)
    for x in g.dgs:  # P_n is the DG's own load at 48 V
        assert x.P_n == pytest.approx((x.load.Y * 48**2 + x.load.I * 48) / 1000, rel=1e-12)
    assert scenarios.get("authors6").grid == g
