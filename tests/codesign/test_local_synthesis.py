"""The local stage by synthesis LMI (codesign.local.synthesize_gains; issue 14 item 1)."""

import warnings

import msgspec
import numpy as np
import pytest

from codesign import local as L
from codesign.errormodel import DesignError, NetworkedModel
from codesign.pipeline import Designer
from codesign.problem import Options
from codesign.verify import verify
from dcmg_model import scenarios
from dcmg_model.schema import DG, Grid, Line, Load

warnings.filterwarnings("ignore")


def test_authors6_scan_fails_synthesis_certifies_and_verifies():
    sc = scenarios.authors6()
    with pytest.raises(DesignError) as e:
        Designer(options=Options(local_method="scan")).design(sc)
    assert e.value.stage == "local" and "gain bound" in str(e.value.nearest["candidates"][0])
    D = Designer()
    d = D.design(sc)
    loc = D.last_solution.extra["local"]
    assert loc["method"] == "synthesis" and "no gain candidate" in loc["scan_failed"]
    assert d.certificate.valid and d.certificate.min_eig > 0 and d.certificate.slack_trace == 0.0
    assert loc["sampled_radius"] < 1.0
    v, rep = verify(d, sc, simulate=True)
    assert rep["ok"], {k: x for k, x in rep["checks"].items() if not x}
    assert v.hinf_norm <= d.global_.gamma and v.max_real_eig < 0
    assert rep["sim"]["droop_inner_loop"]["inner"] == "design K0"  # its 300 rad/s droop needs 65x the headroom


def test_authors6_paper_sequence_names_stage_and_scale():
    with pytest.raises(DesignError) as e:
        Designer().design(scenarios.authors6("paper"))
    assert e.value.stage == "operating point" and "t = 3 s" in e.value.reason
    assert e.value.nearest["max_load_scale"] == pytest.approx(0.7704, abs=2e-3)


def test_paper_keeps_the_scan_design():
    sc = scenarios.paper()
    D = Designer()
    p = D.problem(sc)
    a = D.form.local(p)
    b = Designer(options=Options(local_method="scan")).form.local(p)
    assert a["method"] == "scan" and np.array_equal(a["K0"], b["K0"]) and a["sampled_radius"] < 1.0


def _dg_model(C, L_, R, Y=0.0, P=0.0):
    g = Grid(name="one", V_ref=48.0, V_min=45.6, V_max=50.4,
             dgs=[DG(name="A", R_t=R, L_t=L_, C_t=C, P_n=1.0, load=Load(Y=Y, P=P)),
                  DG(name="B", R_t=R, L_t=L_, C_t=C, P_n=1.0, load=Load(Y=Y, P=P))],
             lines=[Line(name="l", from_="A", to="B", R=0.1, L=1e-3)])
    return NetworkedModel.of(g, np.full(2, Y))


@pytest.mark.parametrize("C, L_, R, a, b", [
    (1e-4, 1e-5, 1e-3, -0.5, 0.2),   # small filter, w0 = 3.2e4 rad/s
    (2e-3, 1e-2, 0.05, 0.0, 0.04),   # the paper's
    (1.0, 0.1, 1.0, -3.0, 0.0),      # a 1 F bank behind 100 mH
])
def test_synthesis_scaled_certified_and_consistent(C, L_, R, a, b):
    m = _dg_model(C, L_, R)
    lmi = L.LocalLMI(accept_inaccurate=True)
    # the scaling alone (no bandwidth cap of the 1 ms controllers: omega_max = inf)
    r = L.synthesize_dg(m, 0, a, b, head=20.0, dV=2.4, dI=5.0, lmi=lmi, omega_max=np.inf)
    K = r["K0"]
    assert abs(K[0]) * 2.4 + abs(K[1]) * 5.0 <= 20.0 * (1 + 1e-9)  # the gain bound, exactly
    assert r["local"]["max_eig_F"] < 0 and r["local"]["min_eig_P"] > 0
    for slope in (a, 0.5 * (a + b), b):  # every member of the sector family is stable ...
        assert np.linalg.eigvals(m.A_hat_i(0, K, slope)).real.max() < 0
    # ... and the certified local gain bounds its linear H-inf norm (a lower bound of it)
    assert r["local"]["gamma"] >= L._local_hinf_lower(m, 0, K, 0.5 * (a + b)) * (1 - 1e-6)


def test_no_local_controller_names_dg_binding_and_figures():
    m = _dg_model(2e-3, 1e-2, 0.05)
    with pytest.raises(DesignError) as e:
        L.synthesize_dg(m, 1, -0.1, 0.05, head=1e-3, dV=2.4, dI=5.0, lmi=L.LocalLMI(), name="B")
    err = e.value
    assert err.stage == "local (synthesis)" and "DG B" in err.reason and "binding: gain bound" in err.reason
    assert err.nearest["binding"] == "gain bound" and err.nearest["headroom_V"] == 1e-3
    need = err.nearest["headroom_needed_V"]
    assert need is not None and need > 1e-3
    # the figure is near the frontier (bisection, numerically fuzzy there): with twice it the synthesis succeeds
    r = L.synthesize_dg(m, 1, -0.1, 0.05, head=need * 2.0, dV=2.4, dI=5.0, lmi=L.LocalLMI(accept_inaccurate=True))
    assert r["local"]["max_eig_F"] < 0
    # a filter at w0 = 3.2e4 rad/s cannot be brought within the 1 ms controllers' 800 rad/s
    small = _dg_model(1e-4, 1e-5, 1e-3)
    with pytest.raises(DesignError) as e:
        L.synthesize_dg(small, 0, -0.5, 0.2, head=20.0, dV=2.4, dI=5.0, lmi=L.LocalLMI(), name="A")
    assert e.value.nearest["binding"] == "bandwidth" and "DG A" in e.value.reason
    assert e.value.nearest["w0_rad_s"] == pytest.approx(1 / np.sqrt(1e-9))
    with pytest.raises(DesignError, match="no converter headroom"):
        L.synthesize_dg(m, 1, 0.0, 0.0, head=0.0, dV=2.4, dI=5.0, lmi=L.LocalLMI(), name="B")


def test_bad_local_method_is_named():
    with pytest.raises(ValueError, match="local_method = 'lmi'"):
        Designer(options=Options(local_method="lmi")).design(scenarios.paper())


def test_resolve_family_and_bad_use():
    from codesign.pipeline import resolve
    from dcmg_model.schema import GridError
    sc = resolve("random", 5, 2, "telecom48")
    assert sc.grid.V_ref == 48.0 and sc.grid.N == 5 and sc.grid.name == "random-telecom48-N5-s2"
    with pytest.raises(GridError, match="family = 'dc380' applies only to the random scenario"):
        resolve("paper", None, None, "dc380")
