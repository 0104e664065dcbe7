"""The operating point of Sec. "Equilibrium Point Analysis": identities and failures."""

import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import InfeasibleOperatingPoint, Loads, operating_point
from dcmg_model.network import arrays, incidence, laplacian
from dcmg_model.schema import GridError


@pytest.fixture(scope="module")
def paper_op():
    g = scenarios.paper_grid()
    return g, operating_point(g)


def test_paper_operating_point_acceptance(paper_op):
    g, op = paper_op
    assert op.residual <= 1e-9  # current-balance residual, relative
    assert op.sharing_spread <= 1e-9  # designed sharing spread
    assert np.all(op.V_r >= g.V_min) and np.all(op.V_r <= g.V_max)
    # the nominal benchmark load needs ~ 18 A/kW (errata item 9: far above the printed bound 1)
    assert 15.0 < op.I_s < 21.0


def test_kcl_at_every_node(paper_op):
    """KCL at each PCC: converter current = load current + current into the lines."""
    g, op = paper_op
    a = arrays(g)
    I_load = op.loads.current(op.V_r)
    I_net = a.B @ op.I_line  # Eq:DGCurrentNetOut
    np.testing.assert_allclose(op.I_t, I_load + I_net, rtol=0, atol=1e-11 * np.max(op.I_t))
    # and each line obeys Ohm's law at equilibrium: R_l I_l = V_from - V_to
    np.testing.assert_allclose(a.R * op.I_line, a.B.T @ op.V_r, atol=1e-12)


def test_power_balance(paper_op):
    """Converter output power = load power + losses in R_t and in the lines."""
    g, op = paper_op
    a = arrays(g)
    p_conv = np.sum(op.u_s * op.I_t)
    p_load = np.sum(op.V_r * op.loads.current(op.V_r))
    p_loss = np.sum(a.R_t * op.I_t**2) + np.sum(a.R * op.I_line**2)
    assert p_conv == pytest.approx(p_load + p_loss, rel=1e-12)


def test_steady_state_input_formula(paper_op):
    g, op = paper_op
    a = arrays(g)
    # Eq:Rm:SteadyStateControl and Lm:equilibrium's u_E agree
    u_E = (np.eye(g.N) + np.diag(a.R_t) @ (laplacian(g) + np.diag(a.Y))) @ op.V_r + a.R_t * (a.I + a.P / op.V_r)
    np.testing.assert_allclose(op.u_s, u_E, rtol=1e-12)
    np.testing.assert_allclose(op.u_s, op.V_r + a.R_t * a.P_n * op.I_s, rtol=1e-14)


@pytest.mark.parametrize("N,seed", [(4, 1), (6, 2), (8, 3), (10, 4), (16, 5), (32, 6)])
def test_uniqueness_remark_on_random_grids(N, seed):
    """Remark after Lm:equilibrium: connected graph -> rank B = N - 1 and
    B R^-1 B^T + Y_L is positive definite, so V_r maps one-to-one to the equilibrium."""
    g = scenarios.random_grid(N, seed)
    a = arrays(g)
    B = incidence(g)
    assert np.linalg.matrix_rank(B) == N - 1
    M = laplacian(g) + np.diag(a.Y)
    assert np.min(np.linalg.eigvalsh(M)) > 0
    op = operating_point(g)
    assert op.residual <= 1e-9 and op.sharing_spread <= 1e-12
    # one-to-one: the equilibrium currents determined by V_r alone
    I_tE = M @ op.V_r + a.I + a.P / op.V_r
    np.testing.assert_allclose(I_tE, op.I_t, rtol=1e-9)
    # and no other V_r near it gives the same I_tE: the map V -> M V + P/V has a regular Jacobian
    J = M - np.diag(a.P / op.V_r**2)
    assert np.linalg.cond(J) < 1e8


def test_window_and_bounds_respected_under_heavy_cpl():
    g = scenarios.paper_grid()
    loads = Loads.nominal(g)
    loads.P = loads.P * 10  # CPL-dominated: 1 kW per DG
    op = operating_point(g, loads)
    assert op.residual <= 1e-9
    assert g.I_s_min <= op.I_s <= g.I_s_upper
    assert np.all(op.V_r >= g.V_min - 1e-12) and np.all(op.V_r <= g.V_max + 1e-12)


def test_infeasible_cpl_reports_largest_scale():
    g = scenarios.paper_grid()
    loads = Loads.nominal(g)
    loads.P = loads.P * 30
    with pytest.raises(InfeasibleOperatingPoint) as e:
        operating_point(g, loads)
    s = e.value.max_load_scale
    assert s is not None and 0 < s < 1
    assert f"{s:.4g}" in str(e.value) and "largest feasible scale" in str(e.value)
    # the reported scale is feasible, and slightly more is not
    operating_point(g, loads.scaled(s))
    with pytest.raises(InfeasibleOperatingPoint):
        operating_point(g, loads.scaled(min(1.0, s * 1.01)), _search_scale=False)


def test_open_line_leaves_islands_each_with_its_own_point():
    """Issue 12: a line whose opening splits the grid gives a microgrid per island (the
    theorem on each: tests/model/test_islands.py), no longer an error."""
    g = scenarios.paper_grid()
    closed = np.array([False, True, True, True])  # L1 open: DG1 islanded
    op = operating_point(g, closed=closed)
    assert op.n_islands == 2 and list(op.island) == [0, 1, 1, 1] and op.I_line[0] == 0
    assert op.I_t[0] == pytest.approx(Loads.nominal(g).current(op.V_r)[0], rel=1e-9)  # DG1 carries its own load
    # opening a line inside the loop keeps the grid connected and feasible
    op = operating_point(g, closed=np.array([True, True, False, True]))
    assert op.I_line[2] == 0 and op.residual <= 1e-9


def test_tripped_dg_carries_no_current():
    g = scenarios.paper_grid()
    op = operating_point(g, active=np.array([True, True, False, True]))
    assert op.I_t[2] == 0 and op.residual <= 1e-9 and op.sharing_spread <= 1e-12
    with pytest.raises(GridError, match="no active DG"):
        operating_point(g, active=np.zeros(4, bool))


def test_negative_load_state_rejected():
    g = scenarios.paper_grid()
    loads = Loads.nominal(g)
    loads.I[1] = -2.0
    with pytest.raises(GridError, match=r"load.I of 'DG2' = -2.0"):
        operating_point(g, loads)


# ---------------------------------------------------------------- reference lead
def _lead_case(grid_fn, active=None):
    from dcmg_model.equilibrium import reference_lead

    g = grid_fn()
    before = operating_point(g, active=active)
    after = operating_point(g, Loads.nominal(g).scaled(0.6), active=active)
    lead = reference_lead(g, after, before.I_line, 0.2)
    return g, before, after, lead


def test_reference_lead_drives_the_lines_at_rate_one_over_tau():
    """With V(s) = V_r + V_lead e^{-s/tau} imposed on the line equation (Eq:line) the
    line currents follow I_new + (I_now - I_new) e^{-s/tau}: exactly on a tree, and up to
    the loop (circulating) part, which node voltages cannot drive, on the meshed paper grid."""
    from scipy.integrate import solve_ivp

    tree = lambda: scenarios.random_grid(5, seed=1, threshold=0.4)  # noqa: E731 (4 lines: a tree)
    assert tree().L == tree().N - 1
    for fn in (tree, scenarios.paper_grid):
        g, before, after, lead = _lead_case(fn)
        a = arrays(g)
        B = incidence(g)
        dI = before.I_line - after.I_line
        assert np.max(np.abs(dI)) > 0.1  # the lead has something to do
        assert abs(lead.V.mean()) < 1e-9 * max(1.0, np.abs(lead.V).max())  # minimum norm: zero mean
        # the converter voltage along the lead satisfies the DG filter equation
        # L_t dI_t/dt = u - V - R_t I_t (Eq:DGEQ) with I_t(s) = I_t + I_lead e^{-s/tau}
        for s in (0.0, 0.1):
            e = np.exp(-s / lead.tau)
            lhs = a.L_t * (-lead.I / lead.tau * e)
            rhs = (after.u_s + lead.u * e) - (after.V_r + lead.V * e) - a.R_t * (after.I_t + lead.I * e)
            assert np.allclose(lhs, rhs, atol=1e-9 * max(1.0, np.abs(lhs).max())), (g.name, s)
        tau = lead.tau
        rhs = lambda s, I: (B.T @ (after.V_r + lead.V * np.exp(-s / tau)) - a.R * I) / a.L  # noqa: E731
        sol = solve_ivp(rhs, (0, 1.0), before.I_line, rtol=1e-10, atol=1e-12, dense_output=True)
        for s in (0.05, 0.2, 0.5, 1.0):
            want = after.I_line + dI * np.exp(-s / tau)
            err = np.max(np.abs(sol.sol(s) - want))
            if g.L == g.N - 1:  # a tree: exact
                assert err < 1e-6, (g.name, s, err)
            else:  # the residual is the loop part: its current decays at the loop's own L/R
                assert lead.residual > 0 and err < 0.2 * np.max(np.abs(dI)), (g.name, s, err)
        # without the lead the lines are much slower (their own L/R ~ 0.5 s)
        rhs0 = lambda s, I: (B.T @ after.V_r - a.R * I) / a.L  # noqa: E731
        I0 = solve_ivp(rhs0, (0, 0.5), before.I_line, rtol=1e-10, atol=1e-12).y[:, -1]
        assert np.max(np.abs(I0 - after.I_line)) > 3 * np.max(np.abs(sol.sol(0.5) - after.I_line))


def test_reference_lead_converter_currents_by_kcl():
    """I_lead is the converter current the PCC needs (KCL, C dV/dt = I_t - I_load(V) - B I_l)
    along the lead, linearised at V_r: checked against the nonlinear ZIP current at s = 0.1 s;
    a DG not running gets none; bad input names the field."""
    from dcmg_model.equilibrium import reference_lead

    g, before, after, lead = _lead_case(scenarios.paper_grid)
    a = arrays(g)
    B = incidence(g)
    s, tau = 0.1, lead.tau
    e = np.exp(-s / tau)
    V = after.V_r + lead.V * e
    I_l = after.I_line + (before.I_line - after.I_line) * e
    dV = -lead.V / tau * e
    I_t = after.loads.current(V) + B @ I_l + a.C_t * dV
    assert np.allclose(I_t, after.I_t + lead.I * e, atol=1e-3 * np.abs(lead.I).max() + 1e-9)
    off = reference_lead(g, after, before.I_line, 0.2, running=[True, False, True, True])
    assert off.I[1] == 0.0 and np.allclose(off.I[[0, 2, 3]], lead.I[[0, 2, 3]])
    with pytest.raises(GridError, match="tau = 0"):
        reference_lead(g, after, before.I_line, 0.0)
    with pytest.raises(GridError, match="I_line_now"):
        reference_lead(g, after, before.I_line[:2], 0.2)


def test_held_dg_operating_point_kcl_and_sharing():
    """A DG on a held command (its controller gone) is a Thevenin source (u, R_t): the
    operating point of the others balances every node with its current (u - V)/R_t and
    shares the rest exactly among them; bad input names the field."""
    g = scenarios.paper_grid()
    a = arrays(g)
    loads = Loads.nominal(g)
    full = operating_point(g, loads)
    u = float(full.u_s[2]) - 0.3  # a command held a little below its former equilibrium
    op = operating_point(g, loads, held={2: u})
    assert not op.active[2] and op.active[[0, 1, 3]].all()
    assert op.I_t[2] == pytest.approx((u - op.V_r[2]) / a.R_t[2])
    assert op.u_s[2] == pytest.approx(u)
    Lap = laplacian(g)
    kcl = op.I_t - Lap @ op.V_r - loads.current(op.V_r)  # every node, the held one included
    assert np.max(np.abs(kcl)) < 1e-9 * np.max(np.abs(op.I_t))
    share = op.I_t[[0, 1, 3]] / a.P_n[[0, 1, 3]]
    assert np.ptp(share) < 1e-9 * share.mean() and op.sharing_spread < 1e-9
    assert op.I_t[2] / a.P_n[2] < share.mean()  # held below: it carries less than its share
    with pytest.raises(GridError, match="u = 500.0 V"):
        operating_point(g, loads, held={2: 500.0})
    with pytest.raises(GridError, match="held DG index 7"):
        operating_point(g, loads, held={7: 48.0})
