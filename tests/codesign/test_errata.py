"""Errata items that a test can show (see docs/theory.md for every item)."""

import cvxpy as cp
import numpy as np
import pytest

from codesign.errormodel import (NetworkedModel, cpl_ratio, declared_load_states, phi, tight_sector,
                                 consensus_matrix)
from codesign.lines import line_indices, line_indices_lmi, line_lmi
from dcmg_model.equilibrium import Loads


def test_errata1_A12_is_plus_one_over_C(paper_sc):
    m = NetworkedModel.of(paper_sc.grid)
    for i in range(m.N):
        assert m.A_i(i)[0, 1] == pytest.approx(1.0 / m.C_t[i])


def test_errata3_tight_sector_exact_identity_and_bounds(paper_sc):
    g = paper_sc.grid
    states = declared_load_states(paper_sc)
    P, V_r = 94.38, 47.99
    Vt = np.linspace(g.V_min - V_r, g.V_max - V_r, 2001)
    Vt = Vt[np.abs(Vt) > 1e-9]
    exact = (P / V_r - P / (V_r + Vt)) / Vt
    assert np.allclose(exact, cpl_ratio(P, V_r, Vt), rtol=1e-12)
    # tight sector [P/(V_r V_max), P/(V_r V_min)] is attained at the window ends, and is
    # strictly inside the mean-value sector [P/V_max^2, P/V_min^2] of the paper
    lo, hi = P / (V_r * g.V_max), P / (V_r * g.V_min)
    assert exact.min() >= lo - 1e-12 and exact.max() <= hi + 1e-12
    assert exact.min() == pytest.approx(lo, rel=1e-3) and exact.max() == pytest.approx(hi, rel=1e-3)
    assert P / g.V_max**2 < lo and hi < P / g.V_min**2
    # the design's sector covers phi of every declared state (CPL included) over the window
    sec = tight_sector(g, states)
    for s in states:
        for i in range(g.N):
            Vw = np.linspace(g.V_min - s.op.V_r[i], g.V_max - s.op.V_r[i], 401)
            Vw = Vw[np.abs(Vw) > 1e-6]
            ld = Loads(s.loads.Y[i:i + 1], s.loads.I[i:i + 1], s.loads.P[i:i + 1])
            r = phi(ld, s.op.V_r[i:i + 1], sec.Y_A[i:i + 1], Vw) / Vw
            assert r.min() >= sec.a[i] - 1e-12 and r.max() <= sec.b[i] + 1e-12
    # as g = phi / C (the paper's units): the bounds carry 1/C_t
    a_g, b_g = sec.as_g(NetworkedModel.of(g).C_t)
    assert np.allclose(a_g * NetworkedModel.of(g).C_t, sec.a)


def test_errata4_sprocedure_vector_version_infeasible_scalar_feasible():
    """[R, -P; -P, 0] - lam T Theta T^T >= 0 with g in R^3 (6x6) has a zero lower-right 2x2
    block next to a non-zero off-diagonal one: infeasible for P > 0.  The 4x4 version on
    [x~; g scalar] is feasible."""
    a, b = 0.5, 2.0
    P = np.diag([1.0, 2.0, 3.0])
    e1 = np.array([[1.0], [0.0], [0.0]])
    T = np.zeros((6, 2)); T[0, 0] = 1; T[3, 1] = 1
    Th = np.array([[-a * b, (a + b) / 2], [(a + b) / 2, -1.0]])
    # for ANY R and lam the 6x6 matrix has a zero diagonal entry (row of g_2) beside the
    # entry -P_22 != 0, so a 2x2 principal minor is -P_22^2 < 0: never PSD
    rng = np.random.default_rng(0)
    for _ in range(20):
        Rr = rng.normal(size=(3, 3)); Rr = Rr @ Rr.T * 10
        lam = rng.uniform(0.01, 10)
        M6 = np.block([[Rr, -P], [-P, np.zeros((3, 3))]]) - lam * (T @ Th @ T.T)
        assert M6[4, 4] == 0.0 and M6[1, 4] == -P[1, 1]
        assert np.linalg.det(M6[np.ix_([1, 4], [1, 4])]) < 0
        assert np.linalg.eigvalsh(M6).min() < 0
    R4 = cp.Variable((3, 3), symmetric=True); lam4 = cp.Variable(nonneg=True)
    T4 = np.zeros((4, 2)); T4[0, 0] = 1; T4[3, 1] = 1
    M4 = cp.bmat([[R4, -P @ e1], [-(P @ e1).T, np.zeros((1, 1))]]) - lam4 * (T4 @ Th @ T4.T)
    p4 = cp.Problem(cp.Minimize(cp.trace(R4)), [0.5 * (M4 + M4.T) >> 0, lam4 >= 1e-6])
    p4.solve(solver=cp.CLARABEL)
    assert p4.status == "optimal"
    # and the bound 2 x^T P e1 g <= x^T R x holds on samples of the sector
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = rng.normal(size=3); s = rng.uniform(a, b); g = s * x[0]
        assert 2 * x @ P @ e1[:, 0] * g <= x @ R4.value @ x + 1e-6


def test_errata5_structure_recovered_exactly():
    """K0 = K~ P~^-1 keeps k_I = 0 iff P~_12 = P~_32 = 0 and K~_2 = 0 (the restriction used)."""
    rng = np.random.default_rng(1)
    a, b, c, d = 2.0, 0.3, 1.5, 0.9
    Pt = np.array([[a, 0, b], [0, c, 0], [b, 0, d]])
    Kt = np.array([[rng.normal(), 0.0, rng.normal()]])
    K0 = Kt @ np.linalg.inv(Pt)
    assert abs(K0[0, 1]) < 1e-14
    Pfull = Pt.copy(); Pfull[0, 1] = Pfull[1, 0] = 0.2  # an unrestricted P~ breaks the structure
    assert abs((Kt @ np.linalg.inv(Pfull))[0, 1]) > 1e-3


def test_errata6_paper_bilinear_constraint_constrains_nothing():
    """[[1, nu, rho~], [nu, s1, xi], [rho~, xi, s2]] >= 0 with free s1, s2 admits any xi:
    it does not tie xi to nu * rho~.  (The implementation fixes nu-bar first, so the product
    is linear; see codesign/paper.py.)"""
    nu, rt = -0.01, 0.5
    for xi_target in (-1e3, 0.0, 1e3):
        s1, s2, xi = cp.Variable(), cp.Variable(), cp.Variable()
        M = cp.bmat([[np.ones((1, 1)), np.array([[nu]]), np.array([[rt]])],
                     [np.array([[nu]]), cp.reshape(s1, (1, 1), order="F"), cp.reshape(xi, (1, 1), order="F")],
                     [np.array([[rt]]), cp.reshape(xi, (1, 1), order="F"), cp.reshape(s2, (1, 1), order="F")]])
        pr = cp.Problem(cp.Minimize(0), [0.5 * (M + M.T) >> 0, xi == xi_target])
        pr.solve(solver=cp.CLARABEL)
        assert pr.status == "optimal"  # xi = +-1000 although nu * rho~ = -0.005


def test_errata7_certificate_is_W_itself_with_zero_slack(designs):
    for graph, (designer, d) in designs.items():
        assert d.certificate.slack_trace == 0.0
        w, pmin = designer.last_solution.check()
        assert w == pytest.approx(d.certificate.min_eig)
        assert d.certificate.valid == (w > 0)
        assert w > 0 and pmin > 0


def test_errata8_line_convention_and_lemma_maximum():
    R, L = 0.02, 0.01
    nu, rho, Pb = line_indices(np.array([R]), np.array([L]))
    assert nu[0] == 0.0 and rho[0] == R and Pb[0] == pytest.approx(L / 2)
    assert np.linalg.eigvalsh(line_lmi(Pb[0], nu[0], rho[0], R, L)).min() >= -1e-15
    nu2, rho2, Pb2, st = line_indices_lmi(R, L)
    assert st == "optimal" and rho2 == pytest.approx(R, rel=1e-5) and Pb2 == pytest.approx(L / 2, rel=1e-3)
    # a passive line (nu-bar = 0) cannot have rho-bar > R_l; nu-bar > 0 is infeasible
    assert line_indices_lmi(R, L, nu_fixed=0.0)[1] <= R * (1 + 1e-6)
    assert line_indices_lmi(R, L, nu_fixed=1e-3)[3] != "optimal"


def test_errata9_I_s_bound_in_units_of_P_n(paper_sc):
    g = paper_sc.grid
    s = declared_load_states(paper_sc)[0]
    assert s.op.I_s > 1.0  # ~17.8 A/kW: the paper's 0 <= I_s <= 1 would be infeasible
    assert g.I_s_min <= s.op.I_s <= g.I_s_upper


def test_weighted_laplacian_property():
    rng = np.random.default_rng(3)
    k = rng.normal(size=(5, 5))
    P_n = rng.uniform(0.7, 0.9, 5)
    KI = consensus_matrix(k, P_n)
    assert np.allclose(KI @ P_n, 0.0)  # K_I P_n 1 = 0
