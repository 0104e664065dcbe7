"""The networked error model of Sec. "Nonlinear Networked Error Dynamics", as implemented.

Conventions (see docs/theory.md; errata items 1, 2, 3, 8):

* State order of the whole error system: x~ = [V~ (N), I~_t (N), v~ (N), I~_l (L)], the same
  layout as ``dcmg_model.model.StateIndex``; units V, A, V s, A.
* DG error dynamics (Eq:DG_error_dynamic, with the +1/C_ti of KCL, errata 1):

      C_t dV~/dt  = -Y_A V~ + I~_t - (B I~_l)_i + phi_i(V~) + w_v
      L_t dI~_t/dt = (k_V - 1) V~ + (k_I - R_t) I~_t + k_v v~ + u_G,i + w_c
      dv~/dt       = V~

  where u_G,i = sum_j k_ij (I~_ti/P_ni - I~_tj/P_nj) (Eq:ControllerG) and phi_i is the load
  current deviation not kept in A_i:  phi_i = -(I_L(V_r + V~) - I_L(V_r)) + Y_A V~.  With a
  pure CPL and Y_A = Y it is C_t g_i of (nonlinear_scalar); in general it also carries the
  part Y - Y_A of the impedance load that changes along the load sequence.
* Line error dynamics with the input gain 1/L_l (errata 8; the convention of
  Lm:LineDissipativityStep):  L_l dI~_l/dt = -R_l I~_l + (B^T V~)_l + w-bar_l.
* Disturbances in physical channels: w = [w_v (N) in A, w_c (N) in V, w-bar (L) in V], i.e.
  w_v/C_t into dV/dt, w_c/L_t into dI_t/dt, w-bar/L_l into dI_l/dt.
* Performance output z = all error states (H = I, H-bar = I).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dcmg_model.equilibrium import InfeasibleOperatingPoint, Loads, OperatingPoint, operating_point
from dcmg_model.model import disturbance_input
from dcmg_model.network import arrays
from dcmg_model.schema import DGTripEvent, Grid, GridError, LineEvent, LoadEvent, Scenario


class DesignError(GridError):
    """A design that cannot be made: names the stage that failed and the nearest numbers."""

    def __init__(self, stage: str, msg: str, nearest: dict | None = None):
        super().__init__(f"{stage}: {msg}")
        self.stage = stage
        self.reason = msg
        self.nearest = nearest or {}


# ------------------------------------------------------------------ load states
@dataclass
class LoadState:
    """One load state of a scenario (t = time it starts) and its operating point."""

    t: float
    loads: Loads
    op: OperatingPoint


def _apply_load_event(grid: Grid, nominal: Loads, cur: Loads, ev: LoadEvent) -> Loads:
    new = cur.copy()
    idx = range(grid.N) if ev.dg == "*" else [grid.dg_index(ev.dg)]
    parts = ("Y", "I", "P") if ev.part == "ZIP" else ({"Z": "Y"}.get(ev.part, ev.part),)
    for i in idx:
        for f in parts:
            arr = getattr(new, f)
            arr[i] = getattr(nominal, f)[i] * ev.scale if ev.scale is not None else float(ev.value)
    return new


def _timeline_loads(scenario: Scenario):
    """(t, Loads) after the load events at each event time of the scenario (t = 0 first)."""
    grid = scenario.grid
    nominal = Loads.nominal(grid)
    cur = nominal.copy()
    events = sorted(scenario.events, key=lambda e: e.t)
    times = sorted({e.t for e in events if isinstance(e, LoadEvent)} | {0.0})
    for t in times:
        for ev in events:
            if isinstance(ev, LoadEvent) and ev.t == t:
                cur = _apply_load_event(grid, nominal, cur, ev)
        yield t, cur.copy()


def declared_load_states(scenario: Scenario | Grid, include_nominal: bool = True) -> list[LoadState]:
    """The distinct load states a scenario declares (t = 0 state, then after every load event),
    plus the grid's nominal ZIP load (the design's nominal operating point), each with its
    operating point (V_r, I_s).  Line and DG-trip events are not load states and are skipped
    (a design covers the topology it was made for)."""
    grid = scenario if isinstance(scenario, Grid) else scenario.grid
    nominal = Loads.nominal(grid)
    seq: list[tuple[float, Loads]] = []
    if include_nominal:
        seq.append((-1.0, nominal.copy()))
    if isinstance(scenario, Scenario):
        seq.extend(_timeline_loads(scenario))
    out: list[LoadState] = []
    seen: list[Loads] = []
    for t, ld in seq:
        if any(np.allclose(ld.Y, s.Y) and np.allclose(ld.I, s.I) and np.allclose(ld.P, s.P) for s in seen):
            continue
        try:
            op = operating_point(grid, ld)
        except InfeasibleOperatingPoint as e:
            raise DesignError("operating point", f"load state at t = {t:g} s has no operating point: {e}",
                              {"max_load_scale": e.max_load_scale}) from None
        seen.append(ld)
        out.append(LoadState(t=t, loads=ld, op=op))
    return out


# ------------------------------------------------------------------ sector (Lm:sector_bounded)
@dataclass
class Sector:
    """Per-DG sector of phi_i: a_i <= phi_i(V~)/V~ <= b_i [S] on the voltage window,
    over every declared load state; Y_A [S] is the impedance load kept in A_i."""

    a: np.ndarray
    b: np.ndarray
    Y_A: np.ndarray

    def as_g(self, C_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The same sector for g_i = phi_i / C_ti in 1/s (the paper's alpha_i, beta_i; errata 3)."""
        return self.a / C_t, self.b / C_t


def cpl_ratio(P: float, V_r: float, Vt: np.ndarray) -> np.ndarray:
    """g_i(V~)/V~ * C_t for the CPL alone; the exact identity of errata 3:
    (P/V_r - P/(V_r + V~)) / V~ = P / (V_r (V_r + V~))."""
    return P / (V_r * (V_r + Vt))


def tight_sector(grid: Grid, states: list[LoadState]) -> Sector:
    """Tight sector (errata 3) covering every state: in state s with reference V_r,s,
    phi/V~ = -(Y_s - Y_A) + P_s / (V_r,s (V_r,s + V~)), monotone in V~, so over the window
    V in [V_min, V_max] its range is [-(Y_s-Y_A) + P_s/(V_r V_max), -(Y_s-Y_A) + P_s/(V_r V_min)]."""
    N = grid.N
    Y_A = np.min(np.array([s.loads.Y for s in states]), axis=0)
    a = np.full(N, np.inf)
    b = np.full(N, -np.inf)
    for s in states:
        dY = s.loads.Y - Y_A
        lo = -dY + s.loads.P / (s.op.V_r * grid.V_max)
        hi = -dY + s.loads.P / (s.op.V_r * grid.V_min)
        a = np.minimum(a, lo)
        b = np.maximum(b, hi)
    return Sector(a=a, b=b, Y_A=Y_A)


def phi(loads: Loads, V_r: np.ndarray, Y_A: np.ndarray, Vt: np.ndarray) -> np.ndarray:
    """phi_i(V~) [A] for a load state (see module doc)."""
    V = V_r + Vt
    return -(loads.current(V) - loads.current(V_r)) + Y_A * Vt


# ------------------------------------------------------------------ consensus gains
def consensus_matrix(k: np.ndarray, P_n: np.ndarray) -> np.ndarray:
    """K_I without the 1/L_t (Eq:k_ij): u_G = K_I I~_t with
    K_I[i,i] = sum_j k_ij / P_ni, K_I[i,j] = -k_ij / P_nj.  K_I P_n 1 = 0 by construction."""
    k = np.asarray(k, float).copy()
    np.fill_diagonal(k, 0.0)
    KI = -k / P_n[None, :]
    KI[np.diag_indices_from(KI)] = k.sum(axis=1) / P_n
    return KI


# ------------------------------------------------------------------ linear networked model
@dataclass
class NetworkedModel:
    """Linear part of the networked error system (Eq:NetErrSysMMat) for a grid."""

    grid: Grid
    C_t: np.ndarray
    L_t: np.ndarray
    R_t: np.ndarray
    P_n: np.ndarray
    R: np.ndarray
    L: np.ndarray
    B: np.ndarray
    Y_A: np.ndarray
    N: int = field(init=False)
    nL: int = field(init=False)

    def __post_init__(self):
        self.N = self.C_t.size
        self.nL = self.R.size

    @classmethod
    def of(cls, grid: Grid, Y_A: np.ndarray | None = None) -> "NetworkedModel":
        a = arrays(grid)
        return cls(grid, a.C_t, a.L_t, a.R_t, a.P_n, a.R, a.L, a.B,
                   a.Y.copy() if Y_A is None else np.asarray(Y_A, float))

    # per-DG blocks (paper notation)
    def A_i(self, i: int, slope: float = 0.0) -> np.ndarray:
        """A_i of Eq:DG_Matrix_definition with Y_A (and an optional linear slope of phi)."""
        C, L, R = self.C_t[i], self.L_t[i], self.R_t[i]
        return np.array([[(-self.Y_A[i] + slope) / C, 1.0 / C, 0.0],
                         [-1.0 / L, -R / L, 0.0],
                         [1.0, 0.0, 0.0]])

    def B_i(self, i: int) -> np.ndarray:
        return np.array([[0.0], [1.0 / self.L_t[i]], [0.0]])

    def A_hat_i(self, i: int, K0: np.ndarray, slope: float = 0.0) -> np.ndarray:
        return self.A_i(i, slope) + self.B_i(i) @ np.asarray(K0, float).reshape(1, 3)

    def closed_loop(self, K0: np.ndarray, k: np.ndarray, slope: np.ndarray | None = None,
                    closed: np.ndarray | None = None) -> np.ndarray:
        """Linear closed loop in the state order [V~, I~_t, v~, I~_l] assembled from the networked
        form: diag(A_i + B_i K_i0) + K (consensus) + C-bar (lines into DGs) + C (DGs into lines).
        slope: per-DG linearisation slope of phi (d phi / d V~ at 0) [S]."""
        N, nL = self.N, self.nL
        slope = np.zeros(N) if slope is None else np.asarray(slope, float)
        Bm = self.B if closed is None else self.B * np.asarray(closed, float)[None, :]
        n = 3 * N + nL
        A = np.zeros((n, n))
        iV, iI, iv = np.arange(N), N + np.arange(N), 2 * N + np.arange(N)
        il = 3 * N + np.arange(nL)
        K0 = np.asarray(K0, float).reshape(N, 3)
        for i in range(N):
            Ah = self.A_hat_i(i, K0[i], slope[i])
            idx = [iV[i], iI[i], iv[i]]
            A[np.ix_(idx, idx)] = Ah
        A[np.ix_(iI, iI)] += consensus_matrix(k, self.P_n) / self.L_t[:, None]  # K
        A[np.ix_(iV, il)] = -Bm / self.C_t[:, None]  # C-bar: -(1/C_t) B
        A[np.ix_(il, iV)] = Bm.T / self.L[:, None]  # C with the 1/L_l input gain (errata 8)
        A[il, il] = -self.R / self.L
        return A

    def B_w(self) -> np.ndarray:
        """Physical disturbance channels w = [w_v (N), w_c (N), w-bar (L)] (those of plant_rhs)."""
        return disturbance_input(self.C_t, self.L_t, self.L)

    def C_z(self) -> np.ndarray:
        return np.eye(3 * self.N + self.nL)


def linear_slope(loads: Loads, V_r: np.ndarray, Y_A: np.ndarray) -> np.ndarray:
    """d phi / d V~ at V~ = 0 [S]: -(Y - Y_A) + P / V_r^2 (the CPL's negative impedance)."""
    return -(loads.Y - Y_A) + loads.P / V_r**2


def load_events(scenario, states: list[LoadState]) -> list[tuple[LoadState, LoadState]]:
    """Consecutive pairs (before, after) of load states along the scenario's timeline; a grid
    (no timeline) gets the synthetic pair half load -> nominal and back."""
    def find(ld):
        for s in states:
            if np.allclose(ld.Y, s.loads.Y) and np.allclose(ld.I, s.loads.I) and np.allclose(ld.P, s.loads.P):
                return s
        return None

    if isinstance(scenario, Scenario):
        seq = []
        for _, cur in _timeline_loads(scenario):
            s = find(cur)
            if s is not None and (not seq or s is not seq[-1]):
                seq.append(s)
        pairs = list(zip(seq[:-1], seq[1:]))
        if pairs:
            return pairs
        grid = scenario.grid
    else:
        grid = scenario
    nom = states[0]
    half = nom.loads.scaled(0.5)
    try:
        op = operating_point(grid, half)
    except InfeasibleOperatingPoint:
        return []
    hs = LoadState(t=0.0, loads=half, op=op)
    return [(hs, nom), (nom, hs)]
