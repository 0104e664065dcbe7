"""The sampled-data closed loop of the two executions (codesign/sampled.py; issue 13 item 2):
the lifted map checked against independent constructions (a finite difference of one step of
the simulator's networked path; a finite difference of the nonlinear one-period map of the
converter execution built from the firmware, the set-points and the ZOH plant; the simulator
with its set-point queue over several periods), the margins' search, and the timing options'
errors."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from codesign import sampled as S

T_S = 1e-3


@pytest.fixture(scope="module")
def fx():
    """A fixture design on the paper grid (the robust design's kind of gains, not certified) with a
    secondary layer (kappa on the consensus links, T_p = 0.3 s), its law and equilibrium."""
    from codesign.artifact import Secondary, fixture_design, law_from_design
    from dcmg_model import scenarios
    from dcmg_model.equilibrium import operating_point
    from dcmg_model.model import PlantState, secondary_frozen, steady_state
    from dcmg_model.network import arrays

    g = scenarios.paper().grid
    N = g.N
    k = np.zeros((N, N))
    for i, j in ((0, 1), (1, 2), (1, 3), (2, 3)):
        k[i, j] = k[j, i] = -0.3
    kap = np.where(k != 0, 1.2, 0.0)
    K0 = [[-6.17, -6.0 + 0.2 * i, -438.5] for i in range(N)]
    d = fixture_design(g, K0, k, operating_point(g))
    d = msgspec.structs.replace(d, secondary=Secondary(kappa=kap.tolist(), c=1.2, T_p=0.3))
    law = law_from_design(d)
    st = PlantState.nominal(d.grid)
    xE = steady_state(d.grid, st, law, frozen=secondary_frozen(d.grid, law))
    pm = S.PointModel(arrays(d.grid), st, xE[:N].copy(), S.LawGains.of([law.local(i, T_S) for i in range(N)]))
    return {"design": d, "law": law, "state": st, "xE": xE, "pm": pm, "N": N, "L": d.grid.L}


def _scale(fx):
    N, L = fx["N"], fx["L"]
    return np.concatenate([np.full(N, 1e-3), np.full(N, 1e-3), np.full(N, 1e-6), np.full(L, 1e-3), np.full(N, 1e-4)])


def _match(ev_a, ev_b) -> float:
    """max over a of the distance to the nearest of b, and the other way round."""
    D = np.abs(ev_a[:, None] - ev_b[None, :])
    return float(max(D.min(axis=1).max(), D.min(axis=0).max()))


def _fd(f, z0, eps):
    cols = []
    for i in range(z0.size):
        e = np.zeros_like(z0)
        e[i] = eps[i]
        cols.append((f(z0 + e) - f(z0 - e)) / (2 * eps[i]))
    return np.column_stack(cols)


def test_networked_special_case_equals_finite_difference_of_one_simulated_step(fx):
    """M = 1, D = 0 is the networked execution: F equals the finite-difference Jacobian of one
    step of dcmg_model.simulate's networked path (DiscreteController on the per-DG laws + the
    ZOH plant), and so do its eigenvalues; its spectral radius equals the independent
    codesign.secondary.sampled_radius (built from the continuous error model) on the invariant
    subspace."""
    from dcmg_model.model import StateIndex
    from dcmg_model.network import arrays
    from dcmg_model.simulate import DiscreteController, ZOHPlant

    N, L, law, xE = fx["N"], fx["L"], fx["law"], fx["xE"]
    idx = StateIndex(N, L, N)
    plant = ZOHPlant(arrays(fx["design"].grid), fx["state"], T_S, xE[:N])

    def step(x):
        c = DiscreteController(law, T_S, v0=x[idx.v], delta0=x[idx.delta])
        u = c.step(x[idx.V], x[idx.I_t])
        xp = plant.step(idx.plant(x), u)
        return np.concatenate([xp[:2 * N], c.v, xp[2 * N:], c.delta])

    J = _fd(step, xE, _scale(fx))
    lf = S.lifted(fx["pm"], S.Timing(T_S, 1, 0))
    assert lf.F.shape == J.shape
    assert np.abs(lf.F - J).max() <= 1e-6 * np.abs(J).max()
    ev = np.linalg.eigvals(lf.F)
    assert _match(ev, np.linalg.eigvals(J)) < 1e-6
    # the conserved sum: one eigenvalue 1 (one component) removed by the restriction
    assert lf.F_r.shape[0] == lf.F.shape[0] - 1
    assert _match(np.append(np.linalg.eigvals(lf.F_r), 1.0), ev) < 1e-9
    assert np.allclose(lf.F @ lf.T, lf.T @ lf.F_r, atol=1e-9 * np.abs(lf.F).max())

    from codesign.errormodel import NetworkedModel
    from codesign.secondary import ExtendedModel, sampled_radius

    d = fx["design"]
    m = ExtendedModel(NetworkedModel.of(d.grid, np.zeros(N)), d.K0, d.k, np.array(d.secondary.kappa), 0.3)
    assert abs(sampled_radius(m, _slope(fx), T_S) - lf.rho) < 1e-9


def _slope(fx):
    """The CPL slope phi'/V~ of codesign's error model at the equilibrium: -(Y - Y_A) + P / V^2 (Y_A = 0)."""
    ld, V = fx["state"].loads, fx["xE"][:fx["N"]]
    return -ld.Y + ld.P / V ** 2


def _setpoint_vec(law, x, N, L):
    """[a; r] of the per-DG laws' set-points at state x (LocalLaw.setpoint) and delta next."""
    sp, dn = [], []
    shares = (x[N:2 * N] / law.P_n).tolist()
    for i in range(N):
        s, d1 = law.local(i, T_S).setpoint(float(x[N + i]), shares, (), 0, float(x[3 * N + L + i]))
        sp.append(s)
        dn.append(d1)
    return sp, np.array(dn)


@pytest.mark.parametrize("M,D", [(10, 13), (4, 4), (5, 2)])
def test_converter_lifted_map_equals_finite_difference_of_nonlinear_period_map(fx, M, D):
    """The lifted F of the converter execution (M primary periods, delay D) equals the finite
    difference of the nonlinear one-period map built here from the executed pieces: the
    per-DG LocalLaw.setpoint, the Firmware (dcmg_model/firmware.py) and the ZOH plant over
    h_p, with the queue written out: the set-point of tick k taken at primary tick kM + D."""
    from dcmg_model.firmware import Firmware
    from dcmg_model.network import arrays
    from dcmg_model.simulate import ZOHPlant

    N, L, law, xE = fx["N"], fx["L"], fx["law"], fx["xE"]
    tm = S.Timing(T_S, M, D)
    q = tm.queue
    ny = 3 * N + L
    plant = ZOHPlant(arrays(fx["design"].grid), fx["state"], tm.h_p, xE[:N])
    spE, _ = _setpoint_vec(law, xE, N, L)
    aE = np.array([s.a for s in spE])
    rE = np.array([s.r for s in spE])

    def period(z):
        x = np.concatenate([z[:ny], z[ny:ny + N]])  # [V, I_t, v, I_l, delta]
        sps_k, dnext = _setpoint_vec(law, x, N, L)
        past = {}  # tick offset -l -> set-points
        for l in range(1, q + 1):
            o = ny + N + 2 * N * (l - 1)
            a, r = aE + z[o:o + N], rE + z[o + N:o + 2 * N]
            past[-l] = [msgspec.structs.replace(spE[i], a=float(a[i]), r=float(r[i])) for i in range(N)]
        past[0] = sps_k
        fw = Firmware(N, tm.h_p, v0=x[2 * N:3 * N])
        xp = np.concatenate([x[:2 * N], x[3 * N:3 * N + L]])
        for m in range(M):  # the newest set-point taken by primary tick m: tick floor((m - D) / M)
            for i, sp in enumerate(past[(m - D) // M]):
                fw.take(i, sp)
            V, I = xp[:N], xp[N:2 * N]
            u = fw.u(V, I)
            fw.integrate(V)
            xp = plant.step(xp, u)
        y = np.concatenate([xp[:2 * N], fw.v, xp[2 * N:]])
        Q = [np.concatenate([[s.a for s in sps_k], [s.r for s in sps_k]]) - np.concatenate([aE, rE])]
        Q += [z[ny + N + 2 * N * (l - 1): ny + N + 2 * N * l] for l in range(1, q)]
        return np.concatenate([y, dnext] + Q)

    z0 = np.concatenate([xE[:ny], xE[ny:], np.zeros(2 * N * q)])
    eps = np.concatenate([_scale(fx), np.full(2 * N * q, 1e-4)])
    J = _fd(period, z0, eps)
    lf = S.lifted(fx["pm"], tm)
    assert lf.F.shape == J.shape == (ny + N + 2 * N * q,) * 2
    err = np.abs(lf.F - J).max()
    assert err <= 1e-6 * np.abs(J).max()
    # a delay one primary period off is seen (the comparison can fail)
    other = S.lifted(fx["pm"], S.Timing(T_S, M, D + 1))
    if other.F.shape == J.shape:
        assert np.abs(other.F - J).max() > 100 * err


def test_simulate_setpoint_queue_follows_the_lifted_map(fx):
    """simulate(execution='converter', setpoint_delay=D) from a perturbed equilibrium follows
    F^K over K secondary periods (the queue starts with the set-points the simulation's
    converters are configured with: firmware.configure at x0's currents, delta = 0); with D + 1
    it does not."""
    from dcmg_model.schema import Scenario
    from dcmg_model.simulate import simulate

    N, L, law, xE = fx["N"], fx["L"], fx["law"], fx["xE"]
    M, D, K = 10, 13, 40
    sc = Scenario(name="q", grid=fx["design"].grid, duration=K * T_S, events=[], description="")
    rng = np.random.default_rng(3)
    dx = _scale(fx) * rng.standard_normal(xE.size) * 5
    ny = 3 * N + L

    def predicted(Dq):
        tm = S.Timing(T_S, M, Dq)
        lf = S.lifted(fx["pm"], tm)
        Sy, _, _ = fx["pm"].network()
        sp0 = Sy @ dx[:ny]  # configure: the set-points at x0's currents with delta = 0
        z = np.concatenate([dx[:ny], dx[ny:], np.tile(sp0, tm.queue)])
        for _ in range(K):
            z = lf.F @ z
        return z[:ny + N]

    res = simulate(sc, law, control_period=T_S, execution="converter", primary_steps=M, setpoint_delay=D,
                   x0=xE + dx)
    got = res.x[-1] - xE
    err = np.abs(got - predicted(D)) / _scale(fx)
    off = np.abs(got - predicted(D + 1)) / _scale(fx)
    assert res.meta["setpoint_delay"] == D
    assert err.max() < 1e-3 * np.abs(got / _scale(fx)).max()
    assert off.max() > 10 * err.max()
    # no delay: exactly the committed converter path (the queue is not used)
    r0 = simulate(sc, law, control_period=T_S, execution="converter", primary_steps=M, x0=xE + dx)
    r00 = simulate(sc, law, control_period=T_S, execution="converter", primary_steps=M, setpoint_delay=0, x0=xE + dx)
    assert np.array_equal(r0.x, r00.x)


def test_margins_bracket_the_crossing(fx):
    """The secondary-period and delay margins sit on the crossing of rho = 1: stable at the
    margin, unstable one primary period beyond (a scan that found nothing says so)."""
    pm = fx["pm"]
    h_p = 1e-4
    pmg = S.period_margin([pm], h_p, 10, 3, 400)
    M = pmg["primary_steps_max"]
    assert M is not None and not pmg["limited_by_scan"] and 10 <= M < 400
    assert S.lifted(pm, S.Timing(M * h_p, M, M + 3)).rho < 1.0 <= S.lifted(pm, S.Timing((M + 1) * h_p, M + 1, M + 4)).rho
    assert pmg["secondary_period_max_s"] == pytest.approx(M * h_p)
    tm = S.Timing(1e-3, 10, 13)
    dmg = S.delay_margin([pm], tm, 600)
    D = dmg["delay_max_primary_periods"]
    assert D is not None and not dmg["limited_by_scan"]
    assert S.lifted(pm, S.Timing(1e-3, 10, D)).rho < 1.0 <= S.lifted(pm, S.Timing(1e-3, 10, D + 1)).rho
    assert dmg["delay_max_s"] == pytest.approx(D * 1e-4) and dmg["spare_s"] == pytest.approx((D - 13) * 1e-4)
    # a scan limit below the crossing: reported as the limit, not as a margin
    lim = S.delay_margin([pm], tm, D - 5)
    assert lim["limited_by_scan"] and lim["delay_max_primary_periods"] == D - 5
    # the local law alone at the primary rate
    assert S.local_radius(pm, h_p) < 1.0
    pr = S.primary_margin([pm], h_p, 100)
    n = int(round(pr["primary_period_max_s"] / h_p))
    assert S.local_radius(pm, n * h_p) < 1.0 <= S.local_radius(pm, (n + 1) * h_p)


def test_largest_stable_bisection():
    for edge in (1, 2, 7, 64, 65, 999):
        n, lim = S.largest_stable(lambda k: k <= edge, 1, 1000)
        assert (n, lim) == (edge, False)
    assert S.largest_stable(lambda k: True, 3, 50) == (50, True)
    assert S.largest_stable(lambda k: False, 3, 50) == (None, False)


def test_lag_runs():
    assert S.lag_runs(10, 0) == [(0, 10)]
    assert S.lag_runs(10, 10) == [(1, 10)]
    assert S.lag_runs(10, 13) == [(2, 3), (1, 7)]  # tick k - 1 taken at primary tick 10 k + 3
    assert S.lag_runs(4, 2) == [(1, 2), (0, 2)]
    assert S.Timing(1e-3, 10, 13).queue == 2 and S.Timing(1e-3, 10, 0).queue == 0


def test_timing_options_and_their_errors():
    tm = S.timing(1e-3, 10, latency=0.25e-3)
    assert (tm.M, tm.D) == (10, 13) and tm.h_p == pytest.approx(1e-4)
    assert S.timing(1e-3, primary_period=1e-4).M == 10
    assert S.timing(2e-3, 4, delay=0).D == 0
    bad = [
        (dict(secondary_period=1e-3, primary_period=3e-4), "not a whole multiple of primary_period"),
        (dict(secondary_period=1e-3, primary_steps=10, latency=-1e-3), "latency = -0.001 s"),
        (dict(secondary_period=1e-3, primary_steps=10, latency=float("nan")), "latency = nan"),
        (dict(secondary_period=0.0), "secondary_period = 0.0"),
        (dict(secondary_period=-1e-3), "secondary_period = -0.001"),
        (dict(secondary_period=1e-3, primary_steps=0), "primary_steps = 0"),
        (dict(secondary_period=1e-3, primary_steps=2.5), "primary_steps = 2.5"),
        (dict(secondary_period=1e-3, primary_period=0.0), "primary_period = 0.0"),
        (dict(secondary_period=1e-3, primary_steps=5, primary_period=1e-4), "primary_steps = 5 disagrees"),
        (dict(secondary_period=1e-3, delay=-1), "delay = -1"),
        (dict(secondary_period=1e-3, delay=3, latency=1e-3), "the delay is one or the other"),
    ]
    for kw, msg in bad:
        with pytest.raises(S.SampledError, match=msg.replace("(", r"\(").replace(".", r"\.")):
            S.timing(**kw)


def test_simulate_setpoint_delay_errors(fx):
    from dcmg_model.schema import GridError, Scenario
    from dcmg_model.simulate import simulate

    sc = Scenario(name="q", grid=fx["design"].grid, duration=2e-3, events=[], description="")
    with pytest.raises(GridError, match=r"setpoint_delay = -1: expected an integer >= 0"):
        simulate(sc, fx["law"], control_period=T_S, execution="converter", primary_steps=10, setpoint_delay=-1)
    with pytest.raises(GridError, match=r"setpoint_delay = 2\.5"):
        simulate(sc, fx["law"], control_period=T_S, execution="converter", primary_steps=10, setpoint_delay=2.5)
    with pytest.raises(GridError, match=r"setpoint_delay = 3 needs execution = 'converter'"):
        simulate(sc, fx["law"], control_period=T_S, setpoint_delay=3)


def test_converter_checks_of_a_design(fx):
    """verify's converter part on the fixture design (no simulation): figures and checks."""
    from codesign.verify import converter_checks

    rep = {"checks": {}}
    tm = S.timing(1e-3, 10, latency=0.2e-3)
    out = converter_checks(fx["design"], None, tm, 0.2e-3, simulate=False, scan_s=0.03, rep=rep)
    assert rep["checks"]["converter_stable_every_state"] is True
    assert rep["checks"]["converter_local_stable_every_state"] is True
    assert out["timing"]["delay_primary_periods"] == 12 and out["timing"]["latency_primary_periods"] == 2
    assert out["linear"]["rho"] == pytest.approx(S.lifted(fx["pm"], tm).rho, abs=1e-9)
    mg = out["margins"]
    assert mg["delay"]["delay_max_s"] >= tm.D * tm.h_p
    assert mg["secondary_period"]["secondary_period_max_s"] >= tm.T_s


def test_local_stage_sampled_admissibility_the_faster_loop_runs_faster_gains():
    """Options.sampled_period: a local candidate must keep the local loop stable sampled at the
    period it runs at.  On paper at decay_rate = 1 1/s the unchecked choice (zeta 0.2) is unstable
    sampled at the networked 1 ms; checked at 1 ms the fastest admissible is kept (requirement
    reported not met); at the firmware's 0.1 ms the fast candidate is admissible and certified (the
    scan: local_method 'scan'; 'auto' takes the synthesis where the scan's choice cannot run)."""
    from codesign.pipeline import Designer
    from codesign.problem import Options
    from dcmg_model import scenarios

    sc = scenarios.paper()
    out = {}
    for sp in (None, 1e-3, 1e-4):
        D = Designer("robust", "soft", Options(decay_rate=1.0, sampled_period=sp, local_method="scan"))
        p = D.problem(sc)
        out[sp] = (D.form.local(p), p)
    from codesign.formulations import sampled_check

    p = out[None][1]
    at_h, at_hp = sampled_check(p, 1e-3), sampled_check(p, 1e-4)
    free, net, fw = out[None][0], out[1e-3][0], out[1e-4][0]
    assert free["decay_met"] and not at_h(free["K0"])[0]  # the unchecked choice cannot run at 1 ms
    assert at_h(net["K0"])[0] and not net["decay_met"] and net["decay"] < free["decay"]
    assert fw["decay_met"] and at_hp(fw["K0"])[0] and fw["decay"] > net["decay"]
    assert all(r["max_eig_F"] < 0 for r in fw["local"])  # certified
    assert any(t.get("reason") == "sampled local loop unstable" for t in net["tried"])
    with pytest.raises(ValueError, match=r"Options.sampled_period = -0.001 s"):
        sampled_check(p, -1e-3)


def test_stage_gains_equal_the_executed_laws_gains(fx):
    """converter_radius (the secondary stage's converter check) builds its LawGains from K0, k,
    kappa and T_p; the same lifted radius as the LawGains of the design's per-DG laws
    (LawGains.of of law.local(i): what the controllers run)."""
    from codesign.secondary import converter_radius

    d, pm = fx["design"], fx["pm"]
    tm = S.timing(T_S, 10)
    ref = S.lifted(pm, tm).rho
    pm2 = S.PointModel(pm.arrays, fx["state"], pm.V_eq, None)
    kap = np.asarray(d.secondary.kappa)
    got = converter_radius([pm2], d.K0, d.k, kap, d.secondary.T_p, pm.gains.P_n, tm)
    assert got == pytest.approx(ref, abs=1e-12)
    g1, g2 = pm.gains, pm2.gains
    for f in ("kV", "kIp", "kv", "k", "kappa", "T_p", "P_n"):
        assert np.allclose(getattr(g1, f), getattr(g2, f), atol=1e-12), f


def test_a_design_for_the_converter_execution_keeps_its_secondary_layer():
    """Options(execution='converter'): the local stage checks the local loop at the primary
    period (T_s / M) and the secondary stage the converter's lifted loop (one period of set-point
    delay, two as the margin) instead of the whole law sampled at 1 ms.  On paper at
    decay_rate = 1 1/s the fast local gains (zeta 0.2, only a 10 kHz firmware can run them) get a
    certified secondary layer; the same gains checked as a networked loop get none.  The design
    records its options, and designer_for re-designs with them."""
    from codesign.artifact import dumps, loads_design as loads
    from codesign.pipeline import Designer, designer_for
    from codesign.problem import Options
    from dcmg_model import scenarios

    sc = scenarios.paper()
    conv = Designer("robust", "soft", Options(execution="converter", decay_rate=1.0)).design(sc)
    net = Designer("robust", "soft", Options(decay_rate=1.0, sampled_period=1e-4)).design(sc)
    assert np.allclose(conv.K0, net.K0)  # the same local gains (the local loop checked at 0.1 ms in both)
    assert conv.secondary.certified and conv.secondary.c > 0
    assert conv.secondary.figures["sampling_margin"]["execution"] == "converter"
    assert not net.secondary.certified and net.secondary.c == 0.0 and "sampled at h" in net.secondary.reason
    back = loads(dumps(conv))
    assert back.options.execution == "converter" and back.options.decay_rate == 1.0
    again = designer_for(back)
    assert again.options.execution == "converter" and again.options.decay_rate == 1.0
    assert again.options.local_period == pytest.approx(1e-4)
    assert designer_for(msgspec.structs.replace(back, options=None)).options.execution == "networked"


@pytest.mark.parametrize("kw, match", [
    ({"execution": "firmware"}, "Options.execution = 'firmware'"),
    ({"control_period": 0.0}, "Options.control_period = 0.0 s"),
    ({"primary_steps": 0}, "Options.primary_steps = 0"),
    ({"decay_rate": -1.0}, "Options.decay_rate = -1.0 1/s"),
])
def test_design_options_errors_name_the_field(kw, match):
    from codesign.problem import Options

    with pytest.raises(ValueError, match=match):
        Options(**kw)

