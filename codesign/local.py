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

    def __init__(self, structure_P: str = "free", eps: float = 1e-6):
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
        if self.prob.status not in ("optimal",) or self.x.value is None:
            return None
        xv = self.x.value * vs
        P = np.array([[xv[v["P00"]], xv[v["P01"]], xv[v["P02"]]],
                      [xv[v["P01"]], xv[v["P11"]], xv[v["P12"]]],
                      [xv[v["P02"]], xv[v["P12"]], xv[v["P22"]]]])
        Fm = T.evaluate(xv, D)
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
