"""The co-design pipeline: scenario/grid -> declared load states -> tight sector -> local
stage -> lines -> global stage -> certificate -> (independent verification) -> Design.

``Designer`` keeps its formulation object (codesign.problem.Formulation), so later calls on the
same structure refill cvxpy Parameters and do not canonicalise again (DPP)::

    d = Designer("robust", graph="soft")
    design = d.design(scenario)           # first solve: builds the problems
    design2 = d.design(scenario_changed)  # same topology: parameter-only re-solve
    d.redesign_without(scenario, lost_links=[(0, 1)], previous=design)  # a contingency

A contingency (links lost, DGs absent: ``redesign_without``) is a per-call input, never a
change of the Designer's options, so one long-lived Designer serves a whole table of them:
for the robust formulation the topology SDP and the certificate LMI of a grid are built once
(the forbidden links are Parameter values), the kept local gains and the reported indices are
re-checked from a memo when the sector is unchanged, and the declared load states of an
unchanged source are computed once.  A grid with a line open is another structure (one more
build of the certificate LMI, the other problems re-used).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import threading
import time

import msgspec
import numpy as np

from dcmg_model import scenarios as _scenarios
from dcmg_model.schema import Grid, GridError, Scenario

from .artifact import (SCHEMA, Certificate, Covers, Design, DesignOptions, Equilibrium, Global, LineEntry, LoadStateEntry,
                       LocalEntry, Timing, Verification, indexed_grid, law_from_design)
from .errormodel import DesignError, declared_load_states, load_events, tight_sector
from .formulations import Robust, get
from .global_ import check_forbidden
from .problem import Options, Problem, Solution
from .solve import blas_threads, cold_starts


def resolve(source, n: int | None = None, seed: int | None = None, family: str | None = None) -> Scenario | Grid:
    """A Scenario/Grid as given, or a built-in name / TOML file (random takes n, seed and a
    parameter family, dcmg_model.scenarios.FAMILIES)."""
    if isinstance(source, (Scenario, Grid)):
        return source
    kw = {}
    if source == "random":
        kw = {"N": n or 4, "seed": seed or 0, "family": family or "paper"}
    elif family is not None:
        raise GridError(f"family = {family!r} applies only to the random scenario, not {source!r}")
    return _scenarios.get(source, **kw)


def _edges(pairs) -> list[list[int]]:
    return [list(e) for e in sorted({(min(int(i), int(j)), max(int(i), int(j))) for i, j in pairs})]


class Designer:
    """One formulation object and graph, re-used across calls (see the module doc).  Picklable
    and fork-safe: a Designer made in one process can be used in a forked child (or sent to
    another process: the cached problems go with it, the last results do not).  Calls from
    several threads are serialised (the cached cvxpy problems are shared)."""

    _MEMO = 32  # sources whose declared load states are kept

    def __init__(self, formulation: str = "robust", graph: str = "soft", options: Options | None = None):
        if graph not in ("soft", "hard"):
            raise GridError(f"graph = {graph!r}: expected 'soft' or 'hard'")
        self.formulation = formulation
        self.form = get(formulation)
        self.options = dataclasses.replace(options or Options(), graph=graph)
        self.graph = graph
        self.last_solution: Solution | None = None
        self.last_problem: Problem | None = None
        self.last_report = None
        self._last_covers = Covers()
        self._last_secondary = None  # the secondary layer of the last design (kept by redesign)
        self._states = {}  # hash of the encoded source -> (states, sector, events)
        self._lock, self._pid = threading.RLock(), os.getpid()

    def __getstate__(self):
        return {**self.__dict__, "last_solution": None, "last_problem": None, "last_report": None, "_lock": None}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock, self._pid = threading.RLock(), os.getpid()

    def _serial(self) -> threading.RLock:
        """The lock of this process (a forked child gets a new one: the parent's state of it
        means nothing there)."""
        if self._pid != os.getpid():
            self._lock, self._pid = threading.RLock(), os.getpid()
        return self._lock

    def problem(self, source, lost=(), shared: bool = False) -> Problem:
        """The Problem of a source (Scenario or Grid): its declared load states, tight sector and
        load events (computed once per source), the links this call may not use (lost: pairs
        (i, j), on top of options.forbidden_links) and whether it is a contingency (shared)."""
        key = hashlib.blake2b(msgspec.msgpack.encode(source), digest_size=16).digest()
        hit = self._states.get(key)
        if hit is None:
            states = declared_load_states(source)
            hit = (states, tight_sector(source.grid if isinstance(source, Scenario) else source, states),
                   load_events(source, states))
            if len(self._states) >= self._MEMO:
                self._states.pop(next(iter(self._states)))
            self._states[key] = hit
        grid = source.grid if isinstance(source, Scenario) else source
        states, sector, events = hit
        return Problem(grid, states, sector, self.options, extra_events=events, lost=tuple(lost), shared=shared)

    def solve(self, source):
        """(Problem, Solution) -- raises DesignError naming the failing stage."""
        p = self.problem(source)
        return p, self.form.solve(p)

    def design(self, source, verify: bool = False, simulate: bool = False) -> Design:
        """One full design (the certificate covers basis 'design').  Runs with single-threaded
        OpenBLAS (codesign.solve.blas_threads: the matrices are small; threads only contend)."""
        with self._serial(), blas_threads(1):
            t0 = time.perf_counter()
            src = resolve(source)
            p, s = self.solve(src)
            return self._design(src, p, s, t0, Covers(forbidden_edges=_edges(self.options.forbidden_links)),
                                verify, simulate, secondary="search", earn=self.options.secondary_earns)

    def redesign(self, source, force_solve: bool = True) -> Design:
        """Re-design after a load change on the same topology: the previous gains are kept and
        re-certified for the new load state (a parameter-only re-solve of the cached problem,
        no canonicalisation; with force_solve=False the previous storage is first evaluated at
        the new numbers and, if it still certifies, no solve is needed); if they are not
        certified, or the formulation cannot re-certify, a full design is made."""
        if self.last_solution is None or not self.form.recertifies:
            return self.design(source)
        with self._serial(), blas_threads(1):
            t0 = time.perf_counter()
            src = resolve(source)
            p = self.problem(src)
            try:
                s = self.form.recertify(p, self.last_solution, force_solve=force_solve)
            except DesignError:
                return self.design(source)
            return self._design(src, p, s, t0, self._last_covers, secondary="keep")

    def redesign_without(self, source, lost_links=(), previous: Design | None = None, absent_dgs=()) -> Design:
        """A certified re-design that never uses the lost communication links (see the module
        function :func:`redesign_without`).  Nothing of the Designer changes but its caches:
        the lost links and absent DGs hold for this call only.  Every solve starts cold
        (codesign.solve.cold_starts), so the result does not depend on what this Designer
        solved before: it is the one a fresh Designer gives."""
        with self._serial(), blas_threads(1), cold_starts():
            t0 = time.perf_counter()
            src = resolve(source)
            N = (src.grid if isinstance(src, Scenario) else src).N
            given = list(lost_links)
            lost = list(given)
            gone = []
            for a in absent_dgs:
                a = int(a)
                if not 0 <= a < N:
                    raise DesignError("redesign (input)", f"absent_dgs: {a} is not a DG index in 0..{N - 1}")
                gone.append(a)
                lost += [(a, j) for j in range(N) if j != a] + [(j, a) for j in range(N) if j != a]
            try:
                named, lost = check_forbidden(N, given), check_forbidden(N, lost)
            except ValueError as e:
                raise DesignError("redesign (input)", str(e)) from None
            p = self.problem(src, lost=lost, shared=True)
            keep = previous is not None and self.form.keeps_local_gains
            s = self.form.solve(p, loc=self.form.local_of(p, previous.K0) if keep else None)
            cov = Covers(basis="redesign" if keep else "design",
                         forbidden_edges=_edges(tuple(named) + tuple(self.options.forbidden_links)),
                         gone_dgs=sorted(set(gone)),
                         # the DGs' own local stages (Designer.global_stage) stay theirs when kept
                         local_by_dgs=list(previous.certificate.covers.local_by_dgs) if keep else [])
            d = self._design(src, p, s, t0, cov, secondary="search",
                             rescale=previous.secondary if previous is not None else None)
        k = d.k
        used = [(i, j) for i, j in p.forbidden if k[i, j] != 0.0 or k[j, i] != 0.0]
        if used:  # never expected: the global stage has no variable for them
            raise DesignError("global (forbidden links)", f"links {used} carry gains", {"k": k.tolist()})
        if not d.certificate.valid:
            raise DesignError("certificate", f"the re-design is not certified: min eig {d.certificate.min_eig:.3e}, "
                              f"slack {d.certificate.slack_trace}, status {d.certificate.status}",
                              {"min_eig": d.certificate.min_eig, "status": d.certificate.status})
        return d

    def global_stage(self, source, loc: dict, covers: Covers) -> Design:
        """The design on local gains solved elsewhere: `loc` the local-stage result of every DG
        (codesign.local_stage.global_loc: the DGs' own local stages, each re-checked against this
        Designer's problem of `source`); only the global stage (and the secondary one) runs."""
        if not self.form.keeps_local_gains:
            raise DesignError("global (given local gains)", f"formulation {self.formulation!r} makes its own "
                              "local gains; given local stages need 'robust'")
        with self._serial(), blas_threads(1), cold_starts():
            t0 = time.perf_counter()
            src = resolve(source)
            p = self.problem(src)
            s = self.form.solve(p, loc=loc)
            d = self._design(src, p, s, t0, covers, secondary="search")
        if not d.certificate.valid:
            raise DesignError("certificate", f"the design on the given local gains is not certified: min eig "
                              f"{d.certificate.min_eig:.3e}, status {d.certificate.status}",
                              {"min_eig": d.certificate.min_eig, "status": d.certificate.status})
        return d

    def _design(self, src, p: Problem, s: Solution, t0: float, covers: Covers, verify: bool = False,
                simulate: bool = False, secondary: str | None = None, rescale=None, earn: bool = False) -> Design:
        """secondary: "search" runs the secondary stage after the global one (codesign.secondary:
        kappa chosen and its extended loop certified), "keep" re-certifies the last design's
        kappa for this problem, None leaves the design without a secondary layer; `rescale` (a
        previous design's Secondary) is tried first with "search" (codesign.secondary.rescaled)."""
        grid = indexed_grid(p.grid)
        sec = None
        if secondary is not None:
            from .secondary import stage
            sec = stage(p, s, keep=self._last_secondary if secondary == "keep" else None, rescale=rescale)
            self._last_secondary = sec
        op = p.states[0].op  # the nominal operating point
        eq = Equilibrium(V_r=op.V_r.tolist(), I_s=float(op.I_s), I_t=op.I_t.tolist(),
                         I_line=op.I_line.tolist(), u_s=op.u_s.tolist())
        fin = lambda x: None if not np.isfinite(x) else float(x)
        local = [LocalEntry(K0=[float(v) for v in s.K0[i]], nu=fin(s.nu[i]), rho=fin(s.rho[i]))
                 for i in range(grid.N)]
        lines = [LineEntry(nu=float(s.nu_line[l]), rho=float(s.rho_line[l])) for l in range(grid.L)]
        # valid iff the certified matrix itself, re-evaluated in numpy, is positive definite with
        # zero slack (errata 7); the solver status is recorded beside it (Solution.verdict)
        valid, w_re, _ = s.verdict()
        cert = Certificate(valid=valid, min_eig=w_re, slack_trace=float(s.slack_trace),
                           solver="CLARABEL", status=s.status, covers=covers)
        timing = Timing(total_s=float(time.perf_counter() - t0), solver_s=float(s.timing.get("solver_s", 0.0)))
        d = Design(schema=SCHEMA, grid=grid, formulation=self.formulation, graph=self.graph, equilibrium=eq,
                   local=local, lines=lines,
                   global_=Global(k=s.k.tolist(), gamma=float(s.gamma), links=[list(x) for x in s.links]),
                   certificate=cert, verification=Verification(), timing=timing, secondary=sec,
                   options=DesignOptions.of(self.options),
                   load_states=[LoadStateEntry(Y=st.loads.Y.tolist(), I=st.loads.I.tolist(), P=st.loads.P.tolist())
                                for st in p.states])  # what it is certified for (the manager's envelope)
        if earn and isinstance(src, Scenario) and sec is not None:
            from .secondary import earned
            new = earned(d, src, p, s)  # the layer kept only where it earns its place (Options.secondary_earns)
            if new is not None:
                d.secondary = self._last_secondary = new
                d.timing.total_s = float(time.perf_counter() - t0)
        self.last_solution = s
        self.last_problem = p
        self._last_covers = covers
        if verify:
            from .verify import verify as _verify
            v, rep = _verify(d, src if isinstance(src, Scenario) else None, simulate=simulate)
            d.verification = v
            self.last_report = rep
        return d


def local_of_K0(p: Problem, K0) -> dict:
    """The local stage for given gains K0 (N, 3) (codesign.formulations.Robust.local_of): each
    DG's local LMI certificate re-checked for p's sector; raises DesignError (stage 'local
    (kept K0)') if a DG's gains are not certified any more."""
    return Robust().local_of(p, K0)


def redesign_without(designer: Designer | None, source, lost_links=(), previous: Design | None = None,
                     absent_dgs=()) -> Design:
    """A certified re-design that never uses the lost communication links.

    designer: the Designer to use (its cached problems are re-used: one long-lived Designer
        serves every contingency; nothing of it is changed by the call), or None for a new
        ``Designer(previous.formulation, previous.graph)`` (robust/soft without `previous`).
    source: Scenario, Grid, built-in name or TOML path (the plant as it is now: loads, lines).
    lost_links: iterable of (i, j), 0-based DG indices: DG i can no longer listen to DG j.
        The consensus graph is symmetric, so the link is dropped in both directions.
    previous: the Design in force; when given and the formulation keeps local gains
        (Formulation.keeps_local_gains: robust), its K0 is kept (re-certified per DG for the
        declared loads) and only the global stage is re-run (topology, k_ij, certificate);
        else the full design (local stage too) is made.
    absent_dgs: DG indices that no longer communicate (every link to or from them forbidden;
        the plant model still contains them -- for a DG physically removed pass a grid without it).

    Returns a Design with a valid certificate (zero slack, the certified matrix re-checked
    in numpy) whose k[i, j] == 0 for every forbidden (i, j) (and (j, i)); its
    certificate.covers says basis 'redesign' (K0 kept; 'design' when re-designed in full),
    forbidden_edges the lost links as edges [min, max] (and the Designer's standing
    Options.forbidden_links), gone_dgs the absent DGs.  Raises DesignError naming the stage
    ('redesign (input)', 'local (kept K0)', 'global (certificate, k = 0)', 'certificate', ...)
    when no such design exists.  Verification (eigenvalues, H-inf, simulation) is not run
    here: call codesign.verify.verify(design, scenario) if wanted.
    """
    if designer is None:
        designer = designer_for(previous) if previous is not None else Designer("robust", "soft")
    return designer.redesign_without(source, lost_links=lost_links, previous=previous, absent_dgs=absent_dgs)


def designer_for(design: Design) -> "Designer":
    """A Designer that re-designs as `design` was designed: its formulation, graph and options
    (Design.options: the execution, periods and local stage; the defaults for a file without)."""
    opts = design.options.options() if design.options is not None else None
    return Designer(design.formulation, design.graph, opts)


def design(source, formulation: str = "robust", graph: str = "soft", *, n: int | None = None,
           seed: int | None = None, options: Options | None = None, verify: bool = False,
           simulate: bool = False) -> Design:
    """One design (see module doc).  source: Scenario, Grid, built-in name or TOML path."""
    src = resolve(source, n, seed)
    return Designer(formulation, graph, options).design(src, verify=verify, simulate=simulate)


__all__ = ["Designer", "design", "designer_for", "redesign_without", "local_of_K0", "resolve", "law_from_design", "DesignError"]
