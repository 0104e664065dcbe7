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
set-point's one-shot correction dv is added to v_i when the set-point is taken.

:class:`Firmware` is vectorised over the N DGs (numpy arrays of the set-points); it is
stepped by the offline simulation (dcmg_model.simulate, ``execution='converter'``) and by
the plant emulator (services/plant.py) with the same code: :func:`run_primary`.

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
        self.loaded = np.zeros(N, bool)  # a set-point has been taken (else u is held: `hold`)
        self.hold = np.zeros(N)  # [V] the command of a converter that never had a set-point

    def take(self, i: int, sp: SetPoint) -> None:
        """DG i's set-point from now on (and its one-shot integrator correction)."""
        self.a[i], self.r[i] = sp.a, sp.r
        self.K[0, i], self.K[1, i], self.K[2, i] = sp.k_V, sp.k_I, sp.k_v
        self.act[i] = 1.0 if sp.active else 0.0
        if sp.dv:
            self.v[i] += sp.dv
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
    tick, the mean u over the M ticks)."""
    zV = zI = None
    if noise is not None:
        zV, zI = noise(m0, M)
    u_first = None
    u_sum = np.zeros(N)
    for m in range(M):
        V, I_t = xp[:N], xp[N:2 * N]
        if zV is not None:
            V, I_t = V + zV[m], I_t + zI[m]
        u = fw.u(V, I_t)
        if u_first is None:
            u_first = u
        u_sum += u
        fw.integrate(V)
        xp = step(xp, u)
    return xp, u_first, u_sum / M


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
