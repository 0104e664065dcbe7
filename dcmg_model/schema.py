"""The one schema of dcmg: grids, scenarios and their events, as msgspec Structs.

Units (SI unless stated):
    R_t, R [ohm]; L_t, L [H]; C_t [F]; V_ref, V_min, V_max, V_dc [V];
    load Y [S], I [A], P [W]; P_n [kW] (the paper's power rating, used only
    as a current-sharing weight: I_t/P_n is in A/kW); positions in the unit square.

The same Structs are read from TOML (files people edit), written to JSON
(artifacts) and to MessagePack (the wire).  Validation is separate from decoding
(:func:`validate_grid`, :func:`validate_scenario`) and raises
:class:`GridError` naming the entry, the field and the value.
"""

from __future__ import annotations

from typing import Literal, Union

import msgspec


class GridError(ValueError):
    """A grid or scenario that cannot be used; the message names entry, field and value."""


class Load(msgspec.Struct, forbid_unknown_fields=True):
    """ZIP load at a DG's PCC: I_L(V) = Y V + I + P / V (Eq:LoadModel)."""

    Y: float = 0.0  # [S] constant-impedance part (Y = 1/R_L)
    I: float = 0.0  # [A] constant-current part
    P: float = 0.0  # [W] constant-power part (CPL)

    def current(self, V):
        return self.Y * V + self.I + self.P / V


class Position(msgspec.Struct, forbid_unknown_fields=True):
    x: float = 0.0
    y: float = 0.0


class DG(msgspec.Struct, forbid_unknown_fields=True):
    """Distributed generator: averaged converter behind an RLC filter (DGEQ)."""

    name: str
    R_t: float  # [ohm]
    L_t: float  # [H]
    C_t: float  # [F]
    P_n: float  # [kW] power rating (current-sharing weight)
    V_dc: float = 120.0  # [V] converter input voltage: V_t is saturated to [0, V_dc]
    load: Load = msgspec.field(default_factory=Load)
    position: Position = msgspec.field(default_factory=Position)


class Line(msgspec.Struct, forbid_unknown_fields=True):
    """RL transmission line; positive current flows from `from` to `to` (Eq:line)."""

    name: str
    from_: Union[int, str] = msgspec.field(name="from")  # DG name or 0-based index
    to: Union[int, str] = 0
    R: float = 0.0  # [ohm]
    L: float = 0.0  # [H]
    # a current meter on the line (dcmg_model/sensors.py): its current is measured and
    # published on telemetry; unmetered lines read NaN there (their breaker state is still seen)
    meter: bool = True


class Grid(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    V_ref: float  # [V] desired reference voltage V-bar_r
    V_min: float  # [V] lower bound of the operating window for V_r
    V_max: float  # [V] upper bound of the operating window for V_r
    dgs: list[DG]
    lines: list[Line]
    # Explicit bounds on the current-sharing ratio I_s = I_t/P_n in A/kW
    # (errata item 9).  None for I_s_max means twice the rated current:
    # 2 * 1000 / V_ref A/kW (a DG of P_n kW at V_ref carries 1000 P_n / V_ref A).
    I_s_min: float = 0.0
    I_s_max: float | None = None

    @property
    def I_s_upper(self) -> float:
        return self.I_s_max if self.I_s_max is not None else 2000.0 / self.V_ref

    @property
    def N(self) -> int:
        return len(self.dgs)

    @property
    def L(self) -> int:
        return len(self.lines)

    def dg_index(self, ref: int | str) -> int:
        """0-based index of a DG given its name or index."""
        if isinstance(ref, bool):
            raise GridError(f"DG reference {ref!r} is a bool, expected a name or 0-based index")
        if isinstance(ref, int):
            if 0 <= ref < len(self.dgs):
                return ref
            raise GridError(f"DG index {ref} out of range 0..{len(self.dgs) - 1}")
        for i, dg in enumerate(self.dgs):
            if dg.name == ref:
                return i
        raise GridError(f"unknown DG {ref!r} (known: {', '.join(d.name for d in self.dgs)})")

    def line_index(self, ref: int | str) -> int:
        if isinstance(ref, int) and not isinstance(ref, bool):
            if 0 <= ref < len(self.lines):
                return ref
            raise GridError(f"line index {ref} out of range 0..{len(self.lines) - 1}")
        for l, ln in enumerate(self.lines):
            if ln.name == ref:
                return l
        raise GridError(f"unknown line {ref!r} (known: {', '.join(l.name for l in self.lines)})")

    def endpoints(self) -> list[tuple[int, int]]:
        """(from, to) 0-based DG indices of every line."""
        return [(self.dg_index(ln.from_), self.dg_index(ln.to)) for ln in self.lines]


# ---------------------------------------------------------------- events
LoadPart = Literal["Z", "I", "P", "ZIP"]


class LoadEvent(msgspec.Struct, tag="load", tag_field="kind", forbid_unknown_fields=True):
    """Set a ZIP part of one DG's load (or of all, dg = "*").

    Exactly one of `scale` (times the grid's nominal value) or `value`
    (absolute, in the part's unit: Z in S, I in A, P in W) is given.

    ramp [s]: 0 is a step (a breaker); ramp > 0 is a load switched through a soft
    start / soft stop: the part moves linearly from its value at t to the new one at
    t + ramp, as a staircase of one step per control period (per millisecond in a
    continuous simulation; dcmg_model.model.ramp_steps).  Not allowed at t = 0 (the
    initial load state has no history).
    """

    t: float
    dg: Union[int, str] = "*"
    part: LoadPart = "ZIP"
    scale: float | None = None
    value: float | None = None
    ramp: float = 0.0


class LineEvent(msgspec.Struct, tag="line", tag_field="kind", forbid_unknown_fields=True):
    """Open (closed = false) or close a line."""

    t: float
    line: Union[int, str]
    closed: bool


class DGTripEvent(msgspec.Struct, tag="dg_trip", tag_field="kind", forbid_unknown_fields=True):
    """Trip a DG: its converter current is forced to zero (breaker opens), its load stays.
    reclose = true closes the breaker again: the DG (re)joins (plug-and-play, docs/drills.md)."""

    t: float
    dg: Union[int, str]
    reclose: bool = False


class DGLeaveEvent(msgspec.Struct, tag="dg_leave", tag_field="kind", forbid_unknown_fields=True):
    """A DG leaves gracefully (plug-and-play, docs/drills.md): it is announced as leaving
    (the manager re-designs without it while its converter still runs, its current
    reference 0), and its breaker opens once |I_t| < I_open [A] or `timeout` [s] after
    the announcement, whichever comes first.  The plant service's breaker logic (dcmg up,
    dcmg drill) carries it out; the offline simulation refuses it (use dg_trip there)."""

    t: float
    dg: Union[int, str]
    I_open: float = 0.3
    timeout: float = 1.0


Event = Union[LoadEvent, LineEvent, DGTripEvent, DGLeaveEvent]


class Scenario(msgspec.Struct, forbid_unknown_fields=True):
    """A grid, a timeline of events and a duration [s].

    Events with t = 0 define the initial load state; the run starts from the
    steady state of that state.
    """

    name: str
    grid: Grid
    duration: float
    events: list[Event] = msgspec.field(default_factory=list)
    description: str = ""


# ---------------------------------------------------------------- validation
def _positive(where: str, field: str, value: float) -> None:
    if not (isinstance(value, (int, float)) and value == value and value > 0):
        raise GridError(f"{where}: {field} = {value!r} must be positive")


def validate_grid(grid: Grid) -> Grid:
    """Check a grid; raise GridError naming entry, field and value. Returns the grid."""
    if grid.N == 0:
        raise GridError(f"grid {grid.name!r}: dgs is empty")
    for f in ("V_ref", "V_min", "V_max"):
        _positive(f"grid {grid.name!r}", f, getattr(grid, f))
    if grid.V_min >= grid.V_max:
        raise GridError(
            f"grid {grid.name!r}: V_min = {grid.V_min} must be below V_max = {grid.V_max}"
        )
    if not (grid.V_min <= grid.V_ref <= grid.V_max):
        raise GridError(
            f"grid {grid.name!r}: V_ref = {grid.V_ref} outside [V_min, V_max] = [{grid.V_min}, {grid.V_max}]"
        )
    if grid.I_s_min < 0 or grid.I_s_min >= grid.I_s_upper:
        raise GridError(
            f"grid {grid.name!r}: I_s bounds [{grid.I_s_min}, {grid.I_s_upper}] A/kW must satisfy 0 <= I_s_min < I_s_max"
        )
    names = set()
    for i, dg in enumerate(grid.dgs):
        where = f"dgs[{i}] ({dg.name!r})"
        if dg.name in names:
            raise GridError(f"{where}: duplicate DG name {dg.name!r}")
        names.add(dg.name)
        for f in ("R_t", "L_t", "C_t", "P_n", "V_dc"):
            _positive(where, f, getattr(dg, f))
        for f in ("Y", "I", "P"):
            v = getattr(dg.load, f)
            if not (v == v) or v < 0:
                raise GridError(f"{where}: load.{f} = {v!r} must be non-negative")
        if dg.V_dc <= grid.V_max:
            raise GridError(
                f"{where}: V_dc = {dg.V_dc} V must exceed V_max = {grid.V_max} V (a buck converter cannot reach V_max)"
            )
    seen: dict[frozenset, str] = {}
    lnames = set()
    for l, ln in enumerate(grid.lines):
        where = f"lines[{l}] ({ln.name!r})"
        if ln.name in lnames:
            raise GridError(f"{where}: duplicate line name {ln.name!r}")
        lnames.add(ln.name)
        try:
            a = grid.dg_index(ln.from_)
        except GridError as e:
            raise GridError(f"{where}: from = {ln.from_!r}: {e}") from None
        try:
            b = grid.dg_index(ln.to)
        except GridError as e:
            raise GridError(f"{where}: to = {ln.to!r}: {e}") from None
        if a == b:
            raise GridError(f"{where}: self-loop, from = to = {grid.dgs[a].name!r}")
        key = frozenset((a, b))
        if key in seen:
            raise GridError(
                f"{where}: duplicate line between {grid.dgs[a].name!r} and {grid.dgs[b].name!r} (also {seen[key]!r})"
            )
        seen[key] = ln.name
        _positive(where, "R", ln.R)
        _positive(where, "L", ln.L)
    comps = connected_components(grid.N, grid.endpoints())
    if len(comps) > 1:
        parts = "; ".join("{" + ", ".join(grid.dgs[i].name for i in c) + "}" for c in comps)
        raise GridError(f"grid {grid.name!r}: physical graph is disconnected: {parts}")
    return grid


def connected_components(n: int, edges: list[tuple[int, int]]) -> list[list[int]]:
    parent = list(range(n))

    def find(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for a, b in edges:
        parent[find(a)] = find(b)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values())


def check_ramp(ev: LoadEvent, live: bool = False) -> None:
    """A load event's ramp [s]: finite, >= 0, and 0 at t = 0 in a scenario (GridError
    naming it); live (an EventMsg: its t is ignored) the t = 0 rule does not apply."""
    r = ev.ramp
    if not (isinstance(r, (int, float)) and r == r and 0 <= r < float("inf")):
        raise GridError(f"ramp = {r!r} s must be a finite number >= 0")
    if r > 0 and ev.t == 0 and not live:
        raise GridError(f"ramp = {r} s at t = 0: the initial load state has no ramp (give ramp = 0)")


def check_leave(grid: Grid, ev: DGLeaveEvent) -> None:
    grid.dg_index(ev.dg)
    for f in ("I_open", "timeout"):
        v = getattr(ev, f)
        if not (isinstance(v, (int, float)) and v == v and 0 < v < float("inf")):
            raise GridError(f"{f} = {v!r} must be a positive finite number")


def validate_scenario(sc: Scenario) -> Scenario:
    validate_grid(sc.grid)
    _positive(f"scenario {sc.name!r}", "duration", sc.duration)
    for k, ev in enumerate(sc.events):
        where = f"scenario {sc.name!r}: events[{k}] ({type(ev).__name__})"
        if not (0 <= ev.t <= sc.duration):
            raise GridError(f"{where}: t = {ev.t} outside [0, duration = {sc.duration}]")
        try:
            if isinstance(ev, LoadEvent):
                if ev.dg != "*":
                    sc.grid.dg_index(ev.dg)
                if (ev.scale is None) == (ev.value is None):
                    raise GridError(
                        f"give exactly one of scale or value (scale = {ev.scale!r}, value = {ev.value!r})"
                    )
                if ev.value is not None and ev.part == "ZIP":
                    raise GridError("value needs a single part Z, I or P (part = 'ZIP')")
                v = ev.scale if ev.scale is not None else ev.value
                if v < 0:
                    raise GridError(f"{'scale' if ev.scale is not None else 'value'} = {v} must be non-negative")
                check_ramp(ev)
            elif isinstance(ev, LineEvent):
                sc.grid.line_index(ev.line)
            elif isinstance(ev, DGTripEvent):
                sc.grid.dg_index(ev.dg)
            elif isinstance(ev, DGLeaveEvent):
                check_leave(sc.grid, ev)
        except GridError as e:
            raise GridError(f"{where}: {e}") from None
    return sc
