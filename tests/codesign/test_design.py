"""Certificates, independent checks and the artifact on the benchmark (robust, soft and hard)."""

import numpy as np
import pytest

from codesign.artifact import dumps, load_design, loads_design, save_design
from codesign.errormodel import DesignError, NetworkedModel, declared_load_states, linear_slope, tight_sector
from codesign.verify import hinf_norm, linear_checks, physical_Bw, recertify
from dcmg_model.model import HierarchicalLaw, PlantState, linearize


@pytest.mark.parametrize("graph", ["soft", "hard"])
def test_certificate_and_independent_eigs(designs, paper_sc, graph):
    _, d = designs[graph]
    assert d.certificate.valid and d.certificate.min_eig > 0 and d.certificate.slack_trace == 0.0
    lin = linear_checks(d, paper_sc)
    assert lin["max_real_eig"] < 0
    assert lin["hinf_norm"] <= d.global_.gamma * (1 + 1e-6)  # channels coincide: hinf <= gamma
    rc = recertify(d, paper_sc)
    assert rc["valid"] and rc["min_eig"] > 0
    assert d.global_.links and all(d.k[i, j] != 0 for i, j in d.global_.links)
    if graph == "hard":
        phys = {tuple(e) for e in paper_sc.grid.endpoints()} | {tuple(e[::-1]) for e in paper_sc.grid.endpoints()}
        assert all(tuple(l) in phys for l in d.global_.links)


def test_linearisation_matches_networked_error_model(designs, paper_sc):
    _, d = designs["soft"]
    g = d.grid
    states = declared_load_states(paper_sc)
    sec = tight_sector(g, states)
    m = NetworkedModel.of(g, sec.Y_A)
    for s in states:
        law = HierarchicalLaw.from_operating_point(g, d.K0, d.k, s.op)
        st = PlantState.nominal(g)
        st.loads = s.loads.copy()
        A_phys = linearize(g, s.op, law, st)
        A_net = m.closed_loop(d.K0, d.k, linear_slope(s.loads, s.op.V_r, sec.Y_A))
        assert np.allclose(A_phys, A_net, rtol=1e-10, atol=1e-8 * np.abs(A_phys).max())


def test_hinf_bisection_matches_known_value():
    # first-order system 1/(s + 2): H-inf = 1/2 at w = 0; a resonant 2nd-order one: peak known
    assert hinf_norm(np.array([[-2.0]]), np.array([[1.0]]), np.array([[1.0]]))[0] == pytest.approx(0.5, rel=1e-6)
    z, w0 = 0.1, 3.0
    A = np.array([[0, 1], [-w0**2, -2 * z * w0]])
    B = np.array([[0.0], [w0**2]])
    C = np.array([[1.0, 0.0]])
    peak = 1 / (2 * z * np.sqrt(1 - z**2))
    assert hinf_norm(A, B, C)[0] == pytest.approx(peak, rel=1e-5)


def test_artifact_roundtrip_and_law(designs, tmp_path):
    _, d = designs["soft"]
    p = tmp_path / "design.json"
    save_design(d, p)
    d2 = load_design(p)
    assert d2 == d
    raw = p.read_text()
    for key in ('"schema": "dcmg.design/1"', '"global"', '"certificate"', '"verification"', '"timing"',
                '"equilibrium"', '"local"', '"lines"'):
        assert key in raw
    law = d2.law()
    assert np.allclose(law.K0, d.K0) and np.allclose(law.k, d.k)
    x = np.array(d.equilibrium.V_r)
    assert np.allclose(law.u(x, np.array(d.equilibrium.I_t), np.zeros(d.grid.N)), d.equilibrium.u_s)


def test_artifact_errors_name_the_field(designs):
    _, d = designs["soft"]
    bad = dumps(d).replace(b'"formulation": "robust"', b'"formulation": "magic"')
    with pytest.raises(Exception) as e:
        loads_design(bad, "x.json")
    assert "formulation" in str(e.value)


def test_infeasible_design_reported_cleanly(paper_sc):
    """The paper formulation with its default structure fails at a named stage, no traceback."""
    from codesign.pipeline import Designer
    with pytest.raises(DesignError) as e:
        Designer("paper", "soft").design(paper_sc)
    assert e.value.stage.startswith("local") or e.value.stage.startswith("global")
    assert isinstance(e.value.nearest, dict) and e.value.nearest


def test_dpp_resolve_same_as_fresh(paper_sc):
    """A parameter-only re-solve (same Designer, changed loads) equals a fresh design."""
    import msgspec
    from codesign.pipeline import Designer
    g2 = msgspec.structs.replace(paper_sc.grid, dgs=[msgspec.structs.replace(
        dg, load=msgspec.structs.replace(dg.load, P=dg.load.P * 1.3)) for dg in paper_sc.grid.dgs])
    sc2 = msgspec.structs.replace(paper_sc, grid=g2)
    D = Designer("robust", "soft")
    D.design(paper_sc)
    builds = D.form.n_builds()
    d_re = D.design(sc2)
    assert D.form.n_builds() == builds  # no new problem built
    d_fresh = Designer("robust", "soft").design(sc2)
    assert d_re.global_.gamma == pytest.approx(d_fresh.global_.gamma, rel=1e-4)
    assert np.allclose(d_re.k, d_fresh.k, rtol=1e-4, atol=1e-8)  # bisection on solver output
    assert d_re.certificate.valid == d_fresh.certificate.valid


def test_redesign_is_parameter_only_and_matches_fresh_certificate(paper_sc):
    """Designer.redesign after a load change re-uses the built problem (no canonicalisation),
    keeps the gains, and its certificate equals an independent fresh analysis of those gains."""
    import msgspec
    from codesign.pipeline import Designer
    from codesign.verify import recertify
    g2 = msgspec.structs.replace(paper_sc.grid, dgs=[msgspec.structs.replace(
        dg, load=msgspec.structs.replace(dg.load, P=dg.load.P * 1.2)) for dg in paper_sc.grid.dgs])
    sc2 = msgspec.structs.replace(paper_sc, grid=g2)
    D = Designer("robust", "soft")
    d1 = D.design(paper_sc)
    nb = D.form.n_builds()
    d2 = D.redesign(sc2)
    assert D.form.n_builds() == nb and D.last_solution.extra.get("recertified")
    assert np.array_equal(d2.k, d1.k) and np.array_equal(d2.K0, d1.K0)
    assert d2.certificate.valid
    fresh = recertify(d2, sc2)
    assert fresh["valid"] and fresh["gamma"] == pytest.approx(d2.global_.gamma, rel=1e-4)


def test_redesign_without_solve_when_previous_storage_still_certifies(paper_sc):
    import msgspec
    from codesign.pipeline import Designer
    g2 = msgspec.structs.replace(paper_sc.grid, dgs=[msgspec.structs.replace(
        dg, load=msgspec.structs.replace(dg.load, P=dg.load.P * 1.02)) for dg in paper_sc.grid.dgs])
    D = Designer("robust", "soft")
    D.design(paper_sc)
    d2 = D.redesign(msgspec.structs.replace(paper_sc, grid=g2), force_solve=False)
    s = D.last_solution
    assert d2.certificate.valid
    if s.timing["n_solves"] == 0:  # the old storage certified the new sector: re-check it here
        w, pm = s.check()
        assert w > 0 and pm > 0
