"""The controller laws of the closed loop: the paper's hierarchical law with its secondary
layer (:class:`HierarchicalLaw`) and the droop baseline (:class:`DroopLaw`), vectorised over
the DGs (arguments may carry leading batch dimensions, shape (..., N)).  The per-DG form of
the hierarchical law is :class:`dcmg_model.local_law.LocalLaw` (``HierarchicalLaw.local``;
tests/model/test_local_law.py holds them equal).  The closed loop they drive is
:mod:`dcmg_model.model` (which re-exports every name here).

Sign convention: u enters dI_t/dt as +u/L_t, so a stabilising PI has NEGATIVE
k_V and k_v (u decreases when V > V_r).
"""

from __future__ import annotations

import numpy as np

from .equilibrium import Loads, OperatingPoint, operating_point
from .network import arrays as grid_arrays
from .schema import Grid, GridError


def _vec(name: str, value, N: int) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, dtype=float), (N,)).copy() if np.ndim(value) <= 1 else None
    if arr is None or arr.shape != (N,):
        raise GridError(f"{name}: expected {N} values, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise GridError(f"{name} = {arr.tolist()} must be finite")
    return arr


def _K0(K0, N: int, who: str) -> np.ndarray:
    K = np.asarray(K0, dtype=float)
    if K.shape == (3,):
        K = np.tile(K, (N, 1))
    if K.shape != (N, 3):
        raise GridError(f"{who}: K0 must have shape ({N}, 3) [k_V, k_I, k_v] or (3,), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise GridError(f"{who}: K0 = {K.tolist()} must be finite")
    return K.copy()


def secondary_gains(kappa, N: int, who: str = "HierarchicalLaw") -> np.ndarray:
    """The secondary gains kappa (N, N) [V/s per A/kW] checked: finite, >= 0, symmetric
    (kappa_ij = kappa_ji, so that sum delta is conserved), zero diagonal; None -> zeros.
    GridError naming the entry and value otherwise."""
    if kappa is None:
        return np.zeros((N, N))
    K = np.asarray(kappa, dtype=float)
    if K.shape != (N, N):
        raise GridError(f"{who}: kappa must be a ({N}, {N}) matrix [V/s per A/kW], got shape {K.shape}")
    for test, what in ((~np.isfinite(K), "is not finite"), (K < 0, "is negative (kappa >= 0)"),
                       (np.abs(K - K.T) > 1e-12 * np.maximum(1.0, np.abs(K)), "!= kappa[j][i] (symmetric)")):
        bad = np.argwhere(test)
        if bad.size:
            i, j = (int(z) for z in bad[0])
            raise GridError(f"{who}: kappa[{i}][{j}] = {float(K[i, j])!r} {what}")
    K = 0.5 * (K + K.T)
    np.fill_diagonal(K, 0.0)
    return K


class HierarchicalLaw:
    """The paper's law (Eq:controlinput = u_S + u_L + u_G) with the secondary layer, per DG i::

        u_i = u_s,i + k_V,i (V_i - V_r,i - delta_i) + k_I,i (I_ti - I_t_ref,i) + k_v,i v_i
              + sum_j k_ij (I_ti/P_ni - I_tj/P_nj)             (Eq:Controller, Eq:ControllerG)
        dv_i/dt = V_i - V_r,i - Delta_i                          (Eq:error)
        d delta_i/dt = -sum_j kappa_ij (I_ti/P_ni - I_tj/P_nj)   (Eq:secondary, local_law.py)
        Delta_i = delta_i + T_p d delta_i/dt                     (Eq:secondary_pi: the integrator's reference)

    K0 (N, 3) = [k_V [V/V], k_I [V/A], k_v [V/(V s)]]; k (N, N) consensus gains
    [V per A/kW] (k_ij != 0 means a link j -> i; the diagonal is ignored; k = 0 is
    allowed: no communication); kappa (N, N) secondary gains [V/s per A/kW], symmetric,
    >= 0 (:func:`secondary_gains`; None or 0: no secondary layer, S = 0, delta absent and
    the law is exactly the primary one); T_p [s] >= 0 the proportional time of the
    secondary layer (kp_ij = T_p kappa_ij).  V_r [V], u_s [V], I_t_ref [A] come from an
    :class:`OperatingPoint` (Eq:Rm:SteadyStateControl).  Defaults of V_r, u_s,
    I_t_ref: the grid's nominal operating point.
    """

    name = "hierarchical"

    def __init__(self, grid: Grid, K0, k=None, V_r=None, u_s=None, I_t_ref=None, kappa=None, T_p: float = 0.0):
        N = grid.N
        self.grid = grid
        self.N = N
        self.K0 = _K0(K0, N, "HierarchicalLaw")
        kk = np.zeros((N, N)) if k is None else np.asarray(k, dtype=float)
        if kk.shape != (N, N) or not np.all(np.isfinite(kk)):
            raise GridError(f"HierarchicalLaw: k must be a finite ({N}, {N}) matrix, got shape {kk.shape}")
        self.k = kk.copy()
        np.fill_diagonal(self.k, 0.0)
        self.kappa = secondary_gains(kappa, N)
        self.S = N if np.any(self.kappa) else 0  # secondary states in the closed loop
        T_p = float(T_p)
        if not (np.isfinite(T_p) and T_p >= 0.0):
            raise GridError(f"HierarchicalLaw: T_p = {T_p!r} s must be finite and >= 0")
        self.T_p = T_p if self.S else 0.0
        self.P_n = grid_arrays(grid).P_n
        self.active = np.ones(N, bool)
        self.island = np.zeros(N, int)  # per DG its island (set_operating_point): no link crosses islands
        if V_r is None or u_s is None or I_t_ref is None:
            op = operating_point(grid)
            V_r = op.V_r if V_r is None else V_r
            u_s = op.u_s if u_s is None else u_s
            I_t_ref = op.I_t if I_t_ref is None else I_t_ref
        self.V_r = _vec("V_r", V_r, N)
        self.u_s = _vec("u_s", u_s, N)
        self.I_t_ref = _vec("I_t_ref", I_t_ref, N)
        self._update()

    @classmethod
    def from_operating_point(cls, grid: Grid, K0, k, op: OperatingPoint, kappa=None,
                             T_p: float = 0.0) -> "HierarchicalLaw":
        return cls(grid, K0, k, op.V_r, op.u_s, op.I_t, kappa=kappa, T_p=T_p)

    def _update(self) -> None:
        a = self.active.astype(float)
        same = (self.island[:, None] == self.island[None, :]).astype(float)
        ke = self.k * a[:, None] * a[None, :] * same  # links to/from tripped DGs and across islands drop out
        self.Lk = np.diag(ke.sum(axis=1)) - ke  # u_G = Lk (I_t / P_n)
        self._Lk_T = (self.Lk / self.P_n[None, :]).T  # u_G = I_t @ _Lk_T
        self.kappa_eff = self.kappa * a[:, None] * a[None, :] * same  # the secondary links in force
        self.Lkappa = np.diag(self.kappa_eff.sum(axis=1)) - self.kappa_eff  # d delta/dt = -Lkappa s
        self._Lkap_T = (self.Lkappa / self.P_n[None, :]).T
        self._a = a
        self._jac = None
        self.version = getattr(self, "version", 0) + 1  # DiscreteController rebuilds its local laws

    def set_operating_point(self, op: OperatingPoint) -> None:
        self.V_r = _vec("V_r", op.V_r, self.N)
        self.u_s = _vec("u_s", op.u_s, self.N)
        self.I_t_ref = _vec("I_t_ref", op.I_t, self.N)
        self.version += 1
        isl = getattr(op, "island", None)
        if isl is not None and not np.array_equal(isl, self.island):  # a split or a merge
            self.island = np.asarray(isl, int).copy()
            self._update()

    def set_active(self, active) -> None:
        """DGs in service; tripped ones leave the consensus and freeze their integrator."""
        self.active = np.asarray(active, bool).copy()
        self._update()

    def shift(self, I_t, delta):
        """Delta = delta + T_p d delta/dt [V] (Eq:secondary_pi): the integrator's reference shift."""
        return delta - self.T_p * (I_t @ self._Lkap_T) if self.T_p else delta

    def u(self, V, I_t, v, delta=None):
        """u [V] (N); delta (N) the secondary states (None: 0)."""
        K = self.K0
        u = (self.u_s + K[:, 0] * (V - self.V_r) + K[:, 1] * (I_t - self.I_t_ref)
             + K[:, 2] * v + I_t @ self._Lk_T)
        return u if delta is None else u - K[:, 0] * delta

    def dv(self, V, I_t, v, delta=None):
        """dv/dt = V - V_r - Delta [V] (Eq:error); 0 for DGs out of service."""
        if delta is None:
            return (V - self.V_r) * self._a
        return (V - self.V_r - self.shift(I_t, delta)) * self._a

    def ddelta(self, V, I_t, v, delta=None):
        """d delta/dt = -Lkappa (I_t / P_n) [V/s] (Eq:secondary); 0 for DGs out of service."""
        return -(I_t @ self._Lkap_T)

    def local(self, i: int, h: float = 1e-3):
        """The law of DG i alone (dcmg_model.local_law.LocalLaw): its gains, references, the
        consensus row k_i and the secondary row kappa_i (links to and from DGs out of service
        dropped); h [s] is the control period of its forward-Euler integrators."""
        from .local_law import LocalLaw, Peer

        a = self._a * (self.island == self.island[i])
        row = self.k[i] * a * a[i]
        srow = self.kappa[i] * a * a[i]
        K = self.K0[i]
        return LocalLaw(dg=int(i), K0=(float(K[0]), float(K[1]), float(K[2])), V_r=float(self.V_r[i]),
                        u_s=float(self.u_s[i]), I_t_ref=float(self.I_t_ref[i]), P_n=float(self.P_n[i]),
                        h=float(h), peers=tuple(Peer(int(j), float(row[j])) for j in np.nonzero(row)[0]),
                        active=bool(a[i]), sec=tuple(Peer(int(j), float(srow[j])) for j in np.nonzero(srow)[0]),
                        sec_tp=self.T_p if srow.any() else 0.0)

    def u_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares, delta_i: float = 0.0) -> float:
        """u_i from DG i's own measurements and the shares I_tj/P_nj it receives
        (LocalLaw.u of :meth:`local`).  shares: length-N; entries j with k_ij = 0 are not read."""
        return self.local(i).u(float(V_i), float(I_ti), float(v_i), shares, delta=float(delta_i))

    def dv_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares=None, delta_i: float = 0.0) -> float:
        return self.local(i).dv(float(V_i), delta=float(delta_i), I_t=float(I_ti), shares=shares if shares is not None else ())

    def ddelta_local(self, i: int, I_ti: float, shares) -> float:
        return self.local(i).secondary(float(I_ti), shares)

    def jac(self):
        """(du/d[V, I_t, v(, delta)], d(dv/dt)/d[V, I_t, v(, delta)]), each (N, 3N + S)."""
        if self._jac is None:
            N, K = self.N, self.K0
            du = np.hstack([np.diag(K[:, 0]), np.diag(K[:, 1]) + self.Lk / self.P_n[None, :],
                            np.diag(K[:, 2])])
            ddv = np.hstack([np.diag(self._a), np.zeros((N, N)), np.zeros((N, N))])
            if self.S:
                if self.T_p:  # the integrator's Delta = delta - T_p Lkappa I_t / P_n (Eq:secondary_pi)
                    ddv[:, N:2 * N] += self._a[:, None] * (self.T_p * self.Lkappa / self.P_n[None, :])
                du = np.hstack([du, np.diag(-K[:, 0])])
                ddv = np.hstack([ddv, np.diag(-self._a)])
            self._jac = (du, ddv)
        return self._jac

    def jac_delta(self):
        """d(d delta/dt)/d[V, I_t, v, delta], (S, 4N) (empty without a secondary layer)."""
        N = self.N
        if not self.S:
            return np.zeros((0, 3 * N))
        Z = np.zeros((N, N))
        return np.hstack([Z, -self.Lkappa / self.P_n[None, :], Z, Z])

    def describe(self) -> dict:
        d = {"law": self.name, "K0": self.K0.tolist(), "k": self.k.tolist(),
             "V_r": self.V_r.tolist(), "u_s": self.u_s.tolist(), "I_t_ref": self.I_t_ref.tolist()}
        if self.S:
            d["kappa"] = self.kappa.tolist()
            d["T_p"] = self.T_p
        return d


# ---------------------------------------------------------------- droop baseline
# Tuned by dcmg_model.simulate.tune_droop on the `paper` scenario (see docs/model.md):
# the fraction of the lower half of the voltage window that the droop uses at the
# grid's nominal full load.
DROOP_RHO = 0.39


def local_pi_gains(grid: Grid, omega: float = 300.0, zeta: float = 0.7, loads: Loads | None = None) -> np.ndarray:
    """Inner-loop gains K0 = [k_V, k_I, k_v] per DG by pole placement (the baseline's rule).

    Each DG alone on its linearised load conductance G = Y - P/V_ref^2 under
    u = k_V V + k_I I_t + k_v v has the characteristic polynomial
        L C s^3 + (L G + C (R - k_I)) s^2 + ((R - k_I) G + 1 - k_V) s - k_v;
    the three gains place its roots at -omega and -zeta omega +/- j omega sqrt(1-zeta^2)
    [rad/s], i.e. (s + omega)(s^2 + 2 zeta omega s + omega^2).
    """
    a = grid_arrays(grid)
    ld = Loads.nominal(grid) if loads is None else loads
    G = ld.Y - ld.P / grid.V_ref**2
    LC = a.L_t * a.C_t
    c2 = omega + 2 * zeta * omega  # desired monic coefficients
    c1 = omega**2 + 2 * zeta * omega**2
    c0 = omega**3
    k_I = a.R_t + (a.L_t * G - LC * c2) / a.C_t
    k_V = 1.0 + (a.R_t - k_I) * G - LC * c1
    k_v = -LC * c0
    return np.column_stack([k_V, k_I, k_v])


def nominal_sharing_ratio(grid: Grid) -> float:
    """I_s [A/kW] that carries the grid's nominal full ZIP load at V_ref: sum I_L(V_ref) / sum P_n."""
    a = grid_arrays(grid)
    return float(np.sum(a.Y * grid.V_ref + a.I + a.P / grid.V_ref) / np.sum(a.P_n))


def droop_slope(grid: Grid, rho: float = DROOP_RHO) -> float:
    """Droop slope m [V per A/kW]: rho (V_ref - V_min) / I_s,nominal (see docs/model.md)."""
    return float(rho * (grid.V_ref - grid.V_min) / nominal_sharing_ratio(grid))


class DroopLaw:
    """Conventional primary droop with an inner PI voltage loop (the baseline), per DG i::

        V*_i = V_nom - m_i I_ti / P_ni                         (per-unit current droop)
        u_i  = V*_i + k_V,i (V_i - V*_i) + k_I,i I_ti + k_v,i v_i   (feed-forward V*_i + PI)
        dv_i/dt = V_i - V*_i

    No communication and no secondary layer: its voltages settle at V*_i, below V_nom
    under load.  K0 default :func:`local_pi_gains`; m default :func:`droop_slope`
    (the same m for every DG, since I_t/P_n is already per unit); V_nom default V_ref.
    ``V_r`` (the voltage the law aims at, used by the metrics) is V_nom.
    """

    name = "droop"

    def __init__(self, grid: Grid, K0=None, m=None, V_nom: float | None = None):
        N = grid.N
        self.grid = grid
        self.N = N
        self.K0 = _K0(local_pi_gains(grid) if K0 is None else K0, N, "DroopLaw")
        self.m = _vec("droop slope m", droop_slope(grid) if m is None else m, N)
        if np.any(self.m < 0):
            raise GridError(f"DroopLaw: droop slope m = {self.m.tolist()} must be non-negative")
        self.V_nom = float(grid.V_ref if V_nom is None else V_nom)
        self.V_r = np.full(N, self.V_nom)
        self.P_n = grid_arrays(grid).P_n
        self.active = np.ones(N, bool)
        self._a = np.ones(N)
        self._mp = self.m / self.P_n
        self._jac = None

    def set_active(self, active) -> None:
        self.active = np.asarray(active, bool).copy()
        self._a = self.active.astype(float)
        self._jac = None

    def V_star(self, I_t):
        return self.V_nom - self._mp * I_t

    def u(self, V, I_t, v):
        K = self.K0
        Vs = self.V_nom - self._mp * I_t
        return Vs + K[:, 0] * (V - Vs) + K[:, 1] * I_t + K[:, 2] * v

    def dv(self, V, I_t, v):
        return (V - (self.V_nom - self._mp * I_t)) * self._a

    def u_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares=None) -> float:
        K = self.K0[i]
        Vs = self.V_nom - self._mp[i] * I_ti
        return float(Vs + K[0] * (V_i - Vs) + K[1] * I_ti + K[2] * v_i)

    def dv_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares=None) -> float:
        return float((V_i - (self.V_nom - self._mp[i] * I_ti)) * self._a[i])

    def jac(self):
        if self._jac is None:
            N, K = self.N, self.K0
            Z = np.zeros((N, N))
            du = np.hstack([np.diag(K[:, 0]), np.diag(-(1.0 - K[:, 0]) * self._mp + K[:, 1]),
                            np.diag(K[:, 2])])
            ddv = np.hstack([np.diag(self._a), np.diag(self._mp * self._a), Z])
            self._jac = (du, ddv)
        return self._jac

    def describe(self) -> dict:
        return {"law": self.name, "K0": self.K0.tolist(), "m": self.m.tolist(), "V_nom": self.V_nom}
