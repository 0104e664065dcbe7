"""The nonlinear closed loop of the DC microgrid: DGs, RL lines, ZIP loads, controller laws.

State of the closed loop (``StateIndex``)::

    x = [V (N), I_t (N), v (N), I_l (L), delta (S)]  length 3N + L + S

    V     [V]    PCC voltages                               (DGEQ, Eq:ss:voltages)
    I_t   [A]    converter (filter-inductor) currents       (DGEQ, Eq:ss:currents)
    v     [V s]  controller integrator states               (Eq:error, Eq:ss:ints)
    I_l   [A]    line currents, positive from `from` to `to` (Eq:line)
    delta [V]    secondary states (reference shifts, Eq:secondary; local_law.py); S = N
                 when the law has a secondary layer (``law.S``), else 0 (x as before)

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
keeps collapsing runs finite; so is the constant-current part (the loads of a de-energised
island collapse with its voltage).

Controller laws are objects with ``.u(V, I_t, v)``, ``.dv(V, I_t, v)`` and
``.jac()``; both laws here are affine in the state, so ``.jac()`` is constant.
Their arguments may carry leading batch dimensions (shape (..., N)).  A law with
secondary states has ``S = N`` and takes them as a fourth argument (``u(V, I_t, v,
delta)``, ``dv``, ``ddelta``); its ``jac()`` columns are then [V, I_t, v, delta] and
``jac_delta()`` is the Jacobian of d delta/dt.

Sign convention: u enters dI_t/dt as +u/L_t, so a stabilising PI has NEGATIVE
k_V and k_v (u decreases when V > V_r).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import root

from .equilibrium import Loads, OperatingPoint, operating_point  # noqa: F401 (re-exported)
from .network import GridArrays, arrays as grid_arrays
from .events import (_PART_FIELDS, PlantState, RampStep, _event_dgs, apply_event, expand_ramps,  # noqa: F401
                     ramp_steps)
from .laws import (DROOP_RHO, DroopLaw, HierarchicalLaw, _K0, _vec, droop_slope, local_pi_gains,  # noqa: F401
                   nominal_sharing_ratio, secondary_gains)
from .schema import Grid, GridError

CPL_V_MIN = 1.0  # [V] below this PCC voltage a CPL is modelled as a resistor (see module doc)


# ---------------------------------------------------------------- state layout
@dataclass(frozen=True)
class StateIndex:
    """Slices of the closed-loop state x = [V, I_t, v, I_l, delta] (S = 0: no delta)."""

    N: int
    L: int
    S: int = 0

    @property
    def n(self) -> int:
        return 3 * self.N + self.L + self.S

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

    @property
    def delta(self) -> slice:
        return slice(3 * self.N + self.L, 3 * self.N + self.L + self.S)

    def law_cols(self):
        """The positions in x of the law's Jacobian columns [V, I_t, v, delta]."""
        N = self.N
        if not self.S:
            return slice(0, 3 * N)
        return np.r_[0:3 * N, 3 * N + self.L:self.n]

    def plant(self, x: np.ndarray) -> np.ndarray:
        """[V, I_t, I_l] of a closed-loop state (last axis)."""
        return np.concatenate([x[..., : 2 * self.N], x[..., 3 * self.N:3 * self.N + self.L]], axis=-1)


# ---------------------------------------------------------------- plant
def _cpl(P: np.ndarray, V: np.ndarray, I=None):
    """CPL current P/V and its derivative dI/dV = -P/V^2 (resistive below CPL_V_MIN).  With
    I (the constant-current part) given: I + P/V and its derivative, both parts resistive
    below CPL_V_MIN (a load cannot draw a fixed current from a collapsed bus either: a
    de-energised island's loads collapse to 0 with its voltage)."""
    low = V < CPL_V_MIN
    I0 = 0.0 if I is None else I
    if not low.any():
        iv = 1.0 / V
        return I0 + P * iv, -P * iv * iv
    Vs = np.where(low, CPL_V_MIN, V)
    cur = np.where(low, P * V / CPL_V_MIN**2 + I0 * V / CPL_V_MIN, I0 + P / Vs)
    der = np.where(low, P / CPL_V_MIN**2 + I0 / CPL_V_MIN, -P / Vs**2)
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
    cpl, _ = _cpl(ld.P, V, ld.I)  # I + P/V
    Bc = a.B * cl
    dV = I_t - (ld.Y * V + cpl) - Bc @ I_l
    dI = (-V - a.R_t * I_t + V_t)
    dl = Bc.T @ V - state.R_lines(a.R) * I_l
    if w is not None:
        w_v, w_c, w_l = w
        dV = dV + w_v
        dI = dI + w_c
        dl = dl + w_l
    return np.concatenate([dV / a.C_t, on * dI / a.L_t, cl * dl / a.L])


# ---------------------------------------------------------------- disturbance channels
def disturbance_input(C_t: np.ndarray, L_t: np.ndarray, L_l: np.ndarray, S: int = 0) -> np.ndarray:
    """B_w of the closed-loop state [V, I_t, v, I_l, delta] for w = [w_v (N), w_c (N), w_l (L)]: the
    physical channels of plant_rhs (w_v/C_t into dV, w_c/L_t into dI_t, w_l/L_l into dI_l; none
    into the integrator v or the secondary states).  Shape (3N+L+S, 2N+L)."""
    C_t, L_t, L_l = (np.asarray(z, float) for z in (C_t, L_t, L_l))
    N, nL = C_t.size, L_l.size
    Bw = np.zeros((3 * N + nL + int(S), 2 * N + nL))
    Bw[np.arange(N), np.arange(N)] = 1.0 / C_t
    Bw[N + np.arange(N), N + np.arange(N)] = 1.0 / L_t
    Bw[3 * N + np.arange(nL), 2 * N + np.arange(nL)] = 1.0 / L_l
    return Bw


# ---------------------------------------------------------------- closed loop
class ClosedLoop:
    """RHS and Jacobian of the closed loop for one (arrays, state, law): what stays fixed
    between events is precomputed here; the simulator builds one per segment."""

    def __init__(self, arrays: GridArrays, state: PlantState, law):
        a = arrays
        self.a, self.state, self.law = a, state, law
        N, L = a.N, a.n_lines
        self.N, self.L = N, L
        self.S = S = int(getattr(law, "S", 0))
        self.idx = StateIndex(N, L, S)
        self.on = (~state.tripped).astype(float)
        self.cl = state.closed.astype(float)
        self.Bc = a.B * self.cl
        self.BcT = np.ascontiguousarray(self.Bc.T)
        self.invC = 1.0 / a.C_t
        self.onL = self.on / a.L_t
        self.clL = self.cl / a.L
        self.Y, self.I, self.P = state.loads.Y, state.loads.I, state.loads.P
        self.R_l = state.R_lines(a.R)  # [ohm] the lines' resistance in force (a pre-charge resistor included)
        self.n_rhs = 0
        self.n_jac = 0
        self._J0 = None

    def rhs(self, t, x):
        self.n_rhs += 1
        N, L = self.N, self.L
        V, I_t, v, I_l = x[:N], x[N:2 * N], x[2 * N:3 * N], x[3 * N:3 * N + L]
        if self.S:
            return self._rhs_sec(x, V, I_t, v, I_l)
        u = self.law.u(V, I_t, v)
        V_t = np.minimum(np.maximum(u, 0.0), self.a.V_dc)
        cpl = self.I + self.P / V if V.min() >= CPL_V_MIN else _cpl(self.P, V, self.I)[0]  # I + P/V
        dx = np.empty_like(x)
        dx[:N] = (I_t - self.Y * V - cpl - self.Bc @ I_l) * self.invC
        dx[N:2 * N] = (V_t - V - self.a.R_t * I_t) * self.onL
        dx[2 * N:3 * N] = self.law.dv(V, I_t, v) * self.on
        dx[3 * N:] = (self.BcT @ V - self.R_l * I_l) * self.clL
        return dx

    def _rhs_sec(self, x, V, I_t, v, I_l):
        """rhs with the secondary states x[3N+L:] (the same physics; law.u/dv/ddelta of delta)."""
        N, L = self.N, self.L
        d = x[3 * N + L:]
        u = self.law.u(V, I_t, v, d)
        V_t = np.minimum(np.maximum(u, 0.0), self.a.V_dc)
        cpl = self.I + self.P / V if V.min() >= CPL_V_MIN else _cpl(self.P, V, self.I)[0]  # I + P/V
        dx = np.empty_like(x)
        dx[:N] = (I_t - self.Y * V - cpl - self.Bc @ I_l) * self.invC
        dx[N:2 * N] = (V_t - V - self.a.R_t * I_t) * self.onL
        dx[2 * N:3 * N] = self.law.dv(V, I_t, v, d) * self.on
        dx[3 * N:3 * N + L] = (self.BcT @ V - self.R_l * I_l) * self.clL
        dx[3 * N + L:] = self.law.ddelta(V, I_t, v, d) * self.on
        return dx

    def _base_jac(self) -> np.ndarray:
        """The constant part of the Jacobian (no CPL term, no saturation masking)."""
        if self._J0 is None:
            a, N, L = self.a, self.N, self.L
            n = 3 * N + L + self.S
            J = np.zeros((n, n))
            iV, iI, iv, il = slice(0, N), slice(N, 2 * N), slice(2 * N, 3 * N), slice(3 * N, 3 * N + L)
            cols = self.idx.law_cols()
            J[iV, iV] = np.diag(-self.Y * self.invC)
            J[iV, iI] = np.diag(self.invC)  # +1/C_t (errata item 1)
            J[iV, il] = -self.Bc * self.invC[:, None]
            J[iI, iV] = np.diag(-self.onL)
            J[iI, iI] = np.diag(-a.R_t * self.onL)
            du, ddv = self.law.jac()
            self._du = du * self.onL[:, None]
            if self.S:
                J[np.ix_(np.arange(2 * N, 3 * N), cols)] = ddv * self.on[:, None]
                J[np.ix_(np.arange(3 * N + L, n), cols)] = self.law.jac_delta() * self.on[:, None]
            else:
                J[iv, :3 * N] = ddv * self.on[:, None]
            J[il, iV] = self.BcT * self.clL[:, None]
            J[il, il] = np.diag(-self.R_l * self.clL)
            self._J0 = J
        return self._J0

    def jac(self, t, x):
        self.n_jac += 1
        N, L = self.N, self.L
        J = self._base_jac().copy()
        V, I_t, v = x[:N], x[N:2 * N], x[2 * N:3 * N]
        _, dcpl = _cpl(self.P, V, self.I)
        J[np.arange(N), np.arange(N)] -= dcpl * self.invC
        if self.S:
            u = self.law.u(V, I_t, v, x[3 * N + L:])
            sat = ((u > 0.0) & (u < self.a.V_dc)).astype(float)
            J[np.ix_(np.arange(N, 2 * N), self.idx.law_cols())] += self._du * sat[:, None]
            return J
        u = self.law.u(V, I_t, v)
        sat = ((u > 0.0) & (u < self.a.V_dc)).astype(float)  # d clip/du (0 when saturated)
        J[N:2 * N, :3 * N] += self._du * sat[:, None]
        return J

    def u(self, x):
        """The law's u (before the clip) at closed-loop states x (last axis: 3N+L+S)."""
        i = self.idx
        if self.S:
            return self.law.u(x[..., i.V], x[..., i.I_t], x[..., i.v], x[..., i.delta])
        return self.law.u(x[..., i.V], x[..., i.I_t], x[..., i.v])


def closed_loop_rhs(t, x, arrays: GridArrays, state: PlantState, law) -> np.ndarray:
    """dx/dt of the closed loop x = [V, I_t, v, I_l(, delta)] (see module doc)."""
    return ClosedLoop(arrays, state, law).rhs(t, x)


def jacobian(x, arrays: GridArrays, state: PlantState, law) -> np.ndarray:
    """Analytic d(closed_loop_rhs)/dx, (3N+L+S) x (3N+L+S)."""
    return ClosedLoop(arrays, state, law).jac(0.0, x)


def operating_state(op: OperatingPoint, N: int, L: int, S: int = 0) -> np.ndarray:
    """x at an operating point: [V_r, I_t, 0, I_line(, delta = 0)]."""
    return np.concatenate([op.V_r, op.I_t, np.zeros(N), op.I_line, np.zeros(S)])


def linearize(grid: Grid, op: OperatingPoint, law, state: PlantState | None = None) -> np.ndarray:
    """The Jacobian A of the closed loop at the operating-point state [V_r, I_t, 0, I_line(, 0)].

    state defaults to the operating point's own loads, lines and active DGs.  With a
    secondary layer A has one zero eigenvalue per component of the secondary graph (the
    conserved sum of delta): see :func:`reduced`."""
    if state is None:
        state = PlantState(op.loads, np.asarray(op.closed, bool).copy(), ~np.asarray(op.active, bool))
    S = int(getattr(law, "S", 0))
    return jacobian(operating_state(op, grid.N, grid.L, S), grid_arrays(grid), state, law)


def held_mask(state: PlantState, S: int = 0) -> np.ndarray:
    """States held constant by the events: I_t, v (and delta) of tripped DGs, I_l of open lines."""
    N, L = state.tripped.size, state.closed.size
    held = np.zeros(3 * N + L + S, bool)
    held[N:2 * N] = state.tripped
    held[2 * N:3 * N] = state.tripped
    held[3 * N:3 * N + L] = ~state.closed
    if S:
        held[3 * N + L:] = state.tripped
    return held


def dead_mask(grid: Grid, state: PlantState, S: int = 0) -> np.ndarray:
    """The states of de-energised islands (dcmg_model/islands.py: no DG in service): their PCC
    voltages and line currents, 0 at equilibrium (the loads collapse).  Length 3N + L + S."""
    from .islands import deenergised

    N, L = grid.N, grid.L
    m = np.zeros(3 * N + L + int(S), bool)
    dead = deenergised(grid, state.closed, ~np.asarray(state.tripped, bool))
    if dead.any():
        m[:N] = dead
        ends = grid.endpoints()
        m[3 * N:3 * N + L] = [bool(dead[a] and dead[b]) for a, b in ends]
    return m


def secondary_components(law, state: PlantState) -> list[list[int]]:
    """The connected components of the secondary graph (kappa links in force) among the DGs
    in service, singletons included: sum_{i in C} delta_i is conserved on each (symmetric
    kappa).  [] without a secondary layer."""
    if not getattr(law, "S", 0):
        return []
    from .schema import connected_components

    K = np.asarray(law.kappa_eff)
    on = ~np.asarray(state.tripped, bool)
    N = K.shape[0]
    comps = connected_components(N, [(i, j) for i in range(N) for j in range(i + 1, N) if K[i, j] > 0])
    return [c for c in comps if all(on[i] for i in c)]


def reduced(J: np.ndarray, law, state: PlantState, frozen=None) -> tuple[np.ndarray, np.ndarray]:
    """(A_r, T): the closed-loop Jacobian J restricted to the states that move (held and
    `frozen` states removed) and, with a secondary layer, to the invariant subspace
    sum_{i in C} delta_i = 0 of every secondary component C (whose conserved sums give J its
    zero eigenvalues).  T (n, m) has orthonormal columns, J T = T A_r exactly; the
    eigenvalues of A_r are those of J without the held states and the conserved modes; a
    disturbance B_w (no delta rows) and an output C enter as T^T B_w and C T."""
    n = J.shape[0]
    S = int(getattr(law, "S", 0))
    keep = ~held_mask(state, S)
    if frozen is not None:
        keep &= ~np.asarray(frozen, bool)
    E = np.eye(n)[:, keep]
    if S:
        N, L = state.tripped.size, state.closed.size
        W = np.zeros((n, 0))
        for c in secondary_components(law, state):
            w = np.zeros(n)
            w[[3 * N + L + i for i in c]] = 1.0
            if np.all(keep[w > 0]):
                W = np.column_stack([W, w])
        if W.shape[1]:
            from scipy.linalg import null_space

            E = E @ null_space(W[keep].T)
    return E.T @ J @ E, E


def initial_guess(grid: Grid, state: PlantState, law, arrays: GridArrays | None = None) -> np.ndarray:
    """A state near the closed-loop equilibrium: V at the law's target, the line and
    converter currents that balance it, and v from the steady-state input."""
    a = grid_arrays(grid) if arrays is None else arrays
    N = grid.N
    V = np.array(getattr(law, "V_r", np.full(N, grid.V_ref)), float)
    if hasattr(law, "V_star"):  # droop: two fixed-point passes of V = V*(I_t)
        for _ in range(3):
            I_l = state.closed * (a.B.T @ V) / a.R
            I_t = state.loads.current(V) + (a.B * state.closed) @ I_l
            share = I_t.sum() / a.P_n[state.active].sum()
            V = law.V_nom - law.m * share
    I_l = state.closed * (a.B.T @ V) / a.R
    ld = state.loads
    I_t = (ld.Y * V + _cpl(ld.P, V, ld.I)[0] + (a.B * state.closed) @ I_l) * state.active
    u0 = law.u(V, I_t, np.zeros(N))
    du, _ = law.jac()
    kv = np.diag(du[:, 2 * N:3 * N]).copy()
    kv[kv == 0] = -1.0
    v = np.where(state.active, (V + a.R_t * I_t - u0) / kv, 0.0)
    return np.concatenate([V, I_t, v, I_l, np.zeros(int(getattr(law, "S", 0)))])


def steady_state(grid: Grid, state: PlantState, law, x0=None, tol: float = 1e-11,
                 frozen=None) -> np.ndarray:
    """The closed-loop equilibrium for `state` (root of closed_loop_rhs; held states keep x0's values).

    frozen: optional boolean mask (length 3N+L+S) of further states held at x0's values (e.g. the
    integrator of a DG whose controller is gone; the secondary states at the start of a run,
    :func:`secondary_frozen`).  With a secondary layer, on every secondary component C none of
    whose deltas is held the equation of its first delta is replaced by the conserved sum
    sum_{i in C} delta_i = sum_{i in C} x0 delta_i (x0's deltas: 0 from the guess).  Raises
    GridError when no equilibrium is found from the guess."""
    a = grid_arrays(grid)
    cl = ClosedLoop(a, state, law)
    x0 = initial_guess(grid, state, law, a) if x0 is None else np.asarray(x0, float).copy()
    S = cl.S
    for name, arr in (("x0", x0), ("frozen", frozen)):
        if arr is not None and np.size(arr) != cl.idx.n:
            raise GridError(f"steady_state: {name} has {np.size(arr)} entries, expected {cl.idx.n} = 3N + L + S "
                            f"(S = {S} secondary states)")
    held = held_mask(state, S)
    if frozen is not None:
        held = held | np.asarray(frozen, bool)
    N, L = grid.N, grid.L
    dead = dead_mask(grid, state, S)  # de-energised islands: V = I_l = 0
    held = held | dead
    x0[N:2 * N][state.tripped] = 0.0
    x0[3 * N:3 * N + L][~state.closed] = 0.0
    x0[dead] = 0.0
    xh = x0[held]
    scale = np.maximum(np.abs(cl.rhs(0.0, initial_guess(grid, state, law, a))), 1.0)
    sums = []  # (row replaced, the component's delta positions, their conserved sum)
    for c in secondary_components(law, state):
        pos = [3 * N + L + i for i in c]
        if not held[pos].any():
            sums.append((pos[0], pos, float(x0[pos].sum())))

    def F(x):
        r = cl.rhs(0.0, x)
        r[held] = x[held] - xh
        for row, pos, c in sums:
            r[row] = x[pos].sum() - c
        return r

    def J(x):
        M = cl.jac(0.0, x)
        M[held] = 0.0
        M[held, held] = 1.0
        for row, pos, _ in sums:
            M[row] = 0.0
            M[row, pos] = 1.0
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
    if not np.all(np.isfinite(x)) or bad > 1e-6 or np.any(x[:N][~dead[:N]] <= 0):
        raise GridError(f"grid {grid.name!r}: no closed-loop steady state found for this load state "
                        f"(scaled residual {bad:.3g}, min V = {np.min(x[:N]):.4g} V)")
    return x


def secondary_frozen(grid: Grid, law) -> np.ndarray | None:
    """The mask (length 3N+L+S) of the secondary states, for steady_state(frozen=): the
    initial state of a run is the equilibrium with delta held at 0 (the controllers start
    with delta = 0); None without a secondary layer."""
    S = int(getattr(law, "S", 0))
    if not S:
        return None
    m = np.zeros(3 * grid.N + grid.L + S, bool)
    m[3 * grid.N + grid.L:] = True
    return m


def eigenvalues(grid: Grid, state: PlantState, law, x=None) -> np.ndarray:
    """Eigenvalues [1/s] of the Jacobian at x (default: the steady state), held states and
    the conserved modes of the secondary layer removed (:func:`reduced`)."""
    x = steady_state(grid, state, law) if x is None else x
    J = jacobian(x, grid_arrays(grid), state, law)
    dead = dead_mask(grid, state, int(getattr(law, "S", 0)))  # a de-energised island is not regulated
    if not getattr(law, "S", 0):
        keep = ~held_mask(state) & ~dead
        return np.linalg.eigvals(J[np.ix_(keep, keep)])
    return np.linalg.eigvals(reduced(J, law, state, frozen=dead)[0])
