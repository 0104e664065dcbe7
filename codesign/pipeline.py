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

    def design(self, source, verify: bool = False, simulate: bool = False, _prev=None, _force=True) -> Design:
        t0 = time.perf_counter()
        src = resolve(source)
        if _prev is not None:
            p = self.problem(src)
            s = self.form.recertify(p, _prev, force_solve=_force)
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


def design(source, formulation: str = "robust", graph: str = "soft", *, n: int | None = None,
           seed: int | None = None, options: Options | None = None, verify: bool = False,
           simulate: bool = False) -> Design:
    """One design (see module doc).  source: Scenario, Grid, built-in name or TOML path."""
    src = resolve(source, n, seed)
    return Designer(formulation, graph, options).design(src, verify=verify, simulate=simulate)


__all__ = ["Designer", "design", "resolve", "law_from_design", "DesignError"]
