"""Local stage: gains K_i0 per DG and the local storage (Th:Local_CPL, Th:LocalControllerDesign).

Gains are searched directly (errata 5): a family of candidates by pole placement of each
DG on its load (``structure='full'``: K0 = [k_V, k_I, k_v]) or of the paper's structure
(``structure='pi'``: K0 = [k_V, 0, k_v]), each candidate checked by an LMI certificate of
the DG with its load nonlinearity in the sector (S-procedure on [x~_i; phi_i], errata 4).
Gain bounds keep u inside [0, V_dc] over the voltage window (see :func:`gain_ok`).
Among the candidates, :func:`choose_gains` keeps the one that makes the *networked* closed
loop decay at least at the required rate (Options.decay_rate [1/s], :func:`network_decay`)
with the smallest local L2 gain; the lines bound what any gains can reach (:func:`line_limit`).

The local LMI (robust) for DG i, in xi = [V~, I~_t, v~, phi, w_v, w_c]:

    He(P [A^_i  e1/C  E_i]) + diag(I_3, 0, 0, 0) - gamma_i^2 I_w + tau (phi - a V~)(b V~ - phi) <= -eps I

i.e. the DG alone is L2-stable from its physical disturbances to its error states for every
phi in the sector, with storage x~^T P x~.  It is solved in scaled variables (errata 10):
P = W P^ W, W = diag(sqrt(C_t), sqrt(L_t), sqrt(C_t) w0), w0 = 1/sqrt(L_t C_t), with the
congruence scaling of :func:`codesign.lmi.diag_scaling`.  Its P gives the I_t-column
c_i = P e2 (scaled to c_i[1] = L_t/2) that the robust global stage keeps.
"""

from __future__ import annotations

from dataclasses import dataclass

import cvxpy as cp
import numpy as np

from .errormodel import NetworkedModel, Sector
from .solve import cold, forget_solvers, solve
from .lmi import ParamLMI, SymTerms, VarIndex, diag_scaling, min_eig


# ------------------------------------------------------------------ gains
def pole_placement(m: NetworkedModel, G: np.ndarray, omega: float, zeta: float,
                   structure: str = "full", alpha: float = 1.0) -> np.ndarray:
    """K0 per DG placing the roots of DG i on conductance G_i [S] at -alpha omega,
    -zeta omega +/- j omega sqrt(1 - zeta^2) (full; alpha = 1 is the classic pattern, zeta > 1
    gives a real pair), or for 'pi' (k_I = 0) the best two-parameter match: k_V, k_v from the
    s^1 and s^0 coefficients only (the s^2 coefficient, the damping, cannot be moved without
    k_I: sum of the local poles = -(R_t/L_t + G/C_t)).

    The DG alone, u = K0 x~, has the characteristic polynomial
        L_t C_t s^3 + (L_t G + C_t (R_t - k_I)) s^2 + ((R_t - k_I) G + 1 - k_V) s - k_v,
    matched to L_t C_t (s + alpha omega)(s^2 + 2 zeta omega s + omega^2)."""
    if not (omega > 0 and zeta > 0 and alpha > 0):
        raise ValueError(f"pole pattern omega = {omega!r} rad/s, zeta = {zeta!r}, alpha = {alpha!r}: "
                         "all must be positive")
    LC = m.L_t * m.C_t
    c2 = alpha * omega + 2 * zeta * omega
    c1 = omega**2 + 2 * zeta * alpha * omega**2
    c0 = alpha * omega**3
    if structure == "full":
        k_I = m.R_t + (m.L_t * G - LC * c2) / m.C_t
    elif structure == "pi":
        k_I = np.zeros_like(m.R_t)
    else:
        raise ValueError(f"structure = {structure!r}: expected 'full' or 'pi'")
    k_V = 1.0 + (m.R_t - k_I) * G - LC * c1
    k_v = -LC * c0
    return np.column_stack([k_V, k_I, k_v])


def matched_placement(m: NetworkedModel, G: np.ndarray, omega: float, zeta: float,
                      structure: str = "full", alpha: float = 1.0) -> np.ndarray:
    """K0 matched in per unit of rating (the default family of the robust local stage).

    The pole pattern (omega [rad/s], zeta, alpha; see :func:`pole_placement`) is placed for the
    fleet's mean DG (mean L_t, C_t, R_t, G) and applied to every DG per unit of its rating P_n:
    the same k_V [V/V] and k_v [V/(V s)], and the virtual resistance r_i = R_t,i - k_I,i
    = r_mean P_mean / P_n,i [ohm] (structure 'full'; 'pi' keeps k_I = 0).

    Why: above the integrators' corner the DG's output impedance is about r_i / (1 - k_V), so
    equal r_i P_n,i make a load change shared in proportion to the ratings while it happens;
    and when the manager re-chooses V_r the new currents are proportional to P_n, so the
    bumpless transfer of every controller (its integrator re-initialised by
    (u_old - u_new)/k_v, docs/drills.md) moves every integrator alike -- a common-mode offset
    that does not excite the slow modes of currents circulating between DGs.  Gains placed per
    DG on its own L_t, C_t differ by the spread of the filters (+-20 %), and that difference is
    what the slow modes see (measured on the paper-loads drill: sharing 20.7 % -> about 4 %
    1 s after the re-design with the same slowest eigenvalue)."""
    N = m.N
    one = lambda x: np.full(N, float(np.mean(x)))
    ref = NetworkedModel(m.grid, one(m.C_t), one(m.L_t), one(m.R_t), one(m.P_n), m.R, m.L, m.B, m.Y_A)
    K = pole_placement(ref, one(G), omega, zeta, structure, alpha)
    if structure == "full":
        r = float(ref.R_t[0] - K[0, 1])
        K[:, 1] = m.R_t - r * float(np.mean(m.P_n)) / m.P_n
    return K


# ------------------------------------------------------------------ network-aware decay
def network_decay(m: NetworkedModel, K0: np.ndarray, states, Y_A: np.ndarray,
                  k: np.ndarray | None = None) -> np.ndarray:
    """Decay rate [1/s] of the linearised *networked* closed loop at each load state:
    sigma_s = -max Re eig(A_s), A_s = m.closed_loop(K0, k, slope_s) (diag(A^_i) + consensus +
    lines, the linearised load slope of state s; the same matrix as the physical Jacobian,
    tests/codesign/test_verify.py).  k = None: the local gains alone (k = 0).

    Why the network and not the DG alone: a DG's own poles (pole placement, hundreds of
    rad/s) say nothing about the slow modes of the grid.  Those are the circulating currents
    between DGs: with the DG voltages held by the integrators, a line current can only
    follow its new value with the line's own time constant L_l/R_l, and the virtual
    resistance r = R_t - k_I that damps the DG's LC filter slows it further.  A reduced model
    (filters quasi-static, one line-Laplacian mode lambda of B B^T, uniform lines) gives
        g L_l s^2 + (r lambda + g R_l + kappa L_l) s + kappa R_l = 0,  g = 1 - k_V, kappa = -k_v,
    whose slow root is about -kappa R_l / (r lambda + kappa L_l + g R_l): never faster than
    -R_l/L_l for r >= 0 (see :func:`line_limit`), and close to it only if kappa/r >> lambda/L_l."""
    from .errormodel import linear_slope
    kk = np.zeros((m.N, m.N)) if k is None else np.asarray(k, float)
    out = []
    for s in states:
        A = m.closed_loop(K0, kk, linear_slope(s.loads, s.op.V_r, Y_A))
        out.append(-float(np.linalg.eigvals(A).real.max()))
    return np.array(out)


def line_limit(m: NetworkedModel) -> float:
    """min_l R_l/L_l [1/s]: the decay no local gains of the law's structure can beat on a grid
    whose lines are inductive (see :func:`network_decay`): with V held at V_r the line
    currents relax at their own R_l/L_l; currents circulating in a loop of lines (B c = 0)
    are not reached by any DG at all and decay at about sum R_l / sum L_l of the loop.
    Reported beside the achieved decay; inf for a grid without lines."""
    return float(np.min(m.R / m.L)) if m.nL else float("inf")


def gain_ok(K0: np.ndarray, u_s: np.ndarray, V_dc: np.ndarray, dV: float, dI: np.ndarray,
            share: float = 0.5) -> np.ndarray:
    """Gain bound: the proportional terms may use at most `share` of the converter's headroom
    min(u_s, V_dc - u_s) over the voltage window |V~| <= dV and a current excursion |I~| <= dI:
    |k_V| dV + |k_I| dI <= share * headroom.  (The integrator term is bounded by the window
    itself at steady state; the remaining headroom is left to it and to the consensus.)"""
    head = np.minimum(u_s, V_dc - u_s)
    return np.abs(K0[:, 0]) * dV + np.abs(K0[:, 1]) * dI <= share * head


# ------------------------------------------------------------------ local LMI (robust)
class LocalLMI:
    """DPP problem for one DG (re-solved for every DG and every gain candidate), with a memo of
    the exact inputs: the same DG, gains and sector give the same LMI and the same answer, so a
    long-lived instance re-checks kept gains of an unchanged sector without a solve."""

    def __init__(self, structure_P: str = "free", eps: float = 1e-6, accept_inaccurate: bool = False):
        # accept_inaccurate: a solve that ends 'optimal_inaccurate' is kept when its matrix,
        # re-evaluated in numpy, is negative definite and P > 0 (the certificate is that
        # evaluation, never the status); the scan keeps the strict default (its candidates, and
        # so the paper design, unchanged), the synthesis' re-check and kept gains use it
        # (small filters, w0 ~ 1e4 rad/s: Clarabel reports 'inaccurate' on a valid point)
        self.accept_inaccurate = accept_inaccurate
        self.memo = {}
        self.vars = VarIndex()
        for nm in ("P00", "P01", "P02", "P11", "P12", "P22", "tau", "g2"):
            self.vars.add(nm, 1)
        self.n = 6
        self.structure_P = structure_P
        self._terms_cache = None
        self.x = cp.Variable(self.vars.size)
        self.eps = eps
        self.prob = None

    def __getstate__(self):  # picklable: without Clarabel's warm-start objects
        forget_solvers(self.prob)
        return self.__dict__

    def terms(self, Ah, C, L, a, b) -> SymTerms:
        v = {k: s.start for k, s in self.vars.slices.items()}
        T = SymTerms(6)
        Pv = {(0, 0): v["P00"], (0, 1): v["P01"], (0, 2): v["P02"], (1, 1): v["P11"],
              (1, 2): v["P12"], (2, 2): v["P22"]}
        Pe = lambda r, c: Pv[(r, c)] if (r, c) in Pv else Pv[(c, r)]
        # columns of [A^, e1/C, E]: phi -> 3, w_v -> 4, w_c -> 5
        cols = {0: [(0, Ah[0, 0]), (1, Ah[0, 1]), (2, Ah[0, 2]), (3, 1.0 / C), (4, 1.0 / C)],
                1: [(0, Ah[1, 0]), (1, Ah[1, 1]), (2, Ah[1, 2]), (5, 1.0 / L)],
                2: [(0, Ah[2, 0]), (1, Ah[2, 1]), (2, Ah[2, 2])]}
        for r in range(3):
            for mm in range(3):
                for col, coef in cols[mm]:
                    T.he(r, col, Pe(r, mm), coef)  # zero coefs keep the structure fixed
        for k in range(3):
            T.const(k, k, 1.0)
        T.sym(0, 0, v["tau"], -a * b)
        T.sym(0, 3, v["tau"], 0.5 * (a + b))
        T.sym(3, 3, v["tau"], -1.0)
        T.sym(4, 4, v["g2"], -1.0)
        T.sym(5, 5, v["g2"], -1.0)
        return T

    def pterms(self) -> SymTerms:
        v = {k: s.start for k, s in self.vars.slices.items()}
        T = SymTerms(3)
        for (r, c), nm in {(0, 0): "P00", (0, 1): "P01", (0, 2): "P02", (1, 1): "P11",
                           (1, 2): "P12", (2, 2): "P22"}.items():
            T.sym(r, c, v[nm], 1.0)
        return T

    def solve(self, Ah, C, L, a, b):
        key = (np.asarray(Ah, float).tobytes(), float(C), float(L), float(a), float(b), cold())
        if key not in self.memo:
            if len(self.memo) > 4096:
                self.memo.clear()
            self.memo[key] = self._solve(Ah, C, L, a, b)
        r = self.memo[key]
        return None if r is None else dict(r)

    def _solve(self, Ah, C, L, a, b):
        T = self.terms(Ah, C, L, a, b)
        w0 = 1.0 / np.sqrt(L * C)
        W = np.array([np.sqrt(C), np.sqrt(L), np.sqrt(C) * w0])
        vs = np.ones(self.vars.size)
        v = {k: s.start for k, s in self.vars.slices.items()}
        vs[v["P00"]], vs[v["P01"]], vs[v["P02"]] = W[0] ** 2, W[0] * W[1], W[0] * W[2]
        vs[v["P11"]], vs[v["P12"]], vs[v["P22"]] = W[1] ** 2, W[1] * W[2], W[2] ** 2
        vs[v["tau"]] = C * w0 / max(abs(a), abs(b), 1e-3 * C * w0) if max(abs(a), abs(b)) > 0 else 1.0
        vs[v["g2"]] = 1.0
        # reference point: energy-like storage, for the congruence scaling
        ref = np.zeros(self.vars.size)
        ref[[v["P00"], v["P11"], v["P22"]]] = vs[[v["P00"], v["P11"], v["P22"]]] * 10
        ref[v["tau"]] = vs[v["tau"]]
        ref[v["g2"]] = 100.0
        D = diag_scaling(T.evaluate(ref))
        Tp = self.pterms()
        Dp = 1.0 / W
        if self.prob is None:
            self.F = ParamLMI(T, self.x, "loc")
            self.Pm = ParamLMI(Tp, self.x, "locP")
            cons = [self.F.expr << -self.eps * np.eye(6), self.Pm.expr >> self.eps * np.eye(3),
                    self.x[v["tau"]] >= 0]
            if self.structure_P == "decoupled":
                cons += [self.x[v["P01"]] == 0, self.x[v["P02"]] == 0]
            self.prob = cp.Problem(cp.Minimize(self.x[v["g2"]]), cons)
        self.F.set(D, vs, T)
        self.Pm.set(Dp, vs, Tp)
        if solve(self.prob).startswith("solver_error"):
            return None
        ok_status = ("optimal", "optimal_inaccurate") if self.accept_inaccurate else ("optimal",)
        if self.prob.status not in ok_status or self.x.value is None:
            return None
        xv = self.x.value * vs
        P = np.array([[xv[v["P00"]], xv[v["P01"]], xv[v["P02"]]],
                      [xv[v["P01"]], xv[v["P11"]], xv[v["P12"]]],
                      [xv[v["P02"]], xv[v["P12"]], xv[v["P22"]]]])
        Fm = T.evaluate(xv, D)
        if self.prob.status != "optimal" and not (np.linalg.eigvalsh(Fm)[-1] < 0
                                                  and min_eig(P * Dp[:, None] * Dp[None, :]) > 0):
            return None
        return {"P": P, "gamma": float(np.sqrt(max(xv[v["g2"]], 0.0))), "tau": float(xv[v["tau"]]),
                "max_eig_F": float(np.linalg.eigvalsh(Fm)[-1]), "min_eig_P": min_eig(P * Dp[:, None] * Dp[None, :])}


@dataclass
class LocalResult:
    K0: np.ndarray  # (N, 3)
    P: list  # local storages (3x3 each)
    gamma: np.ndarray  # local L2 gains
    cI: np.ndarray  # (N, 3) I_t column of the storage shape with cI[:,1] = L_t/2
    nu: np.ndarray  # reported scalar IF-OFP indices (analysis)
    rho: np.ndarray
    candidate: dict
    solver_s: float = 0.0


# ------------------------------------------------------------------ choice of K0 (robust)
def _local_hinf_lower(m: NetworkedModel, i: int, K0_i, slope: float) -> float:
    """A lower bound of DG i's local L2 gain from (w_v, w_c) to x~_i (the local LMI's gamma_i):
    the H-inf norm, sampled on a frequency grid, of the DG linearised at a slope inside the
    sector (one member of the family the certificate covers); inf if that linearisation is
    unstable.  numpy only (a few hundred 3x2 SVDs)."""
    A = m.A_hat_i(i, K0_i, slope)
    ev = np.linalg.eigvals(A)
    if ev.real.max() >= 0:
        return float("inf")
    B = np.array([[1.0 / m.C_t[i], 0.0], [0.0, 1.0 / m.L_t[i]], [0.0, 0.0]])
    w = np.concatenate([[0.0], np.geomspace(1e-2, 10 * np.abs(ev).max(), 240), np.abs(ev.imag)])
    M = 1j * w[:, None, None] * np.eye(3)[None] - A[None]
    H = np.linalg.solve(M, np.broadcast_to(B, (w.size, 3, 2)))
    return float(np.linalg.svd(H, compute_uv=False)[:, 0].max())


def choose_gains(m: NetworkedModel, G: np.ndarray, states, sector: Sector, patterns, structure: str,
                 bound_ok, decay_rate: float | None, lmi: LocalLMI, family: str = "matched",
                 sampled_ok=None) -> dict:
    """Choose K0 among pole-placement candidates by a network-aware criterion.

    patterns: (omega [rad/s], zeta, alpha) triples; family 'matched' (:func:`matched_placement`,
    the default) or 'per_dg' (:func:`pole_placement` on each DG's own filter); bound_ok(K0) ->
    bool per DG (the converter headroom, :func:`gain_ok`); states: the declared load states
    (states[0] the nominal one); decay_rate [1/s] the required decay of the networked closed
    loop with the local gains alone (None or 0: no requirement).

    1. every candidate must pass the gain bound (and, with `sampled_ok` (K0 -> (bool, radius)),
       keep the local loop stable sampled at the period it is executed at);
    2. its decay sigma (:func:`network_decay`, k = 0) is computed at the nominal state (one
       eigenvalue computation per candidate);
    3. among those with sigma >= decay_rate the one with the smallest max_i gamma_i of the
       local certificate (Th:Local_CPL, :class:`LocalLMI`) is kept -- the requirement is met
       with the most robust local loop -- provided sigma >= decay_rate holds at *every*
       declared state (checked for the kept candidate; else the next one);
    4. if none qualifies, the certified candidate with the largest decay is kept and the
       shortfall is recorded (``decay_met`` False): a design is still made and certified, the
       requirement is reported as not met, never silently dropped.

    Returns {K0, local (per-DG LMI results), omega, zeta, alpha, tried, decay (min over the
    states, 1/s), decay_states, decay_required, decay_met, line_limit}; raises DesignError
    (stage 'local') if no candidate passes the gain bound and the certificate."""
    from .errormodel import DesignError
    req = float(decay_rate) if decay_rate else 0.0
    place = {"matched": matched_placement, "per_dg": pole_placement}.get(family)
    if place is None:
        raise ValueError(f"gain family = {family!r}: expected 'matched' or 'per_dg'")
    tried, cands = [], []
    for om, ze, al in patterns:
        K0 = place(m, G, om, ze, structure, al)
        ent = {"omega": float(om), "zeta": float(ze), "alpha": float(al)}
        if not np.all(bound_ok(K0)):
            tried.append({**ent, "reason": "gain bound"})
            continue
        if sampled_ok is not None:
            ok, ent["sampled_radius"] = sampled_ok(K0)
            if not ok:
                tried.append({**ent, "reason": "sampled local loop unstable"})
                continue
        sig = float(network_decay(m, K0, states[:1], sector.Y_A)[0])
        if not sig > 0:
            tried.append({**ent, "reason": "networked loop unstable (k = 0)", "decay": sig})
            continue
        ent["decay_nominal"] = sig
        cands.append((ent, K0))
        tried.append(ent)

    def certify(K0, bound=np.inf):
        res = []
        for i in range(m.N):
            r = lmi.solve(m.A_hat_i(i, K0[i]), m.C_t[i], m.L_t[i], sector.a[i], sector.b[i])
            if r is None or r["max_eig_F"] >= 0:
                return None, "no local certificate"
            if r["gamma"] >= bound:
                return None, "local gain above the best so far"
            res.append(r)
        return res, None

    # 3. the requirement met at every state: smallest local L2 gain.  Candidates in the order of
    #    a lower bound of their local gain (the linear H-inf norm at the mid-sector slope, which
    #    the certified gamma can only exceed), so that the best is certified early and a
    #    candidate whose bound already exceeds the best certified gain needs no LMI at all
    fast = [c for c in cands if c[0]["decay_nominal"] >= req]
    for ent, K0 in fast:
        ent["gamma_lower"] = max(_local_hinf_lower(m, i, K0[i], 0.5 * (sector.a[i] + sector.b[i])) for i in range(m.N))
    fast.sort(key=lambda c: c[0]["gamma_lower"])
    chosen, best = None, np.inf
    for ent, K0 in fast:
        if ent["gamma_lower"] >= best:
            ent["reason"] = "local gain above the best so far"
            continue
        sig = network_decay(m, K0, states, sector.Y_A) if len(states) > 1 else np.array([ent["decay_nominal"]])
        ent["decay_min"] = float(sig.min())
        if sig.min() < req:
            ent["reason"] = "decay below the requirement at a declared state"
            continue
        res, why = certify(K0, best)
        if res is None:
            ent["reason"] = why
            continue
        ent["gamma_local_max"] = best = max(r["gamma"] for r in res)
        chosen = (ent, K0, res, sig)
    # 4. not met: the fastest certified candidate
    if chosen is None:
        for ent, K0 in sorted(cands, key=lambda c: -c[0]["decay_nominal"]):
            res, why = certify(K0)
            if res is None:
                ent["reason"] = why
                continue
            ent["gamma_local_max"] = max(r["gamma"] for r in res)
            chosen = (ent, K0, res, network_decay(m, K0, states, sector.Y_A))
            break
    if chosen is None:
        raise DesignError("local", f"no gain candidate ({structure}) passes the gain bound and the local "
                          "LMI certificate", {"candidates": tried})
    ent, K0, res, sig = chosen
    return {"K0": K0, "local": res, "omega": ent["omega"], "zeta": ent["zeta"], "alpha": ent["alpha"],
            "family": family, "tried": tried, "decay": float(sig.min()), "decay_states": sig.tolist(), "decay_required": req,
            "decay_met": bool(sig.min() >= req), "line_limit": line_limit(m)}


# ------------------------------------------------------------------ local synthesis by LMI (issue 14)
# Th:Local_CPL as a synthesis: the same dissipation inequality as LocalLMI (storage x~^T P x~,
# sector S-procedure on phi, L2 gain from (w_v, w_c) to x~), with K0 a decision variable through
# the change of variables Q = P^-1, Y = K Q (docs/theory.md §3.1b).
SYNTH_BANDWIDTH = 4.0  # closed-loop poles (mid-sector) in |s| <= 4 w0, w0 = 1/sqrt(L_t C_t) [-] ...
SYNTH_OMEGA_MAX = 800.0  # ... and |s| <= 800 rad/s [rad/s]: the controllers run at h = 1 ms (services),
# a loop faster than about 1/h is not realisable by the sampled law (the scan's paper design: 600 rad/s)
SYNTH_EPS = 1e-6  # strictness margin of the scaled LMIs
SYNTH_DELTAS = (1.0, 0.1, 0.01)  # disturbance weights tried in turn (see _synth_problem)


@dataclass
class LocalScaling:
    """Energy/time scaling of one DG (errata 10 applied to the synthesis): states
    x^ = T x~, T = diag(sqrt C_t, sqrt L_t, sqrt C_t w0), time t^ = w0 t, w0 = 1/sqrt(L_t C_t)
    [rad/s]; input u^ = sqrt(C_t) u [V sqrt(F)]; phi^ = sqrt(L_t) phi, w^ = [sqrt L_t w_v,
    sqrt C_t w_c]; sector slopes in units of Z0 = sqrt(L_t / C_t) [ohm].  In these units the
    open loop is [[-Y_A Z0, 1, 0], [-1, -R_t/Z0, 0], [1, 0, 0]], input e2, phi^ and w^ enter
    as e1 and [e1, e2]: every entry O(1) for any C_t, L_t (1e-4..1 F, 1e-5..1e-1 H)."""

    C: float
    L: float
    R: float
    Y_A: float

    @property
    def w0(self):
        return 1.0 / np.sqrt(self.L * self.C)

    @property
    def Z0(self):
        return np.sqrt(self.L / self.C)

    @property
    def T(self):
        return np.array([np.sqrt(self.C), np.sqrt(self.L), np.sqrt(self.C) * self.w0])

    def A(self) -> np.ndarray:
        return np.array([[-self.Y_A * self.Z0, 1.0, 0.0], [-1.0, -self.R / self.Z0, 0.0], [1.0, 0.0, 0.0]])

    def gain(self, Ks: np.ndarray) -> np.ndarray:
        """K0 [k_V, k_I, k_v] (V/V, V/A, V/(V s)) from the scaled gain K^ (u^ = K^ x^)."""
        return np.asarray(Ks, float).ravel() * self.T / np.sqrt(self.C)


def _synth_problem(sc: LocalScaling, a: float, b: float, s_vecs, bound: bool = True, disk: float | None = SYNTH_BANDWIDTH,
                   eps: float = SYNTH_EPS, delta: float = 1.0):
    """The scaled synthesis LMIs of one DG; returns (problem, Q, Yv, g2, ts, lam).

    Robust L2 (bounded-real lemma with the sector as a norm-bounded uncertainty): phi^ =
    c^ V^ + p, |p| <= r^ |V^|, c^ = Z0 (a+b)/2, r^ = Z0 (b-a)/2, A_c = A^ + c^ e1 e1^T,

        [[He(A_c Q + e2 Y) + lam e1 e1^T, E, r^ Q e1, Q],
         [E^T, -g2 I_2, 0, 0], [r^ e1^T Q, 0, -lam, 0], [Q, 0, 0, -I_3]]  <=  -eps I

    (congruence diag(Q, 1, I) and two Schur complements of the analysis LMI of LocalLMI with
    lam = 1/tau: exactly the same condition).  Gain bound (converter headroom h, window dV, dI):
    |K s_j| <= 1 for s_j = (dV, +-Z0 dI, 0)/h by [[t_j, Y], [Y^T, Q]] >= 0, Q >= t_j s_j s_j^T
    (Cauchy-Schwarz: (Y Q^-1 s)^2 <= (Y Q^-1 Y^T)(s^T Q^-1 s) <= t_j / t_j).  Bandwidth: the
    poles of A_c + e2 K^ in the disk |s^| <= disk: [[-disk Q, A_c Q + e2 Y], [*, -disk Q]] <= 0.
    Objective: minimise g2 (the scaled local L2 gain).

    delta (<= 1) weighs the disturbance, E -> delta E, with g2 = delta^2 g (g the variable): the
    L2 gain from w^ to x^ is still sqrt(g), but the storage may be scaled so that the ellipsoid of
    the gain bound is not held by the performance block (the bound is homogeneous of degree 0
    in (Q, Y), the block [Q, -I] is not).  delta -> 0 leaves robust stability + gain bound +
    bandwidth: the widest set of K the bound admits."""
    Q = cp.Variable((3, 3), symmetric=True)
    Yv = cp.Variable((1, 3))
    g2 = cp.Variable()
    A = sc.A()
    c, r = sc.Z0 * 0.5 * (a + b), sc.Z0 * 0.5 * (b - a)
    Ac = A + c * np.outer([1, 0, 0], [1, 0, 0])
    e1 = np.array([[1.0], [0.0], [0.0]])
    e2 = np.array([[0.0], [1.0], [0.0]])
    E = delta * np.hstack([e1, e2])
    AQ = Ac @ Q + e2 @ Yv
    He = AQ + AQ.T
    rob = r > 1e-12
    lam = cp.Variable() if rob else None
    top = He + (lam * (e1 @ e1.T) if rob else 0)
    rows = [[top, E] + ([r * (Q @ e1)] if rob else []) + [Q],
            [E.T, -(delta**2) * g2 * np.eye(2)] + ([np.zeros((2, 1))] if rob else []) + [np.zeros((2, 3))]]
    if rob:
        rows.append([r * (e1.T @ Q), np.zeros((1, 2)), cp.reshape(-lam, (1, 1), order="C"), np.zeros((1, 3))])
    rows.append([Q, np.zeros((3, 2))] + ([np.zeros((3, 1))] if rob else []) + [-np.eye(3)])
    M = cp.bmat(rows)
    n = M.shape[0]
    cons = [0.5 * (M + M.T) << -eps * np.eye(n), Q >> eps * np.eye(3)]
    if rob:
        cons.append(lam >= eps)
    ts = []
    if bound:
        for s in s_vecs:
            t = cp.Variable(nonneg=True)
            s = np.asarray(s, float).reshape(3, 1)
            G = cp.bmat([[cp.reshape(t, (1, 1), order="C"), Yv], [Yv.T, Q]])
            cons += [0.5 * (G + G.T) >> 0, Q - t * (s @ s.T) >> 0]
            ts.append(t)
    if disk is not None:
        D = cp.bmat([[-disk * Q, AQ], [AQ.T, -disk * Q]])
        cons.append(0.5 * (D + D.T) << 0)
    return cp.Problem(cp.Minimize(g2), cons), Q, Yv, g2, ts, lam


def _synth_solve(sc, a, b, s_vecs, **kw):
    """Solve the synthesis LMIs; ({K0, gamma_scaled, status, Q, lam}, status) or (None, status)."""
    prob, Q, Yv, g2, _, lam = _synth_problem(sc, a, b, s_vecs, **kw)
    st = solve(prob)
    if st.startswith("solver_error") or prob.status not in ("optimal", "optimal_inaccurate") or Q.value is None:
        return None, prob.status
    Qv = 0.5 * (Q.value + Q.value.T)
    if min_eig(Qv) <= 0:
        return None, "Q not positive definite"
    Ks = np.linalg.solve(Qv, Yv.value.ravel())  # K^ = Y Q^-1 (Q symmetric)
    if kw.get("bound", True) and max(abs(float(Ks @ np.asarray(v, float))) for v in s_vecs) > 1.0 + 1e-6:
        return None, "recovered gains outside the bound (inaccurate solve)"  # decided on K, not on the LMI
    lam_v = None if lam is None else float(lam.value)  # the S-procedure multiplier 1/tau^ (none when r^ = 0)
    return {"K0": sc.gain(Ks), "gamma_scaled": float(np.sqrt(max(g2.value, 0.0))), "status": prob.status,
            "Q": Qv, "lam": lam_v}, prob.status


def storage_certificate(m: NetworkedModel, i: int, K: np.ndarray, sc: LocalScaling, Qs: np.ndarray, lam, a: float,
                        b: float, lmi: "LocalLMI") -> dict | None:
    """The analysis certificate of LocalLMI (the same matrix, SymTerms of LocalLMI.terms) for
    gains K, built from the synthesis' storage instead of a solve, decided in numpy.

    The scaled inequality holds for V^ = x^T Q^-1 x^ with tau^ = 1/lam; in physical time and
    states it is d/dt(x~^T P1 x~) <= -|T x~|^2 + g |D_w w|^2 - tau^ L_t (r^2 V~^2 - p^2) with
    P1 = T Q^-1 T / w0 (x^ = T x~, d/dt = w0 d/dt^, p^2 r^ ... = L_t (r^2 V~^2 - p^2)).  The physical
    certificate takes P = c P1, tau = c tau^ L_t and the smallest gamma^2 for which the matrix is
    negative definite (Schur complement on the w block), c by a golden search in log c.
    Returns the LocalLMI result dict or None."""
    T = lmi.terms(m.A_hat_i(i, K), m.C_t[i], m.L_t[i], a, b)
    v = {k: s_.start for k, s_ in lmi.vars.slices.items()}
    Tv = sc.T
    P1 = (Tv[:, None] * np.linalg.inv(Qs) * Tv[None, :]) / sc.w0
    tau1 = (1.0 / lam if lam else 0.0) * sc.L

    def fill(c, g2):
        x = np.zeros(lmi.vars.size)
        P = c * P1
        x[v["P00"]], x[v["P01"]], x[v["P02"]] = P[0, 0], P[0, 1], P[0, 2]
        x[v["P11"]], x[v["P12"]], x[v["P22"]] = P[1, 1], P[1, 2], P[2, 2]
        x[v["tau"]], x[v["g2"]] = c * tau1, g2
        return x, P

    def g2_of(c):
        x, _ = fill(c, 0.0)
        F = T.evaluate(x)
        F11, F12, F22 = F[:4, :4], F[:4, 4:], F[4:, 4:]
        d = diag_scaling(F11)
        e11 = np.linalg.eigvalsh(F11 * d[:, None] * d[None, :])[-1]
        if not e11 < 0:
            return np.inf
        S = F22 - F12.T @ np.linalg.solve(F11, F12)
        return float(np.linalg.eigvalsh(S)[-1])

    lo, hi = np.log(1e-6), np.log(1e8)
    grid = np.linspace(lo, hi, 57)
    vals = [g2_of(np.exp(u)) for u in grid]
    k = int(np.argmin(vals))
    if not np.isfinite(vals[k]):
        return None
    a_, b_ = grid[max(k - 1, 0)], grid[min(k + 1, len(grid) - 1)]
    for _ in range(40):  # golden section on log c
        m1, m2 = a_ + 0.382 * (b_ - a_), a_ + 0.618 * (b_ - a_)
        if g2_of(np.exp(m1)) < g2_of(np.exp(m2)):
            b_ = m2
        else:
            a_ = m1
    c = float(np.exp(0.5 * (a_ + b_)))
    g2 = max(g2_of(c), 0.0) * (1 + 1e-6) + 1e-12
    x, P = fill(c, g2 * 1.01)
    F = T.evaluate(x)
    D = diag_scaling(F)
    eF = float(np.linalg.eigvalsh(F * D[:, None] * D[None, :])[-1])
    Dp = 1.0 / np.sqrt(np.abs(np.diag(P)))
    mP = min_eig(P * Dp[:, None] * Dp[None, :])
    if not (eF < 0 and mP > 0):
        return None
    return {"P": P, "gamma": float(np.sqrt(x[v["g2"]])), "tau": float(x[v["tau"]]), "max_eig_F": eF, "min_eig_P": mP,
            "from": "synthesis storage"}


def synthesize_dg(m: NetworkedModel, i: int, a: float, b: float, head: float, dV: float, dI: float,
                  lmi: "LocalLMI", name: str | None = None, disk: float = SYNTH_BANDWIDTH,
                  omega_max: float = SYNTH_OMEGA_MAX) -> dict:
    """K0 of DG i by the local synthesis LMI (:func:`_synth_problem`), re-checked independently:
    the exact gain bound |k_V| dV + |k_I| dI <= head [V] and the analysis certificate
    (:class:`LocalLMI`: its matrix re-evaluated in numpy, max eig < 0) of the recovered gains.

    a, b [S]: the sector of phi_i; head [V]: the converter headroom; dV [V], dI [A]: the
    window of the gain bound.  Returns {K0, local (the LocalLMI result), gamma_scaled, status};
    raises DesignError (stage 'local (synthesis)') naming the DG, the binding constraint and
    the nearest figures when no local controller exists (:func:`_no_local_controller`)."""
    sc = LocalScaling(float(m.C_t[i]), float(m.L_t[i]), float(m.R_t[i]), float(m.Y_A[i]))
    name = name or f"DG{i + 1}"
    if not head > 0:
        from .errormodel import DesignError
        raise DesignError("local (synthesis)", f"DG {name}: no converter headroom (min(u_s, V_dc - u_s) = {head:.4g} V)",
                          {"dg": name, "binding": "gain bound", "headroom_V": head})
    s_vecs = [np.array([dV, sgn * sc.Z0 * dI, 0.0]) / head for sgn in (1.0, -1.0)]
    disk = min(disk, omega_max / sc.w0)  # in units of w0
    r, status = None, "not solved"
    for delta in SYNTH_DELTAS:  # the plain objective first; smaller delta where the gain bound holds it
        r, status = _synth_solve(sc, a, b, s_vecs, disk=disk, delta=delta)
        if r is not None:
            r["delta"] = delta
            break
    if r is not None:
        K = r["K0"]
        used = abs(K[0]) * dV + abs(K[1]) * dI
        cert = lmi.solve(m.A_hat_i(i, K), m.C_t[i], m.L_t[i], a, b)
        if cert is None or not cert["max_eig_F"] < 0:  # the solve failed: the synthesis' own storage
            cert = storage_certificate(m, i, K, sc, r["Q"], r["lam"], a, b, lmi)
        if used <= head * (1 + 1e-9) and cert is not None and cert["max_eig_F"] < 0:
            return {"K0": K, "local": cert, "gamma_scaled": r["gamma_scaled"], "status": r["status"], "delta": r["delta"],
                    "gain_used_V": float(used), "headroom_V": float(head)}
        from .errormodel import DesignError
        raise DesignError("local (synthesis)", f"DG {name}: the synthesised gains K0 = {np.round(K, 5).tolist()} fail "
                          f"the independent re-check (gain bound {used:.4g} of {head:.4g} V; certificate "
                          f"{'none' if cert is None else 'max eig ' + format(cert['max_eig_F'], '.3e')})",
                          {"dg": name, "binding": "re-check", "K0": K.tolist(), "gain_used_V": float(used),
                           "headroom_V": float(head)})
    raise _no_local_controller(sc, a, b, s_vecs, head, dV, dI, name, status, disk)


def _no_local_controller(sc, a, b, s_vecs, head, dV, dI, name, status, disk):
    """The DesignError of a DG without a local controller: which constraint binds and the
    nearest figures.  Drop the gain bound: if then feasible, the gain bound binds (figures: the
    headroom the unbounded synthesis uses); else drop the bandwidth disk too: if feasible, the
    bandwidth binds; else the sector binds (figures: the largest certifiable fraction theta of
    the sector's half-width about its centre, by bisection)."""
    from .errormodel import DesignError
    near = {"dg": name, "synthesis_status": status, "sector_S": [float(a), float(b)], "headroom_V": float(head),
            "window_dV_V": float(dV), "window_dI_A": float(dI), "w0_rad_s": float(sc.w0), "Z0_ohm": float(sc.Z0)}
    d_min = SYNTH_DELTAS[-1]
    r, _ = _synth_solve(sc, a, b, s_vecs, bound=False, disk=disk, delta=d_min)
    if r is not None:
        # the smallest headroom (a factor beta of the available one) with which the synthesis
        # is feasible: bisection on beta in [1, 2^k] (s_j / beta)
        lo, hi = 1.0, None
        for k in range(1, 12):
            if _synth_solve(sc, a, b, [v / 2.0**k for v in s_vecs], disk=disk, delta=d_min)[0] is not None:
                hi = 2.0**k
                break
            lo = 2.0**k
        if hi is not None:
            for _ in range(6):
                mid = np.sqrt(lo * hi)
                if _synth_solve(sc, a, b, [v / mid for v in s_vecs], disk=disk, delta=d_min)[0] is not None:
                    hi = mid
                else:
                    lo = mid
        need = None if hi is None else float(hi * head)
        near.update(binding="gain bound", headroom_needed_V=need)
        return DesignError("local (synthesis)", f"DG {name}: no local controller within the gain bound "
                           f"|k_V| dV + |k_I| dI <= {head:.4g} V (dV = {dV:.4g} V, dI = {dI:.4g} A): the synthesis "
                           f"needs a headroom of {'more than 2048x' if need is None else format(need, '.4g') + ' V'} "
                           "(binding: gain bound)", near)
    r, _ = _synth_solve(sc, a, b, s_vecs, bound=False, disk=None, delta=d_min)
    if r is not None:
        near.update(binding="bandwidth", disk_rad_s=float(disk * sc.w0))
        return DesignError("local (synthesis)", f"DG {name}: no local controller with its poles in |s| <= "
                           f"{disk * sc.w0:.4g} rad/s (min(4 w0, {SYNTH_OMEGA_MAX:g} rad/s), w0 = {sc.w0:.4g} rad/s; "
                           "binding: bandwidth)", near)
    c, h = 0.5 * (a + b), 0.5 * (b - a)
    lo, hi = 0.0, 1.0
    if _synth_solve(sc, c, c, s_vecs, bound=False, disk=None, delta=d_min)[0] is None:
        lo = None
    else:
        for _ in range(8):
            mid = 0.5 * (lo + hi)
            if _synth_solve(sc, c - mid * h, c + mid * h, s_vecs, bound=False, disk=None, delta=d_min)[0] is None:
                hi = mid
            else:
                lo = mid
    near.update(binding="sector", sector_fraction_certifiable=lo)
    return DesignError("local (synthesis)", f"DG {name}: no local controller for the load sector [{a:.4g}, {b:.4g}] S "
                       f"(binding: sector; the largest certifiable fraction of its half-width is "
                       f"{'none' if lo is None else format(lo, '.3g')})", near)


def synthesize_gains(m: NetworkedModel, states, sector: Sector, heads: np.ndarray, dV: float, dI: np.ndarray,
                     lmi: "LocalLMI", names=None, decay_rate: float | None = None,
                     disk: float = SYNTH_BANDWIDTH) -> dict:
    """The local stage by synthesis, every DG (same keys as :func:`choose_gains`; omega, zeta,
    alpha None; method 'synthesis').  The networked decay of the result is reported against
    decay_rate [1/s] (a requirement the synthesis does not impose: decay_met records it)."""
    req = float(decay_rate) if decay_rate else 0.0
    K0, res, per = np.zeros((m.N, 3)), [], []
    for i in range(m.N):
        r = synthesize_dg(m, i, float(sector.a[i]), float(sector.b[i]), float(heads[i]), float(dV), float(dI[i]),
                          lmi, None if names is None else names[i], disk)
        K0[i] = r["K0"]
        res.append(r["local"])
        per.append({k: r[k] for k in ("gamma_scaled", "status", "delta", "gain_used_V", "headroom_V")})
    sig = network_decay(m, K0, states, sector.Y_A)
    return {"K0": K0, "local": res, "omega": None, "zeta": None, "alpha": None, "family": "synthesis",
            "method": "synthesis", "tried": per, "decay": float(sig.min()), "decay_states": sig.tolist(),
            "decay_required": req, "decay_met": bool(sig.min() >= req), "line_limit": line_limit(m)}
