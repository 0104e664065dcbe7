"""The plant's propagator: :class:`dcmg_model.simulate.ZOHPlant` (ETD2RK, the offline
simulation's sample-and-hold step) folded into two small matrix products per tick."""

from __future__ import annotations

import numpy as np


class FastZOH:
    """ZOHPlant.step (dcmg_model.simulate, the offline propagator: ETD2RK with the CPL
    linearised at V0) with its matrices folded so that a step is two small matrix products.

    With r(V) = a/V + b + c V (a = -P/C_t, b = 2P/(V0 C_t), c = g0/C_t, as ZOHPlant._r):
      x_a  = E x + F1b + F1I (g_u V_t) + F1V r(V)   = [E + F1V c | F1V a | F1I g_u] [x; 1/V; V_t] + (F1b + F1V b)
      x'   = x_a + F2V (r(V_a) - r(V))              = x_a + [F2V a | F2V c] [1/V_a - 1/V; V_a - V]
    The same mathematics as ZOHPlant.step (rounding aside); checked against it when built.
    Below CPL_V_MIN (the CPL becomes a resistor) ZOHPlant.step itself runs."""

    def __init__(self, z, xp):
        from dcmg_model.model import CPL_V_MIN

        self.z = z
        N, n = z.N, z.E.shape[0]
        self.N, self.substeps, self.V_min = N, z.substeps, CPL_V_MIN
        a = -z.P * z.invC  # r(V) = -(P/V - 2P/V0 - g0 V)/C = a/V + b + c V
        b = 2.0 * z.P / z.V0 * z.invC
        c = z.g0 * z.invC
        E1 = z.E.copy()
        E1[:, :N] += z.F1V * c[None, :]
        self.M1 = np.ascontiguousarray(np.hstack([E1, z.F1V * a[None, :], z.F1I * z.gu[None, :]]))
        self.k1 = z.F1b + z.F1V @ b
        self.M2 = np.ascontiguousarray(np.hstack([z.F2V * a[None, :], z.F2V * c[None, :]]))
        self.V_dc = z.a.V_dc
        self.V_dc_l = [float(x) for x in self.V_dc]
        self.n = n
        self.z1 = np.empty(n + 2 * N)  # [x; 1/V; V_t]
        self.z2 = np.empty(2 * N)  # [1/V_a - 1/V; V_a - V]
        self.ok = True
        self._check(np.asarray(xp, float))

    def _check(self, xp):
        u = np.asarray(self.V_dc, float) * 0.5 + 0.0
        ref = self.z.step(xp, u)
        got = self.step(xp, u.tolist())
        if not np.allclose(got, ref, rtol=1e-11, atol=1e-9 * max(1.0, float(np.max(np.abs(ref))))):
            self.ok = False  # keep the reference propagator

    def step(self, xp, u):
        N = self.N
        if not self.ok or self.substeps != 1:
            return self.z.step(xp, np.asarray(u, float))
        V = xp[:N]
        if min(V.tolist()) < self.V_min:
            return self.z.step(xp, np.asarray(u, float))
        n = self.n
        z1, z2 = self.z1, self.z2
        z1[:n] = xp
        iV = z1[n:n + N]
        np.divide(1.0, V, out=iV)
        z1[n + N:] = [0.0 if x < 0.0 else (d if x > d else x) for x, d in zip(u, self.V_dc_l)]  # V_t
        xa = self.M1 @ z1
        xa += self.k1
        Va = xa[:N]
        if min(Va.tolist()) < self.V_min:
            return self.z.step(xp, np.asarray(u, float))
        np.divide(1.0, Va, out=z2[:N])
        z2[:N] -= iV
        np.subtract(Va, V, out=z2[N:])
        xa += self.M2 @ z2
        return xa
