"""The nonlinear closed loop: Jacobian, CPL, events, KCL, power balance, steady state."""

import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import Loads, operating_point
from dcmg_model.model import (CPL_V_MIN, DroopLaw, HierarchicalLaw, PlantState, StateIndex,
                              apply_event, closed_loop_rhs, eigenvalues, jacobian, linearize,
                              disturbance_input, local_pi_gains, plant_rhs, steady_state)
from dcmg_model.network import arrays, laplacian
from dcmg_model.schema import DGTripEvent, GridError, LineEvent, LoadEvent

# TEST FIXTURE gains (not a product design): a PI with current feedback, the
# same for every DG, and consensus gains -1 V per A/kW on the physical lines.
FIXTURE_K0 = (-2.5, -6.0, -600.0)


def fixture_k(grid, kappa=-1.0):
    k = kappa * (laplacian(grid) != 0).astype(float)
    np.fill_diagonal(k, 0.0)
    return k


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


@pytest.fixture(scope="module")
def grid(paper):
    return paper.grid


def _laws(grid):
    return [HierarchicalLaw(grid, FIXTURE_K0, fixture_k(grid)), HierarchicalLaw(grid, FIXTURE_K0),
            DroopLaw(grid)]


def _random_state(grid, law, st, rng, spread=0.05):
    x = steady_state(grid, st, law)
    x = x * (1 + spread * rng.standard_normal(x.size))
    return x


# ---------------------------------------------------------------- Jacobian
@pytest.mark.parametrize("case", ["nominal", "open_line", "tripped"])
def test_jacobian_matches_finite_differences(grid, case):
    rng = np.random.default_rng(1)
    st = PlantState.nominal(grid)
    if case == "open_line":
        apply_event(grid, st, LineEvent(t=0.0, line="L4", closed=False))
    if case == "tripped":
        apply_event(grid, st, DGTripEvent(t=0.0, dg="DG3"))
    a = arrays(grid)
    for law in _laws(grid):
        law.set_active(st.active)
        x = _random_state(grid, law, st, rng)
        J = jacobian(x, a, st, law)
        n = x.size
        Jfd = np.empty((n, n))
        for j in range(n):
            h = 1e-6 * max(1.0, abs(x[j]))
            e = np.zeros(n)
            e[j] = h
            Jfd[:, j] = (closed_loop_rhs(0, x + e, a, st, law) - closed_loop_rhs(0, x - e, a, st, law)) / (2 * h)
        scale = np.abs(J).max(axis=1, keepdims=True) + 1e-12
        assert np.max(np.abs(J - Jfd) / scale) < 1e-6, (law.name, case)


def test_jacobian_matches_paper_linearisation(grid):
    """linearize() against A_i, B_i (Eq:DG_Matrix_definition with +1/C_t, errata 1),
    K_ij (Eq:k_ij), C-bar, C and the line matrices (Eq:LineMatrices), plus the CPL slope."""
    op = operating_point(grid)
    k = fixture_k(grid, -1.3)
    k[0, 3] = -0.7  # a link that is not a line
    law = HierarchicalLaw.from_operating_point(grid, np.array([FIXTURE_K0] * 4) * [1, 1.1, 0.9], k, op)
    A = linearize(grid, op, law)
    a = arrays(grid)
    N, L = grid.N, grid.L
    n = 3 * N + L
    Ap = np.zeros((n, n))  # in the paper's ordering [x_1, ..., x_N, I_1, ..., I_L], x_i = [V, I_t, v]
    for i in range(N):
        C, Lt, R, Y = a.C_t[i], a.L_t[i], a.R_t[i], a.Y[i]
        Ai = np.array([[-Y / C, 1 / C, 0], [-1 / Lt, -R / Lt, 0], [1, 0, 0]])
        Bi = np.array([[0], [1 / Lt], [0]])
        Ki0 = law.K0[i][None, :]
        blk = Ai + Bi @ Ki0
        blk[0, 0] += a.P[i] / (C * op.V_r[i] ** 2)  # d g_i / dV: the CPL's negative conductance
        Ap[3 * i:3 * i + 3, 3 * i:3 * i + 3] += blk
        for j in range(N):
            if j == i:
                Ap[3 * i + 1, 3 * i + 1] += k[i].sum() / (Lt * a.P_n[i])  # K_ii (2,2)
            else:
                Ap[3 * i + 1, 3 * j + 1] += -k[i, j] / (Lt * a.P_n[j])  # K_ij (2,2)
        for l in range(L):
            Ap[3 * i, 3 * N + l] = -a.B[i, l] / C  # C-bar_il
            Ap[3 * N + l, 3 * i] = a.B[i, l] / a.L[l]  # B-bar_l C_il
    for l in range(L):
        Ap[3 * N + l, 3 * N + l] = -a.R[l] / a.L[l]  # A-bar_l
    perm = np.concatenate([3 * np.arange(N), 3 * np.arange(N) + 1, 3 * np.arange(N) + 2, 3 * N + np.arange(L)])
    Ap = Ap[np.ix_(perm, perm)]
    assert np.allclose(A, Ap, rtol=1e-12, atol=1e-9)


def test_cpl_negative_small_signal_impedance(grid):
    """Z_CPL = dV/dI_P = -V^2/P < 0 (the paper's equation after Eq:LoadModel)."""
    a = arrays(grid)
    z = np.zeros(grid.N)
    st = PlantState(Loads(z.copy(), z.copy(), a.P.copy()), np.ones(grid.L, bool), np.zeros(grid.N, bool))
    V = np.full(grid.N, 47.0)
    xp = np.concatenate([V, np.zeros(grid.N), np.zeros(grid.L)])
    h = 1e-5
    # C dV/dt = -I_P(V) here, so dI_P/dV = -C d(dV/dt)/dV
    f = lambda dV: plant_rhs(xp + np.concatenate([np.full(grid.N, dV), np.zeros(grid.N + grid.L)]),
                             np.zeros(grid.N), a, st)[:grid.N] * a.C_t
    dI_dV = -(f(h) - f(-h)) / (2 * h)
    Z = 1.0 / dI_dV
    assert np.all(Z < 0)
    assert np.allclose(Z, -V**2 / a.P, rtol=1e-6)
    # below CPL_V_MIN the CPL is a resistor (finite current, positive impedance)
    xp[:grid.N] = 0.5 * CPL_V_MIN
    assert np.all(np.isfinite(plant_rhs(xp, np.zeros(grid.N), a, st)))


# ---------------------------------------------------------------- events
def test_initial_state_of_paper(paper, grid):
    st = PlantState.initial(paper)
    a = arrays(grid)
    assert np.allclose(st.loads.Y, a.Y) and np.all(st.loads.I == 0) and np.all(st.loads.P == 0)
    assert st.closed.all() and not st.tripped.any()


def test_load_events_per_dg_and_all(grid):
    a = arrays(grid)
    st = PlantState.nominal(grid)
    apply_event(grid, st, LoadEvent(t=1, dg="DG2", part="P", scale=2.0))
    assert st.loads.P[1] == pytest.approx(2 * a.P[1]) and np.allclose(st.loads.P[[0, 2, 3]], a.P[[0, 2, 3]])
    apply_event(grid, st, LoadEvent(t=1, dg=3, part="I", value=7.5))
    assert st.loads.I[3] == 7.5 and np.allclose(st.loads.I[:3], a.I[:3])
    apply_event(grid, st, LoadEvent(t=1, dg="*", part="Z", scale=0.0))
    assert np.all(st.loads.Y == 0) and st.loads.I[3] == 7.5
    apply_event(grid, st, LoadEvent(t=1, dg="DG1", part="ZIP", scale=0.5))
    assert st.loads.Y[0] == pytest.approx(a.Y[0] / 2) and st.loads.I[0] == pytest.approx(a.I[0] / 2)
    assert st.loads.P[0] == pytest.approx(a.P[0] / 2)
    with pytest.raises(GridError, match="DG9"):
        apply_event(grid, st, LoadEvent(t=1, dg="DG9", part="P", scale=1.0))


def test_line_and_trip_events_hold_states(grid):
    st = PlantState.nominal(grid)
    apply_event(grid, st, LineEvent(t=1, line="L2", closed=False))
    apply_event(grid, st, DGTripEvent(t=1, dg="DG1"))
    assert not st.closed[1] and st.tripped[0]
    a = arrays(grid)
    law = DroopLaw(grid)
    law.set_active(st.active)
    idx = StateIndex(grid.N, grid.L)
    x = np.random.default_rng(0).uniform(1, 50, idx.n)
    dx = closed_loop_rhs(0, x, a, st, law)
    assert dx[idx.I_l][1] == 0.0  # open line: held
    assert dx[idx.I_t][0] == 0.0 and dx[idx.v][0] == 0.0  # tripped DG: current and integrator held
    apply_event(grid, st, LineEvent(t=2, line=1, closed=True))
    assert st.closed[1]
    assert closed_loop_rhs(0, x, a, st, law)[idx.I_l][1] != 0.0


# ---------------------------------------------------------------- KCL, power balance, steady state
def test_kcl_at_any_state(grid):
    """sum_i C_ti dV_i/dt = sum_i I_ti - sum_i I_Li(V_i): line currents cancel (1^T B = 0)."""
    rng = np.random.default_rng(3)
    a = arrays(grid)
    st = PlantState.nominal(grid)
    law = HierarchicalLaw(grid, FIXTURE_K0, fixture_k(grid))
    idx = StateIndex(grid.N, grid.L)
    for _ in range(5):
        x = rng.uniform(-20, 60, idx.n)
        x[idx.V] = rng.uniform(30, 60, grid.N)
        dx = closed_loop_rhs(0, x, a, st, law)
        lhs = np.sum(a.C_t * dx[idx.V])
        rhs = np.sum(x[idx.I_t]) - np.sum(st.loads.current(x[idx.V]))
        assert lhs == pytest.approx(rhs, rel=1e-12, abs=1e-9)
        # per DG: C dV/dt + I_L + (B I_l) = I_t
        per = a.C_t * dx[idx.V] + st.loads.current(x[idx.V]) + a.B @ x[idx.I_l]
        assert np.allclose(per, x[idx.I_t], atol=1e-9)


@pytest.mark.parametrize("which", [0, 2])
def test_power_balance_at_steady_state(grid, which):
    """sum V_t I_t = sum of load powers + losses in R_t and in the lines."""
    a = arrays(grid)
    st = PlantState.nominal(grid)
    law = _laws(grid)[which]
    x = steady_state(grid, st, law)
    idx = StateIndex(grid.N, grid.L)
    V, I_t, v, I_l = x[idx.V], x[idx.I_t], x[idx.v], x[idx.I_l]
    V_t = np.clip(law.u(V, I_t, v), 0, a.V_dc)
    p_conv = np.sum(V_t * I_t)
    p_load = np.sum(V * st.loads.current(V))
    p_loss = np.sum(a.R_t * I_t**2) + np.sum(a.R * I_l**2)
    assert p_conv == pytest.approx(p_load + p_loss, rel=1e-9)
    assert np.max(np.abs(closed_loop_rhs(0, x, a, st, law))) < 1e-7


def test_hierarchical_steady_state_is_operating_point(grid):
    op = operating_point(grid)
    for k in (np.zeros((4, 4)), fixture_k(grid)):  # also with no communication (k = 0)
        law = HierarchicalLaw.from_operating_point(grid, FIXTURE_K0, k, op)
        x = steady_state(grid, PlantState.nominal(grid), law)
        idx = StateIndex(grid.N, grid.L)
        assert np.allclose(x[idx.V], op.V_r, atol=1e-9)
        assert np.allclose(x[idx.I_t], op.I_t, atol=1e-8)
        assert np.allclose(x[idx.v], 0, atol=1e-9)  # u_s is the exact steady-state input
        assert np.allclose(x[idx.I_l], op.I_line, atol=1e-8)
        assert eigenvalues(grid, PlantState.nominal(grid), law, x).real.max() < 0


def test_sign_convention_by_eigenvalues(grid):
    """u enters dI_t/dt as +u/L_t: NEGATIVE k_V, k_v stabilise, flipped signs destabilise."""
    st = PlantState.nominal(grid)
    op = operating_point(grid)
    good = HierarchicalLaw.from_operating_point(grid, FIXTURE_K0, None, op)
    bad = HierarchicalLaw.from_operating_point(grid, (2.5, -6.0, 600.0), None, op)
    x = np.concatenate([op.V_r, op.I_t, np.zeros(4), op.I_line])
    assert eigenvalues(grid, st, good, x).real.max() < 0
    assert eigenvalues(grid, st, bad, x).real.max() > 0


def test_local_pi_gains_place_the_poles(grid):
    """The baseline's rule: each DG alone on its linearised load has roots at the design poles."""
    K = local_pi_gains(grid, omega=300.0, zeta=0.7)
    a = arrays(grid)
    G = a.Y - a.P / grid.V_ref**2
    for i in range(grid.N):
        kV, kI, kv = K[i]
        C, Lt, R = a.C_t[i], a.L_t[i], a.R_t[i]
        A = np.array([[-G[i] / C, 1 / C, 0], [(kV - 1) / Lt, (kI - R) / Lt, kv / Lt], [1, 0, 0]])
        ev = np.sort_complex(np.linalg.eigvals(A))
        want = np.sort_complex(np.roots(np.polymul([1, 300.0], [1, 2 * 0.7 * 300, 300.0**2])))
        assert np.allclose(ev, want, rtol=1e-6)


def test_bad_law_inputs(grid):
    with pytest.raises(GridError, match="K0"):
        HierarchicalLaw(grid, np.zeros((3, 3)))
    with pytest.raises(GridError, match="k must be"):
        HierarchicalLaw(grid, FIXTURE_K0, np.zeros((2, 2)))
    with pytest.raises(GridError, match="droop slope"):
        DroopLaw(grid, m=-1.0)


def test_disturbance_input_is_the_w_derivative_of_plant_rhs(grid):
    """disturbance_input (the B_w of verification and of the error model) is d plant_rhs / dw
    (plant_rhs is affine in w), placed in the closed-loop layout [V, I_t, v, I_l]."""
    a = arrays(grid)
    st = PlantState.nominal(grid)
    N, L = grid.N, grid.L
    idx = StateIndex(N, L)
    rng = np.random.default_rng(5)
    xp = np.concatenate([rng.uniform(40, 55, N), rng.uniform(0, 10, N), rng.uniform(-3, 3, L)])
    u = rng.uniform(45, 60, N)
    f0 = plant_rhs(xp, u, a, st)
    Bw = disturbance_input(a.C_t, a.L_t, a.L)
    assert Bw.shape == (idx.n, 2 * N + L)
    plant_rows = np.r_[np.arange(2 * N), 3 * N + np.arange(L)]
    assert np.all(Bw[2 * N:3 * N] == 0)  # nothing into the integrator
    for c in range(2 * N + L):
        w = np.zeros(2 * N + L)
        w[c] = 1.0
        df = plant_rhs(xp, u, a, st, w=(w[:N], w[N:2 * N], w[2 * N:])) - f0
        assert np.allclose(df, Bw[plant_rows, c], rtol=1e-9, atol=1e-12)
