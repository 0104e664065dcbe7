"""The secondary layer (issue 11 item 3, Eq:secondary): per DG a reference shift delta_i
driven by the sharing disagreement, d delta_i/dt = -sum_j kappa_ij (s_i - s_j).

The per-DG LocalLaw equals the vectorised HierarchicalLaw with kappa != 0 (tripped DGs,
stale peers included); the closed-loop Jacobian with the delta states equals finite
differences of its rhs; sum delta is conserved on each secondary component (continuous and
ZOH); the equilibrium has exact sharing with the average reference kept; kappa = 0 is
exactly the primary law; bad kappa is refused naming the entry; and the offline acceptance
of the issue on `paper` (references held, no re-design)."""

import math
import types

import msgspec
import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.local_law import LawError, LocalLaw, Peer, design_kappa, design_tp, sec_peers
from dcmg_model.metrics import metrics, sharing_spread
from dcmg_model.model import (ClosedLoop, HierarchicalLaw, PlantState, StateIndex, eigenvalues, held_mask,
                              jacobian, linearize, local_pi_gains, reduced, secondary_components,
                              secondary_frozen, secondary_gains, steady_state)
from dcmg_model.equilibrium import operating_point
from dcmg_model.network import arrays
from dcmg_model.schema import DGTripEvent, GridError, LineEvent, LoadEvent
from dcmg_model.simulate import DiscreteController, simulate

H = 1e-3
R = msgspec.structs.replace


def _links(g):
    return sorted({(min(a, b), max(a, b)) for a, b in g.endpoints()})


def _kappa(g, c=1.0, rng=None):
    """Symmetric kappa on the physical links (random weights when rng is given)."""
    K = np.zeros((g.N, g.N))
    for a, b in _links(g):
        K[a, b] = K[b, a] = c * (rng.uniform(0.3, 2.0) if rng is not None else 1.0)
    return K


def _law(sc, rng, c=5.0, T_p=0.0):
    g = sc.grid
    k = np.zeros((g.N, g.N))
    for i, j in g.endpoints():
        k[i, j], k[j, i] = rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)
    return HierarchicalLaw(g, local_pi_gains(g, omega=600.0), k, kappa=_kappa(g, c, rng), T_p=T_p)


def _state(law, rng):
    V = law.V_r * (1.0 + rng.uniform(-0.03, 0.03, law.N))
    I_t = law.I_t_ref * (1.0 + rng.uniform(-0.3, 0.3, law.N)) + rng.uniform(-1.0, 1.0, law.N)
    return V, I_t, rng.uniform(-0.01, 0.01, law.N), rng.uniform(-0.5, 0.5, law.N)


# ---------------------------------------------------------------- the law, per DG and vectorised
@pytest.mark.parametrize("T_p", [0.0, 0.07])
@pytest.mark.parametrize("N, seed", [(3, 0), (6, 1), (9, 2), (4, -1)])
def test_local_laws_equal_the_vectorised_law_with_kappa(N, seed, T_p):
    """u, dv, d delta and one step of every DG's LocalLaw (HierarchicalLaw.local, with its
    `sec` row and T_p) equal the vectorised law on random states, every DG in service and with
    DGs tripped (their links dropped both ways, their delta frozen)."""
    sc = scenarios.paper() if seed < 0 else scenarios.get("random", N=N, seed=seed)
    rng = np.random.default_rng(40 + seed)
    law = _law(sc, rng, T_p=T_p)
    assert law.T_p == T_p
    assert law.S == law.N
    for trial in range(10):
        active = np.ones(law.N, bool)
        if trial >= 3:
            active[rng.choice(law.N, size=rng.integers(1, law.N), replace=False)] = False
        law.set_active(active)
        V, I_t, v, d = _state(law, rng)
        u_ref, dv_ref, dd_ref = law.u(V, I_t, v, d), law.dv(V, I_t, v, d), law.ddelta(V, I_t, v, d)
        assert np.all(dd_ref[~active] == 0.0) and abs(dd_ref.sum()) < 1e-9 * max(1.0, np.abs(dd_ref).max())
        shares = (I_t / law.P_n).tolist()
        for i in range(law.N):
            loc = law.local(i, H)
            assert {p.j for p in loc.sec} == {j for j in range(law.N) if law.kappa_eff[i, j] > 0}
            assert loc.u(V[i], I_t[i], v[i], shares, delta=d[i]) == pytest.approx(u_ref[i], rel=1e-12, abs=1e-10)
            assert loc.sec_tp == (T_p if loc.sec else 0.0)
            assert loc.dv(V[i], delta=d[i], I_t=I_t[i], shares=shares) == pytest.approx(dv_ref[i], rel=1e-12,
                                                                                      abs=1e-12)
            assert loc.secondary(I_t[i], shares) == pytest.approx(dd_ref[i], rel=1e-11, abs=1e-11)
            u1, v1, d1 = loc.step(V[i], I_t[i], v[i], shares, (), 0, d[i])
            assert u1 == pytest.approx(u_ref[i], rel=1e-12, abs=1e-10)
            assert v1 == pytest.approx(v[i] + H * dv_ref[i], rel=1e-13, abs=1e-15)
            assert d1 == pytest.approx(d[i] + H * dd_ref[i], rel=1e-13, abs=1e-15)
            if not active[i]:
                assert (v1, d1) == (v[i], d[i])  # out of service: both frozen


def test_stale_and_gone_peers_leave_the_secondary_sum():
    """A peer in `skip` (stale share) drops out of d delta too; without() drops the secondary
    links; peer_js lists the secondary-only peers (the controller subscribes to them)."""
    law = LocalLaw(0, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(1, 0.5),),
                   sec=(Peer(1, 3.0), Peer(2, 4.0)))
    assert law.check(3) is law and law.peer_js() == [1, 2]
    sh = [0.0, 17.0, 19.0]
    s0 = 13.0 / 0.75
    full = -3.0 * (s0 - 17.0) - 4.0 * (s0 - 19.0)
    assert law.secondary(13.0, sh) == pytest.approx(full)
    assert law.secondary(13.0, sh, skip=[2]) == pytest.approx(-3.0 * (s0 - 17.0))
    u, v1, d1 = law.step(48.1, 13.0, 0.01, sh, [2], 7, 0.2)
    assert d1 == pytest.approx(0.2 + H * -3.0 * (s0 - 17.0), rel=1e-14)
    assert u == pytest.approx(law.u(48.1, 13.0, 0.01, sh, [2], 7, 0.2), rel=1e-15)
    assert v1 == pytest.approx(0.01 + H * (48.1 - 48.0 - 0.2), rel=1e-14)
    w = law.without([2])
    assert w.sec == (Peer(1, 3.0),) and w.peers == law.peers and w.peer_js() == [1]
    off = law.in_service(False)
    assert off.secondary(13.0, sh) == 0.0 and off.step(48.1, 13.0, 0.01, sh, (), 7, 0.2)[1:] == (0.01, 0.2)
    # delta is the reference shift: u and dv with V_r + delta
    assert law.u(48.3, 13.0, 0.0, sh, delta=0.3) == pytest.approx(
        R(law, V_r=48.3).u(48.3, 13.0, 0.0, sh), rel=1e-15)


def test_proportional_part_and_the_anti_windup():
    """T_p: the integrator's reference is V_r + delta + T_p d delta/dt (Eq:secondary_pi), the
    proportional voltage term keeps V_r + delta, and d delta itself is the integral law's;
    delta_max clamps the stepped delta (and the integrator then sees the clamped rate);
    without_sec drops only secondary links (its own index: none at all, delta frozen)."""
    base = LocalLaw(0, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(1, 0.5),),
                    sec=(Peer(1, 3.0), Peer(2, 4.0)))
    law = R(base, sec_tp=0.05).check(3)
    sh = [0.0, 17.0, 19.0]
    dd = base.secondary(13.0, sh)
    assert dd > 0 and law.secondary(13.0, sh) == dd
    shifted = 0.2 + 0.05 * dd
    assert law.u(48.1, 13.0, 0.01, sh, (), 7, 0.2) == base.u(48.1, 13.0, 0.01, sh, (), 7, 0.2)
    assert law.dv(48.1, 7, 0.2, 13.0, sh) == pytest.approx(base.dv(48.1, 7, shifted))
    u, v1, d1 = law.step(48.1, 13.0, 0.01, sh, (), 7, 0.2)
    assert u == pytest.approx(base.u(48.1, 13.0, 0.01, sh, (), 7, 0.2), rel=1e-14)
    assert v1 == pytest.approx(0.01 + H * (48.1 - 48.0 - shifted), rel=1e-12)
    assert d1 == pytest.approx(0.2 + H * dd, rel=1e-14)
    # anti-windup: the stepped delta stays within +-delta_max; u of this tick is not clipped
    lim = R(law, delta_max=0.2005)
    assert dd * H > 0.0005
    u2, v2, d2 = lim.step(48.1, 13.0, 0.01, sh, (), 7, 0.2)
    assert d2 == 0.2005 and u2 == u
    assert v2 == pytest.approx(0.01 + H * (48.1 - 48.0 - (0.2 + 0.05 * 0.0005 / H)), rel=1e-12)
    assert R(law, delta_max=1e-3).step(48.1, 13.0, 0.01, sh, (), 7, 0.0)[2] == pytest.approx(1e-3)
    # without_sec: secondary links only; the consensus stays
    w = law.without_sec([2])
    assert w.sec == (Peer(1, 3.0),) and w.peers == law.peers
    own = law.without_sec([0])
    assert own.sec == () and own.peers == law.peers and own.step(48.1, 13.0, 0.01, sh, (), 7, 0.2)[2] == 0.2
    assert law.without_sec([5]) is law
    for f, x, msg in (("sec_tp", -0.1, "sec_tp = -0.1"), ("sec_tp", math.nan, "sec_tp = nan"),
                      ("delta_max", 0.0, "delta_max = 0.0"), ("delta_max", math.inf, "delta_max = inf")):
        with pytest.raises(LawError, match=msg):
            R(law, **{f: x}).check(3)
    with pytest.raises(GridError, match="T_p = -1.0"):
        HierarchicalLaw(scenarios.paper().grid, local_pi_gains(scenarios.paper().grid), T_p=-1.0)


def test_bad_kappa_named():
    g = scenarios.paper().grid
    K = _kappa(g)
    bad = [(lambda M: M.__setitem__((0, 1), -1.0), r"kappa\[0\]\[1\] = -1.0 is negative"),
           (lambda M: M.__setitem__((1, 2), np.nan), r"kappa\[1\]\[2\] = nan is not finite"),
           (lambda M: M.__setitem__((0, 1), 2.0), r"kappa\[0\]\[1\] = 2.0 != kappa\[j\]\[i\]")]
    for edit, msg in bad:
        M = K.copy()
        edit(M)
        with pytest.raises(GridError, match=msg):
            HierarchicalLaw(g, local_pi_gains(g), kappa=M)
    with pytest.raises(GridError, match=r"kappa must be a \(4, 4\) matrix"):
        secondary_gains(np.ones((3, 3)), 4)
    law = LocalLaw(1, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H)
    for sec, msg in (((Peer(0, -0.1),), "kappa = -0.1"), ((Peer(1, 1.0),), "secondary peer j = 1"),
                     ((Peer(0, math.inf),), "kappa = inf"), ((Peer(5, 1.0),), "j = 5.*of a 3-DG grid")):
        with pytest.raises(LawError, match=msg):
            R(law, sec=sec).check(3)


def test_kappa_zero_is_the_primary_law_exactly():
    """kappa None or all zeros: no secondary state (S = 0), the same closed loop and the same
    runs, bit for bit, as the law without the argument."""
    sc = scenarios.paper()
    g = sc.grid
    K0 = local_pi_gains(g, omega=600.0)
    plain, zero = HierarchicalLaw(g, K0), HierarchicalLaw(g, K0, kappa=np.zeros((g.N, g.N)))
    assert zero.S == 0 and zero.local(1) == plain.local(1) and zero.local(1).sec == ()
    with pytest.raises(GridError, match=r"LoadEvent at t = 1.0 s outside \[0, duration = 0.2\] s"):
        simulate(R(sc, duration=0.2), plain)
    sc = R(sc, duration=0.2, events=[e for e in sc.events if e.t == 0.0])
    for h in (None, H):
        a, b = simulate(sc, plain, control_period=h), simulate(sc, zero, control_period=h)
        assert a.x.shape[1] == 3 * g.N + g.L and np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


# ---------------------------------------------------------------- the closed loop
@pytest.mark.parametrize("case", ["nominal", "tripped", "open_line", "proportional"])
def test_jacobian_with_secondary_states_matches_finite_differences(case):
    sc = scenarios.get("random", N=6, seed=3)
    g = sc.grid
    rng = np.random.default_rng(5)
    law = _law(sc, rng, c=20.0, T_p=0.05 if case == "proportional" else 0.0)
    st = PlantState.nominal(g)
    if case == "tripped":
        st.tripped[2] = True
    if case == "open_line":
        st.closed[0] = False
    law.set_active(st.active)
    cl = ClosedLoop(arrays(g), st, law)
    idx = StateIndex(g.N, g.L, g.N)
    assert cl.idx == idx and idx.n == 4 * g.N + g.L
    x = steady_state(g, st, law) * (1 + rng.uniform(-0.02, 0.02, idx.n))
    x[idx.delta] = rng.uniform(-0.4, 0.4, g.N)
    J = cl.jac(0.0, x)
    Jfd = np.empty_like(J)
    for m in range(idx.n):
        e = np.zeros(idx.n)
        e[m] = 1e-6 * max(1.0, abs(x[m]))
        Jfd[:, m] = (cl.rhs(0.0, x + e) - cl.rhs(0.0, x - e)) / (2 * e[m])
    scale = np.maximum(np.abs(J), 1.0)
    assert np.max(np.abs(J - Jfd) / scale) < 1e-5
    assert np.any(J[idx.delta, idx.I_t] != 0.0)  # the secondary rows are there
    np.testing.assert_array_equal(jacobian(x, arrays(g), st, law), J)


def test_steady_state_exact_sharing_and_conserved_sum():
    """The equilibrium with the secondary layer: exact proportional sharing on every
    secondary component, V = V_r + delta, sum delta = its conserved value (0 from the guess,
    or x0's); with delta frozen at 0 the primary equilibrium."""
    sc = scenarios.paper()
    g = sc.grid
    rng = np.random.default_rng(9)
    law = HierarchicalLaw(g, local_pi_gains(g, omega=600.0), kappa=_kappa(g, 10.0, rng))
    st = PlantState.nominal(g)
    st.loads.Y[:] *= rng.uniform(0.3, 1.5, g.N)  # loads the references were not chosen for
    law.set_active(st.active)
    idx = StateIndex(g.N, g.L, g.N)
    x = steady_state(g, st, law)
    s = x[idx.I_t] / arrays(g).P_n
    assert np.max(np.abs(s - s.mean())) / s.mean() < 1e-10
    assert abs(x[idx.delta].sum()) < 1e-12
    np.testing.assert_allclose(x[idx.V], law.V_r + x[idx.delta], rtol=0, atol=1e-9)
    assert np.max(np.abs(ClosedLoop(arrays(g), st, law).rhs(0, x))) < 1e-8
    x0 = x.copy()
    x0[idx.delta] += 0.05  # another conserved sum: 4 x 0.05 V
    x2 = steady_state(g, st, law, x0=x0)
    assert x2[idx.delta].sum() == pytest.approx(0.2, abs=1e-10)
    assert np.mean(x2[idx.V]) == pytest.approx(np.mean(law.V_r) + 0.05, abs=1e-9)
    xf = steady_state(g, st, law, frozen=secondary_frozen(g, law))
    assert np.all(xf[idx.delta] == 0.0)
    s0 = xf[idx.I_t] / arrays(g).P_n
    assert np.max(np.abs(s0 - s0.mean())) / s0.mean() > 1e-3  # held references: no exact sharing
    assert secondary_frozen(g, HierarchicalLaw(g, local_pi_gains(g))) is None
    with pytest.raises(GridError, match=r"frozen has 16 entries, expected 20 = 3N \+ L \+ S \(S = 4"):
        steady_state(g, st, law, frozen=np.zeros(16, bool))


def test_components_and_reduced_loop():
    """Two secondary components (a link cut) and a tripped DG: one conserved sum per component
    (zero eigenvalues of the full Jacobian), removed by `reduced` (J T = T A_r), whose
    eigenvalues are the rest."""
    sc = scenarios.get("random", N=6, seed=3)
    g = sc.grid
    rng = np.random.default_rng(2)
    law = _law(sc, rng, c=10.0)
    K = law.kappa.copy()
    comps0 = secondary_components(law, PlantState.nominal(g))
    assert comps0 == [list(range(g.N))]
    st = PlantState.nominal(g)
    st.tripped[0] = True
    law.set_active(st.active)
    comps = secondary_components(law, st)
    assert all(0 not in c for c in comps) and sum(len(c) for c in comps) == g.N - 1
    x = steady_state(g, st, law)
    J = jacobian(x, arrays(g), st, law)
    keep = ~held_mask(st, law.S)
    ev_full = np.linalg.eigvals(J[np.ix_(keep, keep)])
    A, T = reduced(J, law, st)
    assert A.shape[0] == keep.sum() - len(comps)
    np.testing.assert_allclose(J @ T, T @ A, atol=1e-8 * np.abs(J).max())
    assert np.sum(np.abs(ev_full) < 1e-7) == len(comps)  # the conserved sums
    ev = np.linalg.eigvals(A)
    assert ev.real.max() < 0 and np.all(np.abs(ev) > 1e-7)
    np.testing.assert_allclose(np.sort_complex(eigenvalues(g, st, law, x)), np.sort_complex(ev), rtol=1e-6, atol=1e-6)
    assert np.array_equal(law.kappa, K)


def test_linearize_extends_the_state():
    sc = scenarios.paper()
    g = sc.grid
    op = operating_point(g)
    law = HierarchicalLaw.from_operating_point(g, local_pi_gains(g, omega=600.0), np.zeros((4, 4)), op,
                                               kappa=_kappa(g, 30.0))
    A = linearize(g, op, law)
    assert A.shape == (4 * g.N + g.L,) * 2
    Ar, _ = reduced(A, law, PlantState(op.loads, np.asarray(op.closed, bool), ~np.asarray(op.active, bool)))
    assert np.linalg.eigvals(Ar).real.max() < 0


# ---------------------------------------------------------------- simulation
def test_sum_of_delta_conserved_in_runs():
    """Continuous and ZOH runs through a load step, a line opening and a DG trip: sum delta
    stays 0 (it starts at 0: the initial state holds delta at 0) while delta moves; after
    the trip the tripped DG's delta is frozen and the others' sum is kept."""
    sc = scenarios.get("random", N=5, seed=2)
    sc = R(sc, duration=0.6, events=[LoadEvent(t=0.1, part="I", scale=0.3, dg=sc.grid.dgs[1].name),
                                     LineEvent(t=0.25, line=sc.grid.lines[0].name, closed=False),
                                     DGTripEvent(t=0.4, dg=3)])
    g = sc.grid
    law = HierarchicalLaw(g, local_pi_gains(g, omega=600.0), kappa=_kappa(g, 20.0))
    idx = StateIndex(g.N, g.L, g.N)
    for h in (None, H):
        r = simulate(sc, law, control_period=h)
        assert r.x.shape[1] == idx.n and r.delta.shape == (r.t.size, g.N)
        d = r.delta
        assert np.all(d[0] == 0.0) and np.abs(d[-1]).max() > 1e-3
        assert np.abs(d.sum(axis=1)).max() < (1e-9 if h else 1e-5), h
        after = r.t >= 0.4 + (h or 0.0) - 1e-9
        assert np.ptp(d[after, 3]) == 0.0  # frozen after its trip


def test_zoh_steps_the_local_laws_with_delta():
    """DiscreteController with a secondary layer: the per-DG LocalLaws (the controllers' code)
    equal the vectorised u, dv, ddelta step by step."""
    sc = scenarios.get("random", N=7, seed=6)
    rng = np.random.default_rng(11)
    law = _law(sc, rng, c=10.0)

    class Vec:
        def __init__(self, lw):
            self._l = lw

        def __getattr__(self, n):
            if n == "local":
                raise AttributeError(n)
            return getattr(self._l, n)

    a, b = DiscreteController(law, H), DiscreteController(Vec(law), H)
    for k in range(40):
        if k == 20:
            act = np.ones(law.N, bool)
            act[3] = False
            law.set_active(act)
            d3a, d3b = a.delta[3], b.delta[3]
        V, I_t, _, _ = _state(law, rng)
        np.testing.assert_allclose(a.step(V, I_t), b.step(V, I_t), rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(a.delta, b.delta, rtol=1e-11, atol=1e-14)
    assert np.abs(a.delta).max() > 0.1 and a.delta[3] == d3a and b.delta[3] == d3b  # frozen out of service


def test_trace_and_design_reader():
    sc = scenarios.paper()
    sc = R(sc, duration=0.05, events=[e for e in sc.events if e.t == 0.0])
    g = sc.grid
    law = HierarchicalLaw(g, local_pi_gains(g, omega=600.0), kappa=_kappa(g, 5.0))
    from dcmg_model.simulate import trace_columns
    cols = trace_columns(simulate(sc, law, control_period=H))
    assert [c for c in cols if c.startswith("delta_")] == [f"delta_{d.name}" for d in g.dgs]
    # the design's field (codesign adds Design.secondary.kappa): read in one place, absent -> None
    K = _kappa(g, 2.0)
    d = types.SimpleNamespace(secondary=types.SimpleNamespace(kappa=K.tolist()))
    assert design_kappa(d) == K.tolist() and design_kappa(types.SimpleNamespace()) is None
    assert design_kappa(types.SimpleNamespace(secondary=None)) is None
    assert sec_peers(design_kappa(d), 1, drop=[0]) == tuple(Peer(j, 2.0) for j in range(4) if K[1, j] and j != 0)
    assert sec_peers(None, 1) == ()


# ---------------------------------------------------------------- offline acceptance (issue 11)
HAND_KAPPA = 30.0  # [V/s per A/kW] on every designed link of `paper` until the design carries its own


@pytest.fixture(scope="module")
def paper_design():
    import warnings

    warnings.filterwarnings("ignore", module="cvxpy")
    from codesign.pipeline import Designer
    return Designer("robust", "soft").design(scenarios.paper())


@pytest.mark.parametrize("h", [None, H])
def test_offline_acceptance_paper_secondary_alone(paper_design, h):
    """`paper`, no sensor noise, references held (no re-design): sharing spread <= 0.5 % from
    1 s after every event and <= 0.1 % at every stage end; voltages end every stage within
    +-1 % and their average within 0.2 % of V_ref.  kappa: the design's own when it has one
    (Design.secondary.kappa), else HAND_KAPPA on its consensus links (the hand value; the
    same check then holds the co-design's gains)."""
    d = paper_design
    sc = scenarios.paper()
    g = sc.grid
    K = design_kappa(d)
    if K is None:
        K = HAND_KAPPA * ((np.abs(d.k) + np.abs(d.k.T)) > 0)
    eq = d.equilibrium
    law = HierarchicalLaw(g, d.K0, d.k, np.array(eq.V_r), np.array(eq.u_s), np.array(eq.I_t), kappa=K,
                          T_p=design_tp(d))
    m = metrics(simulate(sc, law, control_period=h))
    assert len(m["stages"]) == 5
    for s in m["stages"]:
        f1 = s["sharing_spread_from_1s"]
        assert f1 is None or f1 <= 0.005, s
        assert s["sharing_spread_end"] <= 0.001 and s["end_error_ref_rel"] <= 0.01, s
        assert s["V_mean_end_rel"] <= 0.002, s
    assert all(s["sharing_spread_from_1s"] is not None for s in m["stages"][1:])
    # the same grid with the references held and no secondary layer misses it by far
    plain = metrics(simulate(sc, d.law(g) if design_kappa(d) is None else
                             HierarchicalLaw(g, d.K0, d.k, np.array(eq.V_r), np.array(eq.u_s), np.array(eq.I_t)),
                             control_period=h))
    assert plain["stages"][2]["sharing_spread_end"] > 0.1


def test_metrics_after_one_second():
    """sharing_spread_1s / _from_1s look from t0 + 1 s on (None for a shorter stage);
    end_error_ref_rel and V_mean_end_rel against V_ref."""
    sc = R(scenarios.paper(), duration=1.5,
           events=[LoadEvent(t=0.0, part="P", scale=0.0), LoadEvent(t=0.3, part="I", scale=0.5)])
    g = sc.grid
    r = simulate(sc, HierarchicalLaw(g, local_pi_gains(g, omega=600.0)))
    m = metrics(r)
    s0, s1 = m["stages"]
    assert s0["sharing_spread_1s"] is None and s0["sharing_spread_from_1s"] is None
    P_n = arrays(g).P_n
    sp = sharing_spread(r.I_t, P_n)
    late = r.t >= 1.3 - 1e-9
    assert s1["sharing_spread_1s"] == pytest.approx(sp[late][0]) and s1["sharing_spread_from_1s"] == pytest.approx(
        sp[late].max())
    assert s1["V_mean_end_rel"] == pytest.approx(abs(r.V[-1].mean() - g.V_ref) / g.V_ref)
    assert s1["end_error_ref_rel"] == pytest.approx(np.abs(r.V[-1] - g.V_ref).max() / g.V_ref)
