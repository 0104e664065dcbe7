"""What every formulation shares: :class:`Options`, :class:`Problem`, :class:`Solution`, the
:class:`Formulation` interface, link extraction and the certificate verdict.

A formulation turns a Problem (grid, declared load states, tight sector, options, and the links
this call may not use) into a Solution (K0, indices, k, gamma, the certificate matrix and its
numbers) or raises :class:`codesign.errormodel.DesignError` naming the stage that failed and
the nearest numbers.  The formulations themselves are in :mod:`codesign.formulations`
(``robust``, and the registry) and :mod:`codesign.paper` (``paper``); this module imports
neither, so the graph stays acyclic: problem <- paper <- formulations <- pipeline.
"""

from __future__ import annotations

import functools

from dataclasses import dataclass, field
from typing import Callable, ClassVar

import numpy as np

from dcmg_model.schema import Grid

from .errormodel import DesignError, LoadState, NetworkedModel, Sector
from .global_ import LINK_TOL, check_forbidden


@dataclass
class Options:
    graph: str = "soft"
    structure: str | None = None  # 'full' | 'pi' (default per formulation)
    w_share: float = 2.0  # weight of the sharing-disagreement output [1/(A/kW)] (robust)
    mu_comm: float = 1.0  # weight of the communication cost (relative to gamma^2)
    kmax: float = 2.0  # bound on |k_ij| [V per A/kW]
    soft_factor: float = 4.0  # cost factor of a non-physical link (soft graph)
    link_tol: float = LINK_TOL
    # ((i, j), ...): DG i may never listen to DG j (0-based), in every design made with these
    # options.  The links lost in one contingency are not options: they are per call
    # (Problem.lost, Designer.redesign_without(lost_links=, absent_dgs=)).
    forbidden_links: tuple = ()
    n_bisect: int = 1  # bisection steps on the consensus magnitude after a shrink (robust)
    n_shrink: int = 3  # certification attempts, the magnitude divided by 4 after each failure
    n_scan: int = 7  # magnitudes tried in the consensus line search (robust)
    # local pole-placement candidates (robust, codesign.local.choose_gains): each DG's roots at
    # -alpha omega, -zeta omega +/- j omega sqrt(1 - zeta^2); omega [rad/s], zeta, alpha [-]
    omegas: tuple = (150.0, 200.0, 250.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
    zetas: tuple = (0.2, 0.3, 0.5, 0.7, 1.0)
    alphas: tuple = (0.1, 0.3, 1.0)
    # how the robust local stage finds K0 (codesign.local): 'scan' (the pole-placement candidates
    # above), 'synthesis' (the local synthesis LMI, K0 and the local L2 gain together,
    # synthesize_gains; structure 'full' only) or 'auto' (the scan, and the synthesis where no
    # scan candidate passes the gain bound and the certificate)
    local_method: str = "auto"
    gain_family: str = "matched"  # 'matched' (per unit of rating, local.matched_placement) | 'per_dg'
    # required decay rate [1/s] of the linearised networked closed loop at every declared load
    # state: max Re eig <= -decay_rate, with the local gains alone and with the consensus
    # (robust; None or 0: no requirement).  Bounded by the lines: no gains of this law beat
    # min_l R_l/L_l (about 1.7 1/s on the benchmark), see codesign.local.network_decay.
    decay_rate: float | None = 0.25
    # [s] the period the local law is executed at (robust, codesign.local.choose_gains): a
    # candidate must keep the local loop alone stable sampled at it (plant under ZOH, the
    # integrator by forward Euler: codesign.sampled.local_radius < 1 at every declared state) --
    # the networked execution's control period h, or the converter firmware's primary period
    # h_p (docs/theory.md "Two executions").  None: no sampling check (the designs made before).
    sampled_period: float | None = None
    # the execution the design is for (docs/theory.md "Two executions"): 'networked' (the whole
    # law per control period: the secondary stage checks that loop sampled at control_period) or
    # 'converter' (the local law in the converters' firmware at control_period / primary_steps,
    # the network part per control period, taken one period late: the secondary stage checks
    # that lifted loop, codesign.sampled, and the local stage checks the local loop at the
    # primary period unless sampled_period says otherwise)
    execution: str = "networked"
    control_period: float = 1e-3  # [s] the networked execution's h, the converter's secondary period T_s
    primary_steps: int = 10  # converter: firmware periods per control period (10 kHz at 1 ms)
    # the secondary layer is kept only where it earns its place (codesign.secondary.earned): in
    # the nonlinear run of a scenario's declared events (Designer.design of a Scenario) the
    # sharing-spread integral of every event below that of no coordination (k = 0, no layer);
    # else the scan's larger admissible magnitudes are tried (re-certified), then the layer is dropped
    secondary_earns: bool = True
    p_dg: float = 0.1  # paper: p_i
    p_line: float = 0.01  # paper: p-bar_l

    def __post_init__(self):
        if self.execution not in ("networked", "converter"):
            raise ValueError(f"Options.execution = {self.execution!r}: expected 'networked' or 'converter'")
        cp_ = self.control_period
        if isinstance(cp_, bool) or not isinstance(cp_, (int, float)) or not (np.isfinite(cp_) and cp_ > 0):
            raise ValueError(f"Options.control_period = {cp_!r} s: expected a positive number")
        dr = self.decay_rate
        if dr is not None and (isinstance(dr, bool) or not isinstance(dr, (int, float)) or not (np.isfinite(dr) and dr >= 0)):
            raise ValueError(f"Options.decay_rate = {dr!r} 1/s: expected a finite number >= 0 or None")
        M = self.primary_steps
        if isinstance(M, bool) or not isinstance(M, (int, np.integer)) or not 1 <= M <= 10000:
            raise ValueError(f"Options.primary_steps = {M!r}: expected an integer 1..10000")

    @property
    def local_period(self) -> float | None:
        """[s] the period the local loop must run stably sampled at: sampled_period, else the
        converter's primary period (converter execution), else None (no sampling check)."""
        if self.sampled_period is not None:
            return self.sampled_period
        return self.control_period / self.primary_steps if self.execution == "converter" else None


@dataclass
class Problem:
    grid: Grid
    states: list[LoadState]
    sector: Sector
    options: Options
    extra_events: list = field(default_factory=list)  # (LoadState, LoadState) pairs for the transient objective
    # links this call may not use, on top of options.forbidden_links: ((i, j), ...) DG i may
    # not listen to DG j (the lost links and every link of an absent DG of a contingency)
    lost: tuple = ()
    # a contingency of a family (one grid, many forbidden-link patterns): the global stage's
    # problems are built for the grid without any forbidden link and the forbidden ones are
    # Parameter values (a mask), so every member re-solves the same cvxpy problems (DPP)
    shared: bool = False
    _model: NetworkedModel | None = field(default=None, init=False, repr=False, compare=False)

    @property
    def model(self) -> NetworkedModel:
        if self._model is None:
            self._model = NetworkedModel.of(self.grid, self.sector.Y_A)
        return self._model

    @functools.cached_property
    def cross_island(self) -> tuple[tuple[int, int], ...]:
        """The pairs (i, j) of DGs in different islands of the grid's lines (docs/theory.md
        "Islands"): proportional sharing across islands is meaningless, so no consensus or
        secondary link crosses them; the LMIs of the islands are then decoupled (the
        certificate is block-diagonal over the islands)."""
        from dcmg_model.islands import cross_pairs

        return tuple(cross_pairs(self.grid))

    @property
    def forbidden(self) -> tuple[tuple[int, int], ...]:
        """Every pair (i, j) the design may not use (options' and this call's), normalised;
        a pair out of range is a DesignError naming it."""
        try:
            return check_forbidden(self.grid.N, tuple(self.options.forbidden_links) + tuple(self.lost)
                                   + self.cross_island)
        except ValueError as e:
            raise DesignError("redesign (input)", str(e)) from None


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
    check: Callable | None = None  # re-evaluates (min eig W, min eig P) from the stored numbers (numpy)
    timing: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def verdict(self) -> tuple[bool, float, float]:
        """(valid, min eig W, min eig P) with W re-evaluated in numpy from the stored numbers:
        valid iff W > 0 (and every storage block P > 0 where the formulation has one) with
        zero slack (errata 7) and a solver status of optimal / optimal_inaccurate (recorded
        beside it, never the reason for validity on its own)."""
        w_re, p_re = self.check()
        valid = bool(w_re > 0 and (not np.isfinite(p_re) or p_re > 0) and self.slack_trace == 0.0
                     and self.status in ("optimal", "optimal_inaccurate"))
        return valid, float(w_re), float(p_re)


def link_list(k: np.ndarray, tol: float) -> list[list[int]]:
    """[[i, j], ...] where |k_ij| > tol * max |k| (DG i listens to DG j)."""
    mx = float(np.max(np.abs(k))) if k.size else 0.0
    if mx == 0:
        return []
    return [[int(i), int(j)] for i, j in zip(*np.nonzero(np.abs(k) > tol * mx))]


class Formulation:
    """The interface of a formulation (see the module doc).  Instances are long-lived: the
    cvxpy problems are built on the first call and later calls with the same structure only
    refill Parameters (DPP).  A subclass sets the capabilities below and implements what
    they promise; the base raises a DesignError naming the formulation for the others."""

    name: ClassVar[str] = ""
    default_structure: ClassVar[str] = ""
    # solve(p, loc=...) keeps the given local stage (local_of(p, K0)) and re-runs only the
    # global stage (topology, k_ij, certificate): a re-design without lost links keeps K0
    keeps_local_gains: ClassVar[bool] = False
    # recertify(p, prev) keeps the gains of prev and re-solves only the certificate for the
    # new loads (a re-design after a load change)
    recertifies: ClassVar[bool] = False

    def structure(self, o: Options) -> str:
        return o.structure or self.default_structure

    def solve(self, p: Problem, loc: dict | None = None) -> Solution:
        raise NotImplementedError

    def local_of(self, p: Problem, K0) -> dict:
        """The local stage for given gains K0 (N, 3), re-checked for p's loads."""
        raise self._cannot_keep()

    def recertify(self, p: Problem, prev: Solution, force_solve: bool = True) -> Solution:
        raise DesignError("re-design", f"the {self.name!r} formulation cannot re-certify given gains for new "
                          "loads (make a full design)")

    def _cannot_keep(self) -> DesignError:
        return DesignError("local (kept K0)", f"the {self.name!r} formulation synthesises its own local gains: "
                           "it cannot keep given ones (make a full design)")
