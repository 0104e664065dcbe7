"""Offline simulation of a scenario under a controller law.

Continuous mode (``control_period=None``): the closed loop of :mod:`dcmg_model.model`
is integrated segment by segment between events by a stiff solver (scipy LSODA by
default, or BDF / Radau) with the analytic Jacobian.  Tolerances: rtol = 1e-6 and
absolute tolerances of 1e-5 V on V, 1e-5 A on I_t and I_l, 1e-8 V s on v.

Sample-and-hold mode (``control_period=h``): at every sample t_k = k h the
:class:`DiscreteController` reads V(t_k), I_t(t_k), outputs u_k (held over
[t_k, t_k + h)) and advances its integrator (and its secondary states delta, when the
law has them) by forward Euler, v_{k+1} = v_k + h dv(V_k, I_t_k, v_k, delta_k),
delta_{k+1} = delta_k + h d delta(I_t_k).  The plant between samples is propagated
by an exponential integrator: its linear part (with the CPL linearised at the
voltages of the segment's start) exactly via expm, the remaining CPL nonlinearity
by ETD2RK (Cox-Matthews), second order in the step.  Measured against Radau
(rtol 1e-13) on the paper grid with the CPL 8 V away from its linearisation
point, one 1 ms period errs by 8e-4 V (2e-4 V with ``zoh_substeps=2``); near the
linearisation point the error is far smaller (tests/model/test_simulate.py).  In
this mode events take effect at the first sample instant at or after their time.

The run starts from the closed-loop steady state of the t = 0 load state
(:func:`dcmg_model.model.steady_state`), with the secondary states delta held at 0
(``frozen=secondary_frozen``: the rule shared with the plant service, whose controllers
start with delta = 0).  ``redesign(grid, plant_state)`` (returns an
OperatingPoint or None) is called for the initial state and after every event
to re-choose V_r, u_s, I_t_ref of a law that has ``set_operating_point``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from .model import (CPL_V_MIN, ClosedLoop, PlantState, RampStep, StateIndex, _cpl, apply_event, expand_ramps, held_mask,
                    secondary_frozen, steady_state)
from .network import arrays as grid_arrays
from .schema import DGLeaveEvent, Grid, GridError, Scenario

OUTPUT_DT = 1e-3  # [s] default sample interval of the trace in continuous mode


@dataclass
class SimResult:
    """A simulated run.

    t (T,) [s]; x (T, 3N+L+S) closed-loop states [V, I_t, v, I_l, delta] (S = 0 without a
    secondary layer); u (T, N) [V] the
    applied converter voltage V_t = clip(u, 0, V_dc); events: list of dicts
    {t, kind, description}; stages: list of dicts {t0, t1, V_r (N), label} (the
    reference in force between events); meta: run information.
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    events: list
    grid: Grid
    meta: dict
    stages: list = field(default_factory=list)

    def to_pandas(self):
        """The trace as a pandas DataFrame indexed by t [s] (the columns of trace_columns)."""
        import pandas as pd

        cols = trace_columns(self)
        return pd.DataFrame(cols).set_index("t")

    @property
    def idx(self) -> StateIndex:
        g = self.grid
        return StateIndex(g.N, g.L, int(self.x.shape[1]) - 3 * g.N - g.L)

    @property
    def V(self) -> np.ndarray:
        return self.x[:, self.idx.V]

    @property
    def I_t(self) -> np.ndarray:
        return self.x[:, self.idx.I_t]

    @property
    def v(self) -> np.ndarray:
        return self.x[:, self.idx.v]

    @property
    def I_l(self) -> np.ndarray:
        return self.x[:, self.idx.I_l]

    @property
    def delta(self) -> np.ndarray:
        """(T, S) [V] the secondary states (S = 0: none)."""
        return self.x[:, self.idx.delta]


# ---------------------------------------------------------------- discrete controller
class DiscreteController:
    """The sampled controller: u_k = law.u(V_k, I_t_k, v_k, delta_k); v_{k+1} = v_k + h dv_k;
    delta_{k+1} = delta_k + h d delta_k (when the law has secondary states, ``law.S``).

    Vectorised (``index=None``): ``step(V, I_t)`` with length-N arrays -> u (N,).
    One DG (``index=i``): ``step(V_i, I_ti, shares)`` -> u_i, where shares is a
    length-N array of the received I_tj/P_nj (entries of DGs it does not listen to
    are not read).  ``v`` and ``delta`` are the states (delta: (S,) vectorised, a float for
    one DG; 0 without a secondary layer).  Offline ZOH simulation and the services use this
    same class.
    """

    def __init__(self, law, period: float, index: int | None = None, v0=None, delta0=None):
        if not (period > 0 and math.isfinite(period)):
            raise GridError(f"control period = {period!r} s must be positive")
        self.law = law
        self.h = float(period)
        self.index = index
        N = law.N
        self.S = S = int(getattr(law, "S", 0))
        if index is None:
            self.v = np.zeros(N) if v0 is None else np.array(v0, float).reshape(N)
            self.delta = np.zeros(S) if delta0 is None or not S else np.array(delta0, float).reshape(S)
        else:
            if not 0 <= index < N:
                raise GridError(f"DiscreteController: index {index} out of range 0..{N - 1}")
            self.v = 0.0 if v0 is None else float(v0)
            self.delta = 0.0 if delta0 is None else float(delta0)

    def step(self, V, I_t, shares=None):
        if self.index is None:
            V = np.asarray(V, float)
            I_t = np.asarray(I_t, float)
            if hasattr(self.law, "local"):  # the per-DG laws, as the controllers run them
                return self._step_local(V, I_t)
            if self.S:
                d = self.delta
                u = self.law.u(V, I_t, self.v, d)
                self.v = self.v + self.h * self.law.dv(V, I_t, self.v, d)
                self.delta = d + self.h * self.law.ddelta(V, I_t, self.v, d)
                return u
            u = self.law.u(V, I_t, self.v)
            self.v = self.v + self.h * self.law.dv(V, I_t, self.v)
            return u
        i = self.index
        if shares is None:
            shares = np.full(self.law.N, np.nan)
        if self.S:
            d = self.delta
            u = self.law.u_local(i, float(V), float(I_t), self.v, shares, d)
            self.v = self.v + self.h * self.law.dv_local(i, float(V), float(I_t), self.v, shares, d)
            self.delta = d + self.h * self.law.ddelta_local(i, float(I_t), shares)
            return u
        u = self.law.u_local(i, float(V), float(I_t), self.v, shares)
        self.v = self.v + self.h * self.law.dv_local(i, float(V), float(I_t), self.v, shares)
        return u

    def _refresh_locals(self) -> None:
        """The per-DG LocalLaws of the law (HierarchicalLaw.local), rebuilt when it changed."""
        law = self.law
        if getattr(self, "_version", None) != law.version:
            self._locals = [law.local(i, self.h) for i in range(law.N)]
            self._version = law.version

    def setpoints(self, V, I_t) -> list:
        """The converter execution's network part of tick k for every DG (vectorised
        controller of a law with per-DG forms): [SetPoint] from LocalLaw.setpoint on the
        readings of tick k and the shares of tick k; delta advances (v is the firmware's)."""
        law = self.law
        self._refresh_locals()
        Il = np.asarray(I_t, float).tolist()
        dl = self.delta.tolist() if self.S else [0.0] * law.N
        shares = (np.asarray(I_t, float) / law.P_n).tolist()
        sps = []
        d1 = np.empty(law.N)
        for i, lw in enumerate(self._locals):
            sp, d1[i] = lw.setpoint(Il[i], shares, (), 0, dl[i])
            sps.append(sp)
        if self.S:
            self.delta = d1
        return sps

    def _step_local(self, V, I_t):
        """Every DG's dcmg_model.local_law.LocalLaw (HierarchicalLaw.local), each on its own
        measurements and the shares of tick k: the same code as the controller service."""
        law = self.law
        self._refresh_locals()
        Vl, Il, vl = V.tolist(), I_t.tolist(), self.v.tolist()
        dl = self.delta.tolist() if self.S else [0.0] * law.N
        shares = (I_t / law.P_n).tolist()
        u = np.empty(law.N)
        v1 = np.empty(law.N)
        d1 = np.empty(law.N)
        for i, lw in enumerate(self._locals):
            u[i], v1[i], d1[i] = lw.step(Vl[i], Il[i], vl[i], shares, (), 0, dl[i])
        self.v = v1
        if self.S:
            self.delta = d1
        return u


# ---------------------------------------------------------------- ZOH plant propagator
class ZOHPlant:
    """Propagates x_p = [V, I_t, I_l] over one period h with the input u held.

    dx/dt = A x + Bu sat(u) + b + r(V), with the CPL linearised at V0 inside A and
    r(V) = -(P/V - P/V0 + P (V - V0)/V0^2)/C_t the remainder; ETD2RK on r.
    """

    def __init__(self, arrays, state: PlantState, h: float, V0: np.ndarray, substeps: int = 1):
        a = arrays
        self.substeps = int(substeps)
        if self.substeps < 1:
            raise GridError(f"zoh_substeps = {substeps!r} must be a positive integer")
        h = h / self.substeps
        N, L = a.N, a.n_lines
        self.a, self.N, self.L, self.h = a, N, L, h
        n = 2 * N + L
        on = (~state.tripped).astype(float)
        cl = state.closed.astype(float)
        Bc = a.B * cl
        ld = state.loads
        self.P, self.Il, self.invC = ld.P, ld.I, 1.0 / a.C_t
        self.V0 = np.maximum(np.asarray(V0, float), CPL_V_MIN)
        A = np.zeros((n, n))
        g0 = -self.P / self.V0**2  # d(P/V)/dV at V0
        A[:N, :N] = np.diag(-(ld.Y + g0) * self.invC)
        A[:N, N:2 * N] = np.diag(self.invC)
        A[:N, 2 * N:] = -Bc * self.invC[:, None]
        A[N:2 * N, :N] = np.diag(-on / a.L_t)
        A[N:2 * N, N:2 * N] = np.diag(-a.R_t * on / a.L_t)
        A[2 * N:, :N] = Bc.T * (cl / a.L)[:, None]
        A[2 * N:, 2 * N:] = np.diag(-state.R_lines(a.R) * cl / a.L)
        self.b = np.zeros(n)
        self.b[:N] = -(ld.I + 2 * self.P / self.V0) * self.invC  # constant of the linearised CPL
        self.gu = on / a.L_t
        self.g0 = g0
        # [E, phi1, phi2] from one expm of the 3n augmented matrix
        M = np.zeros((3 * n, 3 * n))
        M[:n, :n] = A * h
        M[:n, n:2 * n] = np.eye(n)
        M[n:2 * n, 2 * n:] = np.eye(n)
        EM = expm(M)
        self.E = EM[:n, :n]
        self.F1 = h * EM[:n, n:2 * n]
        self.F2 = h * EM[:n, 2 * n:]
        self.F1V = np.ascontiguousarray(self.F1[:, :N])
        self.F2V = np.ascontiguousarray(self.F2[:, :N])
        self.F1I = np.ascontiguousarray(self.F1[:, N:2 * N])
        self.F1b = self.F1 @ self.b

    def _r(self, V):
        # the constant-current part I is in b; below CPL_V_MIN it collapses too (model._cpl)
        cur = self.P / V if V.min() >= CPL_V_MIN else _cpl(self.P, V, self.Il)[0] - self.Il
        # -(P/V)/C minus its linearisation (-(2P/V0 - P V/V0^2))/C
        return -(cur - 2 * self.P / self.V0 - self.g0 * V) * self.invC

    def step(self, xp: np.ndarray, u: np.ndarray) -> np.ndarray:
        """x_p after one control period with u held (V_t = clip(u, 0, V_dc))."""
        N = self.N
        V_t = np.minimum(np.maximum(u, 0.0), self.a.V_dc)
        c = self.F1b + self.F1I @ (V_t * self.gu)
        for _ in range(self.substeps):
            r0 = self._r(xp[:N])
            xa = self.E @ xp + c + self.F1V @ r0
            r1 = self._r(xa[:N])
            xp = xa + self.F2V @ (r1 - r0)
        return xp


# ---------------------------------------------------------------- the run
RAMP_STEP = 1e-3  # [s] staircase step of a ramped load event in a continuous simulation


def _event_groups(scenario: Scenario, step: float | None = None, expand: bool = True):
    """[(t, [events at t])] of the events after t = 0, in time order; ramped load
    events expanded into their staircase (model.expand_ramps) with `step` [s]
    (default RAMP_STEP), or left as they are (expand = False: the plant service expands
    each ramp when it starts, from the loads then in force, live events included)."""
    evs = (expand_ramps(scenario, RAMP_STEP if step is None else step) if expand
           else sorted([e for e in scenario.events if e.t > 0], key=lambda e: e.t))
    groups: list[tuple[float, list]] = []
    for e in evs:
        if groups and abs(groups[-1][0] - e.t) <= 1e-12:
            groups[-1][1].append(e)
        else:
            groups.append((float(e.t), [e]))
    return groups


def _kind(ev) -> str:
    return {"LoadEvent": "load", "LineEvent": "line", "DGTripEvent": "dg_trip", "DGLeaveEvent": "dg_leave",
            "RampStep": "load"}.get(
        type(ev).__name__, type(ev).__name__)


def _describe(grid: Grid, e) -> str:
    if isinstance(e, RampStep):
        return e.label
    return apply_event(grid, PlantState.nominal(grid), e)


ATOL = {"V": 1e-5, "I_t": 1e-5, "v": 1e-8, "I_l": 1e-5, "delta": 1e-7}  # [V], [A], [V s], [A], [V]


def ideal_redesign(grid, state: PlantState):
    """The `redesign` of an ideal manager: the operating point re-chosen for the plant state
    after every event (its loads, lines and DGs in service) - what codesign.verify's runs use."""
    from .equilibrium import operating_point
    return operating_point(grid, state.loads, state.closed, state.active)


def simulate(scenario: Scenario, law, *, control_period: float | None = None,
             redesign: Callable | None = None, progress: Callable | None = None,
             method: str = "LSODA", rtol: float = 1e-6, output_dt: float | None = None,
             x0: np.ndarray | None = None, zoh_substeps: int = 1, sensors=None,
             execution: str = "networked", primary_steps: int = 1, setpoint_delay: int = 0) -> SimResult:
    """Simulate `scenario` under `law` (see module doc).

    progress(t, duration) is called as the run advances (about every 5 % of it).
    output_dt: trace sample interval in continuous mode [s] (default 1 ms); in
    ZOH mode the trace is sampled at every control instant.  zoh_substeps: ETD2RK
    steps per control period for the plant (ZOH mode).  sensors: a
    dcmg_model.sensors.SensorModel (ZOH mode only): the controllers see its readings of V
    and I_t at tick k, as the plant service's controllers do (None: the states themselves).
    execution (ZOH mode): 'networked' (the whole law per control period) or 'converter'
    (dcmg_model/firmware.py: the network part per control period h as set-points, the local
    part in the converters at the primary period h / primary_steps, on readings with the
    converters' own noise when `sensors` has noise).  setpoint_delay (converter execution):
    the set-point of tick k is taken by the firmware this many primary periods later (a queue;
    0: at once, as in lockstep); until the first arrives the converters hold the set-points
    they are configured with (firmware.configure).
    """
    grid = scenario.grid
    a = grid_arrays(grid)
    N, L = grid.N, grid.L
    idx = StateIndex(N, L, int(getattr(law, "S", 0)))
    if redesign is not None and not hasattr(law, "set_operating_point"):
        raise GridError(f"redesign given but the {getattr(law, 'name', type(law).__name__)} law "
                        "has no operating point to re-choose")
    if control_period is not None and not (control_period > 0 and math.isfinite(control_period)):
        raise GridError(f"control_period = {control_period!r} s must be positive")
    if sensors is not None and sensors.enabled and control_period is None:
        raise GridError("sensors need the sampled controller (give control_period)")
    if execution not in ("networked", "converter"):
        raise GridError(f"execution = {execution!r}: expected 'networked' or 'converter'")
    if isinstance(primary_steps, bool) or not isinstance(primary_steps, int) or not 1 <= primary_steps <= 10000:
        raise GridError(f"primary_steps = {primary_steps!r}: expected an integer 1..10000 (primary periods "
                        "per control period)")
    if isinstance(setpoint_delay, bool) or not isinstance(setpoint_delay, int) or setpoint_delay < 0:
        raise GridError(f"setpoint_delay = {setpoint_delay!r}: expected an integer >= 0 (primary periods)")
    if setpoint_delay and execution != "converter":
        raise GridError(f"setpoint_delay = {setpoint_delay!r} needs execution = 'converter' (got {execution!r})")
    if execution == "converter" and (control_period is None or not hasattr(law, "local")):
        raise GridError("execution = 'converter' needs the sampled controller (give control_period) and a law "
                        f"with per-DG forms (the {getattr(law, 'name', type(law).__name__)} law has none)")
    wall0 = time.perf_counter()
    T = float(scenario.duration)
    state = PlantState.initial(scenario)
    events_log: list[dict] = [{"t": 0.0, "kind": _kind(e), "description": _describe(grid, e)}
                              for e in scenario.events if e.t == 0]
    prog = _Progress(progress, T)

    def do_redesign(t: float, log: bool = True):
        if redesign is None:
            return
        try:
            op = redesign(grid, state)
        except GridError as err:
            events_log.append({"t": t, "kind": "redesign_failed", "description": str(err)})
            return
        if op is not None:
            law.set_operating_point(op)
            if log:
                from .islands import describe

                isl = describe(grid, op)
                events_log.append({"t": t, "kind": "redesign",
                                   "description": isl or f"V_r mean {np.mean(op.V_r):.4f} V, I_s {op.I_s:.4f} A/kW"})

    if hasattr(law, "set_active"):
        law.set_active(state.active)
    do_redesign(0.0)
    x = steady_state(grid, state, law, frozen=secondary_frozen(grid, law)) if x0 is None else np.array(x0, float)
    if x.size != idx.n:
        raise GridError(f"x0 has {x.size} entries, expected {idx.n} = 3N + L + S (S = {idx.S} secondary states)")
    for e in scenario.events:
        if not 0.0 <= e.t <= T:
            raise GridError(f"scenario {scenario.name!r}: {type(e).__name__} at t = {e.t} s outside "
                            f"[0, duration = {T}] s")
        if isinstance(e, DGLeaveEvent):
            raise GridError(f"scenario {scenario.name!r}: dg_leave at t = {e.t} ({e.dg}) needs the plant "
                            "service's breaker logic (dcmg up, dcmg drill); offline, use dg_trip")
    groups = _event_groups(scenario, control_period)
    bounds = [0.0] + [g[0] for g in groups] + [T]
    stages, ts, xs, us = [], [], [], []
    counters = {"n_rhs": 0, "n_jac": 0, "n_steps": 0}
    ctrl = fw = None
    if control_period is not None:
        h = float(control_period)
        ctrl = DiscreteController(law, h, v0=x[idx.v], delta0=x[idx.delta])
        fw = None
        if execution == "converter":
            from .firmware import Firmware, command_now, configure, sensor_noise

            # the converters start on the law's set-points at x (as the plant's), then every
            # controller starts bumplessly from the converter's present command
            fw = Firmware(N, h / primary_steps, v0=x[idx.v])
            fw.M, fw.noise, fw.cache = primary_steps, sensor_noise(sensors, N), {}
            configure(fw, law, x[idx.I_t], h)
            if sensors is not None and sensors.enabled:
                u_now = command_now(idx.plant(x), fw, N, 0, fw.noise)
                fw.v = _bumpless_v0(law, a, h, *_measured(sensors, 0, x[idx.V], x[idx.I_t]), fw.v, ctrl.delta,
                                    target=u_now)
            ctrl.v = fw.v.copy()
            fw.delay, fw.queue = setpoint_delay, []  # [(primary tick it is taken at, set-points)]
        elif sensors is not None and sensors.enabled:  # as the services' controllers start (owner A)
            ctrl.v = _bumpless_v0(law, a, h, *_measured(sensors, 0, x[idx.V], x[idx.I_t]), ctrl.v, ctrl.delta)
        n_steps = int(round(T / h))
        step_of = [min(n_steps, int(math.ceil(b / h - 1e-9))) for b in bounds]
        step_of[-1] = n_steps
    else:
        dt = float(output_dt or OUTPUT_DT)
        t_grid = np.arange(0, int(math.floor(T / dt + 1e-9)) + 1) * dt
        if T - t_grid[-1] > 1e-9:
            t_grid = np.append(t_grid, T)
    for k in range(len(bounds) - 1):
        t0, t1 = bounds[k], bounds[k + 1]
        last = k == len(bounds) - 2
        silent = False  # a group of silent ramp steps continues the stage before it
        if k > 0:
            silent = all(isinstance(e, RampStep) and not e.label for e in groups[k - 1][1])
            for e in groups[k - 1][1]:
                d = apply_event(grid, state, e)
                if d:
                    events_log.append({"t": t0, "kind": _kind(e), "description": d})
            x[idx.I_t] = np.where(state.tripped, 0.0, x[idx.I_t])  # breaker opens: current forced to 0
            x[idx.I_l] = np.where(state.closed, x[idx.I_l], 0.0)
            if hasattr(law, "set_active"):
                law.set_active(state.active)
            # offline, the operating point follows every step of a ramp (an ideal manager;
            # without a bumpless transfer a single late switch would step u); logged at its end
            isl0 = np.array(getattr(law, "island", np.zeros(N, int)))
            do_redesign(t0, log=any(not isinstance(e, RampStep) or e.final for e in groups[k - 1][1]))
            if idx.S and not np.array_equal(isl0, getattr(law, "island", isl0)):
                # the islands changed: every secondary state restarts at 0, so that each new
                # island's sum of delta is 0 (what the live manager's configs do: delta_reset)
                x[idx.delta] = 0.0
                if ctrl is not None:
                    ctrl.delta = np.zeros_like(np.asarray(ctrl.delta, float))
        if silent and stages:
            stages[-1].update(t1=t1, V_r=np.array(law.V_r, float).tolist())
        else:
            stages.append({"t0": t0, "t1": t1, "V_r": np.array(law.V_r, float).tolist(),
                           "active": state.active.tolist(), "closed": state.closed.tolist(),
                           "label": "initial" if k == 0 else "; ".join(
                               d for d in (_describe(grid, e) for e in groups[k - 1][1]) if d)})
        if ctrl is None:
            sel = (t_grid >= t0 - 1e-12) & ((t_grid < t1 - 1e-12) | (last & (t_grid <= t1 + 1e-12)))
            x, xx = _run_continuous(a, state, law, x, t0, t1, t_grid[sel], method, rtol, prog, counters)
            tt = t_grid[sel]
            uu = ClosedLoop(a, state, law).u(xx)
        else:
            s0, s1 = step_of[k], step_of[k + 1]
            x, tt, xx, uu = _run_zoh(a, state, law, ctrl, x, s0, s1, h, last, prog, idx, counters,
                                     zoh_substeps, sensors, fw)
        ts.append(tt)
        xs.append(xx)
        us.append(uu)
    prog(T, force=True)
    wall = time.perf_counter() - wall0
    t_all = np.concatenate(ts)
    x_all = np.vstack(xs)
    u_all = np.minimum(np.maximum(np.vstack(us), 0.0), a.V_dc)
    meta = {
        "scenario": scenario.name, "controller": getattr(law, "name", type(law).__name__),
        "law": law.describe() if hasattr(law, "describe") else {},
        "mode": "continuous" if ctrl is None else "zoh", "control_period": control_period,
        "method": method if ctrl is None else "ZOH + ETD2RK (expm)",
        "rtol": rtol if ctrl is None else None, "atol": ATOL if ctrl is None else None,
        "zoh_substeps": zoh_substeps if ctrl is not None else None,
        "execution": execution if ctrl is not None else None,
        "primary_period": (control_period / primary_steps) if fw is not None else None,
        "primary": ({"lifted_builds": fw.cache.get("builds", 0), "stepped_periods": fw.cache.get("stepped", 0)}
                    if fw is not None else None),
        "setpoint_delay": setpoint_delay if fw is not None else None,
        **counters, "wall_time_s": wall, "duration_s": T,
        "speed_ratio": T / wall if wall > 0 else None, "redesign": redesign is not None,
    }
    return SimResult(t=t_all, x=x_all, u=u_all, events=events_log, grid=grid, meta=meta, stages=stages)


class _Progress:
    def __init__(self, cb, T):
        self.cb, self.T, self.next = cb, T, 0.0

    def __call__(self, t, force=False):
        if self.cb is not None and (force or t >= self.next):
            self.cb(min(float(t), self.T), self.T)
            self.next = float(t) + 0.05 * self.T


def _atol_vector(N: int, L: int, S: int = 0) -> np.ndarray:
    return np.concatenate([np.full(N, ATOL["V"]), np.full(N, ATOL["I_t"]),
                           np.full(N, ATOL["v"]), np.full(L, ATOL["I_l"]), np.full(S, ATOL["delta"])])


def _run_continuous(a, state, law, x, t0, t1, t_eval, method, rtol, prog, counters):
    cl = ClosedLoop(a, state, law)
    N, L = a.N, a.n_lines
    if prog.cb is not None:
        f0 = cl.rhs

        def fun(t, y):
            if t >= prog.next:
                prog(t)
            return f0(t, y)
    else:
        fun = cl.rhs
    te = t_eval if (t_eval.size and t_eval[-1] >= t1 - 1e-12) else np.append(t_eval, t1)
    # the stage's samples were selected within 1e-12 s of [t0, t1]: a ramp step off the output
    # grid (t0 = 0.578 + 5e-13) put the first one just outside t_span, which solve_ivp refuses
    te = np.clip(te, t0, t1)
    sol = solve_ivp(fun, (t0, t1), x, method=method, jac=cl.jac, rtol=rtol,
                    atol=_atol_vector(N, L, cl.S), t_eval=te)
    if sol.status != 0:
        raise GridError(f"integration failed at t = {sol.t[-1]:.6g} s: {sol.message}")
    counters["n_rhs"] += int(sol.nfev)
    counters["n_jac"] += int(sol.njev)
    y = sol.y.T.copy()
    held = held_mask(state, cl.S)
    y[:, held] = x[held]  # held states (tripped I_t and v, open-line I_l) stay exactly at their values
    return y[-1].copy(), y[:t_eval.size]


def _measured(sensors, k, V, I_t):
    """What the controllers read of V, I_t at tick k (dcmg_model.sensors; None: the states)."""
    if sensors is None or not sensors.enabled:
        return V, I_t
    return sensors.measure("V", k, V), sensors.measure("I_t", k, I_t)


def _bumpless_v0(law, a, h, V, I_t, v, delta, target=None):
    """The integrator states a controller starts with from its first readings V, I_t (a
    first config without v0, services/controller_law.ConfigIntake.start): v_i such that
    u_i = V_i + R_t,i I_ti (the filter's equilibrium command, dI_t/dt = 0), or u_i =
    target_i (the converter execution: the converter's present command); `v` where the
    law has no per-DG form or k_v = 0."""
    if not hasattr(law, "local"):
        return v
    from .local_law import LawError

    v = np.array(v, float)
    shares = (np.asarray(I_t) / law.P_n).tolist()
    dl = np.asarray(delta, float).tolist() if np.size(delta) == law.N else [0.0] * law.N
    for i in range(law.N):
        try:
            u_t = float(V[i] + a.R_t[i] * I_t[i]) if target is None else float(target[i])
            v[i] = law.local(i, h).v_for(u_t, float(V[i]), float(I_t[i]), shares, (), 0, dl[i])
        except LawError:
            pass
    return v


def _run_zoh(a, state, law, ctrl, x, s0, s1, h, last, prog, idx, counters, substeps=1, sensors=None, fw=None):
    N = a.N
    n_out = s1 - s0 + (1 if last else 0)
    tt = (s0 + np.arange(n_out)) * h
    xx = np.empty((n_out, x.size))
    uu = np.empty((n_out, N))
    if n_out == 0:
        return x, tt, xx, uu
    M = fw.M if fw is not None else 1
    plant = ZOHPlant(a, state, h / M, x[idx.V], substeps)
    xp = idx.plant(x)
    V_sl, I_sl = slice(0, N), slice(N, 2 * N)
    nsteps = s1 - s0
    for j in range(nsteps):
        V, I_t = xp[V_sl], xp[I_sl]
        xx[j, :2 * N] = xp[:2 * N]
        xx[j, idx.v] = ctrl.v if fw is None else fw.v
        xx[j, idx.I_l] = xp[2 * N:]
        xx[j, idx.delta] = ctrl.delta
        if fw is None:
            u = ctrl.step(*_measured(sensors, s0 + j, V, I_t))
            xp = plant.step(xp, u)
        elif fw.delay:  # the converter execution with the set-points taken fw.delay primary periods late
            xp, u = _run_delayed(plant.step, xp, fw, ctrl.setpoints(*_measured(sensors, s0 + j, V, I_t)), M, N,
                                 (s0 + j) * M)
        else:  # the converter execution: set-points of tick k, M primary periods (firmware.py)
            for i, sp in enumerate(ctrl.setpoints(*_measured(sensors, s0 + j, V, I_t))):
                fw.take(i, sp)
            from .firmware import propagate

            xp, u = propagate(plant, xp, fw, M, N, (s0 + j) * M, fw.noise, fw.cache)
        uu[j] = u
        if (j & 255) == 0:
            prog(tt[j])
    counters["n_steps"] += nsteps
    v_end = ctrl.v if fw is None else fw.v
    if fw is not None:
        ctrl.v = fw.v.copy()
    x_end = np.concatenate([xp[:2 * N], v_end, xp[2 * N:], ctrl.delta])
    if last and fw is not None and fw.delay:
        from .firmware import command_now

        xx[-1] = x_end
        _take_due(fw, s1 * M)
        uu[-1] = command_now(xp, fw, N, s1 * M, fw.noise)
    elif last and fw is not None:
        from .firmware import command_now

        xx[-1] = x_end
        d_end = ctrl.delta.copy() if idx.S else ctrl.delta
        for i, sp in enumerate(ctrl.setpoints(*_measured(sensors, s1, xp[V_sl], xp[I_sl]))):
            fw.take(i, sp)  # the set-points of the closing tick (as the plant takes them)
        ctrl.delta = d_end
        uu[-1] = command_now(xp, fw, N, s1 * M, fw.noise)
    elif last:
        xx[-1] = x_end
        uu[-1] = law.u(*_measured(sensors, s1, x_end[idx.V], x_end[idx.I_t]), x_end[idx.v],
                       *((x_end[idx.delta],) if idx.S else ()))
    return x_end, tt, xx, uu


def _take_due(fw, m: int) -> None:
    """The firmware takes the queued set-points due at or before primary tick m."""
    while fw.queue and fw.queue[0][0] <= m:
        for i, sp in enumerate(fw.queue.pop(0)[1]):
            fw.take(i, sp)


def _run_delayed(step, xp, fw, sps, M: int, N: int, m0: int):
    """One control period of the converter execution with a set-point delay (setpoint_delay):
    the set-points `sps` of this tick (primary tick m0) are queued to be taken at m0 + fw.delay;
    the M primary periods run in pieces between the queued set-points' take ticks.  A firmware
    that holds none yet takes `sps` at once.  Returns (xp, u of the first primary tick)."""
    from .firmware import run_primary

    if not fw.loaded.all():
        for i, sp in enumerate(sps):
            fw.take(i, sp)
    fw.queue.append((m0 + fw.delay, sps))
    m, end, u_first = m0, m0 + M, None
    while m < end:
        _take_due(fw, m)
        nxt = min(end, fw.queue[0][0]) if fw.queue else end
        xp, u = run_primary(step, xp, fw, nxt - m, N, m, fw.noise)
        u_first = u if u_first is None else u_first
        m = nxt
    return xp, u_first


# ---------------------------------------------------------------- trace file
TRACE_FORMAT = "Apache Parquet (pyarrow), one row per sample"


def trace_columns(result: SimResult) -> dict[str, np.ndarray]:
    """Columns of the trace: t [s], V_<dg> [V], I_t_<dg> [A], v_<dg> [V s], (delta_<dg> [V] with a
    secondary layer), I_<line> [A], u_<dg> [V]."""
    g, idx = result.grid, result.idx
    cols: dict[str, np.ndarray] = {"t": result.t}
    for name, sl in (("V", idx.V), ("I_t", idx.I_t), ("v", idx.v)) + ((("delta", idx.delta),) if idx.S else ()):
        block = result.x[:, sl]
        for i, dg in enumerate(g.dgs):
            cols[f"{name}_{dg.name}"] = block[:, i]
    for l, ln in enumerate(g.lines):
        cols[f"I_{ln.name}"] = result.x[:, idx.I_l][:, l]
    for i, dg in enumerate(g.dgs):
        cols[f"u_{dg.name}"] = result.u[:, i]
    stage = np.zeros(result.t.size, np.int32)
    for k, st in enumerate(result.stages[1:], start=1):
        stage[result.t >= st["t0"] - 1e-12] = k
    cols["stage"] = stage
    return cols


def write_trace(result: SimResult, path) -> None:
    """Write the trace as Parquet; run metadata (meta, events, stages) in the schema metadata."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table(trace_columns(result))
    md = {b"dcmg.meta": json.dumps(result.meta, default=_json_default).encode(),
          b"dcmg.events": json.dumps(result.events, default=_json_default).encode(),
          b"dcmg.stages": json.dumps(result.stages, default=_json_default).encode(),
          b"dcmg.format": b"dcmg.trace/1"}
    table = table.replace_schema_metadata({**(table.schema.metadata or {}), **md})
    pq.write_table(table, str(path), compression="zstd")


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def metrics(result: SimResult) -> dict:
    """Per-stage metrics (see :mod:`dcmg_model.metrics`)."""
    from .metrics import metrics as _m
    return _m(result)


# ---------------------------------------------------------------- droop tuning
def droop_cost(result) -> tuple[float, bool]:
    """(J, feasible) of a droop run:
        J = mean_t max_i |V_i - V_ref| / V_ref  +  mean_t max_i |I_ti/P_ni - mean_j I_tj/P_nj| / I_s,nom
    (I_s,nom = :func:`nominal_sharing_ratio`: the sharing error relative to the rated
    sharing ratio, which stays well defined when a transient takes the mean current
    through zero); feasible iff every stage ends with all voltages inside [V_min, V_max]."""
    from .model import nominal_sharing_ratio
    g = result.grid
    P_n = np.array([d.P_n for d in g.dgs])
    T = result.t[-1] - result.t[0]
    dv = np.abs(result.V - g.V_ref).max(axis=1) / g.V_ref
    r = result.I_t / P_n
    sp = np.abs(r - r.mean(axis=1, keepdims=True)).max(axis=1) / nominal_sharing_ratio(g)
    J = float((np.trapezoid(dv, result.t) + np.trapezoid(sp, result.t)) / T)
    ends = [np.searchsorted(result.t, st["t1"] - 1e-12) - 1 for st in result.stages]
    Vend = result.V[np.clip(ends, 0, result.t.size - 1)]
    feasible = bool(np.all(Vend >= g.V_min) and np.all(Vend <= g.V_max))
    return J, feasible


def tune_droop(scenario: Scenario | None = None, K0=None, bounds=(0.02, 1.0), xatol: float = 0.01):
    """1-D search of the droop fraction rho (m = rho (V_ref - V_min) / I_s,nominal) that
    minimises :func:`droop_cost` on `scenario` (default: the paper's) with inner gains K0
    (default :func:`local_pi_gains`).  Infeasible rho cost J + 1.  Returns
    {"rho", "m", "cost", "evaluations": [(rho, J, feasible)]}."""
    from scipy.optimize import minimize_scalar

    from .model import DroopLaw, droop_slope
    from .scenarios import paper

    sc = paper() if scenario is None else scenario
    g = sc.grid
    evals = []

    def f(rho):
        r = simulate(sc, DroopLaw(g, K0=K0, m=droop_slope(g, rho)))
        J, ok = droop_cost(r)
        evals.append((float(rho), J, ok))
        return J if ok else J + 1.0

    res = minimize_scalar(f, bounds=bounds, method="bounded", options={"xatol": xatol})
    rho = float(res.x)
    return {"rho": rho, "m": droop_slope(g, rho), "cost": float(res.fun), "evaluations": evals}
