"""The operating point (V_r, I_s) of Sec. "Equilibrium Point Analysis".

Implements the theorem that chooses V_r and I_s:

    min  alpha_V ||V_r - V-bar_r||^2 + alpha_I I_s
    s.t. P_n 1 I_s - (B R^-1 B^T + Y_L) V_r = I-bar_L + diag(V_r)^-1 P_L   (current balance)
         V_min <= V_r <= V_max,   I_s_min <= I_s <= I_s_max               (errata item 9)

and then (Lm:equilibrium, Rm:currentsharing) I_tE = P_n 1 I_s,
I-bar_E = R^-1 B^T V_r (Eq:EqLineCompact), u_S = V_r + R_t P_n 1 I_s (Eq:Rm:SteadyStateControl).

Method.  The balance has N equations in N + 1 unknowns, so its solutions form a
curve.  It is followed by continuation in the weighted mean voltage
c = w^T V / w^T 1 (a bordered Newton system that stays regular through the fold
of V(I_s) that a large CPL causes), scanned over the voltage window; the cost is
minimised over the feasible part of the curve by a bounded scalar search and the
balance polished to machine precision.  If no operating point exists, the whole
load is scaled down by bisection and the error states the largest feasible scale.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar

from .network import arrays, laplacian
from .schema import Grid, GridError


class InfeasibleOperatingPoint(GridError):
    """No (V_r, I_s) satisfies the balance, the window and the bounds."""

    def __init__(self, msg: str, max_load_scale: float | None = None):
        super().__init__(msg)
        self.max_load_scale = max_load_scale


@dataclass
class Loads:
    """Per-DG ZIP load state: Y [S], I [A], P [W]."""

    Y: np.ndarray
    I: np.ndarray
    P: np.ndarray

    @classmethod
    def nominal(cls, grid: Grid) -> "Loads":
        a = arrays(grid)
        return cls(a.Y.copy(), a.I.copy(), a.P.copy())

    def scaled(self, s: float) -> "Loads":
        return Loads(self.Y * s, self.I * s, self.P * s)

    def current(self, V: np.ndarray) -> np.ndarray:
        return self.Y * V + self.I + self.P / V

    def copy(self) -> "Loads":
        return Loads(self.Y.copy(), self.I.copy(), self.P.copy())


@dataclass
class OperatingPoint:
    V_r: np.ndarray  # [V] reference (= equilibrium) voltages
    I_s: float  # [A/kW] current-sharing ratio
    I_t: np.ndarray  # [A] equilibrium converter currents, P_n I_s
    I_line: np.ndarray  # [A] equilibrium line currents (0 for open lines)
    u_s: np.ndarray  # [V] steady-state inputs
    residual: float  # max |current balance| / max(|I_t|), relative
    sharing_spread: float  # max_i |I_t,i/P_n,i - mean| / mean
    cost: float
    active: np.ndarray  # DGs that share current (not tripped)
    closed: np.ndarray  # lines in service
    loads: Loads = field(repr=False)
    # islands (dcmg_model/islands.py): per DG the index of its island; per island its
    # sharing ratio [A/kW] (nan: de-energised); per DG whether its island is de-energised
    # (no source: V_r = I_t = u_s = 0 there).  One island: [0]*N, [I_s], all False.
    island: np.ndarray | None = None
    I_s_island: tuple = ()
    dead: np.ndarray | None = None

    @property
    def n_islands(self) -> int:
        return 1 if self.island is None else int(self.island.max()) + 1


def _bordered_newton(Lap, loads: "Loads", w: np.ndarray, c: float, V0: np.ndarray,
                     Is0: float, tol: float = 1e-14, maxit: int = 50):
    """Solve the balance with the weighted mean voltage fixed:

        (Lap + Y) V + I + P / V - w I_s = 0,   w^T V / w^T 1 = c

    for (V, I_s).  The bordered Jacobian [[Lap + Y - diag(P/V^2), -w], [w^T, 0]]
    stays non-singular through the fold of V(I_s) that a large CPL creates, so the
    curve of operating points is followed by continuation in c.  None on failure.
    """
    N = V0.size
    V, Is = V0.copy(), float(Is0)
    Ym = Lap + np.diag(loads.Y)
    sw = w.sum()
    J = np.zeros((N + 1, N + 1))
    J[:N, N] = -w
    J[N, :N] = w / sw
    for _ in range(maxit):
        F = np.empty(N + 1)
        F[:N] = Ym @ V + loads.I + loads.P / V - w * Is
        F[N] = w @ V / sw - c
        J[:N, :N] = Ym - np.diag(loads.P / V**2)
        try:
            d = np.linalg.solve(J, -F)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(d)):
            return None
        step = 1.0
        while np.any(V + step * d[:N] <= 0.2 * V):  # stay on positive voltages
            step *= 0.5
            if step < 1e-4:
                return None
        V = V + step * d[:N]
        Is = Is + step * d[N]
        if step == 1.0 and np.max(np.abs(d[:N])) <= tol * np.max(np.abs(V)):
            return V, Is
    res = np.max(np.abs(Ym @ V + loads.I + loads.P / V - w * Is))
    return (V, Is) if res <= 1e-11 * max(1.0, np.max(np.abs(w * Is))) else None


def operating_point(grid: Grid, loads: Loads | None = None, closed=None, active=None,
                    alpha_V: float | None = None, alpha_I: float | None = None,
                    V_bar: np.ndarray | float | None = None, held=None, V_fix=None,
                    _search_scale: bool = True) -> OperatingPoint:
    """(V_r, I_s) of the theorem, with I_tE, line currents and u_S (see module doc).

    loads: the load state (default: the grid's nominal ZIP loads).
    closed: boolean per line (default all closed).  active: boolean per DG that
    shares current (default all; a tripped DG has I_t = 0).
    alpha_V [1/V^2], alpha_I [kW/A]: cost weights; defaults 1/V_ref^2 and
    1e-3/I_s_max, so that voltage regulation dominates and I_s breaks ties.
    held: {DG index: u [V]} DGs whose converter runs on a fixed command u (their
    controller is gone and the plant holds its last command): at equilibrium
    I_t = (u - V)/R_t (dI_t/dt = 0 in the DG's filter equation), a Thevenin source that
    enters the balance as its Norton equivalent (conductance 1/R_t, current u/R_t); they
    are out of the sharing, and the point is chosen for the others.  Their I_t and u_s in
    the result are that current and u.
    V_fix: {DG index: V [V]} at most one node per island whose voltage is fixed instead of
    minimising the cost (the synchronism check of a reclose, docs/theory.md "Islands"): the
    point of the island's curve of balanced points with V_n = V (within the window and I_s
    bounds, else InfeasibleOperatingPoint).
    """
    a = arrays(grid)
    N = grid.N
    loads = Loads.nominal(grid) if loads is None else loads
    closed = np.ones(grid.L, bool) if closed is None else np.asarray(closed, bool)
    active = np.ones(N, bool) if active is None else np.asarray(active, bool)
    for f in ("Y", "I", "P"):
        v = getattr(loads, f)
        if np.any(v < 0) or not np.all(np.isfinite(v)):
            k = int(np.argmax((v < 0) | ~np.isfinite(v)))
            raise GridError(f"load.{f} of {grid.dgs[k].name!r} = {float(v[k])!r} must be finite and non-negative")
    held = {} if not held else {int(j): float(u) for j, u in dict(held).items()}
    loads_in = loads
    if held:
        g, inj = np.zeros(N), np.zeros(N)
        for j, u in held.items():
            if not 0 <= j < N:
                raise GridError(f"held DG index {j} out of range 0..{N - 1}")
            if not (math.isfinite(u) and 0 <= u <= a.V_dc[j]):
                raise GridError(f"held command of {grid.dgs[j].name!r}: u = {u!r} V must be in [0, V_dc = {a.V_dc[j]}]")
            g[j], inj[j] = 1.0 / a.R_t[j], u / a.R_t[j]  # Norton equivalent of (u, R_t)
        active = active.copy()
        active[list(held)] = False
        loads = Loads(loads.Y + g, loads.I - inj, loads.P.copy())  # the balance below sees it as a load
    from .islands import islands

    parts = islands(grid, closed, ~(active | np.isin(np.arange(N), list(held))))
    V_fix = {} if not V_fix else {int(n): float(v) for n, v in dict(V_fix).items()}
    for n, v in V_fix.items():
        if not 0 <= n < N or not (math.isfinite(v) and v > 0):
            raise GridError(f"V_fix: DG {n} at {v!r} V: expected a DG index in 0..{N - 1} and a positive voltage")
    if len(parts) > 1:  # a microgrid per island: the theorem on each (its own I_s)
        return _per_island(grid, parts, loads_in, closed, active, held, alpha_V, alpha_I, V_bar, _search_scale,
                           V_fix)
    if len(V_fix) > 1:
        raise GridError(f"V_fix: {len(V_fix)} nodes fixed in one island; at most one")
    if not active.any():
        raise GridError(f"grid {grid.name!r}: no active DG left to supply the load")
    Lap = laplacian(grid, closed)
    w = a.P_n * active  # sharing weights
    V_bar = np.full(N, grid.V_ref) if V_bar is None else np.broadcast_to(np.asarray(V_bar, float), (N,)).copy()
    Is_lo, Is_hi = grid.I_s_min, grid.I_s_upper
    alpha_V = 1.0 / grid.V_ref**2 if alpha_V is None else alpha_V
    alpha_I = 1e-3 / Is_hi if alpha_I is None else alpha_I

    def fail(reason: str):
        scale = _max_load_scale(grid, loads, closed, active, alpha_V, alpha_I, V_bar) if _search_scale else None
        extra = f"; the largest feasible scale of this load is {scale:.4g}" if scale is not None else ""
        raise InfeasibleOperatingPoint(f"grid {grid.name!r}: no operating point: {reason}{extra}", scale)

    # Follow the curve of balanced points by continuation in the weighted mean
    # voltage c, from the no-load point c = V_bar-mean, over the window.
    sw = w.sum()
    c0 = float(w @ V_bar / sw)
    span = grid.V_max - grid.V_min
    n_scan = 48
    pts: dict[float, tuple[np.ndarray, float] | None] = {}

    def solve_at(c: float, start):
        if c not in pts:
            pts[c] = _bordered_newton(Lap, loads, w, c, start[0], start[1])
        return pts[c]

    # start from the zero-load solution V = c0 1 (exact for zero load) with a homotopy in the load
    sol = (np.full(N, c0), 0.0)
    for lam in (0.25, 0.5, 0.75, 1.0):
        part = Loads(loads.Y * lam, loads.I * lam, loads.P * lam)
        sol = _bordered_newton(Lap, part, w, c0, sol[0], sol[1]) if sol is not None else None
    if sol is None:
        fail(f"the current balance has no solution with mean voltage {c0:.4g} V "
             "(the constant-power load is beyond the grid's nose point)")
    pts[c0] = sol
    grid_c = np.linspace(grid.V_min, grid.V_max, n_scan + 1)
    for direction in (1, -1):  # continuation up and down from c0
        cur = sol
        for c in (grid_c[grid_c > c0] if direction > 0 else grid_c[grid_c < c0][::-1]):
            nxt = solve_at(float(c), cur)
            if nxt is None:
                break
            cur = nxt

    def viol(p) -> float:
        """Largest violation of window and I_s bounds (<= 0 when feasible)."""
        V, Is = p
        return max(float(np.max(grid.V_min - V)), float(np.max(V - grid.V_max)),
                   Is_lo - Is, Is - Is_hi)

    def cost_of(p) -> float:
        V, Is = p
        return alpha_V * float(np.sum((V - V_bar) ** 2)) + alpha_I * Is

    cs = sorted(c for c, p in pts.items() if p is not None)
    feas = [c for c in cs if viol(pts[c]) <= 0]
    if not feas:
        best = min((viol(pts[c]), c) for c in cs)
        V, Is = pts[best[1]]
        fail(f"no balanced point meets the window [{grid.V_min:.4g}, {grid.V_max:.4g}] V and "
             f"I_s in [{Is_lo:.4g}, {Is_hi:.4g}] A/kW; the closest has V = {np.min(V):.4g}..{np.max(V):.4g} V, "
             f"I_s = {Is:.4g} A/kW")
    if V_fix:
        return _fixed_node(grid, a, Lap, loads, loads_in, w, pts, viol, cost_of, V_fix, closed, active, held)
    # refine: bounded scalar minimisation of the cost around the best feasible scan point,
    # keeping feasibility (infeasible points cost +inf)
    cbest = min(feas, key=lambda c: cost_of(pts[c]))
    k = cs.index(cbest)
    a_, b_ = cs[max(k - 1, 0)], cs[min(k + 1, len(cs) - 1)]

    def f(c: float) -> float:
        near = min(cs, key=lambda q: abs(q - c))
        p = _bordered_newton(Lap, loads, w, c, pts[near][0], pts[near][1])
        if p is None:
            return 1e30
        v = viol(p)  # finite penalty keeps the scalar search well defined
        return cost_of(p) + (1e6 * (1.0 + v) if v > 0 else 0.0)

    if b_ > a_:
        res = minimize_scalar(f, bounds=(a_, b_), method="bounded",
                              options={"xatol": 1e-10 * span})
        c_opt = float(res.x) if res.fun < cost_of(pts[cbest]) else cbest
    else:
        c_opt = cbest
    near = min(cs, key=lambda q: abs(q - c_opt))
    p = _bordered_newton(Lap, loads, w, c_opt, pts[near][0], pts[near][1], tol=1e-15)
    V, Is = p if p is not None else pts[cbest]
    return _result(grid, a, Lap, loads, loads_in, w, V, Is, closed, active, held, cost_of((V, Is)))


def _result(grid, a, Lap, loads, loads_in, w, V, Is, closed, active, held, cost) -> OperatingPoint:
    N = grid.N
    I_t = w * Is
    bal = I_t - (Lap + np.diag(loads.Y)) @ V - loads.I - loads.P / V
    scale = max(1e-12, float(np.max(np.abs(I_t))), float(np.max(np.abs(loads.current(V)))))
    I_line = (closed / a.R) * (a.B.T @ V)  # Eq:EqLineCompact
    for j, u in held.items():
        I_t[j] = (u - V[j]) / a.R_t[j]  # the held source's current (in the balance as Norton)
    u_s = V + a.R_t * I_t  # Eq:Rm:SteadyStateControl (= u for a held DG)
    share = I_t[active] / a.P_n[active]
    spread = float(np.max(np.abs(share - share.mean())) / share.mean()) if share.mean() > 0 else 0.0
    return OperatingPoint(V_r=V, I_s=float(Is), I_t=I_t, I_line=I_line, u_s=u_s,
                          residual=float(np.max(np.abs(bal)) / scale), sharing_spread=spread, cost=cost,
                          active=active, closed=closed, loads=loads_in, island=np.zeros(N, int),
                          I_s_island=(float(Is),), dead=np.zeros(N, bool))


def _fixed_node(grid, a, Lap, loads, loads_in, w, pts, viol, cost_of, V_fix, closed, active, held):
    """The balanced point with V_n = target (V_fix = {n: target}): a root in the mean voltage c
    of V_n(c) - target between two adjacent points of the continuation (brentq)."""
    from scipy.optimize import brentq

    (n, target), = V_fix.items()
    cs = sorted(c for c, p in pts.items() if p is not None)
    f_of = {c: pts[c][0][n] - target for c in cs}
    name = grid.dgs[n].name
    for c0, c1 in zip(cs, cs[1:]):
        if f_of[c0] == 0.0 or f_of[c0] * f_of[c1] < 0:
            def g(c):
                near = min(cs, key=lambda q: abs(q - c))
                p = _bordered_newton(Lap, loads, w, c, pts[near][0], pts[near][1])
                return np.nan if p is None else p[0][n] - target
            c = c0 if f_of[c0] == 0.0 else brentq(g, c0, c1, xtol=1e-12 * max(1.0, abs(c0)))
            near = min(cs, key=lambda q: abs(q - c))
            p = _bordered_newton(Lap, loads, w, c, pts[near][0], pts[near][1], tol=1e-15)
            if p is None or viol(p) > 0:
                break
            return _result(grid, a, Lap, loads, loads_in, w, p[0], p[1], closed, active, held, cost_of(p))
    raise InfeasibleOperatingPoint(f"grid {grid.name!r}: no operating point: no balanced point has V = {target:.4g} V "
                                   f"at {name} within the window [{grid.V_min:.4g}, {grid.V_max:.4g}] V and the "
                                   "I_s bounds")


def _per_island(grid, parts, loads, closed, active, held, alpha_V, alpha_I, V_bar, search,
                V_fix=None) -> OperatingPoint:
    """The operating point of a grid the closed lines split into islands (docs/theory.md
    "Islands"): the theorem on every energised island as a grid of its own (its DGs, its
    lines, its loads: its own I_s, V_r and u_s); a de-energised island (no DG in service)
    has V_r = I_t = u_s = 0 (its loads collapse).  The cost is the sum of the islands'.
    InfeasibleOperatingPoint names the island that cannot carry its load and its largest
    feasible load scale."""
    from .islands import island_of, subgrid

    N = grid.N
    V, I_t, u_s = np.zeros(N), np.zeros(N), np.zeros(N)
    I_line = np.zeros(grid.L)
    dead = np.zeros(N, bool)
    Is_isl, res, spread, cost = [], 0.0, 0.0, 0.0
    V_bar = np.broadcast_to(np.asarray(V_bar if V_bar is not None else grid.V_ref, float), (N,))
    for isl in parts:
        ix = list(isl.dgs)
        if not isl.energised:
            dead[ix] = True
            Is_isl.append(float("nan"))
            continue
        sub = subgrid(grid, isl)
        pos = {g: n for n, g in enumerate(ix)}
        try:
            op = operating_point(sub, Loads(loads.Y[ix], loads.I[ix], loads.P[ix]), None, active[ix],
                                 alpha_V, alpha_I, V_bar[ix], {pos[j]: u for j, u in held.items() if j in pos},
                                 V_fix={pos[j]: v for j, v in (V_fix or {}).items() if j in pos},
                                 _search_scale=search)
        except InfeasibleOperatingPoint as e:
            why = str(e).split(": no operating point: ", 1)[-1].replace("scale of this load", "scale of this island's load")
            what = "cannot carry its load: " if e.max_load_scale is not None else ""
            raise InfeasibleOperatingPoint(f"grid {grid.name!r}: island {isl.names(grid)} {what}"
                                           f"no operating point: {why}", e.max_load_scale) from None
        except GridError as e:
            raise GridError(f"grid {grid.name!r}: island {isl.names(grid)}: {e}") from None
        V[ix], I_t[ix], u_s[ix] = op.V_r, op.I_t, op.u_s
        I_line[list(isl.lines)] = op.I_line
        Is_isl.append(op.I_s)
        res, spread, cost = max(res, op.residual), max(spread, op.sharing_spread), cost + op.cost
    on = active & ~dead
    Is = float(I_t[on].sum() / arrays(grid).P_n[on].sum()) if on.any() else 0.0
    return OperatingPoint(V_r=V, I_s=Is, I_t=I_t, I_line=I_line, u_s=u_s, residual=res, sharing_spread=spread,
                          cost=cost, active=active, closed=closed, loads=loads, island=island_of(parts, N),
                          I_s_island=tuple(Is_isl), dead=dead)


def _max_load_scale(grid, loads, closed, active, alpha_V, alpha_I, V_bar, it=40) -> float | None:
    """Largest s in [0, 1] such that s * loads has an operating point (bisection)."""
    def ok(s):
        try:
            operating_point(grid, loads.scaled(s), closed, active, alpha_V, alpha_I, V_bar,
                            _search_scale=False)
            return True
        except GridError:
            return False

    if not ok(1e-6):
        return 0.0
    lo, hi = 1e-6, 1.0
    for _ in range(it):
        m = 0.5 * (lo + hi)
        lo, hi = (m, hi) if ok(m) else (lo, m)
    return lo


@dataclass
class ReferenceLead:
    """A transient lead on the references of a new operating point (docs/theory.md,
    "Reference lead").  With s the time since the switch:
    V_r(s) = V_r + V e^{-s/tau}, I_t_ref(s) = I_t + I e^{-s/tau}, u_s(s) = u_s + u e^{-s/tau}."""

    V: np.ndarray  # [V]
    I: np.ndarray  # [A]
    u: np.ndarray  # [V] = V + (R_t - L_t/tau) I: the converter voltage along the lead (DG filter equation)
    tau: float  # [s]
    residual: float  # [V] max |B^T V - (R - L/tau) dI|: the part node voltages cannot drive (loop currents)


def reference_lead(grid: Grid, op: OperatingPoint, I_line_now, tau: float, running=None) -> ReferenceLead:
    """The lead that moves the line currents from the measured I_line_now to the new
    equilibrium op.I_line along I(s) = I_new + (I_now - I_new) e^{-s/tau} instead of at
    the lines' own rate R_l/L_l (tau_l ~ 0.5 s on the benchmark).

    From the line equation L_l dI_l/dt = (B^T V)_l - R_l I_l (Eq:line) and
    B^T V_r = R_l I_new at the new equilibrium:  B^T V_lead = (R_l - L_l/tau) dI,
    dI = I_now - I_new (open lines: 0), solved by least squares (minimum norm, so zero
    mean on a connected grid; the circulating part of dI around a loop is not reachable
    by node voltages and is left: `residual`).  The converter currents follow by KCL at
    each PCC (C_t dV/dt = I_t - I_load(V) - (B I_l)), linearised at V_r:
    I_lead = B dI + (Y - P/V_r^2) V_lead - C_t V_lead / tau, for the DGs in `running`
    (converter on; default: op.active), 0 for the others; and the converter voltage from
    the DG's filter equation L_t dI_t/dt = u - V - R_t I_t along the lead:
    u_lead = V_lead + (R_t - L_t/tau) I_lead."""
    if not (tau > 0 and math.isfinite(tau)):
        raise GridError(f"reference_lead: tau = {tau!r} s must be positive")
    a = arrays(grid)
    I_now = np.asarray(I_line_now, float)
    if I_now.shape != (grid.L,) or not np.all(np.isfinite(I_now)):
        raise GridError(f"reference_lead: I_line_now must be {grid.L} finite line currents, got {I_now!r}")
    closed = np.asarray(op.closed, bool)
    B = a.B * closed[None, :]
    dI = (I_now - op.I_line) * closed
    rhs = (a.R - a.L / tau) * dI
    V_lead = np.linalg.lstsq(B.T, rhs, rcond=None)[0]
    resid = float(np.max(np.abs(B.T @ V_lead - rhs))) if grid.L else 0.0
    loads = op.loads
    g = loads.Y - loads.P / op.V_r ** 2  # d I_load / dV at V_r (ZIP)
    run = np.asarray(op.active if running is None else running, bool)
    I_lead = np.where(run, B @ dI + g * V_lead - a.C_t * V_lead / tau, 0.0)
    return ReferenceLead(V=V_lead, I=I_lead, u=V_lead + (a.R_t - a.L_t / tau) * I_lead, tau=float(tau),
                         residual=resid)
