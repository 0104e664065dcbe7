"""The ``paper`` formulation: the paper's LMIs with the errata fixed.

Local (Th:Local_CPL / Th:LocalControllerDesign), DG error subsystem u~ -> x~ with the paper's
input convention x~' = A^_i x~ + e1 g_i + u~ (u~ in state-derivative units), IF-OFP(nu, rho):

    [[rho~ I + R~, R~, 0, 0], [R~, R~, P~, 0], [0, P~, -He(A P~ + B K~), -I + P~/2],
     [0, 0, -I + P~/2, -nu I]] > 0                                   (main LMI)
    [[2 P~ - R~, -lam~ e1 - c P~ e1, sqrt(-a b) P~ e1], [*, lam~, 0], [*, 0, lam~]] >= 0
                                                     (S-procedure, errata 4; last block if ab < 0)

with g's sector [a, b] = [alpha_i, beta_i] (1/s, errata 3: with 1/C_t, tight), c = (a+b)/2,
the Lm:InvSchur bound P~ R~^-1 P~ >= 2 P~ - R~ (sufficient), lam~ = 1/lam > 0.  K0 = K~ P~^-1.
Structure 'pi' (errata 5): P~_12 = P~_32 = 0 and K~_2 = 0, so K0 = [k_V, 0, k_v] exactly.

Lines: Lm:LineDissipativityStep at its maximum nu-bar = 0, rho-bar = R_l (errata 8 convention).
With nu-bar = 0 the (2, .) block row of W is X-bar^11_p [0 0 0 C 0 E-bar] = 0 and its
Schur contribution -p-bar nu-bar |C x + E-bar w|^2 vanishes, so that row is dropped: the
limit nu-bar -> 0- taken exactly instead of p-bar -> 1e7, nu-bar -> -1e-8 (errata 10).
The bilinear nu-bar_l rho~_i of Th:LocalControllerDesign (errata 6) does not arise: the
line indices are fixed before the DG stage, so every product with them is linear.

Global: W of Eq. globalcontrollertheorem with Q = X_p^11 K (only (2,2) entries, q_ij =
-p_i nu_i k_ij, Q_I P_n 1 = 0 by construction), S = 0 (errata 7): certified iff W > 0.
Phase 1 maximises t with D W D >= t I (bounded variables) -- its t* < 0 and the necessary
conditions at its solution are the "nearest numbers" of a failure.
"""

from __future__ import annotations

import time

import cvxpy as cp
import numpy as np

from .errormodel import DesignError, NetworkedModel, Sector
from .global_ import allowed_pairs, comm_costs
from .lines import line_indices
from .solve import solve
from .lmi import ParamLMI, SymTerms, VarIndex, diag_scaling, min_eig
from .problem import Formulation, Problem, Solution, link_list


# ------------------------------------------------------------------ local analysis (indices)
def ifofp_indices(Ah: np.ndarray, C: float, a: float, b: float, nu_floor: float | None = None):
    """IF-OFP(nu, rho) of x~' = Ah x~ + e1 g + u~, y = x~, g/V~ in [a/C, b/C]:
    maximise rho + nu subject to the dissipation LMI with the 4x4 S-procedure (errata 4).
    Returns (nu, rho); (nan, nan) if no index pair is certified."""
    aa, bb = a / C, b / C
    cc = 0.5 * (aa + bb)
    P = cp.Variable((3, 3), symmetric=True)
    tau = cp.Variable(nonneg=True)
    nu = cp.Variable()
    rho = cp.Variable()
    e1 = np.array([[1.0], [0.0], [0.0]])
    I3 = np.eye(3)
    M = cp.bmat([[P @ Ah + Ah.T @ P + rho * I3 - tau * aa * bb * (e1 @ e1.T), P @ e1 + tau * cc * e1, P - 0.5 * I3],
                 [(P @ e1 + tau * cc * e1).T, -tau * np.ones((1, 1)), np.zeros((1, 3))],
                 [P - 0.5 * I3, np.zeros((3, 1)), nu * I3]])
    cons = [0.5 * (M + M.T) << 0, P >> 1e-9 * I3, rho <= 1e3, nu >= -1e3]
    if nu_floor is not None:
        cons.append(nu >= nu_floor)
    pr = cp.Problem(cp.Maximize(rho + nu), cons)
    if solve(pr).startswith("solver_error"):
        return float("nan"), float("nan")
    if pr.status not in ("optimal", "optimal_inaccurate") or rho.value is None:
        return float("nan"), float("nan")
    return float(nu.value), float(rho.value)


# ------------------------------------------------------------------ local synthesis (Th:Local_CPL)
def local_synthesis(m: NetworkedModel, i: int, a: float, b: float, structure: str = "pi",
                    nu_min: float = -10.0):
    """Th:Local_CPL with the errata fixed (see module doc).  Returns dict or None."""
    A = m.A_i(i)
    B = m.B_i(i)
    C = m.C_t[i]
    aa, bb = a / C, b / C
    cc = 0.5 * (aa + bb)
    # scaled variables: P~ = S P^ S with S = diag(1/sqrt(C), 1/sqrt(L), 1/(sqrt(C) w0)) (errata 10)
    w0 = 1.0 / np.sqrt(m.L_t[i] * C)
    S = np.diag([1 / np.sqrt(C), 1 / np.sqrt(m.L_t[i]), 1 / (np.sqrt(C) * w0)])
    Ph = cp.Variable((3, 3), symmetric=True)
    Pt = S @ Ph @ S
    Kt = cp.Variable((1, 3))
    Rh = cp.Variable((3, 3), symmetric=True)
    Rt = S @ Rh @ S
    lam_s = float(S[0, 0] ** 2)  # lam~ is compared with P~_11 ~ 1/C (see the S-procedure block)
    lh = cp.Variable(nonneg=True)
    lam = lam_s * lh
    nu = cp.Variable()
    rt = cp.Variable(nonneg=True)  # rho~ = 1/rho
    I3 = np.eye(3)
    Z = np.zeros((3, 3))
    AP = A @ Pt + B @ Kt
    main = cp.bmat([[rt * I3 + Rt, Rt, Z, Z], [Rt, Rt, Pt, Z], [Z, Pt, -(AP + AP.T), -I3 + 0.5 * Pt],
                    [Z, Z, -I3 + 0.5 * Pt, -nu * I3]])
    e1 = np.array([[1.0], [0.0], [0.0]])
    col = -lam * e1 - cc * (Pt @ e1)
    if aa * bb < 0:
        sp_ = cp.bmat([[2 * Pt - Rt, col, np.sqrt(-aa * bb) * (Pt @ e1)],
                       [col.T, cp.reshape(lam, (1, 1), order="F"), np.zeros((1, 1))],
                       [np.sqrt(-aa * bb) * (Pt @ e1).T, np.zeros((1, 1)), cp.reshape(lam, (1, 1), order="F")]])
        nsp = 5
    else:
        sp_ = cp.bmat([[2 * Pt - Rt, col], [col.T, cp.reshape(lam, (1, 1), order="F")]])
        nsp = 4
    # congruence scaling (errata 10) from a reference point P^ = I, R^ = I, nu = -1, rho~ = 1
    Pr = S @ S
    Kr = np.zeros((1, 3))
    APr = A @ Pr
    d_main = np.concatenate([1.0 + np.diag(Pr), np.diag(Pr), np.maximum(np.abs(np.diag(APr + APr.T)), np.diag(Pr) * 1e-2
                             / np.sqrt(m.L_t[i] * C)), np.ones(3)])
    Dm = np.diag(1.0 / np.sqrt(d_main))
    d_sp = np.concatenate([np.diag(Pr), [lam_s], [lam_s]])[:nsp]
    Ds = np.diag(1.0 / np.sqrt(d_sp))
    cons = [Dm @ (0.5 * (main + main.T)) @ Dm >> 1e-7 * np.eye(12), Ds @ (0.5 * (sp_ + sp_.T)) @ Ds >> 0,
            Ph >> 1e-6 * I3, Rh >> 1e-9 * I3, lh >= 1e-9, nu >= nu_min, nu <= -1e-9, rt <= 1e3]
    if structure == "pi":
        cons += [Ph[0, 1] == 0, Ph[1, 2] == 0, Kt[0, 1] == 0]
    pr = cp.Problem(cp.Minimize(rt - 1e-2 * nu), cons)
    st = solve(pr)
    if st.startswith("solver_error"):
        return {"status": st}
    if pr.status not in ("optimal", "optimal_inaccurate") or Ph.value is None:
        return {"status": pr.status}
    Ptv = S @ Ph.value @ S
    K0 = (Kt.value @ np.linalg.inv(Ptv)).ravel()
    if structure == "pi":
        K0[1] = 0.0  # exactly zero by the structure (errata 5); numerically ~1e-12
    return {"status": pr.status, "K0": K0, "nu": float(nu.value), "rho": 1.0 / max(float(rt.value), 1e-12),
            "P": np.linalg.inv(Ptv)}


# ------------------------------------------------------------------ global W
class PaperW:
    """W of Eq. globalcontrollertheorem (row 2 dropped, nu-bar = 0), as DPP terms."""

    def __init__(self, N: int, nL: int, pairs):
        self.N, self.nL, self.pairs = N, nL, list(pairs)
        self.vars = VarIndex()
        for nm, n in (("p", N), ("pl", nL), ("q", len(self.pairs)), ("g2", 1)):
            self.vars.add(nm, n)
        n3, ns, nw = 3 * N, 3 * N + nL, 2 * N + nL
        # block offsets: [1] X11 (3N) | [3] I (ns) | [4] y (3N) | [5] ybar (L) | [6] w (nw)
        self.o1, self.o3 = 0, n3
        self.o4 = n3 + ns
        self.o5 = self.o4 + n3
        self.o6 = self.o5 + nL
        self.n = self.o6 + nw

    def terms(self, m: NetworkedModel, nu: np.ndarray, rho: np.ndarray, rho_l: np.ndarray) -> SymTerms:
        N, nL = self.N, self.nL
        T = SymTerms(self.n)
        vp, vpl, vq, vg = (self.vars[k].start for k in ("p", "pl", "q", "g2"))
        o1, o3, o4, o5, o6 = self.o1, self.o3, self.o4, self.o5, self.o6
        st = lambda i, c: c * N + i  # DG state index within a 3N block: c = 0 V, 1 I, 2 v
        for i in range(N):
            for c in range(3):
                T.sym(o1 + st(i, c), o1 + st(i, c), vp + i, -nu[i])  # X_p^11
                T.sym(o4 + st(i, c), o4 + st(i, c), vp + i, rho[i])  # -X_p^22
            for l in np.nonzero(m.B[i])[0]:
                Bil = m.B[i, l]
                T.sym(o1 + st(i, 0), o5 + l, vp + i, nu[i] * Bil / m.C_t[i])  # X_p^11 C-bar
                T.sym(o4 + st(i, 0), o5 + l, vp + i, Bil / (2 * m.C_t[i]))  # -X21 X11 C-bar
                T.sym(o4 + st(i, 0), o5 + l, vpl + l, -Bil / 2)  # -C^T X-bar11 X-bar12
            # X_p^11 E_c and -X21 X_p^11 E_c (w_v into V~ with 1/C, w_c into I~ with 1/L)
            T.sym(o1 + st(i, 0), o6 + i, vp + i, -nu[i] / m.C_t[i])
            T.sym(o1 + st(i, 1), o6 + N + i, vp + i, -nu[i] / m.L_t[i])
            T.sym(o4 + st(i, 0), o6 + i, vp + i, -1.0 / (2 * m.C_t[i]))
            T.sym(o4 + st(i, 1), o6 + N + i, vp + i, -1.0 / (2 * m.L_t[i]))
        # Q: (2,2) entries, Q_ij = -q_ij/(L_i P_nj), Q_ii = sum_j q_ij/(L_i P_ni)
        for t, (i, j) in enumerate(self.pairs):
            qi = 1.0 / (m.L_t[i] * m.P_n[i])
            qj = -1.0 / (m.L_t[i] * m.P_n[j])
            T.sym(o1 + st(i, 1), o4 + st(i, 1), vq + t, qi)
            T.sym(o1 + st(i, 1), o4 + st(j, 1), vq + t, qj)
            # -Q^T X12 - X21 Q = (Q + Q^T)/(2 nu) row-wise: entries (i,i) and (i,j) of Q / (2 nu_i)
            T.sym(o4 + st(i, 1), o4 + st(i, 1), vq + t, qi / nu[i])  # (Q/2nu + Q^T/2nu) diagonal = Q_ii/nu_i
            T.sym(o4 + st(i, 1), o4 + st(j, 1), vq + t, qj / (2 * nu[i]))
        for l in range(nL):
            T.sym(o5 + l, o5 + l, vpl + l, rho_l[l])  # -X-bar_p^22
            T.sym(o5 + l, o6 + 2 * N + l, vpl + l, -0.5)  # -X-bar21 X-bar11 E-bar
        for k in range(3 * N + nL):  # identity block and H_c, H-bar_c
            T.const(o3 + k, o3 + k, 1.0)
            T.const(o3 + k, (o4 + k) if k < 3 * N else (o5 + k - 3 * N), 1.0)
        for k in range(2 * N + nL):
            T.sym(o6 + k, o6 + k, vg, 1.0)
        return T


class Paper(Formulation):
    """The paper's formulation (module doc): local synthesis, lines, W.  It synthesises its
    own local gains (keeps_local_gains False: a re-design without lost links is a full
    design) and has no re-certification for new loads (recertifies False)."""

    name = "paper"
    default_structure = "pi"

    def __init__(self):
        self._cache = {}

    def solve(self, p: Problem, loc: dict | None = None) -> Solution:
        if loc is not None:
            raise self._cannot_keep()
        t0 = time.perf_counter()
        m = p.model
        o = p.options
        structure = self.structure(o)
        K0 = np.zeros((m.N, 3))
        nu = np.zeros(m.N)
        rho = np.zeros(m.N)
        for i in range(m.N):
            r = local_synthesis(m, i, p.sector.a[i], p.sector.b[i], structure)
            if r.get("K0") is None:
                raise DesignError("local (Th:Local_CPL)", f"DG {p.grid.dgs[i].name}: the local LMI is {r['status']}",
                                  {"dg": i, "sector": [float(p.sector.a[i]), float(p.sector.b[i])]})
            K0[i] = r["K0"]
            # the indices are re-derived by analysis for the recovered gains (a synthesis that
            # ended 'optimal_inaccurate' is never trusted): IF-OFP LMI with the 4x4 S-procedure
            nu[i], rho[i] = ifofp_indices(m.A_hat_i(i, K0[i]), m.C_t[i], p.sector.a[i], p.sector.b[i])
            if not (np.isfinite(nu[i]) and np.isfinite(rho[i]) and nu[i] < 0 and rho[i] > 0):
                raise DesignError("local (Th:Local_CPL, analysis of the recovered gains)",
                                  f"DG {p.grid.dgs[i].name}: K0 = {np.round(K0[i], 4).tolist()} has no IF-OFP(nu < 0, "
                                  f"rho > 0) certificate (nu = {nu[i]:.4g}, rho = {rho[i]:.4g}; synthesis status "
                                  f"{r['status']})", {"dg": i, "K0": K0[i].tolist()})
        t_loc = time.perf_counter() - t0
        nu_l, rho_l, _ = line_indices(m.R, m.L)
        pairs = allowed_pairs(m.N, p.grid.endpoints(), o.graph, p.forbidden)
        key = (m.N, m.nL, tuple(map(tuple, p.grid.endpoints())), o.graph, tuple(pairs))
        Wb = self._cache.get(key) or PaperW(m.N, m.nL, pairs)
        self._cache[key] = Wb
        T = Wb.terms(m, nu, rho, rho_l)
        V = Wb.vars
        vs = np.ones(V.size)
        vs[V["p"]] = o.p_dg
        vs[V["pl"]] = o.p_line
        rows = np.array([i for i, _ in pairs], int)
        vs[V["q"]] = o.p_dg * np.abs(nu[rows]) if len(rows) else 1.0
        vs[V["g2"]] = 100.0
        ref = vs.copy()
        ref[V["q"]] = 0.0
        D = diag_scaling(T.evaluate(ref))
        x = cp.Variable(V.size)
        Wp = ParamLMI(T, x, "Wpaper")
        Wp.set(D, vs)
        tvar = cp.Variable()
        gbar = 1000.0  # bound on gamma^2 (paper-benchmark.md)
        base = [x[V["p"]] >= 0, x[V["pl"]] >= 0, x[V["g2"]] * vs[V["g2"]][0] <= gbar,
                x[V["p"]] <= 1e4, x[V["pl"]] <= 1e4, cp.abs(x[V["q"]]) <= 1e4]
        ph1 = cp.Problem(cp.Maximize(tvar), [Wp.expr >> tvar * np.eye(T.n)] + base)
        st1 = solve(ph1, time_limit=30.0, chordal_decomposition_merge_method="parent_child")
        if st1.startswith("solver_error"):
            raise DesignError("global (W, phase 1)", st1)
        t1 = float(tvar.value) if tvar.value is not None else float("nan")
        xv1 = None if x.value is None else x.value * vs
        nearest = {"t_max_of_DWD": t1, "nu": nu.tolist(), "rho": rho.tolist(), "K0": K0.tolist()}
        if xv1 is not None:
            pp, ppl = xv1[V["p"]], xv1[V["pl"]]
            # necessary conditions (Lm:CodesignConditions) at the phase-1 point: the 2x2 minor
            # {X11 V_i, ybar_l}: pbar rho-bar (-p nu) > (p nu / C)^2; and p rho > 1 (z = x)
            ratios = []
            for l in range(m.nL):
                for i in np.nonzero(m.B[:, l])[0]:
                    lhs = ppl[l] * rho_l[l] * (-pp[i] * nu[i])
                    rhs = (pp[i] * nu[i] / m.C_t[i]) ** 2
                    ratios.append(float(rhs / lhs) if lhs > 0 else float("inf"))
            nearest.update({"p": pp.tolist(), "p_bar": ppl.tolist(),
                            "p_rho": (pp * rho).tolist(),
                            "line_minor_ratio_max": max(ratios) if ratios else None,
                            "R_l_C_t_min": float(min(m.R[l] * m.C_t[i] for l in range(m.nL) for i in np.nonzero(m.B[:, l])[0])),
                            "nu_abs_max": float(np.max(np.abs(nu)))})
        if not (t1 > 0):
            raise DesignError("global (W > 0, Th:CentralizedTopologyDesign)",
                              f"W cannot be made positive definite: max_t D W D >= t I gives t* = {t1:.4g} "
                              f"(phase 1 status {ph1.status})", nearest)
        # phase 2: cost with W > eps I
        cost = comm_costs(np.array([[d.position.x, d.position.y] for d in p.grid.dgs]), pairs,
                          p.grid.endpoints(), o.graph, o.soft_factor)
        eps = min(1e-6, 0.1 * t1)
        obj = x[V["g2"]] + o.mu_comm * cp.sum(cp.multiply(cost, cp.abs(x[V["q"]]))) / 100.0
        ph2 = cp.Problem(cp.Minimize(obj), [Wp.expr >> eps * np.eye(T.n)] + base)
        solve(ph2, time_limit=30.0, chordal_decomposition_merge_method="parent_child")
        if x.value is None:
            raise DesignError("global (phase 2)", f"status {ph2.status}", nearest)
        xv = x.value * vs
        Wm = T.evaluate(xv, D)
        k = np.zeros((m.N, m.N))
        for t, (i, j) in enumerate(pairs):
            k[i, j] = xv[V["q"]][t] / (-xv[V["p"]][i] * nu[i])
        links = link_list(k, o.link_tol)
        k_out = np.zeros_like(k)
        for i, j in links:
            k_out[i, j] = k[i, j]
        gamma = float(np.sqrt(max(xv[V["g2"]][0], 0.0)))

        def check(T=T, D=D, xv=xv):
            return min_eig(T.evaluate(xv, D)), float("nan")

        st = ph2.solver_stats
        return Solution(K0=K0, nu=nu, rho=rho, nu_line=nu_l, rho_line=rho_l, k=k_out, gamma=gamma, links=links,
                        W_min_eig=min_eig(Wm), slack_trace=0.0, status=ph2.status, check=check,
                        timing={"local_s": t_loc, "solver_s": float((ph1.solver_stats.solve_time or 0) + (st.solve_time or 0)),
                                "compile_s": float((ph1.compilation_time or 0) + (ph2.compilation_time or 0)),
                                "total_s": time.perf_counter() - t0},
                        extra={"phase1_t": t1, "structure": structure, "nearest": nearest,
                               "note": "pruned entries below link_tol are not re-certified in the paper formulation"
                               if not np.array_equal(k_out, k) else ""})
