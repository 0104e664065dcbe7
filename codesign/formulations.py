"""The ``robust`` formulation and the registry of formulations (``paper``: :mod:`codesign.paper`).

Every formulation implements :class:`codesign.problem.Formulation` (``solve(p, loc=None)``,
``recertify(p, prev, force_solve=True)``, ``local_of(p, K0)`` and the capabilities
``keeps_local_gains`` / ``recertifies``); :data:`FORMULATIONS` lists them, :func:`get` makes
one by name.  Problem, Options and Solution live in :mod:`codesign.problem` (re-exported here).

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

Re-use (a long-lived ``Robust``): the local LMI and the IF-OFP index LMI are one DPP problem
each, with a memo of exact inputs; the topology SDP is one problem per set of candidate pairs
(the forbidden links a Parameter mask); the certificate LMI is one problem per grid structure
(N, lines) and consensus pattern -- the support of k for a full design, and for a contingency
(Problem.shared) the superset of every allowed pair, the absent links Parameter values 0, so
every forbidden-link pattern of one grid re-solves the same problem.
"""

from __future__ import annotations

import time

import numpy as np

from dcmg_model.equilibrium import Loads
from dcmg_model.network import arrays

from .errormodel import DesignError, NetworkedModel, Sector
from .global_ import (IfofpDPP, RobustData, RobustGlobal, ShapeSDP, allowed_pairs, comm_costs, robust_terms,
                      storage_terms, transient_costs)
from .lines import line_indices
from .lmi import min_eig
from .local import LocalLMI, choose_gains, gain_ok, network_decay, synthesize_gains
from .paper import Paper
from .problem import Formulation, Options, Problem, Solution, link_list
from .solve import FAST

__all__ = ["FORMULATIONS", "Formulation", "Options", "Paper", "Problem", "Robust", "Solution", "analysis_indices",
           "get"]


def _headroom_inputs(p: Problem):
    a = arrays(p.grid)
    u_s = np.array([s.op.u_s for s in p.states])
    I_t = np.array([s.op.I_t for s in p.states])
    dI = 0.5 * (I_t.max(axis=0) - I_t.min(axis=0))  # excursion about the mid-range operating point
    dI = np.maximum(dI, 0.05 * I_t.max(axis=0))
    V_r = np.array([s.op.V_r for s in p.states])
    dV = max(float(np.max(p.grid.V_max - V_r)), float(np.max(V_r - p.grid.V_min)))
    return u_s.min(axis=0), u_s.max(axis=0), a.V_dc, dV, dI


def sampled_check(p: Problem, period: float):
    """K0 -> (ok, radius): the local loop alone (k = 0, network part held) sampled at `period`
    [s] at every declared load state of p (codesign.sampled.local_radius), ok iff radius < 1."""
    from dcmg_model.model import PlantState

    from .sampled import LawGains, PointModel, local_radius

    if isinstance(period, bool) or not (isinstance(period, (int, float)) and np.isfinite(period) and period > 0):
        raise ValueError(f"Options.sampled_period = {period!r} s: expected a positive number or None")
    a = arrays(p.grid)
    N = p.grid.N
    pts = []  # one point per declared state; its plant ZOH is computed once (PointModel's cache)
    for s in p.states:
        st = PlantState.nominal(p.grid)
        st.loads = s.loads.copy()
        pts.append(PointModel(a, st, np.asarray(s.op.V_r, float), None))

    def ok(K0):
        g = LawGains.of_gains(K0, np.zeros((N, N)), np.zeros((N, N)), 0.0, a.P_n)  # the local loop alone
        rad = 0.0
        for pm in pts:
            pm.gains = g
            rad = max(rad, local_radius(pm, float(period)))
            if not rad < 1.0:
                break
        return bool(rad < 1.0), float(rad)

    return ok


def sampled_local_radius(p: Problem, K0, h: float = 1e-3) -> float:
    """Largest spectral radius, over the declared load states' slopes, of the networked loop
    with the local gains alone (k = 0) sampled at the controllers' period h [s] (ZOH plant,
    forward-Euler integrators: codesign.secondary.sampled_radius); < 1: the sampled law is
    stable."""
    from .errormodel import linear_slope
    from .secondary import ExtendedModel, sampled_radius
    net = p.model
    z = np.zeros((net.N, net.N))
    mod = ExtendedModel(net, np.asarray(K0, float), z, z, 0.0, {})
    return float(max(sampled_radius(mod, linear_slope(s.loads, s.op.V_r, p.sector.Y_A), h) for s in p.states))


def _c0(m: NetworkedModel) -> np.ndarray:
    return np.column_stack([np.zeros(m.N), m.L_t / 2, np.zeros(m.N)])  # P_i[I,I] = p_i L_t/2


def _pair_matrix(N: int, pairs) -> np.ndarray:
    pat = np.zeros((N, N), bool)
    for i, j in pairs:
        pat[i, j] = True
    return pat


def _valid(r: dict) -> bool:
    """The certificate of an analysis result, decided in numpy: W > 0 and every P_i > 0
    (records W_min, P_min in r); the solver's status only says whether there is a point."""
    if r["x"] is None:
        return False
    r["W_min"] = min_eig(-r["T"].evaluate(r["x"], r["D"]))
    r["P_min"] = min(min_eig(t.evaluate(r["x"])) for t in r["Ps"])
    return r["status"] in ("optimal", "optimal_inaccurate") and r["W_min"] > 0 and r["P_min"] > 0


def _check_of(r: dict):
    def check(T=r["T"], D=r["D"], xv=r["x"], Ps=r["Ps"]):
        return min_eig(-T.evaluate(xv, D)), min(min_eig(t.evaluate(xv)) for t in Ps)
    return check


def _add_timing(timing: dict, r: dict) -> None:
    timing["solver_s"] += r.get("solve_s", 0.0)
    timing["compile_s"] += r.get("compile_s", 0.0)
    timing["n_solves"] += 1


def certify_gains(G: RobustGlobal, d: RobustData, gamma_base: float, timing: dict, nonzero_only: bool = False):
    """(certified, result) of the analysis LMI for the fixed gains of d: valid iff the
    re-evaluated W (numpy) is positive definite and every P_i > 0 -- the solver's status is
    recorded, not trusted.  A failed or inaccurate solve is retried with another conditioning
    scale (the cheap settings first; they decide only a clean infeasibility)."""
    r = None
    attempts = ((gamma_base, FAST), (gamma_base, None), (10 * gamma_base, None), (gamma_base / 10, None))
    for gb, st in attempts:
        r = G._run("analysis", d, gb, settings=st, nonzero_only=nonzero_only)
        _add_timing(timing, r)
        if _valid(r):
            return True, r
        if st is FAST:
            if r["status"] == "infeasible":
                break
            continue
        if not r["status"].startswith("solver_error") and (r["status"] != "optimal_inaccurate" or G.N > 12):
            break  # a genuine answer (retries of an inaccurate solve only for small grids)
    return False, r


def scan_magnitude(p: Problem, m: NetworkedModel, K0, Wsh: np.ndarray, loc: dict) -> tuple[float, dict]:
    """The consensus magnitude kappa (k = kappa Wsh) from the transient costs of the load events
    (linearised loop at the state after each event, V_r re-chosen at it); the sign is found
    first from a small step, then magnitudes up to the gain bound; every candidate must be
    stable at every declared state, no slower than the decay floor and better than k = 0 at
    every event.  Returns (kappa, history); kappa = 0 if none qualifies."""
    o = p.options
    evs = p.extra_events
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
    return best[1], {"scan": scan, "kappa": best[1], "kappa_max": kap_max, "decay_floor": sig_floor,
                     "max_real_eig_k0": mx0}


def certified_magnitude(certify, Wsh: np.ndarray, kap: float, o: Options, N: int):
    """The largest certified magnitude from kappa down: certify(k) -> (ok, result); divided by
    4 after each failure (o.n_shrink attempts), then bisected back up (o.n_bisect steps).
    Returns (result, k, kappa) or (None, 0, 0) if no magnitude is certified."""
    r_fin, k = None, np.zeros((N, N))
    if kap == 0.0:
        return None, k, 0.0
    hi = None
    if N > 12:  # large grids: each certificate costs seconds; start where it usually holds
        hi, kap = kap, 0.25 * kap
    for _ in range(o.n_shrink if N <= 12 else 2):
        ok, r = certify(kap * Wsh)
        if ok:
            r_fin, k = r, kap * Wsh
            break
        hi = kap
        kap *= 0.25
    if r_fin is not None and hi is not None:  # bisect towards the largest certified magnitude
        lo = kap
        for _ in range(o.n_bisect if N <= 12 else 0):
            mid = 0.5 * (lo + hi)
            ok, r = certify(mid * Wsh)
            if ok:
                lo, r_fin, k = mid, r, mid * Wsh
            else:
                hi = mid
        kap = lo
    return (r_fin, k, kap) if r_fin is not None else (None, np.zeros((N, N)), 0.0)


# ====================================================================== robust
class Robust(Formulation):
    name = "robust"
    default_structure = "full"
    keeps_local_gains = True
    recertifies = True

    def __init__(self):
        self._lmi = LocalLMI()  # the local LMI (DPP, memo of exact inputs), every structure
        self._lmi_syn = LocalLMI(accept_inaccurate=True)  # the synthesis' re-check (numpy-decided)
        self._global = {}  # (N, nL, line ends) -> RobustGlobal (analysis problems by pattern)
        self._shape = {}  # (N, candidate pairs) -> ShapeSDP (forbidden links a Parameter mask)
        self._ifofp = IfofpDPP()  # the reported IF-OFP indices (DPP, memo of exact inputs)

    # ---------------- cached problems
    def global_problem(self, p: Problem) -> RobustGlobal:
        m = p.model
        key = (m.N, m.nL, tuple(map(tuple, p.grid.endpoints())))
        if key not in self._global:
            self._global[key] = RobustGlobal(m, [])
        return self._global[key]

    def shape_problem(self, p: Problem) -> ShapeSDP:
        cand = tuple(allowed_pairs(p.grid.N, p.grid.endpoints(), p.options.graph))
        key = (p.grid.N, cand)
        if key not in self._shape:
            self._shape[key] = ShapeSDP(p.grid.N, cand)
        return self._shape[key]

    def n_builds(self) -> int:
        """cvxpy problems built so far by the global stage (analysis + topology)."""
        return sum(G.n_builds for G in self._global.values()) + sum(s.n_builds for s in self._shape.values())

    # ---------------- local stage
    def local(self, p: Problem):
        """Local stage: K0 by codesign.local.choose_gains -- pole-placement candidates within
        the converter headroom (gain_ok) and with the local certificate (Th:Local_CPL), chosen
        by the decay of the networked closed loop (p.options.decay_rate [1/s]) and, among
        those that meet it, the smallest local L2 gain."""
        m = p.model
        o = p.options
        structure = self.structure(o)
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

        method = o.local_method
        if method not in ("auto", "scan", "synthesis"):
            raise ValueError(f"Options.local_method = {method!r}: expected 'auto', 'scan' or 'synthesis'")
        if method == "synthesis" and structure != "full":
            raise DesignError("local (synthesis)", f"the local synthesis LMI gives K0 = [k_V, k_I, k_v] (structure "
                              f"'full'); structure {structure!r} has only the scan (local_method 'scan')")
        sampled_ok = None  # Options.local_period: the local loop must run sampled at that period
        h_run = o.control_period if o.local_period is None else float(o.local_period)  # the rate 'auto' judges at
        if o.local_period is not None:
            sampled_ok = sampled_check(p, o.local_period)
        t0 = time.perf_counter()
        scan_err, r_scan = None, None
        if method in ("auto", "scan"):
            try:
                r_scan = choose_gains(m, G, p.states, p.sector, pats, structure, bound_ok, o.decay_rate, self._lmi,
                                      o.gain_family, sampled_ok)
                r_scan["method"] = "scan"
            except DesignError as e:
                if method == "scan" or structure != "full":
                    raise
                scan_err = e
            # 'auto': the scan's gains are kept where they meet the decay requirement and their
            # networked loop (k = 0) sampled at the controllers' period h = 1 ms is stable at
            # every declared state (the paper grid: its tuned design stays); else the synthesis
            # is made too and kept unless the scan's loop is the better of the two
            if r_scan is not None:
                r_scan["sampled_radius"] = sampled_local_radius(p, r_scan["K0"], h_run)
            if r_scan is not None and (method == "scan" or structure != "full"
                                       or (r_scan["decay_met"] and r_scan["sampled_radius"] < 1.0)):
                r_scan["time_s"] = time.perf_counter() - t0
                return r_scan
        # the synthesis LMI (codesign.local.synthesize_gains): every DG's K0 and local gain together
        heads = np.minimum(np.minimum(us_lo, V_dc - us_lo), np.minimum(V_dc - us_hi, us_hi))
        try:
            r = synthesize_gains(m, p.states, p.sector, heads, dV, dI, self._lmi_syn, [d.name for d in p.grid.dgs],
                                 o.decay_rate)
        except DesignError as e:
            if r_scan is None:
                if scan_err is not None:
                    e.nearest["scan"] = scan_err.reason
                raise
            r_scan["synthesis_failed"] = e.reason
            r_scan["time_s"] = time.perf_counter() - t0
            return r_scan
        r["sampled_radius"] = sampled_local_radius(p, r["K0"], h_run)
        if r_scan is not None and (r_scan["sampled_radius"] < 1.0 <= r["sampled_radius"]
                                   or (r_scan["decay"] > r["decay"]
                                       and (r_scan["sampled_radius"] < 1.0) == (r["sampled_radius"] < 1.0))):
            r_scan["synthesis_decay"] = r["decay"]
            r_scan["time_s"] = time.perf_counter() - t0
            return r_scan
        if scan_err is not None:
            r["scan_failed"] = scan_err.reason
        if r_scan is not None:
            r["scan_decay"] = r_scan["decay"]
        r["time_s"] = time.perf_counter() - t0
        return r

    def local_of(self, p: Problem, K0) -> dict:
        """The local stage for given gains K0 (N, 3): each DG's local LMI certificate
        (codesign.local.LocalLMI, the sector of the problem) re-checked; raises DesignError
        (stage 'local (kept K0)') if a DG's gains are not certified any more."""
        t0 = time.perf_counter()
        m = p.model
        K0 = np.asarray(K0, float)
        if K0.shape != (m.N, 3):
            raise DesignError("local (kept K0)", f"K0 has shape {K0.shape}, expected ({m.N}, 3)")
        res = []
        for i in range(m.N):
            r = self._lmi.solve(m.A_hat_i(i, K0[i]), m.C_t[i], m.L_t[i], p.sector.a[i], p.sector.b[i])
            if r is None or r["max_eig_F"] >= 0:
                r = self._lmi_syn.solve(m.A_hat_i(i, K0[i]), m.C_t[i], m.L_t[i], p.sector.a[i], p.sector.b[i])
            if r is None or r["max_eig_F"] >= 0:
                raise DesignError("local (kept K0)", f"DG {p.grid.dgs[i].name}: K0 = {np.round(K0[i], 4).tolist()} "
                                  "has no local certificate for the declared loads",
                                  {"dg": i, "max_eig_F": None if r is None else r["max_eig_F"]})
            res.append(r)
        return {"K0": K0, "local": res, "omega": None, "zeta": None, "tried": ["kept K0"],
                "time_s": time.perf_counter() - t0}

    # ---------------- re-design after a load change (parameter-only)
    def recertify(self, p: Problem, prev: Solution, force_solve: bool = True) -> Solution:
        """Keep the gains (K0, k) of `prev`, refill the cached analysis problem with the new
        load state's numbers (sector, Y_A, A_i: Parameters only, no canonicalisation) and solve
        it once.  Raises DesignError if the gains are not certified for the new loads."""
        t_all = time.perf_counter()
        m = p.model
        G = self.global_problem(p)
        K0, k = prev.K0, prev.k
        pat = prev.extra.get("k_pattern")
        nz = bool(prev.extra.get("nonzero_only", False))
        d = RobustData(m, p.sector, K0, _c0(m), [], w_share=0.0, k_fixed=k, free_I_column=True,
                       k_pattern=None if pat is None else np.asarray(pat, bool))
        gb = prev.extra.get("gamma_base", 10.0 * prev.gamma)
        keep = dict(K0=K0, nu=prev.nu, rho=prev.rho, nu_line=prev.nu_line, rho_line=prev.rho_line, k=k,
                    links=prev.links, slack_trace=0.0)
        xprev = prev.extra.get("x_cert")
        if not force_solve and xprev is not None:
            # the previous storage may already certify the new loads: evaluate the new matrix at
            # the previous solution (numpy only, no solve); valid iff W > 0 and every P_i > 0
            T = robust_terms(d, G.lay_a)
            D, _, _ = G.physical_scaling(d, G.lay_a, gb)
            r = {"x": xprev, "T": T, "D": D, "Ps": [storage_terms(d, G.lay_a, i) for i in range(m.N)],
                 "status": "optimal"}
            if _valid(r):
                timing = {"local_s": 0.0, "solver_s": 0.0, "compile_s": 0.0, "n_solves": 0,
                          "total_s": time.perf_counter() - t_all}
                return Solution(**keep, gamma=prev.gamma, W_min_eig=r["W_min"], status=prev.status,
                                check=_check_of(r), timing=timing,
                                extra={**prev.extra, "P_min_eig": r["P_min"],
                                       "recertified": "previous storage (no solve)"})
        timing = {"local_s": 0.0, "solver_s": 0.0, "compile_s": 0.0, "n_solves": 0}
        for st in (FAST, None):  # the cheap attempt first; validity is decided below in numpy
            r = G._run("analysis", d, gb, settings=st, nonzero_only=nz)
            _add_timing(timing, r)
            if _valid(r):
                break
        if not _valid(r):
            if r["x"] is None:
                raise DesignError("re-design (certificate)", f"status {r['status']}")
            raise DesignError("re-design (certificate)", f"the gains are not certified for the new loads: "
                              f"min eig W = {r['W_min']:.3e}, min eig P = {r['P_min']:.3e}, status {r['status']}",
                              {"W_min_eig": r["W_min"]})
        timing["total_s"] = time.perf_counter() - t_all
        return Solution(**keep, gamma=float(np.sqrt(r["x"][G.lay_a.vars["g2"]][0])), W_min_eig=r["W_min"],
                        status=r["status"], check=_check_of(r), timing=timing,
                        extra={**prev.extra, "P_min_eig": r["P_min"], "recertified": True, "x_cert": r["x"]})

    # ---------------- global stage
    def solve(self, p: Problem, loc: dict | None = None) -> Solution:
        """loc: a local stage result to keep (same keys as :meth:`local`, e.g. :meth:`local_of`),
        else the local stage is run.  The pairs in p.forbidden are never used.  The load events
        of the transient objective are p.extra_events (codesign.errormodel.load_events)."""
        t_all = time.perf_counter()
        m = p.model
        o = p.options
        loc = self.local(p) if loc is None else loc
        K0 = loc["K0"]
        fb = p.forbidden
        G = self.global_problem(p)
        shape = self.shape_problem(p)
        timing = {"local_s": loc["time_s"], "solver_s": 0.0, "compile_s": 0.0, "n_solves": 0}
        gamma_base = 10.0 * max(r["gamma"] for r in loc["local"])
        # the LMI's structure: the support of k (every kappa * Wsh shares one; k = 0 is
        # block-sparse along the lines), or for a contingency every allowed pair of the grid
        # (one problem for every forbidden-link pattern; Clarabel gets the data without the
        # absent links' zeros, so it solves the very problem of the support)
        wide = _pair_matrix(m.N, allowed_pairs(m.N, p.grid.endpoints(), o.graph)) if p.shared else None

        def certify(k):
            d = RobustData(m, p.sector, K0, _c0(m), [], w_share=0.0, k_fixed=k, free_I_column=True,
                           k_pattern=k != 0 if wide is None else wide)
            return certify_gains(G, d, gamma_base, timing, nonzero_only=p.shared)

        # topology: least-cost connected consensus graph (communication cost from distances)
        c_und = comm_costs(arrays(p.grid).pos, shape.und, p.grid.endpoints(), o.graph, o.soft_factor)
        t0 = time.perf_counter()
        Wsh = shape.solve(c_und, fb)
        timing["solver_s"] += time.perf_counter() - t0
        Wsh[Wsh < o.link_tol] = 0.0
        t0 = time.perf_counter()
        kap, hist = scan_magnitude(p, m, K0, Wsh, loc)
        timing["scan_s"] = time.perf_counter() - t0
        r_fin, k, hist["kappa_certified"] = certified_magnitude(certify, Wsh, kap, o, m.N)
        if r_fin is None:  # no certified consensus: certify the local design alone (k = 0)
            ok0, r_fin = certify(np.zeros((m.N, m.N)))
            if not ok0:
                raise DesignError("global (certificate, k = 0)", "the network dissipation LMI with the local gains "
                                  f"and no communication is {r_fin['status']} (or its W is not positive definite)",
                                  {"local_gamma": [r["gamma"] for r in loc["local"]], "gamma_base": gamma_base,
                                   "W_min_eig": r_fin.get("W_min"), "max_real_eig_linear": hist["max_real_eig_k0"]})
        xv = r_fin["x"]
        nu_l, rho_l, _ = line_indices(m.R, m.L)
        nu, rho = analysis_indices(m, K0, p.sector, self._ifofp)
        timing["total_s"] = time.perf_counter() - t_all
        return Solution(K0=K0, nu=nu, rho=rho, nu_line=nu_l, rho_line=rho_l, k=k,
                        gamma=float(np.sqrt(xv[G.lay_a.vars["g2"]][0])), links=link_list(k, o.link_tol),
                        W_min_eig=r_fin["W_min"], slack_trace=0.0, status=r_fin["status"], check=_check_of(r_fin),
                        timing=timing,
                        extra={"P_min_eig": r_fin["P_min"], "history": hist, "shape": Wsh.tolist(),
                               "gamma_base": gamma_base, "x_cert": xv, "k_pattern": k != 0 if wide is None else wide,
                               "nonzero_only": p.shared, "forbidden": [list(f) for f in fb],
                               "local": {"omega": loc["omega"], "zeta": loc["zeta"], "tried": loc["tried"],
                                         "gamma_local": [r["gamma"] for r in loc["local"]],
                                         **{f: loc[f] for f in ("alpha", "family", "method", "sampled_radius", "scan_failed", "scan_decay",
                                                                "synthesis_failed", "synthesis_decay", "decay", "decay_states",
                                                                "decay_required", "decay_met", "line_limit")
                                            if f in loc}},
                               "structure": self.structure(o)})


def analysis_indices(m: NetworkedModel, K0: np.ndarray, sector: Sector, solver=None):
    """Scalar IF-OFP indices (nu_i, rho_i) of each DG error subsystem u~ -> x~ (paper's
    input convention: u~ enters x~' directly), for the report: the largest rho_i with
    nu_i = -max(|nu|) chosen so the local IF-OFP LMI (Th:Local_CPL analysis form, with the
    4x4 S-procedure) is feasible.  The LMI of :func:`codesign.paper.ifofp_indices`, as one DPP
    problem re-solved per DG (:class:`codesign.global_.IfofpDPP`)."""
    solver = solver or IfofpDPP()
    nu = np.zeros(m.N)
    rho = np.zeros(m.N)
    for i in range(m.N):
        nu[i], rho[i] = solver(m.A_hat_i(i, K0[i]), m.C_t[i], sector.a[i], sector.b[i])
    return nu, rho


FORMULATIONS: dict[str, type[Formulation]] = {"paper": Paper, "robust": Robust}


def get(name: str) -> Formulation:
    """A new formulation object by name (see FORMULATIONS); a DesignError names a bad value."""
    cls = FORMULATIONS.get(name)
    if cls is None:
        raise DesignError("formulation", f"formulation = {name!r}: expected one of {', '.join(sorted(FORMULATIONS))}")
    return cls()
