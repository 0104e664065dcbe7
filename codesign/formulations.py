"""Two formulations behind one interface: ``paper`` and ``robust``.

A formulation turns a :class:`Problem` (grid, declared load states, tight sector, options)
into a :class:`Solution` (K0, indices, k, gamma, the certificate matrix and its numbers) or
raises :class:`codesign.errormodel.DesignError` naming the stage that failed and the nearest
numbers.  Both are re-usable objects: the cvxpy problems are built on the first call and
later calls with the same topology only refill Parameters (DPP).

* ``robust`` (default structure 'full', K0 = [k_V, k_I, k_v]): local gains by a direct search
  (pole placement candidates, each certified by the local LMI of :mod:`codesign.local`,
  chosen by the decay rate of the networked closed loop, Options.decay_rate);
  global stage: least-cost connected topology (:class:`codesign.global_.ShapeSDP`), consensus
  magnitude from the load-event transients, then the certificate
  :class:`codesign.global_.RobustGlobal` (network dissipation inequality with structured
  block-diagonal storage) for exactly the delivered k.
* ``paper`` (default structure 'pi', K0 = [k_V, 0, k_v]): Th:Local_CPL / Th:LocalControllerDesign
  with the errata fixed, Lm:LineDissipativityStep, and W of Th:CentralizedTopologyDesign with
  scalar IF-OFP indices and S = 0 (see :mod:`codesign.paper`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dcmg_model.equilibrium import Loads
from dcmg_model.network import arrays
from dcmg_model.schema import Grid

from .errormodel import DesignError, LoadState, NetworkedModel, Sector
from .global_ import (LINK_TOL, IfofpDPP, RobustData, RobustGlobal, ShapeSDP, allowed_pairs, check_forbidden,
                      comm_costs, robust_terms,
                      storage_terms,
                      transient_costs)
from .lines import line_indices
from .lmi import min_eig
from .solve import FAST
from .local import LocalLMI, choose_gains, gain_ok, network_decay, pole_placement


@dataclass
class Options:
    graph: str = "soft"
    structure: str | None = None  # 'full' | 'pi' (default per formulation)
    w_share: float = 2.0  # weight of the sharing-disagreement output [1/(A/kW)] (robust)
    mu_comm: float = 1.0  # weight of the communication cost (relative to gamma^2)
    kmax: float = 2.0  # bound on |k_ij| [V per A/kW]
    soft_factor: float = 4.0  # cost factor of a non-physical link (soft graph)
    link_tol: float = LINK_TOL
    forbidden_links: tuple = ()  # ((i, j), ...): DG i may not listen to DG j (0-based; lost links)
    n_bisect: int = 1  # bisection steps on the consensus magnitude after a shrink (robust)
    n_shrink: int = 3  # certification attempts, the magnitude divided by 4 after each failure
    n_scan: int = 7  # magnitudes tried in the consensus line search (robust)
    # local pole-placement candidates (robust, codesign.local.choose_gains): each DG's roots at
    # -alpha omega, -zeta omega +/- j omega sqrt(1 - zeta^2); omega [rad/s], zeta, alpha [-]
    omegas: tuple = (150.0, 200.0, 250.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    zetas: tuple = (0.2, 0.3, 0.5, 0.7, 1.0)
    alphas: tuple = (0.1, 0.3, 1.0)
    gain_family: str = "matched"  # 'matched' (per unit of rating, local.matched_placement) | 'per_dg'
    # required decay rate [1/s] of the linearised networked closed loop at every declared load
    # state: max Re eig <= -decay_rate, with the local gains alone and with the consensus
    # (robust; None or 0: no requirement).  Bounded by the lines: no gains of this law beat
    # min_l R_l/L_l (about 1.7 1/s on the benchmark), see codesign.local.network_decay.
    decay_rate: float | None = 0.25
    p_dg: float = 0.1  # paper: p_i
    p_line: float = 0.01  # paper: p-bar_l


@dataclass
class Problem:
    grid: Grid
    states: list[LoadState]
    sector: Sector
    options: Options
    extra_events: list = field(default_factory=list)  # (LoadState, LoadState) pairs for the transient objective

    @property
    def model(self) -> NetworkedModel:
        return NetworkedModel.of(self.grid, self.sector.Y_A)


@dataclass
class Solution:
    K0: np.ndarray
    nu: np.ndarray
    rho: np.ndarray
    nu_line: np.ndarray
    rho_line: np.ndarray
    k: np.ndarray
    gamma: float
    links: list
    W_min_eig: float  # smallest eigenvalue of the certified matrix W = -(D F D) (scaled)
    slack_trace: float
    status: str
    check: callable = None  # re-evaluates W from the stored numbers (numpy)
    timing: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)


def _headroom_inputs(p: Problem):
    a = arrays(p.grid)
    u_s = np.array([s.op.u_s for s in p.states])
    I_t = np.array([s.op.I_t for s in p.states])
    dI = 0.5 * (I_t.max(axis=0) - I_t.min(axis=0))  # excursion about the mid-range operating point
    dI = np.maximum(dI, 0.05 * I_t.max(axis=0))
    V_r = np.array([s.op.V_r for s in p.states])
    dV = max(float(np.max(p.grid.V_max - V_r)), float(np.max(V_r - p.grid.V_min)))
    return u_s.min(axis=0), u_s.max(axis=0), a.V_dc, dV, dI


def _links(k: np.ndarray, tol: float) -> list:
    mx = float(np.max(np.abs(k))) if k.size else 0.0
    if mx == 0:
        return []
    return [[int(i), int(j)] for i, j in zip(*np.nonzero(np.abs(k) > tol * mx))]


# ====================================================================== robust
class Robust:
    name = "robust"

    def __init__(self):
        self._local = {}
        self._global = {}

    # ---------------- local stage
    def local(self, p: Problem):
        """Local stage: K0 by codesign.local.choose_gains -- pole-placement candidates within
        the converter headroom (gain_ok) and with the local certificate (Th:Local_CPL), chosen
        by the decay of the networked closed loop (p.options.decay_rate [1/s]) and, among
        those that meet it, the smallest local L2 gain."""
        m = p.model
        o = p.options
        structure = o.structure or "full"
        loc = self._local.setdefault(structure, LocalLMI())
        nom = Loads.nominal(p.grid)
        G = nom.Y - nom.P / p.grid.V_ref**2
        us_lo, us_hi, V_dc, dV, dI = _headroom_inputs(p)
        if structure == "pi":
            pats = [(om, ze, 1.0) for om in (20.0, 40.0, 60.0, 100.0) for ze in (0.3, 0.7)]
        else:
            pats = [(om, ze, al) for om in o.omegas for ze in o.zetas for al in o.alphas]
        if o.decay_rate is not None and not (np.isfinite(o.decay_rate) and o.decay_rate >= 0):
            raise ValueError(f"Options.decay_rate = {o.decay_rate!r} 1/s: expected a finite number >= 0 or None")

        def bound_ok(K0):
            return gain_ok(K0, us_lo, V_dc, dV, dI, share=1.0) & gain_ok(K0, V_dc - us_hi, V_dc, dV, dI, share=1.0)

        t0 = time.perf_counter()
        r = choose_gains(m, G, p.states, p.sector, pats, structure, bound_ok, o.decay_rate, loc, o.gain_family)
        r["time_s"] = time.perf_counter() - t0
        return r

    # ---------------- re-design after a load change (parameter-only)
    def recertify(self, p: Problem, prev: "Solution", force_solve: bool = True) -> Solution:
        """Keep the gains (K0, k) of `prev`, refill the cached analysis problem with the new
        load state's numbers (sector, Y_A, A_i: Parameters only, no canonicalisation) and solve
        it once.  Raises DesignError if the gains are not certified for the new loads."""
        t_all = time.perf_counter()
        m = p.model
        o = p.options
        key = (m.N, m.nL, tuple(map(tuple, p.grid.endpoints())), o.graph, check_forbidden(m.N, o.forbidden_links))
        if key not in self._global:
            raise DesignError("re-design", "no cached problem for this topology: run a full design first")
        G, _ = self._global[key]
        K0, k = prev.K0, prev.k
        c0 = np.column_stack([np.zeros(m.N), m.L_t / 2, np.zeros(m.N)])
        pat = prev.extra.get("k_pattern")
        d = RobustData(m, p.sector, K0, c0, [], w_share=0.0, k_fixed=k, free_I_column=True,
                       k_pattern=None if pat is None else np.asarray(pat, bool))
        gb = prev.extra.get("gamma_base", 10.0 * prev.gamma)
        V = G.lay_a.vars
        xprev = prev.extra.get("x_cert")
        if not force_solve and xprev is not None:
            # the previous storage may already certify the new loads: evaluate the new matrix at
            # the previous solution (numpy only, no solve); valid iff W > 0 and every P_i > 0
            T = robust_terms(d, G.lay_a)
            D, _, _ = G.physical_scaling(d, G.lay_a, gb)
            w = min_eig(-T.evaluate(xprev, D))
            Ps = [storage_terms(d, G.lay_a, i) for i in range(m.N)]
            pm = min(min_eig(t.evaluate(xprev)) for t in Ps)
            if w > 0 and pm > 0:
                def check(T=T, D=D, xv=xprev, Ps=Ps):
                    return min_eig(-T.evaluate(xv, D)), min(min_eig(t.evaluate(xv)) for t in Ps)
                return Solution(K0=K0, nu=prev.nu, rho=prev.rho, nu_line=prev.nu_line, rho_line=prev.rho_line, k=k,
                                gamma=prev.gamma, links=prev.links, W_min_eig=w, slack_trace=0.0, status=prev.status,
                                check=check, timing={"local_s": 0.0, "solver_s": 0.0, "compile_s": 0.0, "n_solves": 0,
                                                     "total_s": time.perf_counter() - t_all},
                                extra={**prev.extra, "P_min_eig": pm, "recertified": "previous storage (no solve)"})
        n_solves, solve_s, compile_s = 0, 0.0, 0.0
        for st in (FAST, None):  # the cheap attempt first; validity is decided below in numpy
            r = G._run("analysis", d, gb, settings=st)
            n_solves += 1
            solve_s += r.get("solve_s", 0.0)
            compile_s += r.get("compile_s", 0.0)
            if r["x"] is None or r["status"] not in ("optimal", "optimal_inaccurate"):
                continue
            T, D, xv = r["T"], r["D"], r["x"]
            w = min_eig(-T.evaluate(xv, D))
            pm = min(min_eig(t.evaluate(xv)) for t in r["Ps"])
            if w > 0 and pm > 0:
                break
        if r["x"] is None:
            raise DesignError("re-design (certificate)", f"status {r['status']}")
        T, D, xv = r["T"], r["D"], r["x"]
        w = min_eig(-T.evaluate(xv, D))
        pm = min(min_eig(t.evaluate(xv)) for t in r["Ps"])
        if not (w > 0 and pm > 0):
            raise DesignError("re-design (certificate)", f"the gains are not certified for the new loads: "
                              f"min eig W = {w:.3e}, min eig P = {pm:.3e}", {"W_min_eig": w})
        timing = {"local_s": 0.0, "solver_s": solve_s, "compile_s": compile_s,
                  "n_solves": n_solves, "total_s": time.perf_counter() - t_all}

        def check(T=T, D=D, xv=xv, Ps=r["Ps"]):
            return min_eig(-T.evaluate(xv, D)), min(min_eig(t.evaluate(xv)) for t in Ps)

        return Solution(K0=K0, nu=prev.nu, rho=prev.rho, nu_line=prev.nu_line, rho_line=prev.rho_line, k=k,
                        gamma=float(np.sqrt(xv[V["g2"]][0])), links=prev.links, W_min_eig=w, slack_trace=0.0,
                        status=r["status"], check=check, timing=timing,
                        extra={**prev.extra, "P_min_eig": pm, "recertified": True, "x_cert": xv})

    # ---------------- global stage
    def solve(self, p: Problem, events=None, loc=None) -> Solution:
        """events: load events (pairs of LoadStates) the transient objective uses (default:
        those of the problem, see codesign.errormodel.load_events).  loc: a local stage result
        to keep (same keys as :meth:`local`; e.g. codesign.pipeline.local_of_K0), else the
        local stage is run.  Links in p.options.forbidden_links are never used."""
        t_all = time.perf_counter()
        m = p.model
        o = p.options
        loc = self.local(p) if loc is None else loc
        K0 = loc["K0"]
        fb = check_forbidden(m.N, o.forbidden_links)
        pairs = allowed_pairs(m.N, p.grid.endpoints(), o.graph, fb)
        key = (m.N, m.nL, tuple(map(tuple, p.grid.endpoints())), o.graph, fb)
        if key not in self._global:
            self._global[key] = (RobustGlobal(m, pairs), ShapeSDP(m.N, pairs))
        G, shape = self._global[key]
        timing = {"local_s": loc["time_s"], "solver_s": 0.0, "compile_s": 0.0, "n_solves": 0}
        gamma_base = 10.0 * max(r["gamma"] for r in loc["local"])
        V = G.lay_a.vars
        c0 = np.column_stack([np.zeros(m.N), m.L_t / 2, np.zeros(m.N)])  # P_i[I,I] = p_i L_t/2

        def analysis(k):
            """Certificate for fixed gains: valid iff the re-evaluated W (numpy) is positive
            definite and every P_i > 0 -- the solver's status is recorded, not trusted.  A
            failed or inaccurate solve is retried with another conditioning scale."""
            # the LMI's structure is the support of k (every kappa * Wsh shares one; k = 0 is
            # block-sparse along the lines): one DPP problem per support, refilled per kappa
            d = RobustData(m, p.sector, K0, c0, [], w_share=0.0, k_fixed=k, free_I_column=True,
                           k_pattern=k != 0)
            r = None
            attempts = ((gamma_base, FAST), (gamma_base, None), (10 * gamma_base, None), (gamma_base / 10, None))
            for gb, st in attempts:
                r = G._run("analysis", d, gb, settings=st)
                timing["solver_s"] += r.get("solve_s", 0.0)
                timing["compile_s"] += r.get("compile_s", 0.0)
                timing["n_solves"] += 1
                ok = r["x"] is not None and r["status"] in ("optimal", "optimal_inaccurate")
                if ok:
                    W = -r["T"].evaluate(r["x"], r["D"])
                    Pm = min(min_eig(t.evaluate(r["x"])) for t in r["Ps"])
                    r["W_min"], r["P_min"] = min_eig(W), Pm
                    ok = r["W_min"] > 0 and Pm > 0
                if ok:
                    return True, r
                if st is FAST:  # the cheap attempt decides only a clean infeasibility; else the defaults
                    if r["status"] == "infeasible":
                        break
                    continue
                if not r["status"].startswith("solver_error") and (r["status"] != "optimal_inaccurate" or m.N > 12):
                    break  # a genuine answer (retries of an inaccurate solve only for small grids)
            return False, r

        # topology: least-cost connected consensus graph (communication cost from distances)
        und = shape.und
        pos = arrays(p.grid).pos
        c_und = comm_costs(pos, und, p.grid.endpoints(), o.graph, o.soft_factor)
        t0 = time.perf_counter()
        Wsh = shape.solve(c_und)
        timing["solver_s"] += time.perf_counter() - t0
        Wsh[Wsh < o.link_tol] = 0.0
        # magnitude: line search on the transient costs of the load events (linearised loop at
        # the state after each event, V_r re-chosen at it); the sign is found first from a
        # small step, then magnitudes up to the gain bound; every candidate must be stable at
        # every declared state and better than k = 0 at every event
        evs = events if events is not None else p.extra_events
        t0 = time.perf_counter()
        base, mx0 = transient_costs(m, K0, np.zeros((m.N, m.N)), evs, p.sector.Y_A)
        us_lo, us_hi, V_dc, dV, dI = _headroom_inputs(p)
        head = float(np.min(np.minimum(us_lo, V_dc - us_hi)))
        I_s = float(np.mean([s.op.I_s for s in p.states]))
        deg = Wsh.sum(axis=1).max() if Wsh.any() else 1.0
        kap_max = min(o.kmax, 0.25 * head / (deg * 0.2 * I_s))  # |u_G| <= 1/4 headroom at 20 % disagreement
        scan = []
        # decay requirement (Options.decay_rate [1/s], codesign.local.choose_gains): the consensus
        # may not make the networked loop slower than it, nor than the local gains alone where
        # those do not meet it
        sig_loc = loc.get("decay")
        if sig_loc is None:
            sig_loc = float(network_decay(m, K0, p.states, p.sector.Y_A).min())
        sig_floor = min(float(o.decay_rate or 0.0), float(sig_loc))

        def evaluate(kap):
            costs, mx = transient_costs(m, K0, kap * Wsh, evs, p.sector.Y_A)
            if mx >= 0 or not costs:
                scan.append({"kappa": float(kap), "stable": False})
                return None
            if mx > -sig_floor:
                scan.append({"kappa": float(kap), "max_real_eig": mx, "slower_than_required": True})
                return None
            rs = [c[0] / b_[0] for c, b_ in zip(costs, base) if b_[0] > 0]
            rv = [c[1] / b_[1] for c, b_ in zip(costs, base) if b_[1] > 0]
            J = float(np.mean(rs)) if rs else 1.0
            okk = bool(rs) and all(r < 1.0 for r in rs) and all(r <= 1.05 for r in rv)
            scan.append({"kappa": float(kap), "J_share_rel": J, "J_V_rel_max": max(rv) if rv else None,
                         "every_event_better": okk, "max_real_eig": mx})
            return J if okk else None

        best = (1.0, 0.0)
        if Wsh.any() and base:
            small = 0.01 * kap_max
            Jp, Jn = evaluate(small), evaluate(-small)
            sign = -1.0 if (Jn is not None and (Jp is None or Jn < Jp)) else 1.0
            for frac in np.geomspace(0.03, 1.0, o.n_scan):
                J = evaluate(sign * frac * kap_max)
                if J is not None and J < best[0]:
                    best = (J, sign * frac * kap_max)
            if best[1] == 0.0:
                for J, kap in ((Jp, small), (Jn, -small)):
                    if J is not None and J < best[0]:
                        best = (J, kap)
        timing["scan_s"] = time.perf_counter() - t0
        kap = best[1]
        hist = {"scan": scan, "kappa": kap, "kappa_max": kap_max, "decay_floor": sig_floor}
        r_fin, k = None, np.zeros((m.N, m.N))
        if kap != 0.0:
            hi = None
            if m.N > 12:  # large grids: each certificate costs seconds; start where it usually holds
                hi, kap = kap, 0.25 * kap
            for _ in range(o.n_shrink if m.N <= 12 else 2):
                ok, r = analysis(kap * Wsh)
                if ok:
                    r_fin, k = r, kap * Wsh
                    break
                hi = kap
                kap *= 0.25
            if r_fin is not None and hi is not None:  # bisect towards the largest certified magnitude
                lo = kap
                for _ in range(o.n_bisect if m.N <= 12 else 0):
                    mid = 0.5 * (lo + hi)
                    ok, r = analysis(mid * Wsh)
                    if ok:
                        lo, r_fin, k = mid, r, mid * Wsh
                    else:
                        hi = mid
                kap = lo
        hist["kappa_certified"] = kap if r_fin is not None else 0.0
        if r_fin is None:  # no certified consensus: certify the local design alone (k = 0)
            ok0, r0 = analysis(np.zeros((m.N, m.N)))
            if not ok0:
                raise DesignError("global (certificate, k = 0)", "the network dissipation LMI with the local gains "
                                  f"and no communication is {r0['status']} (or its W is not positive definite)",
                                  {"local_gamma": [r["gamma"] for r in loc["local"]], "gamma_base": gamma_base,
                                   "W_min_eig": r0.get("W_min"), "max_real_eig_linear": mx0})
            r_fin, k = r0, np.zeros((m.N, m.N))
        T, D, xv = r_fin["T"], r_fin["D"], r_fin["x"]
        W = -T.evaluate(xv, D)
        gamma = float(np.sqrt(xv[V["g2"]][0]))
        nu_l, rho_l, _ = line_indices(m.R, m.L)
        if getattr(self, "_ifofp", None) is None:
            self._ifofp = IfofpDPP()  # built once per formulation object (DPP), memo of exact inputs
        nu, rho = analysis_indices(m, K0, p.sector, self._ifofp)
        timing["total_s"] = time.perf_counter() - t_all

        def check(T=T, D=D, xv=xv, Ps=r_fin["Ps"]):
            return min_eig(-T.evaluate(xv, D)), min(min_eig(t.evaluate(xv)) for t in Ps)

        return Solution(K0=K0, nu=nu, rho=rho, nu_line=nu_l, rho_line=rho_l, k=k, gamma=gamma,
                        links=_links(k, o.link_tol), W_min_eig=min_eig(W), slack_trace=0.0,
                        status=r_fin["status"], check=check, timing=timing,
                        extra={"P_min_eig": r_fin["P_min"], "history": hist, "shape": Wsh.tolist(),
                               "gamma_base": gamma_base, "x_cert": xv, "k_pattern": k != 0,
                               "local": {"omega": loc["omega"], "zeta": loc["zeta"], "tried": loc["tried"],
                                         "gamma_local": [r["gamma"] for r in loc["local"]],
                                         **{f: loc[f] for f in ("alpha", "family", "decay", "decay_states",
                                                                "decay_required", "decay_met", "line_limit")
                                            if f in loc}},
                               "structure": p.options.structure or "full"})


def analysis_indices(m: NetworkedModel, K0: np.ndarray, sector: Sector, solver=None):
    """Scalar IF-OFP indices (nu_i, rho_i) of each DG error subsystem u~ -> x~ (paper's
    input convention: u~ enters x~' directly), for the report: the largest rho_i with
    nu_i = -max(|nu|) chosen so the local IF-OFP LMI (Th:Local_CPL analysis form, with the
    4x4 S-procedure) is feasible.  The LMI of :func:`codesign.paper.ifofp_indices`, as one DPP
    problem re-solved per DG (:class:`codesign.global_.IfofpDPP`)."""
    from .global_ import IfofpDPP
    solver = solver or IfofpDPP()
    nu = np.zeros(m.N)
    rho = np.zeros(m.N)
    for i in range(m.N):
        nu[i], rho[i] = solver(m.A_hat_i(i, K0[i]), m.C_t[i], sector.a[i], sector.b[i])
    return nu, rho


FORMULATIONS = {"robust": Robust}


def get(name: str):
    if name == "paper":
        from .paper import Paper
        return Paper()
    if name in FORMULATIONS:
        return FORMULATIONS[name]()
    raise ValueError(f"formulation = {name!r}: expected 'paper' or 'robust'")
