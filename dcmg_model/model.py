"""The nonlinear closed loop of the DC microgrid: DGs, RL lines, ZIP loads, controller laws.

State of the closed loop (``StateIndex``)::

    x = [V (N), I_t (N), v (N), I_l (L)]            length 3N + L

    V   [V]    PCC voltages                               (DGEQ, Eq:ss:voltages)
    I_t [A]    converter (filter-inductor) currents       (DGEQ, Eq:ss:currents)
    v   [V s]  controller integrator states               (Eq:error, Eq:ss:ints)
    I_l [A]    line currents, positive from `from` to `to` (Eq:line)

The physical plant alone is ``x_plant = [V, I_t, I_l]`` (:func:`plant_rhs`).

Physics (Eq:ss:voltages, Eq:ss:currents, Eq:line, Eq:LoadModel, Eq:DGCurrentNetOut)::

    C_t dV/dt   = I_t - (Y V + I + P/V) - B I_l + w_v
    L_t dI_t/dt = -V - R_t I_t + V_t + w_c,        V_t = clip(u, 0, V_dc)
    L_l dI_l/dt = -R_l I_l + (B^T V)_l + w_l

The (1,2) entry of A_i is +1/C_t (KCL; errata item 1).  Events change a
:class:`PlantState`: an open line has I_l = 0 held (its row of the ODE is 0 and the
simulator zeroes the current when it opens: an ideal breaker); a tripped DG has
I_t = 0 held (breaker on the converter side; its PCC capacitor and load stay on
the grid) and its controller integrator frozen.  Below ``CPL_V_MIN`` the CPL is
modelled as the resistor that draws P at CPL_V_MIN (a converter load cannot draw
constant power at zero volts); this never acts in a normal operating window and
keeps collapsing runs finite.

Controller laws are objects with ``.u(V, I_t, v)``, ``.dv(V, I_t, v)`` and
``.jac()``; both laws here are affine in the state, so ``.jac()`` is constant.
Their arguments may carry leading batch dimensions (shape (..., N)).

Sign convention: u enters dI_t/dt as +u/L_t, so a stabilising PI has NEGATIVE
k_V and k_v (u decreases when V > V_r).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from .equilibrium import Loads, OperatingPoint, operating_point
from .network import GridArrays, arrays as grid_arrays
from .events import (_PART_FIELDS, PlantState, RampStep, _event_dgs, apply_event, expand_ramps,  # noqa: F401
                     ramp_steps)
from .schema import Grid, GridError

CPL_V_MIN = 1.0  # [V] below this PCC voltage a CPL is modelled as a resistor (see module doc)


# ---------------------------------------------------------------- state layout
@dataclass(frozen=True)
class StateIndex:
    """Slices of the closed-loop state x = [V, I_t, v, I_l]."""

    N: int
    L: int

    @property
    def n(self) -> int:
        return 3 * self.N + self.L

    @property
    def V(self) -> slice:
        return slice(0, self.N)

    @property
    def I_t(self) -> slice:
        return slice(self.N, 2 * self.N)

    @property
    def v(self) -> slice:
        return slice(2 * self.N, 3 * self.N)

    @property
    def I_l(self) -> slice:
        return slice(3 * self.N, 3 * self.N + self.L)

    def plant(self, x: np.ndarray) -> np.ndarray:
        """[V, I_t, I_l] of a closed-loop state (last axis)."""
        return np.concatenate([x[..., : 2 * self.N], x[..., 3 * self.N:]], axis=-1)


# ---------------------------------------------------------------- plant
def _cpl(P: np.ndarray, V: np.ndarray):
    """CPL current P/V and its derivative dI/dV = -P/V^2 (resistive below CPL_V_MIN)."""
    low = V < CPL_V_MIN
    if not low.any():
        iv = 1.0 / V
        return P * iv, -P * iv * iv
    Vs = np.where(low, CPL_V_MIN, V)
    cur = np.where(low, P * V / CPL_V_MIN**2, P / Vs)
    der = np.where(low, P / CPL_V_MIN**2, -P / Vs**2)
    return cur, der


def plant_rhs(x_plant: np.ndarray, u: np.ndarray, arrays: GridArrays, state: PlantState,
              w=None) -> np.ndarray:
    """d/dt [V, I_t, I_l] of DGEQ + Eq:line with ZIP loads and V_t = clip(u, 0, V_dc).

    w = (w_v [A] (N), w_c [V] (N), w_l [V] (L)) enter as w_v/C_t, w_c/L_t, w_l/L_l.
    """
    a = arrays
    N, L = a.N, a.n_lines
    V, I_t, I_l = x_plant[:N], x_plant[N:2 * N], x_plant[2 * N:2 * N + L]
    on = (~state.tripped).astype(float)
    cl = state.closed.astype(float)
    V_t = np.minimum(np.maximum(u, 0.0), a.V_dc)
    ld = state.loads
    cpl, _ = _cpl(ld.P, V)
    Bc = a.B * cl
    dV = I_t - (ld.Y * V + ld.I + cpl) - Bc @ I_l
    dI = (-V - a.R_t * I_t + V_t)
    dl = Bc.T @ V - a.R * I_l
    if w is not None:
        w_v, w_c, w_l = w
        dV = dV + w_v
        dI = dI + w_c
        dl = dl + w_l
    return np.concatenate([dV / a.C_t, on * dI / a.L_t, cl * dl / a.L])


# ---------------------------------------------------------------- controller laws
def disturbance_input(C_t: np.ndarray, L_t: np.ndarray, L_l: np.ndarray) -> np.ndarray:
    """B_w of the closed-loop state [V, I_t, v, I_l] for w = [w_v (N), w_c (N), w_l (L)]: the
    physical channels of plant_rhs (w_v/C_t into dV, w_c/L_t into dI_t, w_l/L_l into dI_l; none
    into the integrator v).  Shape (3N+L, 2N+L)."""
    C_t, L_t, L_l = (np.asarray(z, float) for z in (C_t, L_t, L_l))
    N, nL = C_t.size, L_l.size
    Bw = np.zeros((3 * N + nL, 2 * N + nL))
    Bw[np.arange(N), np.arange(N)] = 1.0 / C_t
    Bw[N + np.arange(N), N + np.arange(N)] = 1.0 / L_t
    Bw[3 * N + np.arange(nL), 2 * N + np.arange(nL)] = 1.0 / L_l
    return Bw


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


class HierarchicalLaw:
    """The paper's law (Eq:controlinput = u_S + u_L + u_G), per DG i::

        u_i = u_s,i + k_V,i (V_i - V_r,i) + k_I,i (I_ti - I_t_ref,i) + k_v,i v_i
              + sum_j k_ij (I_ti/P_ni - I_tj/P_nj)             (Eq:Controller, Eq:ControllerG)
        dv_i/dt = V_i - V_r,i                                    (Eq:error)

    K0 (N, 3) = [k_V [V/V], k_I [V/A], k_v [V/(V s)]]; k (N, N) consensus gains
    [V per A/kW] (k_ij != 0 means a link j -> i; the diagonal is ignored; k = 0 is
    allowed: no communication).  V_r [V], u_s [V], I_t_ref [A] come from an
    :class:`OperatingPoint` (Eq:Rm:SteadyStateControl).  Defaults of V_r, u_s,
    I_t_ref: the grid's nominal operating point.
    """

    name = "hierarchical"

    def __init__(self, grid: Grid, K0, k=None, V_r=None, u_s=None, I_t_ref=None):
        N = grid.N
        self.grid = grid
        self.N = N
        self.K0 = _K0(K0, N, "HierarchicalLaw")
        kk = np.zeros((N, N)) if k is None else np.asarray(k, dtype=float)
        if kk.shape != (N, N) or not np.all(np.isfinite(kk)):
            raise GridError(f"HierarchicalLaw: k must be a finite ({N}, {N}) matrix, got shape {kk.shape}")
        self.k = kk.copy()
        np.fill_diagonal(self.k, 0.0)
        self.P_n = grid_arrays(grid).P_n
        self.active = np.ones(N, bool)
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
    def from_operating_point(cls, grid: Grid, K0, k, op: OperatingPoint) -> "HierarchicalLaw":
        return cls(grid, K0, k, op.V_r, op.u_s, op.I_t)

    def _update(self) -> None:
        a = self.active.astype(float)
        ke = self.k * a[:, None] * a[None, :]  # links to/from tripped DGs drop out
        self.Lk = np.diag(ke.sum(axis=1)) - ke  # u_G = Lk (I_t / P_n)
        self._Lk_T = (self.Lk / self.P_n[None, :]).T  # u_G = I_t @ _Lk_T
        self._a = a
        self._jac = None
        self.version = getattr(self, "version", 0) + 1  # DiscreteController rebuilds its local laws

    def set_operating_point(self, op: OperatingPoint) -> None:
        self.V_r = _vec("V_r", op.V_r, self.N)
        self.u_s = _vec("u_s", op.u_s, self.N)
        self.I_t_ref = _vec("I_t_ref", op.I_t, self.N)
        self.version += 1

    def set_active(self, active) -> None:
        """DGs in service; tripped ones leave the consensus and freeze their integrator."""
        self.active = np.asarray(active, bool).copy()
        self._update()

    def u(self, V, I_t, v):
        K = self.K0
        return (self.u_s + K[:, 0] * (V - self.V_r) + K[:, 1] * (I_t - self.I_t_ref)
                + K[:, 2] * v + I_t @ self._Lk_T)

    def dv(self, V, I_t, v):
        return (V - self.V_r) * self._a

    def local(self, i: int, h: float = 1e-3):
        """The law of DG i alone (dcmg_model.local_law.LocalLaw): its gains, references and
        the consensus row k_i (links to and from DGs out of service dropped); h [s] is the
        control period of its forward-Euler integrator."""
        from .local_law import LocalLaw, Peer

        a = self._a
        row = self.k[i] * a * a[i]
        K = self.K0[i]
        return LocalLaw(dg=int(i), K0=(float(K[0]), float(K[1]), float(K[2])), V_r=float(self.V_r[i]),
                        u_s=float(self.u_s[i]), I_t_ref=float(self.I_t_ref[i]), P_n=float(self.P_n[i]),
                        h=float(h), peers=tuple(Peer(int(j), float(row[j])) for j in np.nonzero(row)[0]),
                        active=bool(a[i]))

    def u_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares) -> float:
        """u_i from DG i's own measurements and the shares I_tj/P_nj it receives
        (LocalLaw.u of :meth:`local`).  shares: length-N; entries j with k_ij = 0 are not read."""
        return self.local(i).u(float(V_i), float(I_ti), float(v_i), shares)

    def dv_local(self, i: int, V_i: float, I_ti: float, v_i: float, shares=None) -> float:
        return self.local(i).dv(float(V_i))

    def jac(self):
        """(du/d[V, I_t, v], d(dv/dt)/d[V, I_t, v]), each (N, 3N)."""
        if self._jac is None:
            N, K = self.N, self.K0
            du = np.hstack([np.diag(K[:, 0]), np.diag(K[:, 1]) + self.Lk / self.P_n[None, :],
                            np.diag(K[:, 2])])
            ddv = np.hstack([np.diag(self._a), np.zeros((N, N)), np.zeros((N, N))])
            self._jac = (du, ddv)
        return self._jac

    def describe(self) -> dict:
        return {"law": self.name, "K0": self.K0.tolist(), "k": self.k.tolist(),
                "V_r": self.V_r.tolist(), "u_s": self.u_s.tolist(), "I_t_ref": self.I_t_ref.tolist()}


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


# ---------------------------------------------------------------- closed loop
class ClosedLoop:
    """RHS and Jacobian of the closed loop for one (arrays, state, law): what stays fixed
    between events is precomputed here; the simulator builds one per segment."""

    def __init__(self, arrays: GridArrays, state: PlantState, law):
        a = arrays
        self.a, self.state, self.law = a, state, law
        N, L = a.N, a.n_lines
        self.N, self.L = N, L
        self.idx = StateIndex(N, L)
        self.on = (~state.tripped).astype(float)
        self.cl = state.closed.astype(float)
        self.Bc = a.B * self.cl
        self.BcT = np.ascontiguousarray(self.Bc.T)
        self.invC = 1.0 / a.C_t
        self.onL = self.on / a.L_t
        self.clL = self.cl / a.L
        self.Y, self.I, self.P = state.loads.Y, state.loads.I, state.loads.P
        self.n_rhs = 0
        self.n_jac = 0
        self._J0 = None

    def rhs(self, t, x):
        self.n_rhs += 1
        N = self.N
        V, I_t, v, I_l = x[:N], x[N:2 * N], x[2 * N:3 * N], x[3 * N:]
        u = self.law.u(V, I_t, v)
        V_t = np.minimum(np.maximum(u, 0.0), self.a.V_dc)
        if V.min() >= CPL_V_MIN:
            cpl = self.P / V
        else:
            cpl = _cpl(self.P, V)[0]
        dx = np.empty_like(x)
        dx[:N] = (I_t - self.Y * V - self.I - cpl - self.Bc @ I_l) * self.invC
        dx[N:2 * N] = (V_t - V - self.a.R_t * I_t) * self.onL
        dx[2 * N:3 * N] = self.law.dv(V, I_t, v) * self.on
        dx[3 * N:] = (self.BcT @ V - self.a.R * I_l) * self.clL
        return dx

    def _base_jac(self) -> np.ndarray:
        """The constant part of the Jacobian (no CPL term, no saturation masking)."""
        if self._J0 is None:
            a, N, L = self.a, self.N, self.L
            n = 3 * N + L
            J = np.zeros((n, n))
            iV, iI, iv, il = slice(0, N), slice(N, 2 * N), slice(2 * N, 3 * N), slice(3 * N, n)
            J[iV, iV] = np.diag(-self.Y * self.invC)
            J[iV, iI] = np.diag(self.invC)  # +1/C_t (errata item 1)
            J[iV, il] = -self.Bc * self.invC[:, None]
            J[iI, iV] = np.diag(-self.onL)
            J[iI, iI] = np.diag(-a.R_t * self.onL)
            du, ddv = self.law.jac()
            self._du = du * self.onL[:, None]
            J[iv, :3 * N] = ddv * self.on[:, None]
            J[il, iV] = self.BcT * self.clL[:, None]
            J[il, il] = np.diag(-a.R * self.clL)
            self._J0 = J
        return self._J0

    def jac(self, t, x):
        self.n_jac += 1
        N = self.N
        J = self._base_jac().copy()
        V, I_t, v = x[:N], x[N:2 * N], x[2 * N:3 * N]
        _, dcpl = _cpl(self.P, V)
        J[np.arange(N), np.arange(N)] -= dcpl * self.invC
        u = self.law.u(V, I_t, v)
        sat = ((u > 0.0) & (u < self.a.V_dc)).astype(float)  # d clip/du (0 when saturated)
        J[N:2 * N, :3 * N] += self._du * sat[:, None]
        return J


def closed_loop_rhs(t, x, arrays: GridArrays, state: PlantState, law) -> np.ndarray:
    """dx/dt of the closed loop x = [V, I_t, v, I_l] (see module doc)."""
    return ClosedLoop(arrays, state, law).rhs(t, x)


def jacobian(x, arrays: GridArrays, state: PlantState, law) -> np.ndarray:
    """Analytic d(closed_loop_rhs)/dx, (3N+L) x (3N+L)."""
    return ClosedLoop(arrays, state, law).jac(0.0, x)


def operating_state(op: OperatingPoint, N: int, L: int) -> np.ndarray:
    """x at an operating point: [V_r, I_t, 0, I_line]."""
    return np.concatenate([op.V_r, op.I_t, np.zeros(N), op.I_line])


def linearize(grid: Grid, op: OperatingPoint, law, state: PlantState | None = None) -> np.ndarray:
    """The Jacobian A of the closed loop at the operating-point state [V_r, I_t, 0, I_line].

    state defaults to the operating point's own loads, lines and active DGs."""
    if state is None:
        state = PlantState(op.loads, np.asarray(op.closed, bool).copy(), ~np.asarray(op.active, bool))
    return jacobian(operating_state(op, grid.N, grid.L), grid_arrays(grid), state, law)


def held_mask(state: PlantState) -> np.ndarray:
    """States held constant by the events: I_t and v of tripped DGs, I_l of open lines."""
    N, L = state.tripped.size, state.closed.size
    held = np.zeros(3 * N + L, bool)
    held[N:2 * N] = state.tripped
    held[2 * N:3 * N] = state.tripped
    held[3 * N:] = ~state.closed
    return held


def initial_guess(grid: Grid, state: PlantState, law, arrays: GridArrays | None = None) -> np.ndarray:
    """A state near the closed-loop equilibrium: V at the law's target, the line and
    converter currents that balance it, and v from the steady-state input."""
    a = grid_arrays(grid) if arrays is None else arrays
    N, L = grid.N, grid.L
    V = np.array(getattr(law, "V_r", np.full(N, grid.V_ref)), float)
    if hasattr(law, "V_star"):  # droop: two fixed-point passes of V = V*(I_t)
        for _ in range(3):
            I_l = state.closed * (a.B.T @ V) / a.R
            I_t = state.loads.current(V) + (a.B * state.closed) @ I_l
            share = I_t.sum() / a.P_n[state.active].sum()
            V = law.V_nom - law.m * share
    I_l = state.closed * (a.B.T @ V) / a.R
    I_t = (state.loads.current(V) + (a.B * state.closed) @ I_l) * state.active
    u0 = law.u(V, I_t, np.zeros(N))
    du, _ = law.jac()
    kv = np.diag(du[:, 2 * N:3 * N]).copy()
    kv[kv == 0] = -1.0
    v = np.where(state.active, (V + a.R_t * I_t - u0) / kv, 0.0)
    return np.concatenate([V, I_t, v, I_l])


def steady_state(grid: Grid, state: PlantState, law, x0=None, tol: float = 1e-11,
                 frozen=None) -> np.ndarray:
    """The closed-loop equilibrium for `state` (root of closed_loop_rhs; held states keep x0's values).

    frozen: optional boolean mask (length 3N+L) of further states held at x0's values (e.g. the
    integrator of a DG whose controller is gone).  Raises GridError when no equilibrium is found
    from the guess."""
    a = grid_arrays(grid)
    cl = ClosedLoop(a, state, law)
    x0 = initial_guess(grid, state, law, a) if x0 is None else np.asarray(x0, float).copy()
    held = held_mask(state)
    if frozen is not None:
        held = held | np.asarray(frozen, bool)
    N = grid.N
    x0[N:2 * N][state.tripped] = 0.0
    x0[3 * N:][~state.closed] = 0.0
    xh = x0[held]
    scale = np.maximum(np.abs(cl.rhs(0.0, initial_guess(grid, state, law, a))), 1.0)

    def F(x):
        r = cl.rhs(0.0, x)
        r[held] = x[held] - xh
        return r

    def J(x):
        M = cl.jac(0.0, x)
        M[held] = 0.0
        M[held, held] = 1.0
        return M

    sol = root(F, x0, jac=J, method="hybr", options={"xtol": 1e-13})
    x = sol.x
    # Newton polish with the analytic Jacobian
    for _ in range(8):
        r = F(x)
        try:
            x = x - np.linalg.solve(J(x), r)
        except np.linalg.LinAlgError:
            break
    res = F(x)
    bad = np.max(np.abs(res) / scale)
    if not np.all(np.isfinite(x)) or bad > 1e-6 or np.any(x[:N] <= 0):
        raise GridError(f"grid {grid.name!r}: no closed-loop steady state found for this load state "
                        f"(scaled residual {bad:.3g}, min V = {np.min(x[:N]):.4g} V)")
    return x


def eigenvalues(grid: Grid, state: PlantState, law, x=None) -> np.ndarray:
    """Eigenvalues [1/s] of the Jacobian at x (default: the steady state), held states removed."""
    x = steady_state(grid, state, law) if x is None else x
    J = jacobian(x, grid_arrays(grid), state, law)
    keep = ~held_mask(state)
    return np.linalg.eigvals(J[np.ix_(keep, keep)])
