"""Local stage: gains K_i0 per DG and the local storage (Th:Local_CPL, Th:LocalControllerDesign).

Gains are searched directly (errata 5): a family of candidates by pole placement of each
DG on its load (``structure='full'``: K0 = [k_V, k_I, k_v]) or of the paper's structure
(``structure='pi'``: K0 = [k_V, 0, k_v]), each candidate checked by an LMI certificate of
the DG with its load nonlinearity in the sector (S-procedure on [x~_i; phi_i], errata 4).
Gain bounds keep u inside [0, V_dc] over the voltage window (see :func:`gain_ok`).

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
from .solve import solve
from .lmi import ParamLMI, SymTerms, VarIndex, diag_scaling, min_eig


# ------------------------------------------------------------------ gains
def pole_placement(m: NetworkedModel, G: np.ndarray, omega: float, zeta: float,
                   structure: str = "full") -> np.ndarray:
    """K0 per DG placing the roots of DG i on conductance G_i [S] at -omega,
    -zeta omega +/- j omega sqrt(1 - zeta^2) (full), or for 'pi' (k_I = 0) the best
    two-parameter match: k_V, k_v from the s^1 and s^0 coefficients only (the s^2
    coefficient, the damping, cannot be moved without k_I: sum of the local poles
    = -(R_t/L_t + G/C_t))."""
    LC = m.L_t * m.C_t
    c2 = omega + 2 * zeta * omega
    c1 = omega**2 + 2 * zeta * omega**2
    c0 = omega**3
    if structure == "full":
        k_I = m.R_t + (m.L_t * G - LC * c2) / m.C_t
    elif structure == "pi":
        k_I = np.zeros_like(m.R_t)
    else:
        raise ValueError(f"structure = {structure!r}: expected 'full' or 'pi'")
    k_V = 1.0 + (m.R_t - k_I) * G - LC * c1
    k_v = -LC * c0
    return np.column_stack([k_V, k_I, k_v])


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
    """DPP problem for one DG (re-solved for every DG and every gain candidate)."""

    def __init__(self, structure_P: str = "free", eps: float = 1e-6):
        self.vars = VarIndex()
        for nm in ("P00", "P01", "P02", "P11", "P12", "P22", "tau", "g2"):
            self.vars.add(nm, 1)
        self.n = 6
        self.structure_P = structure_P
        self._terms_cache = None
        self.x = cp.Variable(self.vars.size)
        self.eps = eps
        self.prob = None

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
