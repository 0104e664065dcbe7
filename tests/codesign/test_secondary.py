"""The secondary stage (codesign.secondary): reduced coordinates of the conserved sums, the
certificate of the extended loop (and its honest failures), the gains, verify's new fields."""

import json

import msgspec
import numpy as np
import pytest

from codesign.artifact import dumps, loads_design
from codesign.errormodel import NetworkedModel, Sector, linear_slope
from codesign.secondary import (ExtendedLMI, ExtendedModel, StageOptions, certify_kappa, check_kappa,
                                choose_kappa, consensus_components, held_equilibrium, link_weights,
                                quasi_static_map, reduction_basis, sampled_radius)


@pytest.fixture(scope="module")
def paper_design(paper_sc):
    from codesign.pipeline import Designer
    D = Designer("robust", "soft")
    d = D.design(paper_sc)
    return D, d, D.last_problem


def test_reduction_basis_per_component():
    # components {0, 1, 2} and {3, 4}, DG 5 isolated: 3 conserved sums, 6 - 3 reduced coordinates
    K = np.zeros((6, 6))
    for i, j in ((0, 1), (1, 2), (3, 4)):
        K[i, j] = K[j, i] = 0.5
    assert consensus_components(K) == [[0, 1, 2], [3, 4], [5]]
    U = reduction_basis(K)
    assert U.shape == (6, 3)
    assert np.allclose(U.T @ U, np.eye(3), atol=1e-12)
    for comp in ([0, 1, 2], [3, 4], [5]):
        e = np.zeros(6)
        e[comp] = 1.0
        assert np.allclose(U.T @ e, 0.0, atol=1e-12)  # no component of a conserved sum


def test_extended_model_zero_eigenvalues_and_exact_reduction(paper_design):
    D, d, p = paper_design
    W, _ = link_weights(d.k)
    mod = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, 5.0 * W)
    A, Ar, T = mod.full(), mod.reduced(), mod.embedding()
    assert np.allclose(A @ T, T @ Ar, atol=1e-9 * np.abs(A).max())  # S is invariant: exact restriction
    ev = np.linalg.eigvals(A)
    n_comp = len(consensus_components(W))
    assert np.sum(np.abs(ev) < 1e-8 * np.abs(ev).max()) == n_comp  # one zero per conserved sum
    left = np.zeros(A.shape[0])
    left[-p.grid.N:] = 1.0
    assert np.allclose(left @ A, 0.0, atol=1e-9)  # d/dt sum(delta) = 0
    assert np.linalg.eigvals(Ar).real.max() < 0  # on the invariant subspace: asymptotically stable
    # the quasi-static map: the physical error loop's equilibrium for a constant delta
    Bd, _ = mod.coupling()
    assert np.allclose(mod.net.closed_loop(d.K0, d.k) @ quasi_static_map(mod) + Bd, 0.0, atol=1e-8)


def test_extended_model_matches_physical_jacobian(paper_design):
    # the contract's linear model equals the Jacobian of dcmg_model's ODE with the delta states
    from dcmg_model.model import HierarchicalLaw, PlantState, jacobian
    from dcmg_model.network import arrays
    D, d, p = paper_design
    kap = np.asarray(d.secondary.kappa)
    for s in p.states:
        law = HierarchicalLaw.from_operating_point(p.grid, d.K0, d.k, s.op, kappa=kap)
        st = PlantState.nominal(p.grid)
        st.loads = s.loads.copy()
        N = p.grid.N
        x = np.concatenate([s.op.V_r, s.op.I_t, np.zeros(N), s.op.I_line, np.zeros(N)])
        J = jacobian(x, arrays(p.grid), st, law)
        mod = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, kap)
        A = mod.full(linear_slope(s.loads, s.op.V_r, p.sector.Y_A))
        assert np.allclose(J, A, rtol=1e-10, atol=1e-8 * np.abs(J).max())


def test_held_equilibrium_is_an_equilibrium_of_the_ode(paper_design):
    from dcmg_model.model import ClosedLoop, HierarchicalLaw, PlantState
    from dcmg_model.network import arrays
    D, d, p = paper_design
    kap = np.asarray(d.secondary.kappa)
    ref = p.states[0].op
    for s in p.states[1:]:
        e = held_equilibrium(p.grid, s.loads, ref.V_r, ref.u_s, ref.I_t, d.K0, d.k, kap)
        assert np.ptp(e["s"]) < 1e-9 * np.mean(e["s"])  # exact sharing
        assert abs(np.sum(e["delta"])) < 1e-9  # the conserved sum stays at 0
        law = HierarchicalLaw.from_operating_point(p.grid, d.K0, d.k, ref, kappa=kap)
        st = PlantState.nominal(p.grid)
        st.loads = s.loads.copy()
        x = np.concatenate([e["V"], e["I_t"], e["v"], e["I_l"], e["delta"]])
        r = ClosedLoop(arrays(p.grid), st, law).rhs(0.0, x)
        assert np.max(np.abs(r)) < 1e-6


def test_paper_secondary_certified_and_rechecked(paper_design):
    D, d, p = paper_design
    sec = d.secondary
    assert sec.certified and sec.c > 0 and sec.reason == ""
    cert = sec.certificate
    assert cert["min_eig"] > 0 and cert["P_min_eig"] > 0 and cert["slack_trace"] == 0.0
    assert cert["method"] == "riccati" and cert["solver"] == "riccati" and "stabilising solution" in cert["status"]
    kap = np.asarray(sec.kappa)
    assert np.allclose(kap, kap.T) and np.all(kap >= 0) and np.all(np.diag(kap) == 0)
    assert set(map(tuple, np.argwhere(kap > 0))) <= {tuple(l) for l in d.global_.links}  # designed links only
    # a fresh LMI for the stored gains; its matrix re-evaluated in numpy from P, tau
    r = certify_kappa(p.grid, p.states, d.K0, d.k, kap)
    assert r["valid"] and r["min_eig"] > 0 and r["P_min_eig"] > 0


def test_numpy_recheck_is_the_verdict(paper_design):
    # the verdict is the numpy eigenvalue of the re-evaluated matrix: a P, tau that is not a
    # certificate (P = I, tau = 0) gives a matrix with positive eigenvalues
    D, d, p = paper_design
    kap = np.asarray(d.secondary.kappa)
    mod = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, kap)
    L = ExtendedLMI(mod, p.sector)
    A = L.scaled_A(kap)
    F_bad = L.matrix(A, np.eye(L.n), np.zeros(p.grid.N))
    assert np.linalg.eigvalsh(-0.5 * (F_bad + F_bad.T))[0] <= 0  # not negative definite: no certificate
    for method in ("riccati", "sdp"):
        r = L.certify(kap, method=method)
        assert r["valid"] and r["method"] == method
        P, tau = L.last
        F = L.matrix(A, P, tau)
        assert np.linalg.eigvalsh(-0.5 * (F + F.T))[0] == pytest.approx(r["min_eig"], rel=1e-9, abs=1e-12)
        assert np.linalg.eigvalsh(P)[0] == pytest.approx(r["P_min_eig"], rel=1e-9, abs=1e-12)
    with pytest.raises(ValueError, match="method = 'lmi'"):
        L.certify(kap, method="lmi")


def test_riccati_route_is_the_lmi_for_its_tau(paper_design):
    """The Riccati route (ExtendedLMI.riccati): its P solves A~^T P + P A~ + P G P + Q~ + e I = 0
    for the tau it reports, so F(P, tau) has the Schur complement -e I in -diag(tau) (the LMI
    holds, independently of how P was found); the loop at the sector's centre slope is Hurwitz."""
    D, d, p = paper_design
    kap = np.asarray(d.secondary.kappa)
    W, _ = link_weights(d.k)
    L = ExtendedLMI(ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, W), p.sector)
    A = L.scaled_A(kap)
    r = L.certify(kap, method="riccati")
    assert r["valid"]
    P, tau = L.last
    N = p.grid.N
    F = L.matrix(A, P, tau)
    X, Xp = F[:L.n, :L.n], F[:L.n, L.n:]
    schur = X + Xp @ np.diag(1.0 / tau) @ Xp.T
    e = float(r["status"].split("e = ")[1].split(",")[0])
    assert np.allclose(schur, -e * np.eye(L.n), atol=1e-8 * max(1.0, np.abs(X).max()))
    assert np.linalg.eigvals(L.center_loop(A)).real.max() < 0 and np.all(tau > 0) and N == tau.size

def test_not_certified_when_it_should_not_be(paper_design):
    D, d, p = paper_design
    W, _ = link_weights(d.k)
    net = NetworkedModel.of(p.grid, p.sector.Y_A)
    # a CPL far beyond the declared ones (sector up to +2 S per DG: a negative resistance of 0.5 ohm)
    wide = Sector(a=p.sector.a, b=np.full(p.grid.N, 2.0), Y_A=p.sector.Y_A)
    L = ExtendedLMI(ExtendedModel(net, d.K0, d.k, 5.0 * W), wide)
    for method in ("auto", "riccati", "sdp"):
        assert not L.certify(5.0 * W, method=method)["valid"], method
    # a kappa far too large: the loop sampled at the controllers' 1 ms is unstable, so the gain rule
    # never offers it to the certificate
    mod = ExtendedModel(net, d.K0, d.k, 1e4 * W)
    assert sampled_radius(mod, None, 1e-3) > 1.0
    sec = choose_kappa(p.grid, p.states, p.sector, p.extra_events, d.K0, d.k,
                       opts=StageOptions(rates=(1e8, 1e9)))
    assert sec.c == 0.0 and not sec.certified and not np.any(np.asarray(sec.kappa))
    assert "stable" in sec.reason
    # no link at all: kappa = 0 and the reason
    sec0 = choose_kappa(p.grid, p.states, p.sector, p.extra_events, d.K0, np.zeros_like(d.k))
    assert sec0.c == 0.0 and "no consensus link" in sec0.reason


@pytest.mark.parametrize("bad, word", [
    (lambda K: -K, ">= 0"),
    (lambda K: np.triu(K), "symmetric"),
    (lambda K: K + np.eye(K.shape[0]), "diagonal"),
    (lambda K: K[:-1], "shape"),
    (lambda K: np.where(K > 0, np.nan, 0.0), "finite"),
])
def test_bad_kappa_is_a_clear_error(paper_design, bad, word):
    D, d, p = paper_design
    K = np.asarray(d.secondary.kappa)
    with pytest.raises(ValueError, match="kappa") as e:
        check_kappa(bad(K), p.grid.N)
    assert word in str(e.value)


def test_design_file_with_and_without_secondary(paper_design):
    D, d, p = paper_design
    assert loads_design(dumps(d)) == d
    raw = json.loads(dumps(d))
    raw.pop("secondary")
    old = loads_design(json.dumps(raw))  # a design file from before the secondary layer
    assert old.secondary is None
    from codesign.verify import verify
    v, rep = verify(old, None, simulate=False)
    assert rep["secondary"] == {"present": False} and v.secondary == {}


def test_verify_reports_the_extended_loop(paper_design, paper_sc):
    from codesign.verify import verify
    D, d, p = paper_design
    v, rep = verify(d, paper_sc, simulate=True)
    ch = rep["checks"]
    for k in ("secondary_stable_every_state", "secondary_certificate_stored_valid",
              "secondary_certificate_recomputed_valid", "secondary_sharing_2pct_1s_after_every_event",
              "secondary_V_end_within_1pct"):
        assert ch[k] is True, k
    assert v.secondary["max_real_eig"] < 0 and np.isfinite(v.secondary["hinf_norm"])
    lin = rep["secondary"]["linear"]
    assert {s["kind"] for s in lin["states"]} == {"reference", "held"}
    # the paper acceptance (references held, the secondary layer alone): <= 0.5 % 1 s after every
    # event, <= 0.1 % at the end of every stage, voltages within 1 %, average within 0.2 %
    sm = rep["secondary"]["sim_held"]
    assert sm["max_spread_after"] <= 0.005
    assert max(s["spread_end"] for s in sm["stages"][1:]) <= 0.001
    assert sm["max_V_end_dev_rel"] <= 0.01 and sm["max_V_avg_dev_rel"] <= 0.002
    # kappa = 0 is an honest failure of the check
    d0 = msgspec.structs.replace(d, secondary=msgspec.structs.replace(d.secondary, kappa=np.zeros_like(d.k).tolist(),
                                                                      c=0.0, certified=False, reason="test"))
    _, rep0 = verify(d0, paper_sc, simulate=False)
    assert rep0["checks"]["secondary_layer_present"] is False and not rep0["ok"]


def test_design_file_with_a_bad_kappa_is_refused(paper_design):
    from dcmg_model.schema import GridError
    D, d, p = paper_design
    raw = json.loads(dumps(d))
    raw["secondary"]["kappa"][0][1] = -1.0
    with pytest.raises(GridError, match=r"secondary\.kappa\[0\]\[1\] = -1.0"):
        loads_design(json.dumps(raw))


def test_extended_model_with_T_p_matches_physical_jacobian(paper_design):
    """The proportional part (Eq:secondary_pi, the integrator's reference delta + T_p d delta/dt)
    in the contract's linear model equals the Jacobian of dcmg_model's ODE with the same T_p."""
    from dcmg_model.model import HierarchicalLaw, PlantState, jacobian
    from dcmg_model.network import arrays
    D, d, p = paper_design
    W, _ = link_weights(d.k)
    kap = 7.0 * W
    N = p.grid.N
    for s in p.states:
        law = HierarchicalLaw.from_operating_point(p.grid, d.K0, d.k, s.op, kappa=kap, T_p=0.1)
        st = PlantState.nominal(p.grid)
        st.loads = s.loads.copy()
        x = np.concatenate([s.op.V_r, s.op.I_t, np.zeros(N), s.op.I_line, np.zeros(N)])
        J = jacobian(x, arrays(p.grid), st, law)
        A = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, kap, 0.1).full(
            linear_slope(s.loads, s.op.V_r, p.sector.Y_A))
        assert np.allclose(J, A, rtol=1e-10, atol=1e-8 * np.abs(J).max())
        A0 = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, kap).full(
            linear_slope(s.loads, s.op.V_r, p.sector.Y_A))
        assert not np.allclose(A, A0)  # T_p is in the integrator rows
        assert np.array_equal(A[:2 * N], A0[:2 * N]) and np.array_equal(A[3 * N:], A0[3 * N:])


def test_redesign_without_rescales_the_previous_gains(paper_design, paper_sc):
    """A re-design without a link (the manager's) keeps the previous design's c and T_p on the
    new links when they are admissible and certified (one LMI instead of the scan); the gains
    are certified again independently."""
    D, d, p = paper_design
    lk = tuple(d.global_.links[0])
    r = D.redesign_without(paper_sc, lost_links=[lk], previous=d)
    sec = r.secondary
    assert sec.certified and sec.figures.get("rescaled") == {"c": d.secondary.c, "T_p": d.secondary.T_p}
    kap = np.asarray(sec.kappa)
    assert kap[lk] == 0.0 and kap[lk[::-1]] == 0.0 and kap.max() == pytest.approx(d.secondary.c)
    assert certify_kappa(p.grid, p.states, r.K0, r.k, kap, sec.T_p)["valid"]
    # without a previous design: the scan (no "rescaled")
    fresh = D.redesign_without(paper_sc, lost_links=[lk])
    assert "rescaled" not in fresh.secondary.figures and "scan" in fresh.secondary.figures


def test_probe_events_margin_factor_and_order(paper_design):
    """The stage's pieces: one probe event per DG (its load current stepped by the fraction, the
    others unchanged); the sampling margin asked is at most half the primary loop's and at most
    h_margin (the primary loop is stable just below its critical factor, unstable above); the
    candidates reaching the target come first, smallest c first, then the best predicted."""
    from codesign.secondary import margin_factor, order_candidates, probe_events
    D, d, p = paper_design
    ev = probe_events(p.grid, p.states, 0.25)
    nom = p.states[0]
    I0 = nom.loads.current(nom.op.V_r)
    assert len(ev) == p.grid.N
    for i, (s0, s1) in enumerate(ev):
        assert s0 is nom and np.array_equal(s1.loads.Y, nom.loads.Y) and np.array_equal(s1.loads.P, nom.loads.P)
        dI = s1.loads.I - nom.loads.I
        assert dI[i] == pytest.approx(0.25 * abs(I0[i])) and np.count_nonzero(dI) == 1
    W, _ = link_weights(d.k)
    mod0 = ExtendedModel(NetworkedModel.of(p.grid, p.sector.Y_A), d.K0, d.k, 0.0 * W, 0.0, {})
    m, f_c = margin_factor(mod0, [None], 1e-3, 2.0)
    assert 1.0 < f_c <= 4.0 and m == pytest.approx(min(2.0, 1.0 + 0.5 * (f_c - 1.0)))
    if f_c < 4.0:
        assert sampled_radius(mod0, None, 0.98 * f_c * 1e-3) < 1.0 < sampled_radius(mod0, None, 1.05 * f_c * 1e-3)
    rows = [{"c": 5.0, "T_p": 0.0, "worst": 1e-4, "admissible": True},
            {"c": 1.0, "T_p": 0.3, "worst": 4e-4, "admissible": True},
            {"c": 0.5, "T_p": 0.1, "worst": 0.02, "admissible": True},
            {"c": 0.1, "T_p": 0.0, "worst": 0.0, "admissible": False},
            {"c": 0.2, "T_p": 0.0, "worst": 0.01, "admissible": True}]
    got = [(r["c"], r["T_p"]) for r in order_candidates(rows, 5e-4)]
    assert got == [(1.0, 0.3), (5.0, 0.0), (0.2, 0.0), (0.5, 0.1)]
    # the lazy order (the stage's): the same order, a spread predicted only when the order reaches it
    from codesign.secondary import lazy_candidates
    worst = {(r["c"], r["T_p"]): r["worst"] for r in rows}
    asked = []

    def predict(r):
        asked.append((r["c"], r["T_p"]))
        r["worst"] = worst[(r["c"], r["T_p"])]
        return r

    lazy = [dict(r, worst=float("inf")) for r in rows]
    it = lazy_candidates(lazy, 5e-4, predict)
    assert (next(it)["c"], asked) == (1.0, [(0.2, 0.0), (0.5, 0.1), (1.0, 0.3)])  # 5.0 not predicted yet
    assert [(r["c"], r["T_p"]) for r in it] == got[1:] and len(asked) == 4


def test_a_16_dg_grid_gets_a_certified_secondary_layer():
    """Issue 14: the dense SDP of the extended loop at N = 16 (n + N = 102) did not finish in
    6 minutes and took 16 GB; the Riccati route certifies it.  The certificate is re-checked
    from the stored kappa by a fresh ExtendedLMI (the numpy verdict), and the SDP is not tried."""
    from codesign.pipeline import Designer
    from dcmg_model import scenarios

    D = Designer("robust", "soft")
    d = D.design(scenarios.random(16, seed=0))
    p = D.last_problem
    sec = d.secondary
    assert sec.certified and sec.c > 0, sec.reason
    assert sec.certificate["method"] == "riccati" and sec.certificate["dim"] > 64
    kap = np.asarray(sec.kappa)
    r = certify_kappa(p.grid, p.states, d.K0, d.k, kap, sec.T_p)
    assert r["valid"] and r["method"] == "riccati" and "attempts" not in r


def test_a_layer_that_loses_an_event_gets_a_larger_magnitude_or_is_dropped():
    """Options.secondary_earns (codesign.secondary.earned): on the lv24 family's seed 1 the
    stage's smallest magnitude meeting the linear target (c = 0.128) leaves the nonlinear
    sharing-spread integral of every declared event above no coordination (k = 0, no layer);
    the scan's next admissible magnitudes are certified and tried upwards until every event
    is won; with no try left the layer is dropped with its reason.  The consensus alone is
    untouched, and the paper design's layer, which earns its place, is kept as it is."""
    from codesign.artifact import k0_law, law_from_design
    from codesign.pipeline import Designer
    from codesign.problem import Options
    from codesign.secondary import earned, event_integrals
    from dcmg_model import scenarios

    sc = scenarios.random(5, seed=1, family="lv24")
    D = Designer("robust", "soft", Options(secondary_earns=False))
    d = D.design(sc)
    p, s = D.last_problem, D.last_solution
    base = event_integrals(sc, k0_law(d))
    first = event_integrals(sc, law_from_design(d))
    assert d.secondary.c > 0 and any(a >= b for a, b in zip(first, base)), (first, base)
    new = earned(d, sc, p, s, base=base)
    assert new is not None and new.certified and new.c > d.secondary.c
    won = event_integrals(sc, law_from_design(msgspec.structs.replace(d, secondary=new)))
    assert all(a < b for a, b in zip(won, base)), (won, base)
    assert new.figures["earned"]["tried"][-1]["losing_events"] == []
    r = certify_kappa(sc.grid, p.states, d.K0, d.k, np.asarray(new.kappa), new.T_p)  # re-checked on its own
    assert r["valid"]
    gone = earned(d, sc, p, s, tries=0, base=base)
    assert gone.c == 0.0 and not gone.certified and "dropped" in gone.reason and "events [1, 2, 3, 4]" in gone.reason
    # a design whose layer earns its place: unchanged (the paper's)
    Dp = Designer("robust", "soft")
    dp = Dp.design(scenarios.paper())
    assert "earned" not in (dp.secondary.figures or {}) and dp.secondary.c > 0
    assert earned(dp, scenarios.paper(), Dp.last_problem, Dp.last_solution) is None
