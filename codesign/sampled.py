"""The sampled-data closed loop of the two executions, exact at an operating point (issue 13
item 2; docs/theory.md "Two executions").  numpy / scipy only.

**The converter execution** (dcmg_model/firmware.py, ``simulate(execution='converter')``).  Per
secondary tick k (period T_s) the controller of DG i samples V, I_t (tick k) and the peers'
shares and hands its converter the network part of the law as a set-point
(dcmg_model.local_law.LocalLaw.setpoint): in deviations from the equilibrium::

    a~_i     = -k_V,i delta~_i - sum_j k_ij I~_tj / P_nj          [V]
    d~_i     = -sum_j kappa_ij (I~_ti / P_ni - I~_tj / P_nj)       [V/s]   (d delta/dt)
    r~_i     = delta~_i + T_p d~_i                                 [V]
    delta~_i <- delta~_i + T_s d~_i

The set-point of tick k is taken by the firmware D primary periods later (D >= 0:
``setpoint_delay`` of the simulation; 0 in lockstep, about one period plus the transport
latency in realtime), and held until the next one is taken.  The firmware runs at the primary
period h_p = T_s / M on its own readings::

    u~_i = a~_i + k_V,i V~_i + k_I',i I~_ti + k_v,i v~_i        k_I' = k_I + sum_j k_ij / P_ni
    v~_i <- v~_i + h_p (V~_i - r~_i)

and the plant [V, I_t, I_l] is exact under the zero-order hold over h_p (the ZOH matrices of
dcmg_model.simulate.ZOHPlant, the CPL linearised at the equilibrium voltages): one primary
period is ``y <- A1 y + B1 [a~; r~]`` on ``y = [V~, I~_t, v~, I~_l]`` (state units: V, A, V s, A).

**The lifted map.**  With q = ceil(D / M) past set-points in a queue, the state at secondary
tick k (just before the controller samples) is::

    z_k = [V~, I~_t, v~, I~_l (3N + L),  delta~ (N, with a secondary layer),  Q_1 .. Q_q]

with Q_l = [a~; r~] of tick k - l (2N each, [V]).  Over one secondary period the firmware's
primary tick m (0 <= m < M) uses the set-point of tick k - ceil((D - m) / M); the map
z_{k+1} = F z_k is exact (no approximation beyond the linearisation): stable iff the spectral
radius of F is < 1.  The conserved sum of delta~ on every component of the secondary graph is
an eigenvalue 1 of F (its left eigenvector is the sum's indicator on the delta block, whatever
the queue), a line of equilibria: F is restricted to the invariant subspace of zero sums
(``T = blkdiag(I, U, I)``, ``F T = T F_r``, U an orthonormal basis of the zero-sum vectors of
every component: :func:`zero_sum_basis`), as the continuous checks of the extended loop are.
The slowest mode's equivalent continuous decay is ``-ln(rho) / T_s`` [1/s].

**The networked execution** is the special case M = 1, D = 0 (the whole law per period h):
the lifted map is then the loop ``LocalLaw.step`` + ZOH plant over h, tested equal to a finite
difference of one step of dcmg_model.simulate's networked path (tests/codesign/test_sampled.py).

**The local law alone at the primary rate** (the network part held: a~ = r~ = 0, delta
frozen): the spectral radius of A1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


class SampledError(ValueError):
    """A timing option that does not describe an execution (names the option and its value)."""


# ------------------------------------------------------------------ timing
@dataclass(frozen=True)
class Timing:
    """T_s [s] the secondary period, M primary periods per secondary period (h_p = T_s / M),
    D [primary periods] the set-point delay."""

    T_s: float
    M: int
    D: int

    @property
    def h_p(self) -> float:
        return self.T_s / self.M

    @property
    def queue(self) -> int:
        """q = ceil(D / M): the past set-points the lifted state carries."""
        return -(-self.D // self.M)

    def describe(self) -> dict:
        return {"secondary_period_s": self.T_s, "primary_steps": self.M, "primary_period_s": self.h_p,
                "delay_primary_periods": self.D, "delay_s": self.D * self.h_p}


def _positive_int(name: str, value, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < lo:
        raise SampledError(f"{name} = {value!r}: expected an integer >= {lo}")
    return int(value)


def latency_steps(latency: float, h_p: float) -> int:
    """The transport latency [s] in whole primary periods, rounded up (a set-point is taken
    at a primary tick)."""
    if isinstance(latency, bool) or not isinstance(latency, (int, float, np.floating)) or not math.isfinite(latency) \
            or latency < 0:
        raise SampledError(f"latency = {latency!r} s must be finite and >= 0")
    return int(math.ceil(latency / h_p - 1e-9)) if latency > 0 else 0


def timing(secondary_period: float, primary_steps: int | None = None, primary_period: float | None = None,
           latency: float = 0.0, delay: int | None = None) -> Timing:
    """The execution's timing, checked: `secondary_period` T_s [s] > 0; either `primary_steps`
    M (default 10) or `primary_period` h_p [s] (T_s must then be a whole multiple of it);
    the set-point delay `delay` [primary periods] (default: one secondary period plus
    `latency` [s] rounded up to primary periods).  SampledError names the bad option."""
    T = secondary_period
    if isinstance(T, bool) or not isinstance(T, (int, float, np.floating)) or not (math.isfinite(T) and T > 0):
        raise SampledError(f"secondary_period = {T!r} s must be positive and finite")
    T = float(T)
    if primary_period is not None:
        hp = primary_period
        if isinstance(hp, bool) or not isinstance(hp, (int, float, np.floating)) or not (math.isfinite(hp) and hp > 0):
            raise SampledError(f"primary_period = {hp!r} s must be positive and finite")
        r = T / float(hp)
        M = int(round(r))
        if M < 1 or abs(r - M) > 1e-9 * max(1.0, r):
            raise SampledError(f"secondary_period = {T!r} s is not a whole multiple of primary_period = {hp!r} s "
                               f"(ratio {r:.6g})")
        if primary_steps is not None and int(primary_steps) != M:
            raise SampledError(f"primary_steps = {primary_steps!r} disagrees with secondary_period / primary_period "
                               f"= {M}")
    else:
        M = _positive_int("primary_steps", 10 if primary_steps is None else primary_steps, 1)
    hp = T / M
    if delay is None:
        D = M + latency_steps(latency, hp)
    else:
        if latency:
            latency_steps(latency, hp)  # still checked
            raise SampledError(f"latency = {latency!r} s and delay = {delay!r} given: the delay is one or the other")
        D = _positive_int("delay", delay, 0)
    return Timing(T, M, D)


# ------------------------------------------------------------------ the pieces at one operating point
@dataclass
class LawGains:
    """What the lifted model reads of the executed per-DG laws (dcmg_model.local_law.LocalLaw):
    the firmware gains k_V, k_I' = k_I + sum_j k_ij / P_n, k_v (N) and in-service mask, the
    consensus gains k_ij (N, N) [V per A/kW], the secondary gains kappa_ij (N, N) [V/s per
    A/kW] and T_p (N) [s], P_n (N) [kW]."""

    kV: np.ndarray
    kIp: np.ndarray
    kv: np.ndarray
    active: np.ndarray
    k: np.ndarray
    kappa: np.ndarray
    T_p: np.ndarray
    P_n: np.ndarray

    @classmethod
    def of(cls, laws) -> "LawGains":
        N = len(laws)
        kV, kIp, kv, Tp, Pn = (np.zeros(N) for _ in range(5))
        act = np.zeros(N, bool)
        k, kap = np.zeros((N, N)), np.zeros((N, N))
        for i, lw in enumerate(laws):
            kV[i], kI, kv[i] = lw.K0
            Pn[i], act[i] = lw.P_n, lw.active
            g = 0.0
            if lw.active:
                for p in lw.peers:
                    k[i, p.j] = p.k
                    g += p.k
                for p in lw.sec:
                    kap[i, p.j] = p.k
                Tp[i] = lw.sec_tp if lw.sec else 0.0
            kIp[i] = kI + g / lw.P_n
        return cls(kV, kIp, kv, act, k, kap, Tp, Pn)

    @classmethod
    def of_gains(cls, K0, k, kappa, T_p: float, P_n) -> "LawGains":
        """The gains of the design's arrays (every DG in service): K0 (N x 3), consensus k and
        secondary kappa (N x N, diagonal ignored), T_p [s] on the DGs with secondary links, P_n
        [kW] -- what :meth:`of` reads from the per-DG laws built from them."""
        K0 = np.asarray(K0, float)
        P_n = np.asarray(P_n, float)
        kk = np.array(k, float)
        np.fill_diagonal(kk, 0.0)
        kap = np.array(kappa, float)
        np.fill_diagonal(kap, 0.0)
        N = P_n.size
        return cls(K0[:, 0].copy(), K0[:, 1] + kk.sum(axis=1) / P_n, K0[:, 2].copy(), np.ones(N, bool), kk, kap,
                   np.where(kap.any(axis=1), float(T_p), 0.0), P_n)

    @property
    def S(self) -> int:
        """Secondary states in the lifted model: N when any DG has secondary links, else 0."""
        return self.kV.size if np.any(self.kappa) else 0


@dataclass
class PointModel:
    """The linear pieces at one operating point: the plant's ZOH (dcmg_model.simulate.ZOHPlant
    at the equilibrium voltages V_eq) and the law's gains.  `label` names the point."""

    arrays: object
    state: object  # dcmg_model.model.PlantState
    V_eq: np.ndarray
    gains: LawGains | None  # None until set (a point whose ZOH is shared by many gains)
    label: str = ""
    _zoh: dict = field(default_factory=dict, repr=False)

    @property
    def N(self) -> int:
        return self.gains.kV.size

    @property
    def L(self) -> int:
        return int(self.arrays.n_lines)

    @property
    def n_y(self) -> int:
        return 3 * self.N + self.L

    def zoh(self, h: float) -> tuple[np.ndarray, np.ndarray]:
        """(Phi, Gamma) of the plant [V, I_t, I_l] over h [s] with u held: x <- Phi x + Gamma u."""
        key = float(h)
        if key not in self._zoh:
            from dcmg_model.simulate import ZOHPlant

            p = ZOHPlant(self.arrays, self.state, key, self.V_eq)
            self._zoh[key] = (p.E.copy(), p.F1I * p.gu[None, :])
        return self._zoh[key]

    def primary(self, h_p: float) -> tuple[np.ndarray, np.ndarray]:
        """(A1, B1): one primary period of firmware and plant on y = [V, I_t, v, I_l] with the
        set-point deviation [a~ (N); r~ (N)] held: y <- A1 y + B1 sp."""
        N, L = self.N, self.L
        g = self.gains
        Phi, Gam = self.zoh(h_p)
        ip = np.r_[0:2 * N, 3 * N:3 * N + L]  # plant states in y
        iv = np.arange(2 * N, 3 * N)
        Ku = np.zeros((N, self.n_y))  # u~ = Ku y + a~
        Ku[:, :N] = np.diag(g.kV)
        Ku[:, N:2 * N] = np.diag(g.kIp)
        Ku[:, 2 * N:3 * N] = np.diag(g.kv)
        A1 = np.zeros((self.n_y, self.n_y))
        A1[np.ix_(ip, ip)] = Phi
        A1[ip, :] += Gam @ Ku
        act = g.active.astype(float)
        A1[iv, iv] = 1.0
        A1[iv, np.arange(N)] += h_p * act
        B1 = np.zeros((self.n_y, 2 * N))
        B1[ip, :N] = Gam
        B1[iv, N + np.arange(N)] = -h_p * act
        return A1, B1

    def network(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Sy (2N, n_y), Sd (2N, N), Cd (N, n_y)): the set-point [a~; r~] = Sy y + Sd delta~ of
        a tick and d delta~/dt = Cd y (module doc)."""
        N = self.N
        g = self.gains
        Cd = np.zeros((N, self.n_y))
        Lap = np.diag(g.kappa.sum(axis=1)) - g.kappa
        Cd[:, N:2 * N] = -Lap / g.P_n[None, :]
        Sy = np.zeros((2 * N, self.n_y))
        Sy[:N, N:2 * N] = -g.k / g.P_n[None, :]
        Sy[N:, :] = g.T_p[:, None] * Cd
        Sd = np.vstack([-np.diag(g.kV), np.eye(N)])
        return Sy, Sd, Cd


# ------------------------------------------------------------------ the lifted map
def _run(A1: np.ndarray, B1: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(A1^n, sum_{i<n} A1^i B1): n primary periods with one set-point held."""
    ny, ns = B1.shape
    G = np.zeros((ny + ns, ny + ns))
    G[:ny, :ny], G[:ny, ny:] = A1, B1
    G[ny:, ny:] = np.eye(ns)
    P = np.linalg.matrix_power(G, n)
    return P[:ny, :ny], P[:ny, ny:]


def lag_runs(M: int, D: int) -> list[tuple[int, int]]:
    """[(lag l, run length n)]: the primary ticks m = 0 .. M-1 of a secondary period, grouped
    by the set-point in force (tick k - l, l = ceil((D - m) / M))."""
    runs: list[list[int]] = []
    for m in range(M):
        lag = max(0, -(-(D - m) // M))
        if runs and runs[-1][0] == lag:
            runs[-1][1] += 1
        else:
            runs.append([lag, 1])
    return [(a, b) for a, b in runs]


@dataclass
class Lifted:
    """The lifted map over one secondary period (module doc): F in z = [y, delta, Q_1..Q_q],
    its restriction F_r to the invariant subspace (z = T z_r), the spectral radius rho of F_r
    and the slowest mode's continuous decay -ln(rho)/T_s [1/s]."""

    F: np.ndarray
    T: np.ndarray
    F_r: np.ndarray
    rho: float
    decay_1_s: float
    timing: Timing

    @property
    def stable(self) -> bool:
        return bool(self.rho < 1.0)


def zero_sum_basis(kappa) -> np.ndarray:
    """U (N, N - n_c): orthonormal columns spanning the vectors whose sum is 0 on every connected
    component of the graph of kappa (an isolated DG is its own component: its delta is
    constant)."""
    from scipy.linalg import null_space

    K = np.asarray(kappa, float)
    N = K.shape[0]
    comp = -np.ones(N, int)
    for s in range(N):
        if comp[s] >= 0:
            continue
        comp[s], stack = s, [s]
        while stack:
            i = stack.pop()
            for j in np.nonzero((K[i] != 0) | (K[:, i] != 0))[0]:
                if comp[j] < 0:
                    comp[j] = s
                    stack.append(j)
    E = np.column_stack([(comp == c).astype(float) for c in np.unique(comp)])
    return null_space(E.T).reshape(N, N - E.shape[1])


def lifted(pm: PointModel, tm: Timing) -> Lifted:
    """The exact lifted map of the converter execution at one operating point (module doc)."""
    N, ny = pm.N, pm.n_y
    S = pm.gains.S
    q = tm.queue
    nz = ny + S + 2 * N * q
    A1, B1 = pm.primary(tm.h_p)
    Sy, Sd, Cd = pm.network()
    iy, idl = np.arange(ny), np.arange(ny, ny + S)

    def qcols(l):  # Q_l (l >= 1) in z
        s = ny + S + 2 * N * (l - 1)
        return np.arange(s, s + 2 * N)

    SPk = np.zeros((2 * N, nz))  # the set-point of tick k as a map of z_k
    SPk[:, iy] = Sy
    if S:
        SPk[:, idl] = Sd
    Y = np.zeros((ny, nz))
    Y[:, iy] = np.eye(ny)
    for lag, n in lag_runs(tm.M, tm.D):
        An, Bn = _run(A1, B1, n)
        if lag == 0:
            sp = SPk
        else:
            sp = np.zeros((2 * N, nz))
            sp[:, qcols(lag)] = np.eye(2 * N)
        Y = An @ Y + Bn @ sp
    F = np.zeros((nz, nz))
    F[iy, :] = Y
    if S:
        F[np.ix_(idl, iy)] = tm.T_s * Cd
        F[idl, idl] = 1.0
    if q:
        F[qcols(1), :] = SPk
        for l in range(2, q + 1):
            F[np.ix_(qcols(l), qcols(l - 1))] = np.eye(2 * N)
    if S:
        U = zero_sum_basis(pm.gains.kappa)
        T = np.zeros((nz, nz - S + U.shape[1]))
        T[:ny, :ny] = np.eye(ny)
        T[np.ix_(idl, ny + np.arange(U.shape[1]))] = U
        T[ny + S:, ny + U.shape[1]:] = np.eye(nz - ny - S)
        F_r = T.T @ F @ T
    else:
        T, F_r = np.eye(nz), F
    rho = spectral_radius(F_r)
    return Lifted(F, T, F_r, rho, decay_rate(rho, tm.T_s), tm)


def spectral_radius(A: np.ndarray) -> float:
    if A.size == 0:
        return 0.0
    ev = np.linalg.eigvals(A)
    if not np.all(np.isfinite(ev)):
        return float("inf")
    return float(np.abs(ev).max())


def decay_rate(rho: float, period: float) -> float:
    """The equivalent continuous decay -ln(rho)/period [1/s] (negative: growth)."""
    if not np.isfinite(rho):
        return float("-inf")
    if rho <= 0:
        return float("inf")
    return float(-math.log(rho) / period)


def local_radius(pm: PointModel, h_p: float) -> float:
    """The local law alone at the primary rate h_p (network part held): rho(A1)."""
    return spectral_radius(pm.primary(h_p)[0])


# ------------------------------------------------------------------ margins
def largest_stable(stable, lo: int, hi: int) -> tuple[int | None, bool]:
    """(n, limited): the largest integer n in [lo, hi] with stable(n), found by doubling from
    lo and bisection (one crossing assumed); limited = True when stable(hi) (stable up to the
    scanned limit).  (None, False) when stable(lo) is False."""
    if not stable(lo):
        return None, False
    good, bad = lo, None
    n = lo
    while bad is None:
        nxt = min(hi, max(n + 1, 2 * n))
        if stable(nxt):
            good = nxt
            if nxt >= hi:
                return hi, True
            n = nxt
        else:
            bad = nxt
    while bad - good > 1:
        mid = (good + bad) // 2
        if stable(mid):
            good = mid
        else:
            bad = mid
    return good, False


def max_radius(models, tm: Timing) -> float:
    return max(lifted(pm, tm).rho for pm in models)


def period_margin(models, h_p: float, M0: int, lat: int, M_max: int) -> dict:
    """The largest secondary period T_s = M h_p (M in [M0, M_max], h_p fixed) whose lifted loop
    is stable at every point with the delay one period plus `lat` primary periods."""
    stable = lambda M: max_radius(models, Timing(M * h_p, M, M + lat)) < 1.0  # noqa: E731
    M, limited = largest_stable(stable, M0, max(M0, M_max))
    return {"primary_steps_max": M, "secondary_period_max_s": None if M is None else M * h_p,
            "limited_by_scan": limited, "scan_max_s": M_max * h_p}


def delay_margin(models, tm: Timing, D_max: int) -> dict:
    """The largest set-point delay D (primary periods, in [tm.D, D_max]) at tm's T_s and M whose
    lifted loop is stable at every point."""
    stable = lambda D: max_radius(models, Timing(tm.T_s, tm.M, D)) < 1.0  # noqa: E731
    D, limited = largest_stable(stable, tm.D, max(tm.D, D_max))
    return {"delay_max_primary_periods": D, "delay_max_s": None if D is None else D * tm.h_p,
            "spare_s": None if D is None else (D - tm.D) * tm.h_p,
            "limited_by_scan": limited, "scan_max_s": D_max * tm.h_p}


def primary_margin(models, h_p: float, n_max: int) -> dict:
    """The largest primary period n h_p (n in [1, n_max]) at which the local law alone stays
    stable at every point."""
    stable = lambda n: max(local_radius(pm, n * h_p) for pm in models) < 1.0  # noqa: E731
    n, limited = largest_stable(stable, 1, n_max)
    return {"primary_period_max_s": None if n is None else n * h_p, "limited_by_scan": limited,
            "scan_max_s": n_max * h_p}


# ------------------------------------------------------------------ a design's points
def point_models(design, scenario=None, T_s: float = 1e-3) -> list[PointModel]:
    """The operating points of a design at which the executions are linearised: every declared
    load state at its own references (delta = 0) and, with a secondary layer, the equilibria
    of the later declared loads with the references held at the first (the extended loop's
    equilibrium, dcmg_model.model.steady_state: as codesign.verify.secondary_linear_checks),
    all DGs in service.  The laws are the design's
    per-DG laws (HierarchicalLaw.local at the control period T_s)."""
    from dcmg_model.local_law import design_kappa, design_tp
    from dcmg_model.model import HierarchicalLaw, PlantState, steady_state
    from dcmg_model.network import arrays

    from .errormodel import declared_load_states

    grid = design.grid
    src = scenario if scenario is not None else grid
    states = declared_load_states(src)
    kap = design_kappa(design)
    tp = design_tp(design)
    a = arrays(grid)
    N = grid.N

    def plant_state(loads):
        st = PlantState.nominal(grid)
        st.loads = loads.copy()
        return st

    def laws(op):
        law = HierarchicalLaw.from_operating_point(grid, design.K0, design.k, op, kappa=kap, T_p=tp)
        return LawGains.of([law.local(i, T_s) for i in range(N)])

    out = [PointModel(a, plant_state(s.loads), np.asarray(s.op.V_r, float), laws(s.op), f"t = {s.t:g} s")
           for s in states]
    if kap is not None and np.any(np.asarray(kap)):
        ref = states[0].op
        law = HierarchicalLaw.from_operating_point(grid, design.K0, design.k, ref, kappa=kap, T_p=tp)
        g = LawGains.of([law.local(i, T_s) for i in range(N)])
        for s in states[1:]:
            st = plant_state(s.loads)
            try:  # the equilibrium of the loads of s with the references of the first state
                x = steady_state(grid, st, law)
            except ValueError:
                continue
            out.append(PointModel(a, st, x[:N].copy(), g, f"held, t = {s.t:g} s"))
    return out
