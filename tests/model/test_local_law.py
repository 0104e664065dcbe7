"""dcmg_model.local_law.LocalLaw: the one local law (issue 15).  It equals the vectorised
HierarchicalLaw on random grids (tripped DGs included), carries the reference lead and the
bumpless transfer, inverts for bumpless starts, names bad fields, round-trips the wire, and
the offline ZOH simulation (which steps the LocalLaws) equals the vectorised law."""

import math

import msgspec
import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import operating_point
from dcmg_model.local_law import LEAD_OFF, Lead, LawError, LocalLaw, Peer, Transfer
from dcmg_model.model import HierarchicalLaw, local_pi_gains
from dcmg_model.schema import DGTripEvent, LoadEvent
from dcmg_model.simulate import DiscreteController, simulate

H = 1e-3
R = msgspec.structs.replace


def _law(sc, rng, dense: bool = False) -> HierarchicalLaw:
    """A law with pole-placed K0 and random consensus gains (on the lines, or dense)."""
    g = sc.grid
    N = g.N
    k = np.zeros((N, N))
    pairs = [(i, j) for i in range(N) for j in range(N) if i != j] if dense else \
        [p for a, b in g.endpoints() for p in ((a, b), (b, a))]
    for i, j in pairs:
        k[i, j] = rng.uniform(-2.0, 2.0)
    return HierarchicalLaw(g, local_pi_gains(g, omega=600.0), k)


def _state(law, rng):
    op_V, op_I = law.V_r, law.I_t_ref
    V = op_V * (1.0 + rng.uniform(-0.03, 0.03, law.N))
    I_t = op_I * (1.0 + rng.uniform(-0.3, 0.3, law.N)) + rng.uniform(-1.0, 1.0, law.N)
    v = rng.uniform(-0.01, 0.01, law.N)
    return V, I_t, v


GRIDS = [("random", 3, 0), ("random", 6, 1), ("random", 9, 2), ("random", 16, 3), ("paper", 4, 0)]


@pytest.mark.parametrize("name, N, seed", GRIDS)
def test_local_laws_equal_the_vectorised_law(name, N, seed):
    """u_i and dv_i of every DG's LocalLaw (HierarchicalLaw.local) equal HierarchicalLaw.u /
    dv on random states, with every DG in service and with DGs tripped (the consensus drops
    the links to and from them, their integrators freeze)."""
    sc = scenarios.get(name, N=N, seed=seed) if name == "random" else scenarios.get(name)
    rng = np.random.default_rng(100 + seed)
    for dense in (False, True):
        law = _law(sc, rng, dense)
        for trial in range(12):
            active = np.ones(law.N, bool)
            if trial >= 4:  # some DGs tripped (never all)
                active[rng.choice(law.N, size=rng.integers(1, law.N), replace=False)] = False
            law.set_active(active)
            V, I_t, v = _state(law, rng)
            u_ref, dv_ref = law.u(V, I_t, v), law.dv(V, I_t, v)
            shares = (I_t / law.P_n).tolist()
            for i in range(law.N):
                loc = law.local(i, H)
                assert loc.active == bool(active[i])
                assert all(active[p.j] for p in loc.peers) or not active[i]
                u = loc.u(V[i], I_t[i], v[i], shares)
                assert u == pytest.approx(u_ref[i], rel=1e-12, abs=1e-10), (i, trial)
                assert loc.dv(V[i]) == pytest.approx(dv_ref[i], rel=1e-12, abs=1e-15)
                u1, v1, d1 = loc.step(V[i], I_t[i], v[i], shares)
                assert u1 == u and v1 == v[i] + H * loc.dv(V[i]) and d1 == 0.0  # step: u and dv written out
                assert law.u_local(i, V[i], I_t[i], v[i], shares) == u


def test_without_and_in_service_equal_set_active():
    """The controller's law in force, ``law.without(tripped).in_service(own not tripped)`` of
    the all-active LocalLaw, equals HierarchicalLaw.local after set_active."""
    sc = scenarios.get("random", N=8, seed=5)
    rng = np.random.default_rng(7)
    law = _law(sc, rng, dense=True)
    full = [law.local(i, H) for i in range(law.N)]
    active = np.ones(law.N, bool)
    active[[1, 4]] = False
    law.set_active(active)
    V, I_t, v = _state(law, rng)
    shares = (I_t / law.P_n).tolist()
    shares[1] = shares[4] = math.nan  # a tripped peer's share is never read
    for i in range(law.N):
        mine = full[i].without([1, 4]).in_service(bool(active[i]))
        assert mine.u(V[i], I_t[i], v[i], shares) == pytest.approx(law.local(i, H).u(V[i], I_t[i], v[i], shares),
                                                                   rel=1e-13)
        assert mine.dv(V[i]) == law.local(i, H).dv(V[i])
    assert full[0].without([]) is full[0] and full[0].in_service(True) is full[0]


def test_skip_drops_a_peer_term():
    law = LocalLaw(0, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(1, 0.5), Peer(2, -1.5)))
    sh = [0.0, 17.0, 19.0]
    s0 = 13.0 / 0.75
    base = 48.7 - 2.0 * (48.1 - 48.0) - 5.0 * (13.0 - 13.5) - 500.0 * 0.01
    assert law.without([1, 2]).u(48.1, 13.0, 0.01) == pytest.approx(base, rel=1e-15)
    assert law.u(48.1, 13.0, 0.01, sh) == pytest.approx(base + 0.5 * (s0 - 17.0) - 1.5 * (s0 - 19.0))
    assert law.u(48.1, 13.0, 0.01, sh, skip=[2]) == pytest.approx(base + 0.5 * (s0 - 17.0))
    assert law.step(48.1, 13.0, 0.01, sh, [1, 2])[0] == pytest.approx(base, rel=1e-15)
    off = law.in_service(False)  # out of service: no consensus, frozen integrator
    assert off.u(48.1, 13.0, 0.01, sh) == pytest.approx(base, rel=1e-15)
    assert off.step(48.1, 13.0, 0.01, sh)[1] == 0.01 and off.dv(48.5) == 0.0


def test_lead_term_and_integrator():
    """The reference lead: u with V_r + f lead.V, I_t_ref + f lead.I, u_s + f lead.u and the
    integrator with V_r + f lead.V, f = exp(-(k - tick) h / tau); nothing before its tick;
    off once f < LEAD_OFF."""
    K0, tau = (-2.0, -5.0, -500.0), 0.05
    ld = Lead(tick=100, tau=tau, V=0.4, I=-2.5, u=0.26)
    law = LocalLaw(0, K0, 48.0, 48.7, 13.5, 0.75, H, (Peer(1, 0.3),), lead=ld)
    plain = R(law, lead=None)
    sh = [0.0, 17.5]
    V, I, v = 48.1, 13.2, 0.003
    for k in (0, 99):
        assert law.lead_factor(k) == 0.0 and law.step(V, I, v, sh, (), k) == plain.step(V, I, v, sh)
    for k in (100, 101, 150, 400):
        f = math.exp(-(k - 100) * H / tau)
        want = (48.7 + f * 0.26 + K0[0] * (V - 48.0 - f * 0.4) + K0[1] * (I - 13.5 + f * 2.5) + K0[2] * v
                + 0.3 * (I / 0.75 - 17.5))
        assert law.lead_factor(k) == pytest.approx(f, rel=1e-12)
        u, v1, d1 = law.step(V, I, v, sh, (), k)
        assert (u, v1, d1) == (law.u(V, I, v, sh, (), k), v + H * law.dv(V, k), 0.0)  # step is u, dv written out
        assert u == pytest.approx(want, rel=1e-12)
        assert v1 == pytest.approx(v + H * (V - 48.0 - f * 0.4), rel=1e-12)
    k_off = 100 + math.ceil(math.log(1 / LEAD_OFF) * tau / H) + 1
    assert law.lead_factor(k_off) == 0.0 and law.step(V, I, v, sh, (), k_off) == plain.step(V, I, v, sh)


def test_transient_end_and_settle():
    """settle(k) drops a lead / transfer that is over at k (the same u and dv from then on);
    transient_end is where to look (the controller drops them: the plain law's cost)."""
    ld = Lead(tick=100, tau=0.02, V=0.4, I=-2.5, u=0.26)
    law = LocalLaw(0, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, lead=ld,
                   transfer=Transfer(tick=100, ticks=50, d=3.0))
    assert R(law, lead=None, transfer=None).transient_end() is None
    end = law.transient_end()
    assert end == 150  # the transfer ends first (the lead at ~100 + 276)
    assert law.settle(149) is law
    s1 = law.settle(150)
    assert s1.transfer is None and s1.lead == ld
    k = s1.transient_end()
    while s1.settle(k) is s1:  # f is checked, not assumed
        assert s1.lead_factor(k) > 0.0
        k += 1
    assert k - s1.transient_end() <= 1
    s2 = s1.settle(k)
    assert s2.lead is None and s2.transfer is None
    for kk in (k, k + 1, k + 1000):
        assert s2.step(48.1, 13.0, 0.0, (), (), kk) == law.step(48.1, 13.0, 0.0, (), (), kk)
    assert R(law, lead=R(ld, tick=500)).settle(200).lead is not None  # a lead not begun stays


def test_v_for_inverts_u():
    sc = scenarios.get("random", N=6, seed=4)
    rng = np.random.default_rng(3)
    law = _law(sc, rng)
    V, I_t, v = _state(law, rng)
    shares = (I_t / law.P_n).tolist()
    for i in range(law.N):
        loc = R(law.local(i, H), lead=Lead(10, 0.2, 0.3, -1.0, 0.1))
        for target in (40.0, 48.3, 55.0):
            vv = loc.v_for(target, V[i], I_t[i], shares, [], 12)
            assert loc.u(V[i], I_t[i], vv, shares, [], 12) == pytest.approx(target, abs=1e-9)
        assert loc.v_for(loc.u(V[i], I_t[i], v[i], shares), V[i], I_t[i], shares) == pytest.approx(v[i], abs=1e-12)
    no_int = R(law.local(0, H), K0=(-2.0, -5.0, 0.0))
    with pytest.raises(LawError, match="k_v = 0"):
        no_int.v_for(48.0, 48.0, 13.0, shares)


@pytest.mark.parametrize("how, ticks", [("feedforward", 50), ("feedforward", 1), ("integrator", 50),
                                        ("feedforward", 0)])
def test_bumpless_switch_keeps_u_continuous(how, ticks):
    """At a switch at tick a the new law's command equals the old law's (with its lead); with
    'feedforward' v is reset to 0 and the transfer d ramps linearly to 0 over `ticks` ticks
    (d (ticks - n) / ticks at tick a + n); with 'integrator' (or ticks = 0) v absorbs it."""
    a = 1000
    old = LocalLaw(2, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(0, 1.0), Peer(1, -0.4)),
                   lead=Lead(900, 0.2, 0.4, -2.5, 0.26))
    new = LocalLaw(2, (-2.5, -6.0, -600.0), 47.8, 48.1, 15.0, 0.75, H, (Peer(1, 0.7), Peer(3, 0.2)),
                   lead=Lead(a, 0.2, -0.3, 1.5, -0.1))
    sh = [17.0, 17.6, 0.0, 18.1]
    V, I, v = 47.95, 14.1, 0.0123
    u_old = old.u(V, I, v, sh, (), a)
    law, v_new = new.bumpless(u_old, V, I, v, sh, (), a, ticks=ticks, how=how)
    assert law.u(V, I, v_new, sh, (), a) == pytest.approx(u_old, abs=1e-9)
    assert law.step(V, I, v_new, sh, (), a) == (law.u(V, I, v_new, sh, (), a), v_new + H * law.dv(V, a), 0.0)
    assert law.step(V, I, v_new, sh, (), a)[0] == pytest.approx(u_old, abs=1e-9)
    if how == "feedforward" and ticks > 0:
        tr = law.transfer
        assert v_new == 0.0 and tr is not None and (tr.tick, tr.ticks) == (a, ticks)
        assert tr.d == pytest.approx(u_old - new.u(V, I, 0.0, sh, (), a), rel=1e-12)
        for n in range(ticks + 3):
            want = tr.d * (ticks - n) / ticks if n < ticks else 0.0
            assert law.transfer_term(a + n) == pytest.approx(want, abs=1e-12)
            x = (V + 0.001 * n, I - 0.01 * n, 0.002 * n)  # any state: the transfer is additive
            assert law.u(*x, sh, (), a + n) - new.u(*x, sh, (), a + n) == pytest.approx(want, abs=1e-9)
        assert law.transfer_term(a - 1) == 0.0
    else:
        assert law.transfer is None
        assert v_new == pytest.approx(v + (u_old - new.u(V, I, v, sh, (), a)) / -600.0, rel=1e-12)
    # a switch with a stale peer dropped on both sides stays continuous too
    u_old2 = old.u(V, I, v, sh, [1], a)
    law2, v2 = new.bumpless(u_old2, V, I, v, sh, [1], a, ticks=ticks, how=how)
    assert law2.u(V, I, v2, sh, [1], a) == pytest.approx(u_old2, abs=1e-9)


def test_bumpless_without_a_match():
    law = LocalLaw(0, (-2.0, -5.0, 0.0), 48.0, 48.7, 13.5, 0.75, H, transfer=Transfer(0, 5, 1.0))
    back, v = law.bumpless(50.0, 48.0, 13.0, 0.1, tick=3)
    assert back.transfer is None and v == 0.1  # k_v = 0: nothing to match with
    ok = R(law, K0=(-2.0, -5.0, -500.0))
    assert ok.bumpless(math.nan, 48.0, 13.0, 0.1) == (R(ok, transfer=None), 0.1)
    with pytest.raises(LawError, match="transfer = 'ramp'"):
        ok.bumpless(48.0, 48.0, 13.0, 0.0, how="ramp")


def test_check_names_bad_fields():
    good = LocalLaw(1, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(0, 1.0), Peer(2, -0.5)),
                    lead=Lead(10, 0.2, 0.1, 0.2, 0.3), transfer=Transfer(10, 5, 0.5))
    assert good.check(3) is good
    nan, inf = math.nan, math.inf
    cases = [
        (R(good, V_r=nan), "V_r = nan"), (R(good, u_s=inf), "u_s = inf"), (R(good, I_t_ref=nan), "I_t_ref = nan"),
        (R(good, P_n=0.0), "P_n = 0.0"), (R(good, h=-1e-3), "h = -0.001"), (R(good, h=nan), "h = nan"),
        (R(good, K0=(-2.0, inf, -500.0)), "K0 = "), (R(good, peers=(Peer(1, 1.0),)), "peer j = 1"),
        (R(good, peers=(Peer(0, 1.0), Peer(0, 2.0))), "peer j = 0"), (R(good, peers=(Peer(-1, 1.0),)), "peer j = -1"),
        (R(good, peers=(Peer(0, nan),)), "k = nan"), (R(good, lead=R(good.lead, tau=0.0)), "lead.tau = 0.0"),
        (R(good, lead=R(good.lead, I=nan)), "lead.I = nan"), (R(good, transfer=Transfer(10, 0, 1.0)), "transfer ticks = 0"),
        (R(good, transfer=Transfer(10, 5, inf)), "d = inf"),
    ]
    for bad, msg in cases:
        with pytest.raises(LawError, match=msg.replace("(", r"\(")) as e:
            bad.check(3)
        assert "law of DG 1" in str(e.value)
    with pytest.raises(LawError, match="peer j = 2.*of a 2-DG grid"):
        good.check(2)
    assert good.check() is good  # N unknown: no upper bound on j


def test_wire_round_trip():
    law = LocalLaw(1, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.75, H, (Peer(0, 1.0),),
                   lead=Lead(10, 0.2, 0.1, 0.2, 0.3), transfer=None, active=True)
    data = msgspec.msgpack.encode(law)
    assert msgspec.msgpack.decode(data, type=LocalLaw) == law
    with pytest.raises(msgspec.ValidationError):
        msgspec.msgpack.decode(msgspec.msgpack.encode([1, [1.0, 2.0], 48.0]), type=LocalLaw)


class _Vectorised:
    """A HierarchicalLaw seen without `local`: DiscreteController then steps the vectorised
    law.u / law.dv (the reference of the per-DG path)."""

    def __init__(self, law):
        self._law = law

    def __getattr__(self, name):
        if name == "local":
            raise AttributeError(name)
        return getattr(self._law, name)


def test_discrete_controller_steps_the_local_laws():
    """DiscreteController (vectorised) steps every DG's LocalLaw; it equals the vectorised
    law step by step, also after a trip and a new operating point (rebuilt laws)."""
    sc = scenarios.get("random", N=7, seed=6)
    rng = np.random.default_rng(11)
    law = _law(sc, rng, dense=True)
    a = DiscreteController(law, H, v0=np.zeros(law.N))
    b = DiscreteController(_Vectorised(law), H, v0=np.zeros(law.N))
    for k in range(60):
        if k == 20:
            act = np.ones(law.N, bool)
            act[3] = False
            law.set_active(act)
        if k == 40:
            law.set_operating_point(operating_point(sc.grid))
        V, I_t, _ = _state(law, rng)
        np.testing.assert_allclose(a.step(V, I_t), b.step(V, I_t), rtol=1e-12, atol=1e-10)
        np.testing.assert_allclose(a.v, b.v, rtol=1e-12, atol=1e-15)
    assert len(a._locals) == law.N and a._version == law.version


def test_offline_zoh_simulation_equals_the_vectorised_law():
    """simulate(..., control_period=h) with the HierarchicalLaw (per-DG LocalLaws) and with
    the same law seen without `local` (vectorised u, dv): the same trajectories, through a
    load step and a DG trip."""
    sc = scenarios.get("random", N=5, seed=2)
    sc = R(sc, duration=0.3, events=[LoadEvent(t=0.0, part="I", scale=0.0), LoadEvent(t=0.0, part="P", scale=0.0),
                                     LoadEvent(t=0.1, part="I", scale=1.0), DGTripEvent(t=0.2, dg=1)])
    K0 = local_pi_gains(sc.grid, omega=600.0)
    k = np.zeros((5, 5))
    for i, j in sc.grid.endpoints():
        k[i, j] = k[j, i] = 1.0
    runs = [simulate(sc, lw, control_period=H) for lw in (HierarchicalLaw(sc.grid, K0, k),
                                                          _Vectorised(HierarchicalLaw(sc.grid, K0, k)))]
    assert runs[0].x.shape == runs[1].x.shape and runs[0].x.shape[0] > 250
    np.testing.assert_allclose(runs[0].x, runs[1].x, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(runs[0].u, runs[1].u, rtol=1e-9, atol=1e-9)
