"""The converter execution (dcmg_model/firmware.py, issue 13 item 1): the law split into the
network part (LocalLaw.setpoint, per control period) and the firmware's local part (per
primary period).  With one primary period per control period it IS the networked execution;
with more it is a faster local loop on the same law; a silent controller leaves the
converter its set-point and its local loop."""

import msgspec
import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.firmware import Firmware, run_primary
from dcmg_model.local_law import Lead, LawError, LocalLaw, Peer, SetPoint, Transfer
from dcmg_model.model import HierarchicalLaw, local_pi_gains
from dcmg_model.schema import GridError, LoadEvent
from dcmg_model.sensors import SensorModel
from dcmg_model.simulate import simulate

R = msgspec.structs.replace


def _law(sc, kappa: float = 0.0):
    g = sc.grid
    N = g.N
    k = np.zeros((N, N))
    for a, b in g.endpoints():
        k[a, b] = k[b, a] = -0.4
    kap = None
    if kappa:
        kap = np.zeros((N, N))
        for a, b in g.endpoints():
            kap[a, b] = kap[b, a] = kappa
    return HierarchicalLaw(g, local_pi_gains(g, omega=300.0), k, kappa=kap)


@pytest.mark.parametrize("seed", range(4))
def test_a_setpoint_in_the_firmware_gives_the_networked_step(seed):
    """u and v(k+1) of the firmware on a set-point equal LocalLaw.step, for laws with every
    part: consensus with a skipped peer, secondary layer with T_p and a clamp, lead, transfer,
    out of service."""
    rng = np.random.default_rng(seed)
    law = LocalLaw(dg=1, K0=(-3.0, -0.5, -300.0), V_r=47.9, u_s=48.6, I_t_ref=12.0, P_n=0.8, h=1e-3,
                   peers=(Peer(0, -0.3), Peer(2, 0.7), Peer(3, -1.1)), sec=(Peer(0, 2.0), Peer(2, 1.5)),
                   sec_tp=0.05, delta_max=0.4, lead=Lead(3, 0.2, 0.01, -0.3, 0.02), transfer=Transfer(4, 10, 0.3))
    for trial in range(20):
        lw = law if trial % 5 else R(law, active=False)
        V, I_t, v, dl = 48 + rng.normal(), 12 + 3 * rng.normal(), 0.01 * rng.normal(), 0.3 * rng.normal()
        shares = (15 + rng.normal(size=4)).tolist()
        skip = [3] if trial % 2 else []
        tick = int(rng.integers(0, 12))
        u, v1, d1 = lw.step(V, I_t, v, shares, skip, tick, dl)
        sp, d2 = lw.setpoint(I_t, shares, skip, tick, dl)
        fw = Firmware(1, lw.h, v0=[v])
        fw.take(0, sp)
        assert fw.u(np.array([V]), np.array([I_t]))[0] == pytest.approx(u, rel=1e-13, abs=1e-12)
        fw.integrate(np.array([V]))
        assert fw.v[0] == pytest.approx(v1, rel=1e-13, abs=1e-15) and d2 == d1


def test_setpoint_fields_are_checked():
    with pytest.raises(LawError, match=r"set-point of DG 2: k_I = nan"):
        SetPoint(1.0, 48.0, -3.0, float("nan"), -300.0).check(2)


@pytest.fixture(scope="module")
def paper():
    sc = scenarios.paper()
    sc.duration = 0.6
    sc.events = [LoadEvent(t=0.2, dg="DG2", part="I", scale=1.5)]
    return sc


def test_one_primary_period_is_the_networked_execution(paper):
    law = _law(paper, kappa=3.0)
    a = simulate(paper, law, control_period=1e-3)
    b = simulate(paper, _law(paper, kappa=3.0), control_period=1e-3, execution="converter", primary_steps=1)
    assert b.meta["execution"] == "converter" and b.meta["primary_period"] == 1e-3
    np.testing.assert_allclose(b.x, a.x, rtol=1e-11, atol=1e-9)
    np.testing.assert_allclose(b.u, a.u, rtol=1e-11, atol=1e-9)


def test_a_faster_primary_loop_is_the_same_law_sampled_finer(paper):
    """M = 10 and M = 20 approach the continuous-time local loop: their difference is far
    smaller than their difference to M = 1 (a first-order convergence in h_p), and the load
    step is regulated back (the integrators), with noise on the converters' own readings."""
    runs = {M: simulate(paper, _law(paper), control_period=1e-3, execution="converter", primary_steps=M)
            for M in (1, 10, 20)}
    d_1_10 = np.max(np.abs(runs[1].V - runs[10].V))
    d_10_20 = np.max(np.abs(runs[10].V - runs[20].V))
    assert d_1_10 > 1e-4 and d_10_20 < 0.6 * d_1_10, (d_1_10, d_10_20)
    noisy = simulate(paper, _law(paper), control_period=1e-3, execution="converter", primary_steps=10,
                     sensors=SensorModel.for_grid(paper.grid, True, 0))
    end = noisy.V[-50:].mean(axis=0)
    assert np.all(np.abs(end - noisy.V[0]) < 0.05 * 48), end
    assert np.max(np.abs(noisy.V - runs[10].V)) > 1e-3  # the noise is there


def test_a_silent_controller_leaves_the_converter_its_local_loop():
    """A converter that keeps one set-point (no further ones: its controller is gone) still
    regulates its own voltage against a load step through its local PI; one held command
    (no firmware, the networked execution's hold) does not."""
    sc = scenarios.paper()
    law = _law(sc)
    from dcmg_model.model import PlantState, steady_state
    from dcmg_model.network import arrays
    from dcmg_model.simulate import ZOHPlant

    st = PlantState.initial(sc)
    law.set_active(st.active)
    x = steady_state(sc.grid, st, law)
    N = sc.grid.N
    a = arrays(sc.grid)
    I_t = x[N:2 * N]
    fw = Firmware(N, 1e-4, v0=x[2 * N:3 * N])
    for i in range(N):
        fw.take(i, law.local(i, 1e-3).setpoint(float(I_t[i]), (I_t / law.P_n).tolist())[0])
    st.loads.I[2] += 8.0  # a load step the set-points never hear of
    z = ZOHPlant(a, st, 1e-4, x[:N])
    xp = np.concatenate([x[:2 * N], x[3 * N:3 * N + sc.grid.L]])
    u_held = fw.u(xp[:N], xp[N:2 * N]).copy()
    xh = xp.copy()
    for _ in range(300):  # 0.3 s
        xp, _ = run_primary(z.step, xp, fw, 10, N)
        for _ in range(10):
            xh = z.step(xh, u_held)
    dev_fw = np.max(np.abs(xp[:N] - x[:N]))
    dev_held = np.max(np.abs(xh[:N] - x[:N]))
    assert dev_fw < 0.3 * dev_held, (dev_fw, dev_held)


def test_bad_execution_options_are_named(paper):
    law = _law(paper)
    with pytest.raises(GridError, match="execution = 'firmware'"):
        simulate(paper, law, control_period=1e-3, execution="firmware")
    with pytest.raises(GridError, match="primary_steps = 0"):
        simulate(paper, law, control_period=1e-3, execution="converter", primary_steps=0)
    with pytest.raises(GridError, match="needs the sampled controller"):
        simulate(paper, law, execution="converter")
    with pytest.raises(ValueError, match="primary period h_p = 0"):
        Firmware(2, 0.0)


def _grid_at_rest(sc, h_p):
    from dcmg_model.model import PlantState, steady_state
    from dcmg_model.network import arrays
    from dcmg_model.simulate import ZOHPlant

    law = _law(sc)
    st = PlantState.initial(sc)
    law.set_active(st.active)
    x = steady_state(sc.grid, st, law)
    N = sc.grid.N
    I_t = x[N:2 * N]
    fw = Firmware(N, h_p, v0=x[2 * N:3 * N])
    for i in range(N):
        fw.take(i, law.local(i, 1e-3).setpoint(float(I_t[i]), (I_t / law.P_n).tolist())[0])
    st.loads.P[1] = 300.0  # a constant-power load switched on [W]: the remainder r(V) of the propagator works
    z = ZOHPlant(arrays(sc.grid), st, h_p, x[:N])
    return fw, z, np.concatenate([x[:2 * N], x[3 * N:3 * N + sc.grid.L]]), N


@pytest.mark.parametrize("M", [1, 10])
def test_the_lifted_primary_periods_equal_the_periods_one_by_one(M):
    """propagate (one map per secondary period) against run_primary (M steps of the
    plant's propagator): equal for M = 1 (the same ETD2RK step), within the remainder's
    second-order error for M = 10; with the converters' noise in both."""
    from dcmg_model.firmware import propagate, sensor_noise

    sc = scenarios.paper()
    fw_a, z, xp, N = _grid_at_rest(sc, 1e-3 / M)
    fw_b = Firmware(N, fw_a.h_p, v0=fw_a.v)
    for name in ("a", "r", "K", "act", "loaded"):
        setattr(fw_b, name, getattr(fw_a, name).copy())
    noise = sensor_noise(SensorModel.for_grid(sc.grid, True, 0), N)
    xa, xb, cache, worst, moved = xp.copy(), xp.copy(), {}, 0.0, 0.0
    for k in range(200):
        xa, ua = propagate(z, xa, fw_a, M, N, k * M, noise, cache)
        xb, ub = run_primary(z.step, xb, fw_b, M, N, k * M, noise)
        worst = max(worst, float(np.max(np.abs(xa[:N] - xb[:N]))))
        moved = max(moved, float(np.max(np.abs(xb[:N] - xp[:N]))))
    assert cache["builds"] == 1 and cache.get("stepped", 0) == 0
    assert moved > 0.5, moved  # the step moved the voltages [V]
    assert worst <= (1e-10 if M == 1 else 0.01 * moved), (worst, moved)  # measured: 3.3 mV of 0.6 V
    np.testing.assert_allclose(fw_a.v, fw_b.v, rtol=1e-6 if M > 1 else 1e-10, atol=1e-9)


def test_a_saturated_command_steps_the_periods_one_by_one():
    """A command outside [0, V_dc] at an end of the period: the periods are stepped one by
    one (the firmware's command is clipped there), counted."""
    from dcmg_model.firmware import propagate

    sc = scenarios.paper()
    fw, z, xp, N = _grid_at_rest(sc, 1e-4)
    fw.a[0] += 500.0  # a set-point that drives DG 0's command past V_dc
    cache = {}
    x1, u0 = propagate(z, xp, fw, 10, N, 0, None, cache)
    assert cache["stepped"] == 1 and u0[0] > z.a.V_dc[0] and np.all(np.isfinite(x1))


def test_an_integrator_correction_is_applied_once_per_id_whatever_is_lost():
    """SetPoint.reset: the correction dv of a bumpless start or switch is repeated in every
    set-point after it; the converter adds it once - also when the first set-point carrying
    it was lost, or arrives again."""
    sp0 = SetPoint(1.0, 48.0, -3.0, -0.5, -300.0)
    fw = Firmware(2, 1e-4, v0=[0.5, 0.5])
    fw.take(0, sp0)
    fw.take(1, sp0)
    with_dv = R(sp0, dv=-0.2, reset=7)
    fw.take(0, with_dv)  # DG 0: the first one arrives
    fw.take(0, with_dv)  # ... and again (a repeat)
    fw.take(1, R(with_dv, a=1.1))  # DG 1: its first one was lost, the next repeats the correction
    assert fw.v.tolist() == pytest.approx([0.3, 0.3])
    fw.take(0, R(sp0, dv=0.05, reset=9))  # a later correction
    assert fw.v[0] == pytest.approx(0.35)
