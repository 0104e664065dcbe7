"""Decay-rate requirement of the local stage (codesign.local.choose_gains, Options.decay_rate).

The slowest mode of the paper's design is judged on the linearised *physical* closed loop
(dcmg_model.model.linearize, not the networked model the local stage ranks with) at every
declared load state, with the designed consensus.
"""

from __future__ import annotations

import numpy as np
import pytest

from codesign.errormodel import declared_load_states
from codesign.formulations import Options
from codesign.local import line_limit, matched_placement, network_decay, pole_placement
from codesign.pipeline import Designer
from dcmg_model import scenarios
from dcmg_model.model import HierarchicalLaw, PlantState, linearize


@pytest.fixture(scope="module")
def paper_design():
    sc = scenarios.paper()
    D = Designer("robust", "soft")
    d = D.design(sc)
    return sc, D, d


def _physical_decay(grid, K0, k, states):
    """-max Re eig of the physical Jacobian at every state [1/s]."""
    out = []
    for s in states:
        law = HierarchicalLaw.from_operating_point(grid, K0, k, s.op)
        st = PlantState.nominal(grid)
        st.loads = s.loads.copy()
        out.append(-float(np.linalg.eigvals(linearize(grid, s.op, law, st)).real.max()))
    return np.array(out)


def test_paper_design_meets_the_decay_requirement(paper_design):
    sc, D, d = paper_design
    target = Options().decay_rate
    assert target and target > 0
    states = declared_load_states(sc)
    sig = _physical_decay(d.grid, d.K0, d.k, states)  # with the designed consensus
    assert sig.min() >= target, f"slowest mode {-sig.min():.3f} 1/s, required <= {-target} 1/s"
    sig0 = _physical_decay(d.grid, d.K0, np.zeros_like(d.k), states)  # local gains alone
    assert sig0.min() >= target
    loc = D.last_solution.extra["local"]
    assert loc["decay_met"] and loc["decay_required"] == target
    assert d.certificate.valid
    # the consensus is not dropped to meet it on the benchmark
    assert len(d.global_.links) > 0


def test_networked_decay_matches_the_physical_jacobian(paper_design):
    sc, D, d = paper_design
    p = D.last_problem
    states = declared_load_states(sc)
    for k in (np.zeros_like(d.k), d.k):
        a = network_decay(p.model, d.K0, p.states, p.sector.Y_A, k)
        b = _physical_decay(d.grid, d.K0, k, states)
        np.testing.assert_allclose(np.sort(a), np.sort(b), rtol=1e-6, atol=1e-9)


def test_requirement_changes_the_choice(paper_design):
    """Without the requirement the most robust candidate (smallest local L2 gain) is slower
    than the requirement: the requirement is what makes the grid fast."""
    sc, D, d = paper_design
    D0 = Designer("robust", "soft", Options(decay_rate=None))
    p = D0.problem(sc)
    loc0 = D0.form.local(p)
    assert loc0["decay"] < Options().decay_rate
    loc = D.last_solution.extra["local"]
    assert max(loc["gamma_local"]) >= max(r["gamma"] for r in loc0["local"])


def test_no_candidate_beats_the_line_limit(paper_design):
    """The lines bound the decay (docs/theory.md 3.1): over the whole candidate family, with
    no gain bound, no stable candidate is faster than min_l R_l/L_l."""
    sc, D, d = paper_design
    p = D.last_problem
    m = p.model
    from dcmg_model.equilibrium import Loads
    nom = Loads.nominal(p.grid)
    G = nom.Y - nom.P / p.grid.V_ref**2
    lim = line_limit(m)
    best = 0.0
    for om in (150.0, 300.0, 600.0, 1200.0, 2400.0):
        for ze in (0.1, 0.3, 0.7):
            for al in (0.1, 1.0, 5.0):
                K0 = pole_placement(m, G, om, ze, "full", al)
                best = max(best, float(network_decay(m, K0, p.states[:1], p.sector.Y_A)[0]))
    assert 0.5 * lim < best <= lim * (1 + 1e-6)


def test_unreachable_requirement_is_reported_not_dropped():
    sc = scenarios.paper()
    # the scan's own report (local_method 'scan'; 'auto' is checked below)
    D = Designer("robust", "soft", Options(decay_rate=5.0, local_method="scan"))  # above the line limit 1.67 1/s
    p = D.problem(sc)
    loc = D.form.local(p)
    assert loc["decay_met"] is False and loc["decay_required"] == 5.0
    assert loc["decay"] < loc["line_limit"] < 5.0
    # the fastest certified candidate is kept: every faster one failed its certificate
    key = lambda t: (t["omega"], t["zeta"], t["alpha"])
    chosen = [t for t in loc["tried"] if key(t) == (loc["omega"], loc["zeta"], loc["alpha"])]
    assert len(chosen) == 1 and "gamma_local_max" in chosen[0]
    faster = [t for t in loc["tried"] if t.get("decay_nominal", -1.0) > chosen[0]["decay_nominal"]]
    assert all(t.get("reason") == "no local certificate" for t in faster)
    # 'auto': the scan's fastest candidate is not stable sampled at 1 ms, so the synthesis is
    # kept (issue 14); the requirement is still reported as not met
    Da = Designer("robust", "soft", Options(decay_rate=5.0))
    auto = Da.form.local(Da.problem(sc))
    assert loc["sampled_radius"] > 1.0
    assert auto["method"] == "synthesis" and auto["sampled_radius"] < 1.0 and auto["scan_decay"] == loc["decay"]
    assert auto["decay_met"] is False and auto["decay_required"] == 5.0 and auto["decay"] < auto["line_limit"]


@pytest.mark.parametrize("bad", [-1.0, float("nan"), float("inf")])
def test_bad_decay_rate_names_the_field(bad):
    with pytest.raises(ValueError, match=r"Options.decay_rate = .* 1/s"):  # refused when the options are made
        Options(decay_rate=bad)
    D = Designer("robust", "soft")
    D.options.decay_rate = bad  # (a dataclass field set later: the local stage still refuses it)
    p = D.problem(scenarios.paper())
    with pytest.raises(ValueError, match="decay_rate"):
        D.form.local(p)


def test_matched_gains_are_equal_per_unit_of_rating(paper_design):
    """The default family: same k_V and k_v at every DG, virtual resistance R_t - k_I
    inversely proportional to the rating (equal r_i P_n,i), and the mean DG gets exactly the
    pole pattern asked for."""
    sc, D, d = paper_design
    p = D.last_problem
    m = p.model
    assert D.last_solution.extra["local"]["family"] == "matched"
    K0 = d.K0
    np.testing.assert_allclose(K0[:, 0], K0[0, 0])
    np.testing.assert_allclose(K0[:, 2], K0[0, 2])
    rP = (m.R_t - K0[:, 1]) * m.P_n
    np.testing.assert_allclose(rP, rP[0], rtol=1e-12)
    from dcmg_model.equilibrium import Loads
    nom = Loads.nominal(p.grid)
    G = nom.Y - nom.P / p.grid.V_ref**2
    om, ze, al = 500.0, 0.5, 0.3
    K = matched_placement(m, G, om, ze, "full", al)
    L, C, R, Gm = m.L_t.mean(), m.C_t.mean(), m.R_t.mean(), G.mean()
    kV, kI, kv = K[0, 0], R - (m.R_t[0] - K[0, 1]) * m.P_n[0] / m.P_n.mean(), K[0, 2]
    # characteristic polynomial of the mean DG with (k_V, k_I, k_v)
    poly = [L * C, L * Gm + C * (R - kI), (R - kI) * Gm + 1 - kV, -kv]
    want = L * C * np.poly([-al * om, -ze * om + 1j * om * np.sqrt(1 - ze**2), -ze * om - 1j * om * np.sqrt(1 - ze**2)])
    np.testing.assert_allclose(poly, want.real, rtol=1e-9)


def test_verify_reports_and_checks_the_decay(paper_design):
    from codesign.verify import verify
    sc, D, d = paper_design
    target = Options().decay_rate
    _, rep = verify(d, sc, simulate=False, decay_rate=target)
    assert rep["checks"]["decay_rate_met"] and rep["ok"]
    lin = rep["linear"]
    assert lin["decay_1_s"] == pytest.approx(-lin["max_real_eig"]) and lin["decay_1_s"] >= target
    assert lin["line_limit_1_s"] == pytest.approx(line_limit(D.last_problem.model))
    _, rep5 = verify(d, sc, simulate=False, decay_rate=5.0)  # above the lines' bound: must fail
    assert rep5["checks"]["decay_rate_met"] is False and rep5["ok"] is False
