"""The converter execution's firmware: the local part of every DG's law at the primary rate.

In the converter execution (docs/theory.md "Two executions", issue 13) the law of DG i
(:class:`dcmg_model.local_law.LocalLaw`) is split where the paper splits it: the
controller process computes, once per secondary period T_s, the network part - the peers'
shares in the consensus, the secondary state delta, the lead and the transfer - as a
:class:`~dcmg_model.local_law.SetPoint` (LocalLaw.setpoint, the same arithmetic as
LocalLaw.step: LocalLaw.parts); the converter holds it and runs, on its own readings at the
primary rate h_p = T_s / M::

    u_i(m)   = a_i + k_V,i V_i(m) + k_I,i I_ti(m) + k_v,i v_i(m)
    v_i(m+1) = v_i(m) + h_p (V_i(m) - r_i)            (frozen while the DG is out of service)

With M = 1 (h_p = T_s) this is exactly the networked execution's LocalLaw.step.  A
converter whose controller is silent keeps its last set-point, and with it its local loop.
The integrator v_i lives here (the converter reports it with its measurements); a
set-point's correction dv is added to v_i once per correction id (SetPoint.reset).

:class:`Firmware` is vectorised over the N DGs (numpy arrays of the set-points); it is
stepped by the offline simulation (dcmg_model.simulate, ``execution='converter'``) and by
the plant emulator (services/plant.py) with the same code: :func:`propagate`.

The M primary periods of a secondary period are propagated as one map (:class:`Lifted`,
:func:`propagate`): between two set-points the firmware and the plant's ZOH step are linear
but for the constant-power remainder r(V) of the plant's propagator (dcmg_model.simulate.
ZOHPlant: the CPL linearised at the segment's start voltages, ETD2RK on the rest), so with
y = [x_p; v] one primary period is

    y(m+1) = G y(m) + H_r r(m) + H_d (r(m+1) - r(m)) + H_a a + H_rr r_ref + h_0 + H_n n(m)

(n(m) the converters' reading noise) and M of them, with r(m) taken linear in m between
the ends (predictor y_a with r constant, corrector with r(V(y_a))), are two products of
precomputed matrices: exact for the linear part, ETD2RK's order for the remainder, and for
M = 1 the per-step propagator itself.  Where a command leaves [0, V_dc] at either end of
the period, or a voltage is below the CPL's floor, the periods are stepped one by one
(:func:`run_primary`, which clips).

The converter's own readings: ``noise`` (None: the states themselves) is a callable
``noise(m0, M) -> (zV, zI)`` of (M, N) arrays [V], [A] added to V, I_t at the primary ticks
m0 .. m0 + M - 1 (:func:`sensor_noise`: the plant's instruments' Gaussian noise model on a
stream of its own).
"""

from __future__ import annotations

import numpy as np

from .local_law import SetPoint

FIRMWARE_STREAM = 0x5EC0  # the converter's sensors draw their noise on this seed offset


class Firmware:
    """The primary part of the law of every DG (module doc).  Arrays (N,): the held
    set-point a, r [V], k_V, k_I, k_v, active (1.0 / 0.0), and the integrator v [V s]."""

    def __init__(self, N: int, h_p: float, v0=None):
        if not (h_p > 0 and np.isfinite(h_p)):
            raise ValueError(f"primary period h_p = {h_p!r} s must be positive")
        self.N, self.h_p = int(N), float(h_p)
        self.a = np.zeros(N)
        self.r = np.zeros(N)
        self.K = np.zeros((3, N))  # rows k_V, k_I, k_v
        self.act = np.zeros(N)
        self.v = np.zeros(N) if v0 is None else np.array(v0, float).reshape(N)
        self.reset = np.zeros(N, np.int64)  # the id of the last integrator correction applied
        self.loaded = np.zeros(N, bool)  # a set-point has been taken (else u is held: `hold`)
        self.hold = np.zeros(N)  # [V] the command of a converter that never had a set-point

    def take(self, i: int, sp: SetPoint) -> None:
        """DG i's set-point from now on (and its one-shot integrator correction)."""
        self.a[i], self.r[i] = sp.a, sp.r
        self.K[0, i], self.K[1, i], self.K[2, i] = sp.k_V, sp.k_I, sp.k_v
        self.act[i] = 1.0 if sp.active else 0.0
        if sp.reset and sp.reset != self.reset[i]:  # a correction not applied yet (once per id)
            self.v[i] += sp.dv
            self.reset[i] = sp.reset
        self.loaded[i] = True

    def u(self, V, I_t) -> np.ndarray:
        """u [V] (N) on the readings V, I_t (the held command where no set-point was taken)."""
        u = self.a + self.K[0] * V + self.K[1] * I_t + self.K[2] * self.v
        return u if self.loaded.all() else np.where(self.loaded, u, self.hold)

    def integrate(self, V) -> None:
        self.v += self.h_p * (V - self.r) * self.act


def run_primary(step, xp: np.ndarray, fw: Firmware, M: int, N: int, m0: int = 0, noise=None):
    """M primary periods of the converters on the plant: per primary tick m, the firmware
    reads V, I_t (plus ``noise``), commands u, the plant is propagated over h_p with u held
    (``step(xp, u) -> xp``), the integrators advance.  Returns (xp, u of the first primary
    tick)."""
    zV = zI = None
    if noise is not None:
        zV, zI = noise(m0, M)
    u_first = None
    for m in range(M):
        V, I_t = xp[:N], xp[N:2 * N]
        if zV is not None:
            V, I_t = V + zV[m], I_t + zI[m]
        u = fw.u(V, I_t)
        if u_first is None:
            u_first = u
        fw.integrate(V)
        xp = step(xp, u)
    return xp, u_first


def configure(fw: Firmware, law, I_t, h: float, delta=None) -> None:
    """Load every DG's set-point of `law` (a law with per-DG forms, HierarchicalLaw) at the
    converter currents I_t [A] (their shares), the secondary states `delta` (None: 0): the
    firmware's configuration before a run (the plant and the offline simulation alike)."""
    I_t = np.asarray(I_t, float)
    shares = (I_t / law.P_n).tolist()
    d = [0.0] * law.N if delta is None or np.size(delta) != law.N else np.asarray(delta, float).tolist()
    for i in range(law.N):
        sp, _ = law.local(i, h).setpoint(float(I_t[i]), shares, (), 0, d[i])
        fw.take(i, sp)


def command_now(xp: np.ndarray, fw: Firmware, N: int, m: int, noise=None) -> np.ndarray:
    """The firmware's command at primary tick m on the state xp, without stepping (the
    closing row of a run)."""
    V, I_t = xp[:N], xp[N:2 * N]
    if noise is not None:
        zV, zI = noise(m, 1)
        V, I_t = V + zV[0], I_t + zI[0]
    return fw.u(V, I_t)


def sensor_noise(sensors, N: int):
    """``noise(m0, M)`` for :func:`run_primary` from a dcmg_model.sensors.SensorModel (the
    plant's instruments): the same sigma x full scale of the V and I_t channels, on a noise
    stream of the converter's own (seed + FIRMWARE_STREAM), not quantised; None when the
    sensors are off or ideal."""
    if sensors is None or not sensors.enabled or sensors.V is None or sensors.I_t is None:
        return None
    import msgspec

    own = msgspec.structs.replace(sensors, seed=(int(sensors.seed) + FIRMWARE_STREAM) % (2 ** 63))
    sV = np.asarray(sensors.V.full_scale, float) * sensors.V.sigma
    sI = np.asarray(sensors.I_t.full_scale, float) * sensors.I_t.sigma

    def noise(m0: int, M: int):
        ticks = np.arange(m0, m0 + M)
        return own.noise("V", ticks, N) * sV, own.noise("I_t", ticks, N) * sI

    return noise


# ---------------------------------------------------------------- the lifted map
class Lifted:
    """M primary periods of the firmware on the plant propagator `z` (a ZOHPlant at h_p) as
    one map (module doc), for the gains and in-service flags of `fw` (rebuilt when they
    change: :meth:`fits`)."""

    def __init__(self, z, fw: Firmware, M: int):
        N, n = z.N, z.E.shape[0]
        self.N, self.n, self.M = N, n, int(M)
        self.key = (fw.K.tobytes(), fw.act.tobytes())
        h_p = fw.h_p
        Bu = z.F1I * z.gu[None, :]  # x' += Bu u
        kV, kI, kv = fw.K
        G = np.zeros((n + N, n + N))
        G[:n, :n] = z.E
        G[:n, :N] += Bu * kV[None, :]
        G[:n, N:2 * N] += Bu * kI[None, :]
        G[:n, n:] = Bu * kv[None, :]
        G[n:, :N] = np.diag(h_p * fw.act)
        G[n:, n:] = np.eye(N)
        Hr = np.zeros((n + N, N))
        Hr[:n] = z.F1V
        Hd = np.zeros((n + N, N))
        Hd[:n] = z.F2V
        Ha = np.zeros((n + N, N))
        Ha[:n] = Bu
        Hrr = np.zeros((n + N, N))
        Hrr[n:] = np.diag(-h_p * fw.act)
        h0 = np.zeros(n + N)
        h0[:n] = z.F1b
        Hn = np.zeros((n + N, 2 * N))  # noise [nV; nI] of one primary period
        Hn[:n, :N] = Bu * kV[None, :]
        Hn[:n, N:] = Bu * kI[None, :]
        Hn[n:, :N] = np.diag(h_p * fw.act)
        # powers G^j, S0 = sum_m G^(M-1-m), S1 = sum_m (m/M) G^(M-1-m), noise map
        pw = [np.eye(n + N)]
        for _ in range(1, self.M):
            pw.append(G @ pw[-1])
        GM = G @ pw[-1]
        S0 = sum(pw)
        S1 = sum((m / self.M) * pw[self.M - 1 - m] for m in range(self.M))
        self.P_r0 = S0 @ Hr
        self.P_d = S1 @ Hr + S0 @ Hd / self.M
        self.P_a = S0 @ Ha
        self.P_rr = S0 @ Hrr
        self.p0 = S0 @ h0
        self.P = np.ascontiguousarray(np.hstack([GM, self.P_r0, self.P_a, self.P_rr]))  # one product
        self.Wn = np.hstack([pw[self.M - 1 - m] @ Hn for m in range(self.M)])  # (n+N, M 2N)
        self.z = z
        self.V_dc = np.asarray(z.a.V_dc, float)

    def fits(self, fw: Firmware) -> bool:
        return self.key == (fw.K.tobytes(), fw.act.tobytes())

    def advance(self, xp, fw: Firmware, zV=None, zI=None):
        """(xp, u of the first primary period) after the M periods, or None when they must be
        stepped one by one (a command outside [0, V_dc] at an end, a voltage below the floor)."""
        from .model import CPL_V_MIN

        N, n = self.N, self.n
        V = xp[:N]
        if V.min() < CPL_V_MIN:
            return None
        V0r, I0r = (V, xp[N:2 * N]) if zV is None else (V + zV[0], xp[N:2 * N] + zI[0])
        u0 = fw.u(V0r, I0r)
        if not fw.loaded.all() or u0.min() < 0.0 or np.any(u0 > self.V_dc):
            return None
        y = np.concatenate([xp, fw.v])
        r0 = self.z._r(V)  # the CPL's remainder at the period's start (ZOHPlant)
        base = self.P @ np.concatenate([y, r0, fw.a, fw.r]) + self.p0
        if zV is not None:
            base += self.Wn @ np.hstack([zV, zI]).ravel()
        Va = base[:N]
        if Va.min() < CPL_V_MIN:
            return None
        y1 = base + self.P_d @ (self.z._r(Va) - r0)
        u1 = fw.a + fw.K[0] * y1[:N] + fw.K[1] * y1[N:2 * N] + fw.K[2] * y1[n:]
        if u1.min() < 0.0 or np.any(u1 > self.V_dc):
            return None
        fw.v = y1[n:].copy()
        return y1[:n].copy(), u0


def propagate(z, xp, fw: Firmware, M: int, N: int, m0: int = 0, noise=None, cache=None):
    """The converters over one secondary period (M primary periods) on the plant propagator
    `z` (a ZOHPlant at h_p): the lifted map (:class:`Lifted`, kept in `cache`, a dict) where
    it holds, else :func:`run_primary`.  Returns (xp, u of the first primary period)."""
    zV = zI = None
    if noise is not None:
        zV, zI = noise(m0, M)
    lf = None if cache is None else cache.get("lifted")
    if lf is None or lf.z is not z or not lf.fits(fw):
        lf = Lifted(z, fw, M)
        if cache is not None:
            cache["lifted"] = lf
            cache["builds"] = cache.get("builds", 0) + 1
    out = lf.advance(xp, fw, zV, zI)
    if out is not None:
        return out
    if cache is not None:
        cache["stepped"] = cache.get("stepped", 0) + 1
    return run_primary(z.step, xp, fw, M, N, m0, (lambda _m0, _M: (zV, zI)) if zV is not None else None)
