"""The co-design pipeline: scenario/grid -> declared load states -> tight sector -> local
stage -> lines -> global stage -> certificate -> (independent verification) -> Design.

``Designer`` keeps its formulation object, so a re-design of the same topology (after a load
change) refills cvxpy Parameters and does not canonicalise again (DPP)::

    d = Designer("robust", graph="soft")
    design = d.design(scenario)           # first solve: builds the problems
    design2 = d.design(scenario_changed)  # same topology: parameter-only re-solve
"""

from __future__ import annotations

import time

import numpy as np

from dcmg_model import scenarios as _scenarios
from dcmg_model.schema import Grid, GridError, Scenario

from .artifact import (SCHEMA, Certificate, Design, Equilibrium, Global, LineEntry, LocalEntry, Timing,
                       Verification, indexed_grid, law_from_design)
from .errormodel import DesignError, declared_load_states, load_events, tight_sector
from .formulations import Options, Problem, get
from .solve import blas_threads


def resolve(source, n: int | None = None, seed: int | None = None) -> Scenario | Grid:
    """A Scenario/Grid as given, or a built-in name / TOML file (random takes n, seed)."""
    if isinstance(source, (Scenario, Grid)):
        return source
    kw = {}
    if source == "random":
        kw = {"N": n or 4, "seed": seed or 0}
    return _scenarios.get(source, **kw)


class Designer:
    def __init__(self, formulation: str = "robust", graph: str = "soft", options: Options | None = None):
        if graph not in ("soft", "hard"):
            raise GridError(f"graph = {graph!r}: expected 'soft' or 'hard'")
        self.formulation = formulation
        self.form = get(formulation)
        self.options = options or Options()
        self.options.graph = graph
        self.graph = graph

    def problem(self, source) -> Problem:
        grid = source.grid if isinstance(source, Scenario) else source
        states = declared_load_states(source)
        sector = tight_sector(grid, states)
        return Problem(grid, states, sector, self.options, extra_events=load_events(source, states))

    def solve(self, source):
        """(Problem, Solution) -- raises DesignError naming the failing stage."""
        p = self.problem(source)
        return p, self.form.solve(p)

    def redesign(self, source, force_solve: bool = True) -> Design:
        """Re-design after a load change on the same topology: the previous gains are kept and
        re-certified for the new load state (a parameter-only re-solve of the cached problem,
        no canonicalisation; with force_solve=False the previous storage is first evaluated at
        the new numbers and, if it still certifies, no solve is needed); if they are not
        certified, a full design is made."""
        if getattr(self, "last_solution", None) is None or not hasattr(self.form, "recertify"):
            return self.design(source)
        try:
            return self.design(source, _prev=self.last_solution, _force=force_solve)
        except DesignError:
            return self.design(source)

    def design(self, source, verify: bool = False, simulate: bool = False, _prev=None, _force=True,
               _K0=None) -> Design:
        """One design (or, with _prev, a re-certification).  Runs with single-threaded OpenBLAS
        (codesign.solve.blas_threads: the matrices are small; threads only contend)."""
        with blas_threads(1):
            return self._design(source, verify, simulate, _prev, _force, _K0)

    def _design(self, source, verify, simulate, _prev, _force, _K0) -> Design:
        t0 = time.perf_counter()
        src = resolve(source)
        if _prev is not None:
            p = self.problem(src)
            s = self.form.recertify(p, _prev, force_solve=_force)
        elif _K0 is not None:  # global stage only, the local gains kept (see redesign_without)
            p = self.problem(src)
            s = self.form.solve(p, loc=local_of_K0(p, _K0))
        else:
            p, s = self.solve(src)
        grid = indexed_grid(p.grid)
        op = p.states[0].op  # the nominal operating point
        eq = Equilibrium(V_r=op.V_r.tolist(), I_s=float(op.I_s), I_t=op.I_t.tolist(),
                         I_line=op.I_line.tolist(), u_s=op.u_s.tolist())
        fin = lambda x: None if not np.isfinite(x) else float(x)
        local = [LocalEntry(K0=[float(v) for v in s.K0[i]], nu=fin(s.nu[i]), rho=fin(s.rho[i]))
                 for i in range(grid.N)]
        lines = [LineEntry(nu=float(s.nu_line[l]), rho=float(s.rho_line[l])) for l in range(grid.L)]
        w_re, p_re = s.check()  # re-evaluate the certified matrix from the stored numbers (numpy)
        # valid iff the certified matrix itself, re-evaluated in numpy, is positive definite with
        # zero slack (errata 7); the solver status is recorded beside it
        valid = bool(w_re > 0 and (not np.isfinite(p_re) or p_re > 0) and s.slack_trace == 0.0
                     and s.status in ("optimal", "optimal_inaccurate"))
        cert = Certificate(valid=valid, min_eig=float(w_re), slack_trace=float(s.slack_trace),
                           solver="CLARABEL", status=s.status)
        timing = Timing(total_s=float(time.perf_counter() - t0), solver_s=float(s.timing.get("solver_s", 0.0)))
        d = Design(schema=SCHEMA, grid=grid, formulation=self.formulation, graph=self.graph, equilibrium=eq,
                   local=local, lines=lines,
                   global_=Global(k=s.k.tolist(), gamma=float(s.gamma), links=[list(x) for x in s.links]),
                   certificate=cert, verification=Verification(), timing=timing)
        self.last_solution = s
        self.last_problem = p
        if verify:
            from .verify import verify as _verify
            v, rep = _verify(d, src if isinstance(src, Scenario) else None, simulate=simulate)
            d.verification = v
            self.last_report = rep
        return d


def local_of_K0(p: Problem, K0) -> dict:
    """The local stage for given gains K0 (N, 3): each DG's local LMI certificate
    (codesign.local.LocalLMI, the sector of the problem) re-checked; raises DesignError
    (stage 'local (kept K0)') if a DG's gains are not certified any more."""
    from .local import LocalLMI
    t0 = time.perf_counter()
    m = p.model
    K0 = np.asarray(K0, float)
    if K0.shape != (m.N, 3):
        raise DesignError("local (kept K0)", f"K0 has shape {K0.shape}, expected ({m.N}, 3)")
    loc = LocalLMI()
    res = []
    for i in range(m.N):
        r = loc.solve(m.A_hat_i(i, K0[i]), m.C_t[i], m.L_t[i], p.sector.a[i], p.sector.b[i])
        if r is None or r["max_eig_F"] >= 0:
            raise DesignError("local (kept K0)", f"DG {p.grid.dgs[i].name}: K0 = {np.round(K0[i], 4).tolist()} "
                              "has no local certificate for the declared loads",
                              {"dg": i, "max_eig_F": None if r is None else r["max_eig_F"]})
        res.append(r)
    return {"K0": K0, "local": res, "omega": None, "zeta": None, "tried": ["kept K0"],
            "time_s": time.perf_counter() - t0}


def redesign_without(designer: Designer | None, source, lost_links=(), previous: Design | None = None,
                     absent_dgs=()) -> Design:
    """A certified re-design that never uses the lost communication links.

    designer: the Designer to use (its cached problems are re-used where the structure allows),
        or None for a new ``Designer(previous.formulation, previous.graph)`` (robust/soft without
        `previous`).  The lost links are ADDED to ``designer.options.forbidden_links`` and stay
        forbidden for later designs/redesigns with this Designer.
    source: Scenario, Grid, built-in name or TOML path (the plant as it is now: loads, lines).
    lost_links: iterable of (i, j), 0-based DG indices: DG i can no longer listen to DG j.
        The consensus graph is symmetric, so the link is dropped in both directions.
    previous: the Design in force; when given, its local gains K0 are kept (re-certified per
        DG for the declared loads) and only the global stage is re-run (topology, k_ij,
        certificate); without it, the full design (local stage too) is made.
    absent_dgs: DG indices that no longer communicate (every link to or from them forbidden;
        the plant model still contains them -- for a DG physically removed pass a grid without it).

    Returns a Design with a valid certificate (zero slack, the certified matrix re-checked
    in numpy) whose k[i, j] == 0 for every forbidden (i, j) (and (j, i)).  Raises DesignError
    naming the stage ('local (kept K0)', 'global (certificate, k = 0)', 'certificate', ...)
    when no such design exists.  Verification (eigenvalues, H-inf, simulation) is not run
    here: call codesign.verify.verify(design, scenario) if wanted.
    """
    if designer is None:
        designer = Designer(previous.formulation if previous is not None else "robust",
                            previous.graph if previous is not None else "soft")
    src = resolve(source)
    grid = src.grid if isinstance(src, Scenario) else src
    N = grid.N
    lost = [tuple(int(v) for v in pr) for pr in lost_links]
    for a in absent_dgs:
        a = int(a)
        if not 0 <= a < N:
            raise DesignError("redesign (input)", f"absent_dgs: {a} is not a DG index in 0..{N - 1}")
        lost += [(a, j) for j in range(N) if j != a] + [(j, a) for j in range(N) if j != a]
    from .global_ import check_forbidden
    try:
        fb = check_forbidden(N, tuple(designer.options.forbidden_links) + tuple(lost))
    except ValueError as e:
        raise DesignError("redesign (input)", str(e)) from None
    designer.options.forbidden_links = fb
    K0 = None
    if previous is not None and designer.formulation == "robust":
        K0 = previous.K0
    d = designer.design(src, _K0=K0)
    k = d.k
    used = [(i, j) for i, j in fb if k[i, j] != 0.0 or k[j, i] != 0.0]
    if used:  # never expected: the global stage has no variable for them
        raise DesignError("global (forbidden links)", f"links {used} carry gains", {"k": k.tolist()})
    if not d.certificate.valid:
        raise DesignError("certificate", f"the re-design is not certified: min eig {d.certificate.min_eig:.3e}, "
                          f"slack {d.certificate.slack_trace}, status {d.certificate.status}",
                          {"min_eig": d.certificate.min_eig, "status": d.certificate.status})
    return d


def design(source, formulation: str = "robust", graph: str = "soft", *, n: int | None = None,
           seed: int | None = None, options: Options | None = None, verify: bool = False,
           simulate: bool = False) -> Design:
    """One design (see module doc).  source: Scenario, Grid, built-in name or TOML path."""
    src = resolve(source, n, seed)
    return Designer(formulation, graph, options).design(src, verify=verify, simulate=simulate)


__all__ = ["Designer", "design", "redesign_without", "local_of_K0", "resolve", "law_from_design", "DesignError"]
