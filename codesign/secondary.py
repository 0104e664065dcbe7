"""The secondary layer's stage: its gains kappa per grid and the certificate of the extended loop.

The law (issue 11 item 3; the contract shared with dcmg_model.local_law, Eq:secondary of
docs/theory.md), per DG i, secondary state delta_i [V], kappa_ij = kappa_ji >= 0
[V/s per A/kW] on the consensus links::

    d delta_i/dt = - sum_j kappa_ij (s_i - s_j),        s_i = I_ti / P_ni
    u_i     = u_s,i + k_V (V_i - V_r,i - delta_i) + k_I (I_ti - I_t,i) + k_v v_i + sum_j k_ij (s_i - s_j)
    dv_i/dt = V_i - V_r,i - delta_i

Extended error system (Eq:DG_error_dynamic and Eq:Line_error_dynamic of codesign/errormodel.py
plus the delta rows), state [V~, I~_t, v~, I~_l, delta~] (the order of
dcmg_model.model.StateIndex with S = N)::

    C_t dV~/dt    = -Y_A V~ + I~_t - (B I~_l)_i + phi_i(V~) + w_v
    L_t dI~_t/dt  = (k_V - 1) V~ - k_V delta~ + (k_I - R_t) I~_t + k_v v~ + (K_I I~_t)_i + w_c
    dv~/dt        = V~ - delta~
    L_l dI~_l/dt  = -R_l I~_l + (B^T V~)_l + w-bar_l
    d delta~/dt   = -Lap(kappa) diag(P_n)^-1 I~_t

**The conserved sum.**  1_c^T Lap(kappa) = 0 for the indicator 1_c of every connected component
c of the kappa graph (an isolated DG is a component of its own), so each sum_{i in c} delta_i is
conserved: the full linearisation has a zero eigenvalue per component, on the direction of
the conserved sum, and no certificate of asymptotic stability exists in full coordinates.
On the invariant subspace "every component sum = its initial value" the error is
delta~ = U xi with U (N x (N - n_c)) an orthonormal basis of the complement of the indicators
(:func:`reduction_basis`); the reduced coordinates [V~, I~_t, v~, I~_l, xi] hold the loop
exactly (A T = T A_r, T = blkdiag(I, U), because the delta rows lie in range(U)) and
|delta~| = |xi|.  Every equilibrium of one invariant subspace is certified by the same LMI.

**The certificate** (:class:`ExtendedLMI`): a dense quadratic storage V = x_r^T P x_r of the
reduced extended error system and the CPL part as the same sector-bounded nonlinearity phi_i in
[a_i, b_i] (Lm:sector_bounded, errata 3 and 4: the S-procedure on [V~_i; phi_i]) as the global
stage; certified iff W = -D F D re-evaluated in numpy from the returned numbers is positive
definite, P > 0, zero slack and the solver (Clarabel) status optimal.  The sector covers every
declared load state at its re-chosen reference AND at the equilibria of the extended loop with
the references held at those of any declared state (:func:`held_equilibrium`: V = V_r + delta,
exact sharing, component sums of delta 0), because the secondary layer moves the equilibrium
away from V_r.  Why dense and without the disturbance channels: see the class doc and
docs/theory.md section 12 (the H-inf norm of the extended loop is computed by codesign.verify).

**The gains** (:func:`choose_kappa`): kappa = c W over the designed consensus links (W the
symmetric link weights |k_ij|/max|k|); c from a scan of quasi-static loop rates c lambda_W: each
candidate must keep the linearised extended loop stable at every declared and held equilibrium,
in continuous time and sampled at the controllers' 1 ms (and 2 ms: a margin); the linearised loop
with the references held predicts the sharing spread 1 to 2 s after each load event; the
smallest c reaching the target (0.05 %) is certified first, then the larger, then the smaller
(without one reaching it, the best predicted first), and the first certified one is kept.  If no
candidate is certified, kappa = 0 and the reason is stated (an honest failure).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import cvxpy as cp
import msgspec
import numpy as np
import scipy.linalg as sl

from dcmg_model.network import arrays as grid_arrays
from dcmg_model.schema import Grid

from .errormodel import LoadState, NetworkedModel, Sector, consensus_matrix, linear_slope, tight_sector
from .lmi import min_eig
from .solve import solve

EPS = 1e-3  # LMI margin (scaled): F <= -EPS I, P >= EPS I
RICCATI_E = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7)  # the margins e I of the Riccati equation tried, largest first
# (a slow secondary mode, |Re| ~ 0.01 of the scaled loop, needs a small one: e I is an output too)
SLOPE_RTOL = 0.02  # predicted_spread: events whose CPL slopes agree within 2 % share one linearisation
SDP_MAX_DIM = 64  # the extended LMI's SDP is tried (after the Riccati route) up to this n + N (about N = 10)
KAPPA_TOL = 1e-12  # kappa_ij below this is no link


# ------------------------------------------------------------------ reduced coordinates
def check_kappa(kappa, N: int) -> np.ndarray:
    """kappa as a symmetric (N, N) array >= 0 with zero diagonal; a bad value is a ValueError
    naming it."""
    K = np.asarray(kappa, float)
    if K.shape != (N, N):
        raise ValueError(f"kappa: shape {K.shape}, expected ({N}, {N})")
    if not np.all(np.isfinite(K)):
        raise ValueError(f"kappa: entries must be finite, got {K[~np.isfinite(K)][:3].tolist()}")
    if np.any(K < 0):
        i, j = np.argwhere(K < 0)[0]
        raise ValueError(f"kappa[{i}][{j}] = {float(K[i, j])!r}: secondary gains must be >= 0 [V/s per A/kW]")
    if not np.allclose(K, K.T, rtol=1e-12, atol=0.0):
        i, j = np.argwhere(~np.isclose(K, K.T, rtol=1e-12, atol=0.0))[0]
        raise ValueError(f"kappa[{i}][{j}] = {float(K[i, j])!r} != kappa[{j}][{i}] = {float(K[j, i])!r}: "
                         "kappa must be symmetric")
    if np.any(np.diag(K) != 0):
        raise ValueError(f"kappa: non-zero diagonal {np.diag(K).tolist()}")
    return K.copy()


def consensus_components(kappa) -> list[list[int]]:
    """The connected components of the graph kappa_ij > 0 (isolated DGs are components of their own)."""
    from scipy.sparse.csgraph import connected_components
    K = np.asarray(kappa, float) > KAPPA_TOL
    _, lab = connected_components(K | K.T, directed=False)
    return [np.nonzero(lab == c)[0].tolist() for c in range(lab.max() + 1)]


def reduction_basis(kappa) -> np.ndarray:
    """U (N, N - n_c): an orthonormal basis of the vectors with zero sum on every component of
    the kappa graph (delta~ = U xi on the invariant subspace of the conserved sums)."""
    K = np.asarray(kappa, float)
    N = K.shape[0]
    E = np.zeros((N, 0))
    for comp in consensus_components(K):
        e = np.zeros((N, 1))
        e[comp, 0] = 1.0 / np.sqrt(len(comp))
        E = np.hstack([E, e])
    # complement of range(E) (orthonormal columns): the null space of E^T
    U = sl.null_space(E.T)
    return U.reshape(N, N - E.shape[1])


def laplacian(kappa) -> np.ndarray:
    K = np.asarray(kappa, float)
    return np.diag(K.sum(axis=1)) - K


# ------------------------------------------------------------------ the extended linear model
@dataclass
class ExtendedModel:
    """The linear part of the extended error system (module doc), full and reduced."""

    net: NetworkedModel
    K0: np.ndarray  # (N, 3)
    k: np.ndarray  # (N, N) consensus gains [V per A/kW]
    kappa: np.ndarray  # (N, N) secondary gains [V/s per A/kW]
    T_p: float = 0.0  # [s] proportional time: the reference shift is delta + T_p d delta/dt
    cache: dict | None = None  # shared by the candidates of a scan: the primary closed loop per slope
    U: np.ndarray = field(init=False)

    def __post_init__(self):
        N = self.net.N
        self.K0 = np.asarray(self.K0, float).reshape(N, 3)
        self.k = np.asarray(self.k, float)
        self.kappa = check_kappa(self.kappa, N)
        self.U = reduction_basis(self.kappa)

    @property
    def n_phys(self) -> int:
        return 3 * self.net.N + self.net.nL

    @property
    def r(self) -> int:
        return self.U.shape[1]

    def coupling(self) -> tuple[np.ndarray, np.ndarray]:
        """(B_delta (3N+L, N): delta into the physical rows, C_delta (N, 3N+L): d delta/dt)."""
        m, N = self.net, self.net.N
        Bd = np.zeros((self.n_phys, N))
        Bd[N + np.arange(N), np.arange(N)] = -self.K0[:, 0] / m.L_t  # -k_V delta / L_t
        Bd[2 * N + np.arange(N), np.arange(N)] = -1.0  # dv = V - V_r - delta
        Cd = np.zeros((N, self.n_phys))
        Cd[:, N:2 * N] = -laplacian(self.kappa) / m.P_n[None, :]  # -Lap(kappa) diag(P_n)^-1 I~
        return Bd, Cd

    def physical(self, slope=None) -> np.ndarray:
        """The physical block with the proportional part of the secondary layer: the integrator's
        reference shift delta~ + T_p C_delta x~ (Eq:secondary_pi)."""
        if self.cache is not None:
            key = None if slope is None else np.asarray(slope, float).tobytes()
            A = self.cache.get(key)
            if A is None:
                A = self.cache[key] = self.net.closed_loop(self.K0, self.k, slope)
        else:
            A = self.net.closed_loop(self.K0, self.k, slope)
        if self.T_p:  # the integrator rows: dv~/dt = V~ - delta~ - T_p d delta~/dt
            _, Cd = self.coupling()
            N = self.net.N
            A = A.copy()
            A[2 * N:3 * N, :] -= self.T_p * Cd
        return A

    def full(self, slope=None) -> np.ndarray:
        """The (4N+L)-square matrix in [V~, I~_t, v~, I~_l, delta~] (zero eigenvalue per component)."""
        A = self.physical(slope)
        Bd, Cd = self.coupling()
        N = self.net.N
        return np.block([[A, Bd], [Cd, np.zeros((N, N))]])

    def embedding(self) -> np.ndarray:
        """T = blkdiag(I_{3N+L}, U): x_full = T x_r."""
        return sl.block_diag(np.eye(self.n_phys), self.U)

    def reduced(self, slope=None) -> np.ndarray:
        """A_r = T^T A T on [V~, I~_t, v~, I~_l, xi] (exact: A T = T A_r)."""
        A = self.physical(slope)
        Bd, Cd = self.coupling()
        return np.block([[A, Bd @ self.U], [self.U.T @ Cd, np.zeros((self.r, self.r))]])

    def B_phi(self) -> np.ndarray:
        m = self.net
        B = np.zeros((self.n_phys + self.r, m.N))
        B[np.arange(m.N), np.arange(m.N)] = 1.0 / m.C_t
        return B

    def B_w(self) -> np.ndarray:
        return np.vstack([self.net.B_w(), np.zeros((self.r, self.net.B_w().shape[1]))])


def extended_model(grid: Grid, Y_A, K0, k, kappa, T_p: float = 0.0) -> ExtendedModel:
    return ExtendedModel(NetworkedModel.of(grid, Y_A), K0, k, kappa, T_p)


# ------------------------------------------------------------------ equilibria with references held
def held_equilibrium(grid: Grid, loads, V_r, u_s, I_t_ref, K0, k, kappa, closed=None, tol: float = 1e-10) -> dict:
    """The equilibrium of the extended loop for `loads` with the references (V_r, u_s, I_t_ref)
    held and every component sum of delta at 0: exact sharing s_i = s_c on every component c of
    the kappa graph, V = V_r + delta, KCL with the lines' steady currents.  Newton on
    [V (N), s_c per component of two or more DGs, I_t of an isolated DG (its V = V_r)].
    Returns dict V, I_t, v, I_l, delta, s (A/kW per DG), op (an OperatingPoint-like record)."""
    a = grid_arrays(grid)
    N, L = grid.N, grid.L
    cl = np.ones(L) if closed is None else np.asarray(closed, float)
    Lg = (a.B * (cl / a.R)) @ a.B.T
    V_r = np.asarray(V_r, float)
    comps = consensus_components(kappa)
    multi = [c for c in comps if len(c) >= 2]
    single = [c[0] for c in comps if len(c) == 1]
    nm, ns = len(multi), len(single)
    Mi = np.zeros((N, nm))  # I_t = P_n s_c on a component
    for c, comp in enumerate(multi):
        Mi[comp, c] = a.P_n[comp]
    Si = np.zeros((N, ns))
    for c, i in enumerate(single):
        Si[i, c] = 1.0
    I_guess = loads.current(V_r) + Lg @ V_r
    s0 = [I_guess[comp].sum() / a.P_n[comp].sum() for comp in multi]
    z = np.concatenate([V_r, s0, I_guess[single]])

    def F(z):
        V, y = z[:N], z[N:]
        I_t = Mi @ y[:nm] + Si @ y[nm:]
        kcl = I_t - loads.current(V) - Lg @ V
        sums = [np.sum(V[comp] - V_r[comp]) for comp in multi]
        fix = [V[i] - V_r[i] for i in single]
        return np.concatenate([kcl, sums, fix])

    def J(z):
        V = z[:N]
        dI = loads.Y - loads.P / V**2  # d I_L / dV
        top = np.hstack([-np.diag(dI) - Lg, Mi, Si])
        rows = [top]
        for comp in multi:
            r = np.zeros(N + nm + ns)
            r[comp] = 1.0
            rows.append(r[None, :])
        for i in single:
            r = np.zeros(N + nm + ns)
            r[i] = 1.0
            rows.append(r[None, :])
        return np.vstack(rows)

    for _ in range(50):
        f = F(z)
        if np.max(np.abs(f)) < tol * max(1.0, float(np.max(np.abs(I_guess)))):
            break
        z = z - np.linalg.solve(J(z), f)
    V, y = z[:N], z[N:]
    I_t = Mi @ y[:nm] + Si @ y[nm:]
    res = float(np.max(np.abs(F(z))))
    if not np.all(np.isfinite(z)) or res > 1e-6 or np.any(V <= 0):
        raise ValueError(f"held_equilibrium: no equilibrium of the extended loop found (residual {res:.3g} A)")
    K0 = np.asarray(K0, float).reshape(N, 3)
    u_G = consensus_matrix(k, a.P_n) @ I_t
    u_eq = V + a.R_t * I_t  # the filter at rest: u = V + R_t I_t
    v = (u_eq - np.asarray(u_s, float) - K0[:, 1] * (I_t - np.asarray(I_t_ref, float)) - u_G) / K0[:, 2]
    I_l = cl * (a.B.T @ V) / a.R
    return {"V": V, "I_t": I_t, "v": v, "I_l": I_l, "delta": V - V_r, "s": I_t / a.P_n, "residual_A": res}


def _state_at(ls: LoadState, V) -> LoadState:
    """A LoadState whose reference is the equilibrium voltage V (for the sector)."""
    return LoadState(t=ls.t, loads=ls.loads, op=dataclasses.replace(ls.op, V_r=np.asarray(V, float)))


def held_states(grid: Grid, states: list[LoadState], K0, k, kappa) -> tuple[list[LoadState], list[dict]]:
    """The equilibria of the extended loop for every (reference of declared state r, loads of
    declared state s): LoadStates whose op.V_r is the equilibrium voltage (for the sector and
    the linearisations), and a record per pair (r, s, max |delta| [V], in window)."""
    out, rec = [], []
    for ir, sr in enumerate(states):
        for is_, ss in enumerate(states):
            if ir == is_:
                out.append(ss)  # delta = 0: the operating point itself (exact sharing at V_r)
                continue
            e = held_equilibrium(grid, ss.loads, sr.op.V_r, sr.op.u_s, sr.op.I_t, K0, k, kappa, ss.op.closed)
            inside = bool(np.all(e["V"] >= grid.V_min) and np.all(e["V"] <= grid.V_max))
            rec.append({"ref": ir, "loads": is_, "max_abs_delta_V": float(np.abs(e["delta"]).max()),
                        "in_window": inside})
            if inside:
                out.append(_state_at(ss, e["V"]))
    return out, rec


def extended_sector(grid: Grid, states: list[LoadState], held: list[LoadState]) -> Sector:
    """The tight sector (Lm:sector_bounded) over the declared states at their references and at
    the held-reference equilibria (Y_A the design's: the smallest Z load of the declared states)."""
    s1 = tight_sector(grid, states)
    s2 = tight_sector(grid, held) if held else s1
    return Sector(a=np.minimum(s1.a, s2.a), b=np.maximum(s1.b, s2.b), Y_A=s1.Y_A)


# ------------------------------------------------------------------ the certificate of the extended loop
def quasi_static_map(model: ExtendedModel) -> np.ndarray:
    """M ((3N+L) x N): the equilibrium of the physical error loop for a constant delta~
    (A_phys M + B_delta = 0), local by construction: V~ = delta~, I~_l = R^-1 B^T delta~,
    I~_t = (Y_A + B R^-1 B^T) delta~ (KCL at rest), v~ = (delta~ - (k_I - R_t + K_I) I~_t) / k_v
    (the filter at rest, Eq:DG_error_dynamic)."""
    m, N = model.net, model.net.N
    Lg = (m.B / m.R[None, :]) @ m.B.T
    MI = np.diag(m.Y_A) + Lg
    KI = consensus_matrix(model.k, m.P_n)
    Mv = (np.eye(N) - (np.diag(model.K0[:, 1] - m.R_t) + KI) @ MI) / model.K0[:, 2][:, None]
    return np.vstack([np.eye(N), MI, Mv, (m.B.T / m.R[:, None])])


class ExtendedLMI:
    """The Lyapunov LMI of the reduced extended loop with the sector (module doc), for one grid,
    sector and kappa pattern (the basis U): a dense storage P of [x~, xi], multipliers tau_i:

        F = [[He(P A_r) + sum_i tau_i (-a_i b_i) e_i e_i^T, P B_phi + sum_i tau_i (a_i+b_i)/2 e_i f_i^T],
             [*, -diag(tau)]]  <=  -eps I,        P >= eps I

    (the S-procedure of the global stage, errata 4, on [V~_i; phi_i]).  One DPP problem: the
    scaled A_r is a Parameter, so every candidate magnitude re-solves without canonicalisation.

    Why dense and why without the disturbance channels: delta~ moves the physical equilibrium by
    M delta~ (:func:`quasi_static_map`: V_i, the lines at i, the currents of i and its
    neighbours), which a storage block-diagonal per DG cannot follow -- such an LMI (with the
    conserved sums moved to -mu, in the coordinates x~ - M delta~ too) was infeasible on `paper`
    for every magnitude tried (c = 0.01 to 100); a dense storage is.  Clarabel's interior-point
    cost grows with the cube of the dense cone (svec of the LMI: 4753 entries for a 10-DG grid
    with the channels w): with w one 10-DG solve took 170 s, without it 14 s (7 s for 8 DGs).  So
    this certificate is the stability of the nonlinear extended loop for every phi in the sector;
    its H-inf norm in the physical channels is computed exactly (Hamiltonian) by codesign.verify
    and reported next to the design's gamma.

    Scaling (errata 10): energy coordinates W = [sqrt C_t, sqrt L_t, sqrt C_t w_b, sqrt L_l, W_xi]
    with W_xi the mean energy norm of the response M e_i one volt of delta~ stands for, time
    t^ = w_b t (w_b = median 1/sqrt(L_t C_t)), D = [1/(W sqrt w_b), sqrt(C_t w_b)] on [x, phi]:
    the solved matrix is D F D with P~ = W^-1 P W^-1, tau~ = tau C_t w_b, every coefficient O(1)."""

    def __init__(self, model: ExtendedModel, sector: Sector, eps: float = EPS):
        m = model.net
        N, r = m.N, model.r
        self.model, self.sector, self.eps = model, sector, float(eps)
        self.U = model.U.copy()
        self.n = n = model.n_phys + r
        self.wb = wb = float(np.median(1.0 / np.sqrt(m.L_t * m.C_t)))
        Wp = np.concatenate([np.sqrt(m.C_t), np.sqrt(m.L_t), np.sqrt(m.C_t) * wb, np.sqrt(m.L)])
        Wd = float(np.mean(np.maximum(np.linalg.norm(Wp[:, None] * quasi_static_map(model), axis=0),
                                      np.sqrt(np.mean(m.C_t)))))
        self.W = W = np.concatenate([Wp, np.full(r, Wd)])
        self.Bp = W[:, None] * model.B_phi() * np.sqrt(m.C_t)[None, :]
        rr = 1.0 / (m.C_t * wb)  # dV / dphi of the congruence
        a, b = sector.a, sector.b
        self.c1, self.c2 = -a * b * rr**2, 0.5 * (a + b) * rr  # S_i on (V~_i, V~_i), (V~_i, phi_i)
        self.prob = None  # the SDP (built at its first use: _sdp)
        self.last: tuple[np.ndarray, np.ndarray] | None = None  # (P, tau) of the last certify
        self.n_solves = 0

    def _sdp(self):
        """The cvxpy problem (DPP: the scaled A_r a Parameter), built once."""
        if self.prob is None:
            n, N = self.n, self.model.net.N
            E = np.zeros((n, N))
            E[np.arange(N), np.arange(N)] = 1.0
            self.P = cp.Variable((n, n), symmetric=True)
            self.tau = cp.Variable(N, nonneg=True)
            self.A = cp.Parameter((n, n), name="A_r_scaled")
            PA = self.P @ self.A
            X = PA + PA.T + E @ cp.diag(cp.multiply(self.c1, self.tau)) @ E.T
            Xp = self.P @ self.Bp + E @ cp.diag(cp.multiply(self.c2, self.tau))
            Mx = cp.bmat([[X, Xp], [Xp.T, -cp.diag(self.tau)]])
            self.prob = cp.Problem(cp.Minimize(cp.sum(self.tau) * 0.0),
                                   [0.5 * (Mx + Mx.T) << -self.eps * np.eye(n + N), self.P >> self.eps * np.eye(n)])
        return self.prob

    def scaled_A(self, kappa, T_p: float = 0.0) -> np.ndarray:
        """W A_r W^-1 / w_b for kappa, T_p (kappa's consensus components must be this LMI's)."""
        mod = ExtendedModel(self.model.net, self.model.K0, self.model.k, kappa, T_p)
        if mod.r != self.U.shape[1] or not np.allclose(mod.U @ mod.U.T, self.U @ self.U.T, atol=1e-10):
            raise ValueError("ExtendedLMI: kappa's consensus components differ from this LMI's pattern")
        mod.U = self.U
        return (self.W[:, None] * mod.reduced() / self.W[None, :]) / self.wb

    def matrix(self, A: np.ndarray, P: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """D F D in numpy from the variable values (the re-check, no cvxpy)."""
        N = self.model.net.N
        X = P @ A
        X = X + X.T
        X[np.arange(N), np.arange(N)] += self.c1 * tau
        Xp = P @ self.Bp
        Xp[np.arange(N), np.arange(N)] += self.c2 * tau
        return np.block([[X, Xp], [Xp.T, -np.diag(tau)]])

    def certify(self, kappa, T_p: float = 0.0, method: str = "auto") -> dict:
        """The certificate for kappa, T_p.  Valid iff W = -D F D, re-evaluated in numpy from the
        returned P, tau, is positive definite and P > 0 (zero slack); how P, tau were found is
        recorded (`method`, `status`), the numpy check decides:

        * "riccati" (:meth:`riccati`): tau by D-scaling, P the stabilising solution of the
          Riccati equation the LMI is for that tau (KYP lemma); O(n^3), milliseconds at N = 16;
        * "sdp": the LMI solved by Clarabel (status optimal or optimal_inaccurate too); its
          dense cone costs O(svec(n + N)^3) per iteration (14 s at N = 10, minutes at 16);
        * "auto": riccati, then the SDP when riccati found none and n + N <= SDP_MAX_DIM."""
        if method not in ("auto", "riccati", "sdp"):
            raise ValueError(f"method = {method!r}: expected auto, riccati or sdp")
        t0 = time.perf_counter()
        A = self.scaled_A(kappa, T_p)
        dim = int(self.n + self.model.net.N)
        out = {"valid": False, "min_eig": None, "P_min_eig": None, "slack_trace": 0.0, "dim": dim,
               "reduced_states": int(self.n)}
        tries = []
        if method in ("auto", "riccati"):
            r = self.riccati(A)
            tries.append(r)
        if method == "sdp" or (method == "auto" and not tries[-1]["valid"] and dim <= SDP_MAX_DIM):
            tries.append(self._solve_sdp(A))
        best = next((r for r in tries if r["valid"]), tries[-1])
        P, tau = best.pop("P", None), best.pop("tau_arr", None)
        for r in tries:
            r.pop("P", None), r.pop("tau_arr", None)
        if P is not None:
            self.last = (P, tau)
        out.update(best)
        if len(tries) > 1:
            out["attempts"] = [{k: r[k] for k in ("method", "status", "valid", "min_eig")} for r in tries]
        if method == "auto" and not out["valid"] and dim > SDP_MAX_DIM:
            out["status"] += f"; the SDP not attempted (dimension {dim} > {SDP_MAX_DIM})"
        self.n_solves += 1
        out["solve_s"] = time.perf_counter() - t0
        return out

    def _check(self, A, P, tau, method: str, status: str, ok_status=True) -> dict:
        P = 0.5 * (P + P.T)
        tau = np.maximum(np.asarray(tau, float), 0.0)
        me, pe = min_eig(-self.matrix(A, P, tau)), min_eig(P)
        return {"method": method, "status": status, "min_eig": me, "P_min_eig": pe, "tau": tau.tolist(),
                "valid": bool(ok_status and me > 0 and pe > 0), "P": P, "tau_arr": tau}

    def _solve_sdp(self, A) -> dict:
        prob = self._sdp()
        self.A.value = A
        status = solve(prob, max_threads=1)
        if self.P.value is None or self.tau.value is None:
            return {"method": "sdp", "status": status, "valid": False, "min_eig": None, "P_min_eig": None}
        return self._check(A, self.P.value, self.tau.value, "sdp", status,
                           status in ("optimal", "optimal_inaccurate"))

    def center_loop(self, A) -> np.ndarray:
        """A~ = A + B_phi diag(c2) E^T: the loop with phi at the sector's centre slope (scaled);
        Hurwitz is necessary for any certificate (the LMI holds for every slope in the sector)."""
        N = self.model.net.N
        At = A.copy()
        At[:, :N] += self.Bp * self.c2[None, :]
        return At

    def riccati(self, A, iters: int = 6) -> dict:
        """P, tau of the LMI by its Riccati equation (module doc of the method: docs/theory.md
        section 12).  For a fixed tau > 0 the LMI F(P, tau) < 0 is, by its Schur complement in
        -diag(tau), the Riccati inequality  A~^T P + P A~ + P G P + Q~ < 0  with A~ =
        :meth:`center_loop`, G = B_phi diag(tau)^-1 B_phi^T, Q~ = E diag(tau (c1 + c2^2)) E^T >= 0;
        its stabilising solution with Q~ + e I (scipy's solve_continuous_are, r = -diag(tau); e
        from RICCATI_E, largest first)
        exists iff the scaled gain || diag(sqrt tau) T^(s) diag(1/sqrt tau) ||_inf < 1, T^ =
        diag(sqrt(c1 + c2^2)) E^T (sI - A~)^-1 B_phi (the bounded-real lemma: a multi-loop
        circle criterion).  tau: 1 first, then the diagonal scaling that minimises the peak of
        that gain over a frequency grid (Osborne balancing at the peak frequencies, `iters`
        rounds).  Each candidate is checked in numpy (:meth:`_check`); the first valid is kept."""
        N = self.model.net.N
        At = self.center_loop(A)
        lam = np.linalg.eigvals(At)
        if lam.real.max() >= 0:
            return {"method": "riccati", "status": "the loop at the sector's centre slope is not stable "
                    f"(max Re eig {lam.real.max():.3g} of the scaled loop)", "valid": False, "min_eig": None,
                    "P_min_eig": None}
        q = self.c1 + self.c2 ** 2  # >= 0: (a - b)^2 rr^2 / 4
        tau = np.ones(N)
        best = None
        status = "no tau found"
        That = self._gain(At, lam, np.sqrt(np.maximum(q, 0.0)))
        for it in range(iters + 1):
            peak = float(max(np.linalg.norm(np.sqrt(tau)[:, None] * T / np.sqrt(tau)[None, :], 2) for T in That))
            for e in RICCATI_E:
                try:
                    P = sl.solve_continuous_are(At, self.Bp, np.diag(np.concatenate([tau * q, np.zeros(self.n - N)]))
                                                + e * np.eye(self.n), -np.diag(tau))
                except (np.linalg.LinAlgError, ValueError) as ex:
                    status = f"riccati: {ex}"
                    continue
                if not np.all(np.isfinite(P)):
                    continue
                r = self._check(A, P, tau, "riccati", f"stabilising solution (tau round {it}, e = {e:g}, "
                                f"scaled peak gain {peak:.4g})")
                if r["valid"]:
                    return r
                if best is None or (r["min_eig"] or -np.inf) > (best["min_eig"] or -np.inf):
                    best = r
                status = f"riccati: no valid certificate (scaled peak gain {peak:.4g})"
            if it < iters:
                tau = self._balance(That, tau)
        if best is not None:
            best = dict(best, status=status, valid=False)
            return best
        return {"method": "riccati", "status": status, "valid": False, "min_eig": None, "P_min_eig": None}

    def _gain(self, At, lam, wq, n_w: int = 120) -> list[np.ndarray]:
        """T^(j w) = diag(wq) E^T (j w I - A~)^-1 B_phi on a log grid spanning A~'s eigenvalues (and w = 0)."""
        N = self.model.net.N
        mags = np.abs(lam)
        ws = np.concatenate([[0.0], np.geomspace(max(mags.min(), 1e-9) * 0.1, mags.max() * 10.0, n_w)])
        try:  # diagonalised once: T(j w) = C V diag(1 / (j w - lambda)) V^-1 B
            w_, V = np.linalg.eig(At)
            Vi = np.linalg.solve(V, self.Bp)
            CV = V[:N]
            if not np.all(np.isfinite(Vi)) or np.linalg.cond(V) > 1e10:
                V = None  # (nearly) defective: one solve per frequency
        except np.linalg.LinAlgError:
            V = None
        out = []
        for w in ws:
            if V is not None:
                T = (CV / (1j * w - w_)[None, :]) @ Vi
            else:
                T = np.linalg.solve(1j * w * np.eye(At.shape[0]) - At, self.Bp)[:N]
            out.append(wq[:, None] * T)
        return out

    @staticmethod
    def _balance(That, tau, top: int = 5, sweeps: int = 20) -> np.ndarray:
        """tau = d^2 with d the Osborne balancing of sum |T^|^2 over the `top` frequencies where
        the scaled gain peaks (the diagonal scaling that minimises its Frobenius norm there)."""
        d = np.sqrt(tau)
        gains = [np.linalg.norm(d[:, None] * T / d[None, :], 2) for T in That]
        idx = np.argsort(gains)[-top:]
        Mabs = sum(np.abs(That[i]) ** 2 for i in idx)
        Mabs = Mabs - np.diag(np.diag(Mabs))
        for _ in range(sweeps):
            for i in range(len(d)):
                c = float(np.sum(Mabs[:, i] * d ** 2) / d[i] ** 2)  # column i of D M D^-1 (squared scale)
                rw = float(np.sum(Mabs[i, :] / d ** 2) * d[i] ** 2)
                if c > 0 and rw > 0:
                    d[i] *= (c / rw) ** 0.25
        d /= np.exp(np.mean(np.log(d)))
        return d ** 2


# ------------------------------------------------------------------ sampled loop, sharing prediction
def sampled_radius(model: ExtendedModel, slope=None, h: float = 1e-3) -> float:
    """Spectral radius of the sampled extended loop on the invariant subspace: the plant
    [V, I_t, I_l] held-input exact (ZOH over h [s]), the law's v and delta by forward Euler
    (what dcmg_model.local_law.LocalLaw.step does at the control period h).  < 1: stable."""
    m, N, nL = model.net, model.net.N, model.net.nL
    Af = model.full(slope)
    ip = np.r_[0:2 * N, 3 * N:3 * N + nL]  # plant states in x
    il = np.r_[2 * N:3 * N, 3 * N + nL:4 * N + nL]  # law states (v, delta)
    Ku = np.zeros((N, Af.shape[0]))  # u = Ku x (deviations): the law's part of the I rows, times L_t
    Ku[:, :] = Af[N:2 * N, :] * m.L_t[:, None]
    Ku[np.arange(N), np.arange(N)] += 1.0  # remove the plant's own -V/L_t and -R_t I/L_t
    Ku[np.arange(N), N + np.arange(N)] += m.R_t
    App = Af[np.ix_(ip, ip)].copy()
    App[N:2 * N, :] = 0.0
    App[N:2 * N, :N] = -np.diag(1.0 / m.L_t)
    App[N:2 * N, N:2 * N] = -np.diag(m.R_t / m.L_t)
    Bu = np.zeros((ip.size, N))
    Bu[N + np.arange(N), np.arange(N)] = 1.0 / m.L_t
    n = ip.size
    key = ("zoh", h, None if slope is None else np.asarray(slope, float).tobytes())
    EM = model.cache.get(key) if model.cache is not None else None
    if EM is None:  # the plant's ZOH depends on the slope and h only (shared by the candidates)
        Mx = np.zeros((n + N, n + N))
        Mx[:n, :n] = App * h
        Mx[:n, n:] = Bu * h
        EM = sl.expm(Mx)
        if model.cache is not None:
            model.cache[key] = EM
    E, G = EM[:n, :n], EM[:n, n:]
    nx = Af.shape[0]
    Ad = np.zeros((nx, nx))
    Ad[np.ix_(ip, np.arange(nx))] = G @ Ku
    Ad[np.ix_(ip, ip)] += E
    Ad[np.ix_(il, np.arange(nx))] = h * Af[il, :]
    Ad[il, il] += 1.0
    T = model.embedding()
    return float(np.abs(np.linalg.eigvals(T.T @ Ad @ T)).max())


def _x_of(e: dict) -> np.ndarray:
    return np.concatenate([e["V"], e["I_t"], e["v"], e["I_l"], e["delta"]])


def event_responses(grid: Grid, p_states: list[LoadState], events, K0, k, kappa, Y_A) -> list[dict]:
    """For each load event (s0 -> s1) with the references held at the nominal operating point
    (p_states[0]): the held equilibria before and after, the initial error e0 = x(s0) - x(s1)
    and the slope at s1 (for the linearised response).  Independent of the magnitude of kappa."""
    ref = p_states[0].op
    out = []
    for s0, s1 in events:
        e0 = held_equilibrium(grid, s0.loads, ref.V_r, ref.u_s, ref.I_t, K0, k, kappa, s0.op.closed)
        e1 = held_equilibrium(grid, s1.loads, ref.V_r, ref.u_s, ref.I_t, K0, k, kappa, s1.op.closed)
        out.append({"x0": _x_of(e0) - _x_of(e1), "s1": e1["s"], "slope": linear_slope(s1.loads, e1["V"], Y_A),
                    "t": float(s1.t)})
    return out


def predicted_spread(model: ExtendedModel, responses: list[dict], window=(1.0, 2.0), n_t: int = 21) -> list[float]:
    """Per event: the largest sharing spread max_i |s_i - mean s| / mean s of the linearised
    extended loop (references held) over `window` [s after the event], within each consensus
    component of two or more DGs (what the secondary layer equalises; an isolated DG, e.g. an
    absent one, is not judged).  The events whose slopes agree within SLOPE_RTOL share one
    pair of matrix exponentials (the first one's slope: a prediction to rank the candidates,
    not a certificate; at N = 32 every probe event had a slope of its own, 35 exponentials of
    a 194-state loop per candidate)."""
    N = model.net.N
    P_n = model.net.P_n
    comps = [c for c in consensus_components(model.kappa) if len(c) >= 2]
    T = model.embedding()
    ts = np.linspace(window[0], window[1], n_t)
    out = [0.0] * len(responses)
    groups: list[tuple[np.ndarray, list[int]]] = []
    for n, r in enumerate(responses):
        for sl_, idx in groups:
            if np.allclose(sl_, r["slope"], rtol=SLOPE_RTOL, atol=0.0):
                idx.append(n)
                break
        else:
            groups.append((np.asarray(r["slope"]), [n]))
    for sl_, idx in groups:
        Ar = model.reduced(sl_)
        X0 = np.column_stack([T.T @ responses[n]["x0"] for n in idx])
        step = sl.expm(Ar * (ts[1] - ts[0])) if n_t > 1 else None
        m0 = ts[0] / (ts[1] - ts[0]) if n_t > 1 else 0.0
        if n_t > 1 and abs(m0 - round(m0)) < 1e-9 and round(m0) >= 1:  # e^{A t0} = step^m: one expm
            E = np.linalg.matrix_power(step, int(round(m0))) @ X0
        else:
            E = sl.expm(Ar * ts[0]) @ X0
        S1 = np.column_stack([responses[n]["s1"] for n in idx])
        worst = np.zeros(len(idx))
        for j in range(n_t):
            s_all = S1 + E[N:2 * N] / P_n[:, None]
            for comp in comps:
                s = s_all[comp]
                mean = np.mean(s, axis=0)
                ok = np.abs(mean) > 1e-12
                w = np.where(ok, np.max(np.abs(s - mean), axis=0) / np.where(ok, np.abs(mean), 1.0), 0.0)
                worst = np.maximum(worst, w)
            if step is not None and j < n_t - 1:
                E = step @ E
        for m, n in enumerate(idx):
            out[n] = float(worst[m])
    return out


def unique_slopes(slopes) -> list[np.ndarray]:
    """The distinct slope vectors (a held-reference pair often repeats one)."""
    out: list[np.ndarray] = []
    for s in slopes:
        if not any(np.allclose(s, u, rtol=1e-12, atol=1e-15) for u in out):
            out.append(np.asarray(s))
    return out


# ------------------------------------------------------------------ the gains and the stage
@dataclass
class StageOptions:
    """Options of the secondary stage (units in brackets)."""

    rates: tuple = tuple(np.geomspace(1.0, 1e6, 19))  # quasi-static loop rates c lambda_W tried [1/s]
    T_ps: tuple = (0.0, 0.03, 0.1, 0.3)  # proportional times T_p tried [s]
    window: tuple = (1.0, 2.0)  # [s after an event] where the predicted sharing spread is judged
    target: float = 0.0005  # predicted worst spread in the window to reach (a tenth of the paper's 0.5 %: the stage ends need 0.1 %)
    probe: float = 0.25  # the probe events: one DG's load current stepped by this fraction (constant current)
    h: float = 1e-3  # [s] control period of the controllers (forward Euler of v and delta)
    h_margin: float = 2.0  # the sampled loop must be stable at h_margin * h too (timing margin; see margin_factor)
    refine: int = 3  # bisection steps towards the largest admissible magnitude, per T_p
    max_certify: int = 4  # certification attempts
    max_N: int = 64  # larger grids: not attempted (the dense Riccati and the scan grow as N^3; stated as the reason)
    # the execution (codesign.problem.Options.execution): 'networked' - the sampled check above at h;
    # 'converter' - the lifted loop of codesign.sampled at T_s = h, M primary periods per period,
    # the set-point taken D primary periods late (default M: one period), and M later still as
    # the margin (a set-point one more period late)
    execution: str = "networked"
    M: int = 10
    D: int | None = None

    @classmethod
    def of(cls, options) -> "StageOptions":
        """The stage's options for a design's codesign.problem.Options (its execution and period)."""
        return cls(h=float(options.control_period), execution=options.execution, M=int(options.primary_steps))

    def timings(self):
        """(Timing, margin Timing) of the converter execution (codesign.sampled)."""
        from .sampled import Timing
        D = self.M if self.D is None else int(self.D)
        return Timing(float(self.h), int(self.M), D), Timing(float(self.h), int(self.M), D + int(self.M))


def link_weights(k, shape=None) -> tuple[np.ndarray, str]:
    """Symmetric link weights W (max 1) of the designed consensus links: |k_ij| symmetrised, or
    the topology shape when the certified k is 0 (its links then carry only the secondary
    layer); (W, where from)."""
    k = np.abs(np.asarray(k, float))
    Wm = np.maximum(k, k.T)
    np.fill_diagonal(Wm, 0.0)
    if Wm.max() > 0:
        return Wm / Wm.max(), "consensus links (|k_ij|)"
    if shape is not None:
        S = np.abs(np.asarray(shape, float))
        S = np.maximum(S, S.T)
        np.fill_diagonal(S, 0.0)
        if S.max() > 0:
            return S / S.max(), "topology shape (the certified k is 0)"
    return Wm, "none"


def natural_rate(net: NetworkedModel, W: np.ndarray) -> float:
    """lambda_W [1/s per (V/s per A/kW)]: the spectral radius of Lap(W) diag(P_n)^-1 (Y_A + B R^-1 B^T),
    the rate of the secondary loop per unit c when the primary loop holds V = V_r + delta."""
    Lg = (net.B / net.R[None, :]) @ net.B.T
    return float(np.abs(np.linalg.eigvals(laplacian(W) @ np.diag(1.0 / net.P_n) @ (np.diag(net.Y_A) + Lg))).max())


def max_real_eig(mod: ExtendedModel, slopes) -> float:
    """max Re eig of the reduced loop over `slopes`, up to the first unstable one (which decides)."""
    mx = -np.inf
    for x in slopes:
        mx = max(mx, float(np.linalg.eigvals(mod.reduced(x)).real.max()))
        if mx >= 0:
            break
    return mx


def loop_checks(mod: ExtendedModel, slopes, sub, h: float, m: float) -> tuple[float, float, float, bool]:
    """(max Re eig over `slopes`, sampled radius at h and at m h over `sub`, admissible): the
    checks every candidate gain passes (reduced loop stable, sampled loop stable at h and m h);
    the radii are not computed (inf) once an earlier check fails.  A filter before the
    certificate (which covers every slope of the sector, these included): the callers pass
    every held slope up to 12 of them, else the subset `sub`."""
    mx = max_real_eig(mod, slopes)
    rad = max(sampled_radius(mod, x, h) for x in sub) if mx < 0 else float("inf")
    rad2 = max(sampled_radius(mod, x, m * h) for x in sub) if rad < 1 else float("inf")
    return mx, rad, rad2, bool(mx < 0 and rad < 1.0 and rad2 < 1.0)


def converter_points(grid: Grid, states: list[LoadState]) -> list:
    """codesign.sampled PointModels at the (held) states - their op.V_r the equilibrium
    voltages, their lines - for the converter execution's check; the gains are set per
    candidate (each point's plant ZOH is computed once)."""
    from dcmg_model.events import PlantState

    from .sampled import PointModel
    a = grid_arrays(grid)
    out = []
    for s in states:
        st = PlantState.nominal(grid)
        st.loads = s.loads.copy()
        if getattr(s.op, "closed", None) is not None:
            st.closed = np.asarray(s.op.closed, bool).copy()
        out.append(PointModel(a, st, np.asarray(s.op.V_r, float), None, f"t = {s.t:g} s"))
    return out


def converter_radius(points, K0, k, kappa, T_p: float, P_n, tm) -> float:
    """The largest spectral radius over `points` of the converter execution's lifted loop
    (codesign.sampled.lifted at timing tm) with the local gains K0, consensus k, secondary
    kappa and T_p; stops at the first point >= 1."""
    from .sampled import LawGains, lifted
    g = LawGains.of_gains(K0, k, kappa, T_p, P_n)
    rho = 0.0
    for pm in points:
        pm.gains = g
        rho = max(rho, float(lifted(pm, tm).rho))
        if rho >= 1.0:
            break
    return rho


def converter_setup(grid: Grid, held: list[LoadState], K0, k, W, P_n, o: "StageOptions"):
    """(points, tm, tm2, r0) of the converter execution's check: the PointModels at the held
    states (a subset beyond 6), the timing and its margin timing (None when the primary loop
    alone, kappa = 0, is not stable at it: the margin is asked only of a loop that has it), and
    that primary loop's radius at the margin."""
    pts = converter_points(grid, held[:: max(1, len(held) // 6)])
    tm, tm2 = o.timings()
    r0 = converter_radius(pts, K0, k, 0.0 * W, 0.0, P_n, tm2)
    return pts, tm, (tm2 if r0 < 1.0 else None), r0


def converter_checks(mod: ExtendedModel, slopes, points, kappa, T_p: float, tm, tm2) -> tuple[float, float, float, bool]:
    """loop_checks for the converter execution: max Re eig of the reduced loop over `slopes`
    (continuous), then the lifted loop's radius at tm and, when tm2 is given, at tm2 (a
    set-point one period later) over `points`; inf once an earlier check fails."""
    mx = max_real_eig(mod, slopes)
    net = mod.net
    rad = converter_radius(points, mod.K0, mod.k, kappa, T_p, net.P_n, tm) if mx < 0 else float("inf")
    if tm2 is None:
        rad2 = rad
    else:
        rad2 = converter_radius(points, mod.K0, mod.k, kappa, T_p, net.P_n, tm2) if rad < 1 else float("inf")
    return mx, rad, rad2, bool(mx < 0 and rad < 1.0 and rad2 < 1.0)


def certificate_record(r: dict, lmi: "ExtendedLMI", W, sec: Sector) -> dict:
    """The artifact's certificate dict of a valid ExtendedLMI result `r`."""
    cert = {kk: r[kk] for kk in ("status", "min_eig", "P_min_eig", "slack_trace", "dim", "reduced_states")}
    cert.update(solver="CLARABEL" if r.get("method") == "sdp" else "riccati", method=r.get("method"),
                eps=lmi.eps, coordinates=coordinates_text(W),
                sector={"a": sec.a.tolist(), "b": sec.b.tolist(), "Y_A": sec.Y_A.tolist()},
                covers="the declared load states at their references and at the held-reference "
                       "equilibria of the extended loop (every pair reference state x load state)")
    return clean(cert)


def margin_factor(mod0: ExtendedModel, slopes, h: float, want: float, iters: int = 10) -> tuple[float, float]:
    """(m, f_c): the sampling-margin factor asked of the secondary layer and the primary loop's
    critical factor f_c (kappa = 0: the largest f <= 2 want found with spectral radius < 1 at
    f h, bisection).  m = min(want, 1 + (f_c - 1) / 2): the secondary layer must keep the loop
    stable at m h, i.e. it may not take more than half of the timing margin the primary loop
    has, and no more than `want` is asked (2 h: a late command held one more tick).  A primary
    loop unstable at h itself gives m = f_c = 1 (nothing more than h is asked)."""
    rad = lambda f: max(sampled_radius(mod0, x, f * h) for x in slopes)  # noqa: E731
    if rad(1.0) >= 1.0:
        return 1.0, 1.0
    lo, hi = 1.0, 2.0 * want
    if rad(hi) < 1.0:
        f_c = hi
    else:
        for _ in range(iters):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if rad(mid) < 1.0 else (lo, mid)
        f_c = lo
    return float(min(want, 1.0 + 0.5 * (f_c - 1.0))), float(f_c)


def probe_events(grid: Grid, states: list[LoadState], frac: float) -> list[tuple[LoadState, LoadState]]:
    """The probe events of the stage: from the nominal state, one DG's load current stepped up
    by `frac` of its nominal load current at V_r, as constant current, one event per DG.  The
    gains are chosen for any single load step, declared or not (the drills and a real grid
    have events no scenario names); only the loads and the topology of the events are read
    (:func:`event_responses`), so no operating point is computed for them."""
    nom = states[0]
    I0 = nom.loads.current(nom.op.V_r)
    out = []
    for i in range(grid.N):
        ld = nom.loads.copy()
        ld.I[i] += frac * abs(float(I0[i]))
        if I0[i] != 0.0:
            out.append((nom, LoadState(t=-2.0 - i, loads=ld, op=nom.op)))
    return out


def choose_kappa(grid: Grid, states: list[LoadState], sector: Sector, events, K0, k, shape=None,
                 opts: StageOptions | None = None):
    """The secondary gains kappa = c W and the proportional time T_p (module doc), every
    accepted candidate certified.  Returns the artifact's Secondary (codesign.artifact)."""
    from .artifact import Secondary
    o = opts or StageOptions()
    t0 = time.perf_counter()
    N = grid.N
    W, src = link_weights(k, shape)
    fig = {"links_from": src, "window_s": list(o.window), "h_s": o.h}

    def none(reason, **extra):
        fig.update(extra, time_s=time.perf_counter() - t0)
        return Secondary(kappa=np.zeros((N, N)).tolist(), c=0.0, certified=False, figures=clean(fig), reason=reason)

    if not W.any():
        return none("no consensus link to carry the secondary layer")
    if N > o.max_N:
        return none(f"N = {N} > {o.max_N}: the dense certificate of the extended loop is not attempted")
    evs = list(events or []) + probe_events(grid, states, o.probe)
    try:
        held, rec = held_states(grid, states, K0, k, W)
        out = [r for r in rec if not r["in_window"]]
        sec = extended_sector(grid, states, held)
        resp = event_responses(grid, states, evs, K0, k, W, sector.Y_A)
    except ValueError as e:
        return none(f"the extended loop has no equilibrium for a declared state: {e}")
    fig["held_equilibria"] = {"pairs": len(rec),
                              "max_abs_delta_V": max((r["max_abs_delta_V"] for r in rec), default=0.0),
                              "outside_window": out}
    fig["events"] = {"declared": len(events or []), "probe": len(evs) - len(events or []), "probe_frac": o.probe}
    net = NetworkedModel.of(grid, sec.Y_A)
    lam = natural_rate(net, W)
    fig["lambda_W"] = lam
    slopes = unique_slopes([linear_slope(s.loads, s.op.V_r, sec.Y_A) for s in held])
    sub = slopes[:: max(1, len(slopes) // 6)]
    scan = []
    cache: dict = {}
    mod0 = ExtendedModel(net, K0, k, 0.0 * W, 0.0, cache)
    conv = o.execution == "converter"
    if conv:  # the lifted loop of the converter execution
        pts, tm, tm2, r0 = converter_setup(grid, held, K0, k, W, net.P_n, o)
        fig["sampling_margin"] = {"execution": "converter", "timing": tm.describe(),
                                  "margin_delay_primary_periods": None if tm2 is None else tm2.D,
                                  "primary_radius_at_margin": r0}
    else:
        m, f_c = margin_factor(mod0, sub, o.h, o.h_margin)
        fig["sampling_margin"] = {"primary_critical_factor": f_c, "asked_factor": m}

    def row(rate, T_p):
        c = float(rate / lam)
        mod = ExtendedModel(net, K0, k, c * W, float(T_p), cache)
        chk = slopes if len(slopes) <= 12 else sub
        if conv:
            mx, rad, rad2, ok = converter_checks(mod, chk, pts, c * W, float(T_p), tm, tm2)
        else:
            mx, rad, rad2, ok = loop_checks(mod, chk, sub, o.h, m)
        return {"rate_1_s": float(rate), "c": c, "T_p": float(T_p), "max_real_eig": mx,
                "sampled_radius": rad, "sampled_radius_margin": rad2, "predicted_spread": None,
                "worst": float("inf"), "admissible": ok}

    def predict(r):
        """The row's predicted spreads (one matrix exponential per event slope: computed only
        for the candidates the order below reaches)."""
        if r["predicted_spread"] is None:
            mod = ExtendedModel(net, K0, k, r["c"] * W, r["T_p"], cache)
            r["predicted_spread"] = predicted_spread(mod, resp, o.window, 11)
            r["worst"] = max(r["predicted_spread"], default=float("inf"))
        return r

    for T_p in o.T_ps:
        last_ok = None
        for rate in o.rates:
            r = row(rate, T_p)
            scan.append(r)
            if r["admissible"]:
                last_ok = rate
            elif last_ok is not None and r["max_real_eig"] < 0:
                lo, hi = last_ok, rate  # refine towards the largest admissible magnitude
                for _ in range(o.refine):
                    mid = float(np.sqrt(lo * hi))
                    rm = row(mid, T_p)
                    scan.append(rm)
                    lo, hi = (mid, hi) if rm["admissible"] else (lo, mid)
                break  # larger magnitudes only go further out of the unit circle
    fig["scan"] = scan
    if not any(r["admissible"] for r in scan):
        if conv:
            return none("no magnitude keeps the linearised extended loop stable (continuous, and the converter "
                        f"execution's lifted loop at T_s = {tm.T_s:g} s, M = {tm.M}, set-point delay {tm.D}"
                        + ("" if tm2 is None else f" and {tm2.D}") + " primary periods)")
        return none("no magnitude keeps the linearised extended loop stable (continuous, sampled at h and "
                    f"{m:.3g} h)")
    lmi = ExtendedLMI(ExtendedModel(net, K0, k, W), sec)
    tried = []
    for cand in lazy_candidates(scan, o.target, predict):
        if len(tried) >= o.max_certify:
            break
        r = lmi.certify(cand["c"] * W, cand["T_p"])
        tried.append({"c": cand["c"], "T_p": cand["T_p"],
                      **{kk: r[kk] for kk in ("valid", "status", "min_eig", "P_min_eig", "solve_s")}})
        if r["valid"]:
            fig.update(tried=tried, chosen=cand, time_s=time.perf_counter() - t0)
            return Secondary(kappa=(cand["c"] * W).tolist(), c=float(cand["c"]), T_p=float(cand["T_p"]),
                             certified=True, certificate=certificate_record(r, lmi, W, sec), figures=clean(fig))
    fig["tried"] = tried
    return none(f"no candidate magnitude certified ({len(tried)} tried: {[t['status'] for t in tried]})")


def lazy_candidates(scan: list[dict], target: float, predict):
    """The candidates in the order of :func:`order_candidates`, their spreads predicted
    (`predict(row)`) only as far as the order is read: the admissible rows by (c, T_p) until
    the hits run out, the rest (every spread then needed) best predicted first."""
    adm = sorted((s for s in scan if s["admissible"]), key=lambda s: (s["c"], s["T_p"]))
    for s in adm:
        if predict(s)["worst"] <= target:
            yield s
    rest = [s for s in adm if s["worst"] > target]
    yield from sorted(rest, key=lambda s: (s["worst"], -s["c"]))


def order_candidates(scan: list[dict], target: float) -> list[dict]:
    """The admissible candidates in the order they are certified: those whose predicted worst
    spread reaches the target, the smallest integral gain c first (what drives the deltas
    during an electrical transient and integrates the sensor noise; then the smaller T_p),
    then the others, best predicted first."""
    adm = [s for s in scan if s["admissible"]]
    hit = sorted((s for s in adm if s["worst"] <= target), key=lambda s: (s["c"], s["T_p"]))
    rest = sorted((s for s in adm if s["worst"] > target), key=lambda s: (s["worst"], -s["c"]))
    return hit + rest


def clean(obj):
    """obj as plain JSON values (what a design file gives back: lists, floats, no numpy)."""
    import json

    def fin(o):
        if isinstance(o, float):
            return o if np.isfinite(o) else None  # a JSON file has no inf (msgspec writes null)
        if isinstance(o, dict):
            return {k: fin(v) for k, v in o.items()}
        if isinstance(o, list):
            return [fin(v) for v in o]
        return o
    return fin(json.loads(json.dumps(obj, default=lambda o: o.tolist() if hasattr(o, "tolist") else float(o))))


def coordinates_text(W) -> str:
    comps = consensus_components(W)
    return (f"reduced: delta~ = U xi, U an orthonormal basis of the zero-sum vectors of each of the "
            f"{len(comps)} consensus component(s) {comps}; the sum of delta on each is conserved")


def certify_kappa(grid: Grid, states: list[LoadState], K0, k, kappa, T_p: float = 0.0) -> dict:
    """The certificate of the extended loop for given gains (no search): the sector over the
    declared states and the held-reference equilibria, the LMI, its numpy re-check."""
    kappa = check_kappa(kappa, grid.N)
    held, _ = held_states(grid, states, K0, k, kappa)
    sec = extended_sector(grid, states, held)
    return ExtendedLMI(extended_model(grid, sec.Y_A, K0, k, kappa, T_p), sec).certify(kappa, T_p)


EARN_TRIES = 6  # larger admissible magnitudes tried (a nonlinear run each) before the layer is dropped
EARN_MAX_S = 60.0  # [s] the check runs on design scenarios: load events only, at most this long


def event_integrals(scenario, law) -> list[float]:
    """Per declared event (every stage after the first): the sharing-spread integral [s] of the
    nonlinear run of `scenario` under `law`, V_r re-chosen at every load event as the manager
    does (the figure of codesign.verify's consensus_earns_links_every_event)."""
    from dcmg_model.metrics import metrics
    from dcmg_model.simulate import ideal_redesign, simulate

    res = simulate(scenario, law, redesign=ideal_redesign)
    return [float(st["sharing_spread_integral"]) for st in metrics(res)["stages"][1:]]


def earned(design, scenario, p, s, tries: int = EARN_TRIES, base=None):
    """The secondary layer kept only where it earns its place: in the nonlinear run of the
    scenario's declared events the sharing-spread integral of every event is below that of no
    coordination (k = 0, no layer: `base`, computed if None) - what verify's
    consensus_earns_links_every_event checks of the whole law.  The stage (choose_kappa) takes
    the smallest magnitude c whose linear prediction 1-2 s after an event, references held,
    meets the target; the integrators of a slow layer keep what a transient put into them and
    give it back slowly, so on stiff families (lines with R/L ~ 1000-2500 1/s) that choice lost
    events against k = 0 where a larger c wins them (lv24 seed 1: c = 0.128 lost all four, c/2
    and c/4 lost more, 8 c won all four; docs/formulations.md).  So the scan's next admissible
    magnitudes (stable, sampled at h and the margin: the stage's own rule) are tried upwards,
    those at the chosen T_p first, then the other T_p's, each certified, up to `tries` runs; if
    none earns its place the layer is dropped (c = 0 and the reason with the figures: verify
    then fails secondary_layer_present, an honest failure).  Returns the new Secondary, or None when the design's layer earns its
    place as it is (or it has none, or the scenario no event).  It runs on design scenarios:
    load events only, at most EARN_MAX_S long (a drill's timeline of breakers and lines, or a
    30-min soak, is not one: None)."""
    from dcmg_model.schema import LoadEvent

    from .artifact import Secondary, k0_law, law_from_design
    sec = design.secondary
    evs = getattr(scenario, "events", None) or []
    if sec is None or not sec.c > 0 or not evs:
        return None
    if any(not isinstance(e, LoadEvent) for e in evs) or float(scenario.duration) > EARN_MAX_S:
        return None  # a drill's timeline (breakers, lines, a 30-min soak) is not a design scenario
    t0 = time.perf_counter()
    if base is None:
        base = event_integrals(scenario, k0_law(design))

    def losing(d):
        got = event_integrals(scenario, law_from_design(d))
        return got, [n for n, (a, b) in enumerate(zip(got, base)) if not a < b]

    got, bad = losing(design)
    trail = [{"c": sec.c, "T_p": sec.T_p, "integrals": got, "losing_events": bad}]
    if not bad:
        return None
    W = np.asarray(sec.kappa, float) / sec.c
    rows = {(float(r["c"]), float(r["T_p"])) for r in (sec.figures or {}).get("scan", [])
            if r.get("admissible") and float(r["c"]) > sec.c * (1 + 1e-9)}
    same = sorted(x for x in rows if abs(x[1] - sec.T_p) <= 1e-12)  # the same T_p upwards, then the others'
    up = same + sorted((x for x in rows if abs(x[1] - sec.T_p) > 1e-12), key=lambda x: (x[0], x[1]))

    def fig():
        return clean({**(sec.figures or {}), "earned": {"base_k0": base, "tried": trail, "time_s": time.perf_counter() - t0}})
    for c, T_p in up[:tries]:
        try:
            r = certify_kappa(p.grid, p.states, s.K0, s.k, c * W, T_p)
        except ValueError as e:
            r = {"valid": False, "status": f"no equilibrium: {e}"}
        if not r["valid"]:
            trail.append({"c": c, "T_p": T_p, "certified": False, "status": r.get("status")})
            continue
        cert = {**sec.certificate, **{kk: r[kk] for kk in ("status", "min_eig", "P_min_eig", "slack_trace") if kk in r}}
        cand = Secondary(kappa=(c * W).tolist(), c=c, T_p=T_p, certified=True, certificate=clean(cert))
        got, bad = losing(msgspec.structs.replace(design, secondary=cand))
        trail.append({"c": c, "T_p": T_p, "integrals": got, "losing_events": bad})
        if not bad:
            cand.figures = fig()
            return cand
    lost = trail[0]["losing_events"]
    return Secondary(kappa=np.zeros_like(W).tolist(), c=0.0, certified=False, figures=fig(),
                     reason=f"no secondary magnitude earns its place: c = {sec.c:.4g} and {len(trail) - 1} larger "
                            f"admissible ones left the sharing-spread integral of some event above no coordination "
                            f"(k = 0; c = {sec.c:.4g}: events {[n + 1 for n in lost]}); dropped")


def rescaled(p, s, prev, opts: StageOptions | None = None):
    """The previous design's magnitude c and T_p on the links of the new solution s
    (kappa = c W(s.k)): admissible as in the scan (stable, sampled at h and h_margin h) and
    certified, or None.  The manager's re-designs after a lost link or an absent DG
    (Designer.redesign_without) try it before a new scan: one LMI instead of the scan."""
    from .artifact import Secondary
    o = opts or StageOptions()
    t0 = time.perf_counter()
    W, src = link_weights(s.k, s.extra.get("shape"))
    if not W.any() or p.grid.N > o.max_N:
        return None
    kap = prev.c * W
    try:
        held, _ = held_states(p.grid, p.states, s.K0, s.k, kap)
    except ValueError:
        return None
    sec = extended_sector(p.grid, p.states, held)
    net = NetworkedModel.of(p.grid, sec.Y_A)
    cache: dict = {}
    slopes = unique_slopes([linear_slope(x.loads, x.op.V_r, sec.Y_A) for x in held])
    sub = slopes[:: max(1, len(slopes) // 6)]
    mod = ExtendedModel(net, s.K0, s.k, kap, prev.T_p, cache)
    if o.execution == "converter":
        pts, tm, tm2, _ = converter_setup(p.grid, held, s.K0, s.k, W, net.P_n, o)
        mx, rad, rad2, ok = converter_checks(mod, slopes if len(slopes) <= 12 else sub, pts, kap, prev.T_p, tm, tm2)
    else:
        m, _ = margin_factor(ExtendedModel(net, s.K0, s.k, 0.0 * W, 0.0, cache), sub, o.h, o.h_margin)
        mx, rad, rad2, ok = loop_checks(mod, slopes, sub, o.h, m)
    if not ok:
        return None
    lmi = ExtendedLMI(ExtendedModel(net, s.K0, s.k, W), sec)
    r = lmi.certify(kap, prev.T_p)
    if not r["valid"]:
        return None
    fig = {"links_from": src, "rescaled": {"c": prev.c, "T_p": prev.T_p}, "max_real_eig": mx,
           "sampled_radius": rad, "sampled_radius_margin": rad2, "time_s": time.perf_counter() - t0}
    return Secondary(kappa=kap.tolist(), c=float(prev.c), T_p=float(prev.T_p), certified=True,
                     certificate=certificate_record(r, lmi, W, sec), figures=clean(fig))


def stage(p, s, keep=None, opts: StageOptions | None = None, rescale=None):
    """The secondary stage of a design (codesign.pipeline.Designer): for Problem p and the
    global stage's Solution s, kappa chosen and certified (:func:`choose_kappa`); with `keep`
    (a previous Secondary, e.g. after a load change with the gains kept) its kappa is only
    re-certified for p (the links of s must still carry it); with `rescale` (the Secondary of
    the design a re-design starts from) its c and T_p on the new links (:func:`rescaled`);
    else, or when these are not certified, chosen anew."""
    from .artifact import Secondary
    opts = opts or StageOptions.of(p.options)
    if rescale is not None and rescale.c > 0 and rescale.certified:
        r = rescaled(p, s, rescale, opts)
        if r is not None:
            return r
    if keep is not None and keep.c > 0:
        kap = np.asarray(keep.kappa, float)
        W, _ = link_weights(s.k, s.extra.get("shape"))
        if kap.shape == (p.grid.N, p.grid.N) and not np.any((kap > 0) & (W == 0)):
            t0 = time.perf_counter()
            try:
                r = certify_kappa(p.grid, p.states, s.K0, s.k, kap, keep.T_p)
            except ValueError as e:
                r = {"valid": False, "status": f"no equilibrium: {e}"}
            fig = {**keep.figures, "kept": True, "time_s": time.perf_counter() - t0}
            if r["valid"]:
                cert = {**keep.certificate, **{kk: r[kk] for kk in ("status", "min_eig", "P_min_eig", "slack_trace")}}
                return Secondary(kappa=kap.tolist(), c=keep.c, T_p=keep.T_p, certified=True,
                                 certificate=clean(cert), figures=clean(fig))
    return choose_kappa(p.grid, p.states, p.sector, p.extra_events, s.K0, s.k, s.extra.get("shape"), opts)
