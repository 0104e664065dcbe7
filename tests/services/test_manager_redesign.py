"""The manager's certified re-design (services/manager.py, Redesigner; issue 5): the
configuration table keyed by lost links, gone DGs, open lines and the load state, filled
by codesign.pipeline.redesign_without; no processes (the drills run the whole system)."""

from __future__ import annotations

import json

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
