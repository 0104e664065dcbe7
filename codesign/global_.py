"""Global co-design LMIs (Th:CentralizedTopologyDesign): consensus gains k_ij and topology.

Two matrices, one per formulation, both built as :class:`codesign.lmi.SymTerms` whose
coefficients are cvxpy Parameters (DPP):

``robust`` -- the network dissipation inequality with a structured block-diagonal storage
    V = sum_i x~_i^T P_i x~_i + sum_l p-bar_l I~_l^2 and S-procedure multipliers tau_i:

        dV/dt + |z|^2 - gamma^2 |w|^2 + sum_i tau_i (phi_i - a_i V~_i)(b_i V~_i - phi_i) <= 0

    for all (x~, phi, w), i.e. F(vars) = He(P [A  B_phi  B_w]) + H^T H - gamma^2 I_w + S-proc
    <= -eps I.  The I_t-column of P_i is p_i c_i with c_i fixed by the local stage, the
    V~/v~ block of P_i is free (d11, d13, d33).  Then the consensus term enters as
    p_i k_ij = q_ij, so F is affine in (p, d, p-bar, q, tau, gamma^2): no Schur complement,
    no passivity index of any channel is needed (the supply rates are the storages' own).

``paper`` -- W of Eq. globalcontrollertheorem (Prop:synthesizeM with scalar IF-OFP indices),
    see :mod:`codesign.paper_global`.

Link recovery: a link j -> i exists where |k_ij| > LINK_TOL * max |k|.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np

from .errormodel import NetworkedModel, Sector, consensus_matrix
from .lmi import ParamLMI, SymTerms, VarIndex, diag_scaling
from .solve import cold, forget_solvers, solve

LINK_TOL = 1e-3  # a link exists where |k_ij| > LINK_TOL * max|k|


def check_forbidden(N: int, forbidden) -> tuple[tuple[int, int], ...]:
    """Normalise forbidden links ((i, j): DG i may not listen to DG j, 0-based) to a sorted
    tuple of int pairs; a pair out of range or with i == j is an error naming the value."""
    out = set()
    for pr in forbidden or ():
        try:
            i, j = (int(v) for v in pr)
        except (TypeError, ValueError):
            raise ValueError(f"forbidden_links: {pr!r} is not a pair (i, j) of DG indices") from None
        if not (0 <= i < N and 0 <= j < N) or i == j:
            raise ValueError(f"forbidden_links: ({i}, {j}) must be two different DG indices in 0..{N - 1}")
        out.add((i, j))
    return tuple(sorted(out))


def allowed_pairs(N: int, endpoints: list[tuple[int, int]], graph: str,
                  forbidden=()) -> list[tuple[int, int]]:
    """Ordered pairs (i, j), i != j, that may carry a link j -> i: every pair (soft) or the
    physical neighbours only (hard), minus the forbidden pairs ((i, j): DG i may not listen
    to DG j; a lost communication link)."""
    fb = set(check_forbidden(N, forbidden))
    if graph == "hard":
        nb = set()
        for a, b in endpoints:
            nb.add((a, b))
            nb.add((b, a))
        return sorted(nb - fb)
    if graph == "soft":
        return [(i, j) for i in range(N) for j in range(N) if i != j and (i, j) not in fb]
    raise ValueError(f"graph = {graph!r}: expected 'soft' or 'hard'")


def comm_costs(pos: np.ndarray, pairs, endpoints, graph: str, soft_factor: float = 4.0) -> np.ndarray:
    """c_ij from squared DG distances (normalised by the mean squared line length); under the
    soft constraint a pair that is not a physical line costs soft_factor times more."""
    d2 = np.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=-1)
    phys = {(a, b) for a, b in endpoints} | {(b, a) for a, b in endpoints}
    ref = np.mean([d2[a, b] for a, b in endpoints]) if endpoints else 1.0
    ref = ref if ref > 0 else 1.0
    c = np.array([d2[i, j] / ref for i, j in pairs])
    c = np.maximum(c, 1e-3)
    if graph == "soft":
        c = c * np.array([1.0 if (i, j) in phys else soft_factor for i, j in pairs])
    return c


@dataclass
class RobustData:
    """Numbers of the robust global LMI (all physical units, see errormodel)."""

    model: NetworkedModel
    sector: Sector
    K0: np.ndarray  # (N, 3)
    cI: np.ndarray  # (N, 3) I_t column of the local storage shape, c[:,1] = L_t/2
    pairs: list[tuple[int, int]]
    k_fixed: np.ndarray | None = None  # (N, N) consensus gains held fixed (analysis step)
    free_I_column: bool = False  # P_i e2 free too (only without consensus: analysis)
    w_share: float = 0.0  # weight of the current-sharing disagreement output [1/(A/kW)]
    # (N, N) bool: where k_fixed may be non-zero (the structure of the LMI; default k_fixed != 0).
    # Entries of the consensus term outside it are structurally absent, so the LMI stays as
    # sparse as the communication graph (chordal decomposition); k_fixed must vanish outside it.
    k_pattern: np.ndarray | None = None

    def pattern(self) -> np.ndarray | None:
        if self.k_fixed is None:
            return None
        k = np.asarray(self.k_fixed, float)
        pat = (k != 0) if self.k_pattern is None else np.asarray(self.k_pattern, bool).copy()
        np.fill_diagonal(pat, False)
        off = ~pat & (k != 0)
        np.fill_diagonal(off, False)
        if off.any():
            raise ValueError(f"k_fixed is non-zero outside k_pattern at {np.argwhere(off)[:3].tolist()}")
        return pat


@dataclass
class RobustLayout:
    N: int
    nL: int
    npair: int
    vars: VarIndex = field(default_factory=VarIndex)

    def __post_init__(self):
        N, nL = self.N, self.nL
        for name, n in (("p", N), ("d11", N), ("d13", N), ("d33", N), ("d12", N), ("d23", N),
                        ("pl", nL), ("q", self.npair), ("tau", N), ("g2", 1)):
            self.vars.add(name, n)

    # index of the quadratic-form vector xi = [V~, I~, v~, I~_l, phi, w_v, w_c, w_l]
    def iV(self, i): return i
    def iI(self, i): return self.N + i
    def iv(self, i): return 2 * self.N + i
    def il(self, l): return 3 * self.N + l
    def iphi(self, i): return 3 * self.N + self.nL + i
    def iwv(self, i): return 4 * self.N + self.nL + i
    def iwc(self, i): return 5 * self.N + self.nL + i
    def iwl(self, l): return 6 * self.N + self.nL + l

    @property
    def n(self): return 6 * self.N + 2 * self.nL

    @property
    def n_state(self): return 3 * self.N + self.nL


def robust_terms(d: RobustData, lay: RobustLayout) -> SymTerms:
    """The terms of F (see module doc); structure depends only on (N, L, B pattern, pairs)."""
    m, s = d.model, d.sector
    N, nL = m.N, m.nL
    T = SymTerms(lay.n)
    vp, v11, v13, v33 = (lay.vars[k].start for k in ("p", "d11", "d13", "d33"))
    v12, v23 = lay.vars["d12"].start, lay.vars["d23"].start
    vpl, vq, vtau, vg2 = (lay.vars[k].start for k in ("pl", "q", "tau", "g2"))
    pat = d.pattern()
    lines_at = [[] for _ in range(N)]
    for l in range(nL):
        for i in np.nonzero(m.B[:, l])[0]:
            lines_at[i].append(l)
    for i in range(N):
        C, L, R, P = m.C_t[i], m.L_t[i], m.R_t[i], m.P_n[i]
        kV, kI, kv = d.K0[i]
        c = d.cI[i]
        rows = (lay.iV(i), lay.iI(i), lay.iv(i))
        # P_i entries as (var, coef): rows/cols in (V, I, v)
        Pent = {
            (0, 0): [(v11 + i, 1.0)], (0, 1): [(vp + i, c[0])], (0, 2): [(v13 + i, 1.0)],
            (1, 1): [(vp + i, c[1])], (1, 2): [(vp + i, c[2])], (2, 2): [(v33 + i, 1.0)],
        }
        if d.free_I_column:  # analysis only (no consensus): the whole P_i is free
            Pent[(0, 1)] = [(v12 + i, 1.0)]
            Pent[(1, 2)] = [(v23 + i, 1.0)]
        Pfull = lambda r, mm: Pent[(r, mm)] if (r, mm) in Pent else Pent[(mm, r)]
        # rows of [A B_phi B_w] for DG i: state m -> list of (xi index, coefficient)
        Arow = {
            0: [(lay.iV(i), -s.Y_A[i] / C), (lay.iI(i), 1.0 / C), (lay.iphi(i), 1.0 / C),
                (lay.iwv(i), 1.0 / C)] + [(lay.il(l), -m.B[i, l] / C) for l in lines_at[i]],
            1: [(lay.iV(i), (kV - 1.0) / L), (lay.iI(i), (kI - R) / L), (lay.iv(i), kv / L),
                (lay.iwc(i), 1.0 / L)],
            2: [(lay.iV(i), 1.0)],
        }
        if d.k_fixed is not None:  # u_G = K_I I~ with the gains held fixed (only the pattern's links)
            KIrow = consensus_matrix(d.k_fixed, m.P_n)[i] / L
            Arow[1] = [(col, a + (KIrow[i] if col == lay.iI(i) else 0.0)) for col, a in Arow[1]]
            Arow[1] += [(lay.iI(j), KIrow[j]) for j in np.nonzero(pat[i])[0]]
        for r in range(3):
            for mm in range(3):
                for var, coef in Pfull(r, mm):
                    for col, a in Arow[mm]:
                        T.he(rows[r], col, var, coef * a)
        # S-procedure on [x~_i; phi_i] (errata 4): tau (phi - a V)(b V - phi)
        a_, b_ = s.a[i], s.b[i]
        T.sym(lay.iV(i), lay.iV(i), vtau + i, -a_ * b_)
        T.sym(lay.iV(i), lay.iphi(i), vtau + i, 0.5 * (a_ + b_))
        T.sym(lay.iphi(i), lay.iphi(i), vtau + i, -1.0)
    # consensus through q_ij = p_i k_ij: P_i e2 (1/L_i) sum_j k_ij (I~_i/P_i - I~_j/P_j)
    for t, (i, j) in enumerate(d.pairs):
        c = d.cI[i]
        rows = (lay.iV(i), lay.iI(i), lay.iv(i))
        for r in range(3):
            if c[r] != 0.0:
                T.he(rows[r], lay.iI(i), vq + t, c[r] / (m.L_t[i] * m.P_n[i]))
                T.he(rows[r], lay.iI(j), vq + t, -c[r] / (m.L_t[i] * m.P_n[j]))
    # lines: storage p-bar_l I~_l^2, L_l dI~_l = -R_l I~_l + B^T V~ + w_l  (errata 8)
    for l in range(nL):
        Ll = m.L[l]
        T.he(lay.il(l), lay.il(l), vpl + l, -m.R[l] / Ll)
        for i in np.nonzero(m.B[:, l])[0]:
            T.he(lay.il(l), lay.iV(i), vpl + l, m.B[i, l] / Ll)
        T.he(lay.il(l), lay.iwl(l), vpl + l, 1.0 / Ll)
    # performance |z|^2, z = all error states (+ optional weighted sharing disagreement)
    for k in range(lay.n_state):
        T.const(k, k, 1.0)
    if d.w_share > 0:
        Pi = np.eye(N) - np.ones((N, N)) / N
        Dm = np.diag(1.0 / m.P_n)
        Ms = d.w_share**2 * Dm @ Pi @ Dm
        for i in range(N):
            for j in range(i, N):
                T.const(lay.iI(i), lay.iI(j), Ms[i, j])
    # -gamma^2 |w|^2
    for k in range(2 * N + nL):
        T.sym(lay.iwv(0) + k, lay.iwv(0) + k, vg2, -1.0)
    return T


def storage_terms(d: RobustData, lay: RobustLayout, i: int) -> SymTerms:
    """P_i (3 x 3) as terms (for P_i > 0)."""
    vp, v11, v13, v33 = (lay.vars[k].start for k in ("p", "d11", "d13", "d33"))
    v12, v23 = lay.vars["d12"].start, lay.vars["d23"].start
    c = d.cI[i]
    T = SymTerms(3)
    T.sym(0, 0, v11 + i, 1.0)
    if d.free_I_column:
        T.sym(0, 1, v12 + i, 1.0)
        T.sym(1, 2, v23 + i, 1.0)
    else:
        T.sym(0, 1, vp + i, c[0])
        T.sym(1, 2, vp + i, c[2])
    T.sym(0, 2, v13 + i, 1.0)
    T.sym(1, 1, vp + i, c[1])
    T.sym(2, 2, v33 + i, 1.0)
    return T


# ------------------------------------------------------------------ robust global solver
class RobustGlobal:
    """The robust global stage's certificate as a DPP problem: the network dissipation LMI
    with k fixed and the whole block-diagonal storage free (``analysis``).  A synthesis form
    with q_ij = p_i k_ij free was tried and returned |k| ~ 1e-8 (docs/theory.md); k comes
    from the consensus line search instead.

    Problems are built once per consensus pattern (LMI structure); `_run` refills numbers only.
    """

    def __init__(self, model: NetworkedModel, pairs, eps: float = 1e-3):
        self.N, self.nL = model.N, model.nL
        self.pairs = list(pairs)
        self.eps = eps
        self.lay_a = RobustLayout(self.N, self.nL, 0)
        self._pa = {}  # analysis problems by consensus pattern (LMI structure)
        self.n_builds = 0

    def __getstate__(self):  # picklable: without Clarabel's warm-start objects
        forget_solvers(*(st["prob"] for st in self._pa.values()))
        return self.__dict__

    # -- build / refill
    def _build(self, T: SymTerms, Ps: list, lay: RobustLayout):
        x = cp.Variable(lay.vars.size)
        F = ParamLMI(T, x, "W")
        PL = [ParamLMI(t, x, f"P{i}") for i, t in enumerate(Ps)]
        V = lay.vars
        cons = [F.expr << -self.eps * np.eye(T.n)] + [P.expr >> self.eps * np.eye(3) for P in PL]
        cons += [x[V["tau"]] >= 0, x[V["pl"]] >= self.eps, x[V["p"]] >= self.eps]
        par = {"g2w": cp.Parameter(nonneg=True, name="g2w")}
        obj = par["g2w"] * x[V["g2"]][0]
        prob = cp.Problem(cp.Minimize(obj), cons)
        self.n_builds += 1
        return {"x": x, "F": F, "PL": PL, "prob": prob, "par": par, "lay": lay}

    @staticmethod
    def physical_scaling(d: RobustData, lay: RobustLayout, gamma_base: float):
        """Congruence D and variable scales vs of the per-unit, time-scaled problem (errata 10).

        Energy coordinates x^ = W x, W = [sqrt(C_t), sqrt(L_t), sqrt(C_t) w_b, sqrt(L_l)], time
        t^ = w_b t (w_b = median 1/sqrt(L_t C_t)), phi^ = phi / (sqrt(C_t) w_b), w^ = w gamma_base / sqrt(w_b):
        D = 1/(W sqrt(w_b)) on states, sqrt(C_t w_b) on phi, sqrt(w_b)/gamma_base... (see code);
        storages scale as W_a W_b, q like p, tau as 1/(C_t w_b), gamma^2 as gamma_base^2.
        Every coefficient of D F D is then O(1) whatever the grid's physical units."""
        m = d.model
        N, nL = m.N, m.nL
        wb = float(np.median(1.0 / np.sqrt(m.L_t * m.C_t)))
        Wv = np.concatenate([np.sqrt(m.C_t), np.sqrt(m.L_t), np.sqrt(m.C_t) * wb, np.sqrt(m.L)])
        D = np.empty(lay.n)
        D[: lay.n_state] = 1.0 / (Wv * np.sqrt(wb))
        D[lay.iphi(0): lay.iphi(0) + N] = np.sqrt(m.C_t * wb)
        D[lay.iwv(0):] = np.sqrt(wb) / gamma_base
        V = lay.vars
        vs = np.ones(V.size)
        WV, WI, Wi = np.sqrt(m.C_t), np.sqrt(m.L_t), np.sqrt(m.C_t) * wb
        vs[V["d11"]] = WV * WV
        vs[V["d13"]] = WV * Wi
        vs[V["d33"]] = Wi * Wi
        vs[V["d12"]] = WV * WI
        vs[V["d23"]] = WI * Wi
        vs[V["p"]] = 1.0
        vs[V["pl"]] = m.L
        vs[V["q"]] = 1.0
        vs[V["tau"]] = 1.0 / (m.C_t * wb)
        vs[V["g2"]] = gamma_base**2
        DP = [1.0 / np.array([WV[i], WI[i], Wi[i]]) for i in range(N)]
        return D, vs, DP

    def _run(self, which: str, d: RobustData, gamma_base: float, settings=None, time_limit=None,
             nonzero_only: bool = False):
        """One solve of the analysis problem (built on first use per LMI structure).
        settings: extra Clarabel settings (e.g. codesign.solve.FAST); time_limit [s] per attempt;
        nonzero_only: Clarabel gets the data without its explicit zeros (codesign.solve), for a
        problem built on a superset pattern (d.k_pattern wider than the support of k)."""
        if which != "analysis":
            raise ValueError(f"RobustGlobal._run({which!r}): only 'analysis' exists")
        lay = self.lay_a
        T = robust_terms(d, lay)
        Ps = [storage_terms(d, lay, i) for i in range(self.N)]
        pat = d.pattern()
        # one problem per structure and solver path (another solver would re-canonicalise)
        pkey = (None if pat is None else np.packbits(pat).tobytes(), bool(nonzero_only))
        store = self._pa.get(pkey)
        if store is None:
            store = self._build(T, Ps, lay)
            self._pa[pkey] = store
        D, vs, DP = self.physical_scaling(d, lay, gamma_base)
        store["F"].set(D, vs, T)
        for P, t, Dp in zip(store["PL"], Ps, DP):
            P.set(Dp, vs, t)
        store["par"]["g2w"].value = 1.0
        prob = store["prob"]
        kw = dict(settings or {})
        if time_limit is not None:
            kw["time_limit"] = float(time_limit)
        status = solve(prob, nonzero_only=nonzero_only, **kw)
        if status.startswith("solver_error"):
            return {"status": status, "x": None, "T": T, "D": D, "lay": lay, "Ps": Ps}
        xv = None if store["x"].value is None else store["x"].value * vs
        st = prob.solver_stats
        return {"status": prob.status, "x": xv, "T": T, "D": D, "lay": lay, "Ps": Ps,
                "solve_s": float(st.solve_time or 0.0), "setup_s": float(getattr(st, "setup_time", 0.0) or 0.0),
                "compile_s": float(prob.compilation_time or 0.0)}


# ------------------------------------------------------------------ consensus shape and magnitude
class ShapeSDP:
    """Communication topology with the least cost that keeps the consensus graph connected:

        min sum_{i<j} c_ij w_ij  s.t.  Lap(m * w) + M >= I  (algebraic connectivity >= 1),
        w_ij = w_ji >= 0, w_ij = 0 outside the candidate pairs (hard graph: physical lines).

    One DPP problem per set of candidate pairs (`pairs`, the grid's allowed pairs without any
    forbidden link); the costs c, the mask m (0 on a forbidden edge) and M are Parameters, so
    every forbidden-link pattern re-solves the same problem.  M = sum over the connected
    components of the allowed graph of 11^T/n_c (2 on a DG without any allowed edge): the
    block-diagonal form of the constraint Lap_c + 11^T/n_c >= I_c on each component with two
    or more DGs, so that, when the allowed graph falls apart (forbidden links, a DG with every
    link forbidden), the others keep a consensus.  Returns the symmetric weight matrix (max 1).
    The shape is symmetric, so an edge {i, j} is a candidate only if both (i, j) and (j, i)
    are, and a forbidden (i, j) removes the link in both directions."""

    def __init__(self, N: int, pairs):
        import scipy.sparse as sp
        ps = set(pairs)
        und = sorted({(min(i, j), max(i, j)) for i, j in ps if (j, i) in ps})
        self.N, self.und = N, und
        self.n_builds = 0
        if not und:  # no candidate edge: no consensus
            self.prob = None
            return
        self.w = cp.Variable(len(und), nonneg=True)
        self.c = cp.Parameter(len(und), nonneg=True)
        self.mask = cp.Parameter(len(und), nonneg=True)
        self.M = cp.Parameter((N, N), symmetric=True)
        rows, cols, vals = [], [], []
        for t, (i, j) in enumerate(und):
            for (r, c_, v) in ((i, i, 1.0), (j, j, 1.0), (i, j, -1.0), (j, i, -1.0)):
                rows.append(r * N + c_)
                cols.append(t)
                vals.append(v)
        S = sp.csc_matrix((vals, (rows, cols)), shape=(N * N, len(und)))
        Lap = cp.reshape(S @ cp.multiply(self.mask, self.w), (N, N), order="C")
        self.prob = cp.Problem(cp.Minimize(self.c @ self.w), [self.w <= 1e3, Lap + self.M >> np.eye(N)])
        self.n_builds = 1

    def __getstate__(self):  # picklable: without Clarabel's warm-start objects
        forget_solvers(self.prob)
        return self.__dict__

    def components(self, allowed: np.ndarray) -> list[list[int]]:
        """The connected components (two or more DGs) of the candidate edges where allowed."""
        import scipy.sparse as sp
        from scipy.sparse.csgraph import connected_components
        ii = np.array([i for (i, _), a in zip(self.und, allowed) if a], int)
        jj = np.array([j for (_, j), a in zip(self.und, allowed) if a], int)
        A = sp.coo_matrix((np.ones(len(ii)), (ii, jj)), shape=(self.N, self.N))
        _, lab = connected_components(A, directed=False)
        comps = [np.nonzero(lab == c)[0].tolist() for c in range(lab.max() + 1)]
        return [c for c in comps if len(c) >= 2]

    def solve(self, cost_und: np.ndarray, forbidden=()) -> np.ndarray:
        """The shape for the costs of the candidate edges (self.und), without the forbidden
        pairs ((i, j): the edge {i, j} is not used)."""
        W = np.zeros((self.N, self.N))
        fb = {(min(i, j), max(i, j)) for i, j in forbidden}
        allowed = np.array([e not in fb for e in self.und], bool)
        if self.prob is None or not allowed.any():
            return W
        M = 2.0 * np.eye(self.N)  # a DG without an allowed edge: 0 + 2 >= 1, strictly
        for comp in self.components(allowed):
            M[np.ix_(comp, comp)] = 1.0 / len(comp)
        self.c.value = np.asarray(cost_und, float)
        self.mask.value = allowed.astype(float)
        self.M.value = M
        solve(self.prob, nonzero_only=True)
        if self.w.value is None:  # e.g. the allowed graph is disconnected: no consensus
            return W
        for t, (i, j) in enumerate(self.und):
            if allowed[t]:
                W[i, j] = W[j, i] = max(float(self.w.value[t]), 0.0)
        mx = W.max()
        return W / mx if mx > 0 else W


def transient_costs(model: NetworkedModel, K0, k, events, Y_A, C_share=None):
    """Quadratic transient costs of the linearised closed loop for each load event (s0 -> s1):
    the free response e(t) of the error system at s1 from e(0) = x_eq,s0 - x_eq,s1 (V_r, u_s,
    I_t re-chosen at the event, integrators at 0); J_share = int |Pi I~_t/P_n|^2 dt, J_V = int |V~|^2 dt
    (Lyapunov Gramians).  Also the largest real part of the eigenvalues over the events."""
    import scipy.linalg as sl
    N = model.N
    Bw = model.B_w()
    n = 3 * N + model.nL
    Pi = np.eye(N) - np.ones((N, N)) / N
    Cs = np.zeros((N, n))
    Cs[:, N:2 * N] = Pi @ np.diag(1.0 / model.P_n)
    Cv = np.zeros((N, n))
    Cv[:, :N] = np.eye(N)
    out = []
    mx = -np.inf
    from .errormodel import linear_slope
    trsyl = sl.get_lapack_funcs("trsyl", (np.zeros((1, 1)),))
    for s0, s1 in events:
        A = model.closed_loop(K0, k, linear_slope(s1.loads, s1.op.V_r, Y_A))
        # one real Schur form A = Z T Z^T serves both the eigenvalues and the Lyapunov equation
        # (the Bartels-Stewart steps of scipy's solve_continuous_lyapunov, without a second
        # Schur/eigenvalue computation): in the standardised form a 2x2 block of a complex pair
        # has both diagonal entries equal to the pair's real part, so max Re eig = max diag T
        T, Z = sl.schur(A, output="real")
        ev_max = float(np.max(np.diag(T)))
        mx = max(mx, ev_max)
        if ev_max >= 0:
            out.append((np.inf, np.inf))
            continue
        # exact initial error of the event when V_r, u_s, I_t are re-chosen at it (the manager):
        # the state is at the old equilibrium, the integrator at 0, the law at the new point
        e0 = np.concatenate([s0.op.V_r - s1.op.V_r, s0.op.I_t - s1.op.I_t, np.zeros(N),
                             s0.op.I_line - s1.op.I_line])
        f = Z.T @ e0
        y, scale, info = trsyl(T, T, -np.outer(f, f), tranb="T")  # T y + y T^T = -f f^T
        y = y * scale  # Y = int e e^T dt = Z y Z^T
        CsZ, CvZ = Cs @ Z, Cv @ Z
        out.append((float(np.einsum("ij,jk,ik->", CsZ, y, CsZ)), float(np.einsum("ij,jk,ik->", CvZ, y, CvZ))))
    return out, mx


# ------------------------------------------------------------------ reported IF-OFP indices (DPP)
class IfofpDPP:
    """:func:`codesign.paper.ifofp_indices` (without nu_floor) as one DPP problem: built once,
    re-solved per DG with Ah, a/C, b/C as Parameters (no canonicalisation per DG).  The same
    LMI (IF-OFP dissipation with the 4x4 S-procedure, errata 4): maximise rho + nu s.t.

        [[He(P Ah) + rho I - tau aa bb e1 e1^T, P e1 + tau cc e1, P - I/2],
         [*, -tau, 0], [*, 0, nu I]] <= 0,  P >= 1e-9 I, rho <= 1e3, nu >= -1e3."""

    def __init__(self):
        import threading
        self.lock = threading.Lock()
        self.memo = {}
        self.Ah = cp.Parameter((3, 3), name="Ah")
        self.ab = cp.Parameter(name="aabb")
        self.cc = cp.Parameter(name="cc")
        self.P = P = cp.Variable((3, 3), symmetric=True)
        self.tau = tau = cp.Variable(nonneg=True)
        self.nu = nu = cp.Variable()
        self.rho = rho = cp.Variable()
        e1 = np.array([[1.0], [0.0], [0.0]])
        E11 = e1 @ e1.T
        I3 = np.eye(3)
        PA = P @ self.Ah
        top = PA + PA.T + rho * I3 - self.ab * tau * E11
        col = P @ e1 + self.cc * tau * e1
        M = cp.bmat([[top, col, P - 0.5 * I3],
                     [col.T, -tau * np.ones((1, 1)), np.zeros((1, 3))],
                     [P - 0.5 * I3, np.zeros((3, 1)), nu * I3]])
        self.prob = cp.Problem(cp.Maximize(rho + nu),
                               [0.5 * (M + M.T) << 0, P >> 1e-9 * I3, rho <= 1e3, nu >= -1e3])

    def __getstate__(self):  # picklable (a lock is not: a new lock in the copy; no solver objects)
        forget_solvers(self.prob)
        return {k: v for k, v in self.__dict__.items() if k != "lock"}

    def __setstate__(self, state):
        import threading
        self.__dict__.update(state)
        self.lock = threading.Lock()

    def __call__(self, Ah: np.ndarray, C: float, a: float, b: float) -> tuple[float, float]:
        Ah = np.asarray(Ah, float)
        key = (Ah.tobytes(), float(C), float(a), float(b), cold())  # exact inputs -> the same LMI, same answer
        with self.lock:
            if key in self.memo:
                return self.memo[key]
            out = self._solve(Ah, C, a, b)
            if len(self.memo) > 4096:
                self.memo.clear()
            self.memo[key] = out
            return out

    def _solve(self, Ah, C, a, b):
        aa, bb = a / C, b / C
        self.Ah.value = np.asarray(Ah, float)
        self.ab.value = float(aa * bb)
        self.cc.value = float(0.5 * (aa + bb))
        st = solve(self.prob)
        if st.startswith("solver_error") or st not in ("optimal", "optimal_inaccurate") or self.rho.value is None:
            return float("nan"), float("nan")
        return float(self.nu.value), float(self.rho.value)


