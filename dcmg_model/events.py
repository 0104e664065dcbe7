"""What events change in the plant: :class:`PlantState` (ZIP loads, closed lines, tripped
and leaving DGs), :func:`apply_event`, and the staircase of a ramped load event
(:class:`RampStep`, :func:`ramp_steps`, :func:`expand_ramps`).  Re-exported by
dcmg_model.model."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import numpy as np

from .equilibrium import Loads
from .network import arrays as grid_arrays
from .schema import DGLeaveEvent, DGTripEvent, Grid, GridError, LineEvent, LoadEvent, Scenario


@dataclass
class PlantState:
    """What events change: the ZIP loads, which lines are closed, which DGs are tripped."""

    loads: Loads
    closed: np.ndarray  # bool[L]
    tripped: np.ndarray  # bool[N]
    ramps: dict = field(default_factory=dict)  # (load field, DG) -> the ramp in progress there (RampStep.rid)
    leaving: np.ndarray | None = None  # bool[N]: announced as leaving, breaker still closed (DGLeaveEvent)
    # [ohm] per line, a resistor in series with the line (a breaker's pre-charge resistor while it
    # energises a dead bus: services/plant_events.py); None: none
    R_extra: np.ndarray | None = None

    def __post_init__(self):
        if self.leaving is None:
            self.leaving = np.zeros(len(self.tripped), bool)

    def R_lines(self, R: np.ndarray) -> np.ndarray:
        """[ohm] the lines' series resistance in force: R (the grid's) plus R_extra."""
        return R if self.R_extra is None else R + self.R_extra

    @property
    def gone(self) -> np.ndarray:
        """DGs out of the sharing: tripped or leaving (their current reference is 0)."""
        return self.tripped | self.leaving

    @classmethod
    def nominal(cls, grid: Grid) -> "PlantState":
        return cls(Loads.nominal(grid), np.ones(grid.L, bool), np.zeros(grid.N, bool))

    @classmethod
    def initial(cls, scenario: Scenario) -> "PlantState":
        """The nominal state with the scenario's t = 0 events applied (in their order)."""
        st = cls.nominal(scenario.grid)
        for ev in scenario.events:
            if ev.t == 0:
                apply_event(scenario.grid, st, ev)
        return st

    @property
    def active(self) -> np.ndarray:
        return ~self.tripped

    def copy(self) -> "PlantState":
        return PlantState(self.loads.copy(), self.closed.copy(), self.tripped.copy(), dict(self.ramps),
                          self.leaving.copy(), None if self.R_extra is None else self.R_extra.copy())


_PART_FIELDS = {"Z": ("Y",), "I": ("I",), "P": ("P",), "ZIP": ("Y", "I", "P")}


def _event_dgs(grid: Grid, event: LoadEvent) -> np.ndarray:
    """The DG indices a load event acts on ("*": all)."""
    return np.arange(grid.N) if event.dg == "*" else np.array([grid.dg_index(event.dg)])


def apply_event(grid: Grid, state: PlantState, event) -> str:
    """Apply one event to `state` (in place); returns a one-line description.

    LoadEvent: part Z (Y [S]), I (I [A]), P (P [W]) or ZIP of one DG or all ("*"),
    set to `scale` times the grid's nominal value or to an absolute `value`.
    LineEvent: open/close a line.  DGTripEvent: trip a DG (its converter current is 0).
    A ramped LoadEvent is applied at once (its final value); timelines expand it into
    RampStep events first (ramp_steps, expand_ramps).
    """
    if isinstance(event, LoadEvent):
        idx = _event_dgs(grid, event)
        if (event.scale is None) == (event.value is None):
            raise GridError(f"load event at t = {event.t}: give exactly one of scale or value")
        if event.value is not None and event.part == "ZIP":
            raise GridError(f"load event at t = {event.t}: value needs a single part Z, I or P")
        nom = grid_arrays(grid)
        for f in _PART_FIELDS[event.part]:
            for i in idx:
                state.ramps.pop((f, int(i)), None)  # a new value supersedes a ramp in progress
            arr = getattr(state.loads, f)
            if event.scale is not None:
                arr[idx] = getattr(nom, f)[idx] * event.scale
            else:
                arr[idx] = event.value
        how = f"x{event.scale:g}" if event.scale is not None else f"= {event.value:g}"
        who = "all DGs" if event.dg == "*" else grid.dgs[int(idx[0])].name
        return f"load {event.part} {how} at {who}"
    if isinstance(event, RampStep):
        for f, (idx, vals) in event.values.items():
            arr = getattr(state.loads, f)
            for i, v in zip(idx, vals):
                key = (f, int(i))
                if event.first:  # the ramp takes over this load part (superseding one in progress)
                    state.ramps[key] = event.rid
                elif state.ramps.get(key) != event.rid:
                    continue  # superseded by a later event on this part
                arr[i] = v
                if event.final:
                    state.ramps.pop(key, None)
        return event.label
    if isinstance(event, LineEvent):
        l = grid.line_index(event.line)
        state.closed[l] = bool(event.closed)
        return f"line {grid.lines[l].name} {'closed' if event.closed else 'opened'}"
    if isinstance(event, DGLeaveEvent):
        i = grid.dg_index(event.dg)
        if state.tripped[i]:
            return f"DG {grid.dgs[i].name} leaving: already tripped"
        state.leaving[i] = True
        return f"DG {grid.dgs[i].name} leaving (sheds its current, then its breaker opens)"
    if isinstance(event, DGTripEvent):
        i = grid.dg_index(event.dg)
        state.leaving[i] = False
        state.tripped[i] = not event.reclose
        return f"DG {grid.dgs[i].name} {'reclosed (joined)' if event.reclose else 'tripped'}"
    raise GridError(f"unknown event type {type(event).__name__}")


@dataclass
class RampStep:
    """One step of a ramped LoadEvent's staircase (internal, never on the wire or in a
    file): set the load arrays `values` {field: (DG indices, values)}.  `label` is the
    step's description: the ramped event's on the first step, "" on the others (a
    silent step: not listed among the applied events)."""

    t: float
    values: dict
    label: str = ""
    final: bool = False
    first: bool = False
    rid: int = 0  # the ramp it belongs to: a later event on the same load part supersedes it


_RAMP_IDS = itertools.count(1)


def ramp_steps(grid: Grid, state: PlantState, event: LoadEvent, step: float) -> list[RampStep]:
    """The staircase of a ramped load event, from the loads of `state` (those in force
    when the ramp starts) to the event's values: n = ceil(ramp / step) steps at
    t + k ramp / n (k = 0 .. n-1), step k setting the fraction (k + 1) / n of the
    change, so the load reaches its new value one step before t + ramp and the
    staircase lies on the linear ramp's right end points.  A ramp of 0 (or shorter
    than one step) is one step: the event itself.  A later event setting the same
    load part of a DG (a step or the first step of another ramp) supersedes the rest
    of this staircase there (PlantState.ramps)."""
    if not step > 0:
        raise GridError(f"ramp_steps: step = {step!r} s must be positive")
    import msgspec

    target = state.copy()
    descr = apply_event(grid, target, msgspec.structs.replace(event, ramp=0.0))  # the end state
    n = max(1, int(np.ceil(event.ramp / step - 1e-9)))
    fields = _PART_FIELDS[event.part]
    idx = _event_dgs(grid, event)
    start = {f: getattr(state.loads, f)[idx].copy() for f in fields}
    end = {f: getattr(target.loads, f)[idx].copy() for f in fields}
    label = descr + (f" (ramp {event.ramp * 1e3:g} ms, {n} steps)" if n > 1 else "")
    rid = next(_RAMP_IDS)
    out = []
    for k in range(n):
        frac = (k + 1) / n
        vals = {f: (idx, start[f] + (end[f] - start[f]) * frac) if k < n - 1 else (idx, end[f])
                for f in fields}
        out.append(RampStep(t=float(event.t) + k * event.ramp / n, values=vals,
                            label=label if k == 0 else "", final=k == n - 1, first=k == 0, rid=rid))
    return out


def expand_ramps(scenario: Scenario, step: float) -> list:
    """The scenario's events after t = 0 in time order, every ramped LoadEvent replaced
    by its RampStep staircase (ramp_steps, from the load state in force when the ramp
    starts: the state is advanced through the events in time order).  Events at equal
    times keep their order; a step of a ramp that falls on another event's time comes
    after it."""
    import heapq

    st = PlantState.initial(scenario)
    heap = [(float(e.t), n, e) for n, e in enumerate(e for e in scenario.events if e.t > 0)]
    heapq.heapify(heap)
    seq = len(heap)
    out = []
    while heap:
        t, _, e = heapq.heappop(heap)
        if isinstance(e, LoadEvent) and e.ramp > 0:
            steps = ramp_steps(scenario.grid, st, e, step)
            e = steps[0]  # applied now: it takes over the load part at once
            for s in steps[1:]:
                seq += 1
                heapq.heappush(heap, (s.t, seq, s))
        apply_event(scenario.grid, st, e)
        out.append(e)
    return out


