"""Drill files (docs/drills.md): the msgspec Structs of a drill TOML (`Drill`, its
`LinkFault` / `ProcessFault` faults, `DeferredEvent` steps and pass `Criteria`), the
built-in drills (services/drills/*.toml), loading and checking a drill, and its
timeline of labelled faults and events."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Union

import msgspec

from dcmg_model.schema import DGLeaveEvent, DGTripEvent, Event, LineEvent, LoadEvent


class LinkFault(msgspec.Struct, tag="link", tag_field="type", forbid_unknown_fields=True):
    """A message-path fault (services/faults.py) from plant time t to `until` [s]."""

    t: float  # [s]
    kind: str  # drop | loss | delay | isolate
    dst: int = -1  # listening DG (the isolated DG for isolate); -1 every DG
    src: int = -1  # sending DG; -1 every DG
    p: float = 0.0  # loss probability; delay: the fraction of the messages delayed (0: all)
    delay_ticks: int = 0
    jitter_ticks: int = 0
    until: float | None = None  # [s] end of the fault (None: to the end of the run)
    seed: int = 0
    stream: str = "share"  # share (peer shares j -> i) or cmd (commands of DG src -> plant)


class ProcessFault(msgspec.Struct, tag="process", tag_field="type", forbid_unknown_fields=True):
    """Kill a process at plant time t (SIGKILL: a crash) and restart it (restart = true):
    at once, or at plant time `restart_at` (the process is away until then; e.g. a DG's
    controller that comes online while the system runs)."""

    t: float  # [s]
    process: str  # "controller/<i>" or "manager"
    restart: bool = True
    restart_at: float | None = None  # [s] plant time of the restart (None: at once)


class DeferredEvent(msgspec.Struct, forbid_unknown_fields=True):
    """A plant event sent live (events key, at a plant tick) `delay` seconds of plant time
    after the restarted process `after` is alive again: a drill step that must be handled
    by the restarted process, whatever its start-up takes in wall time."""

    after: str  # "manager" or "controller/<i>" (a ProcessFault with restart = true)
    delay: float  # [s] plant time after it is back
    event: Event


class Criteria(msgspec.Struct, forbid_unknown_fields=True):
    """Pass criteria; a criterion left out (None) is reported, not judged."""

    band_during: float | None = 0.05  # max |V - V_r| / V_r over the whole run (V_r in force)
    band_after: float | None = 0.01  # ... from `after_s` after each fault is handled
    after_s: float = 1.0  # [s]
    settling_s: float | None = None  # [s] fault -> V within band_after until the next fault
    sharing_after: float | None = 0.02  # max_i |s_i - mean| / mean at the end of each window
    detection_ticks: int | None = None  # longest link-fault -> stale-report time [ticks]
    redesign_s: float | None = None  # longest trigger -> every DG active time [s wall]
    min_redesigns: int = 0  # at least this many re-designs must happen
    certified: bool = False  # every trigger's re-design ends certified (certificate.valid); the detection
    # criterion then times the certified re-design without the link
    ignore_during: list[list[float]] = []  # [t0, t1] windows excluded from band_during


class Drill(msgspec.Struct, forbid_unknown_fields=True):
    name: str
    description: str = ""
    scenario: str = "paper"
    grid: str | None = None  # a grid TOML (relative to the drill file) replacing the scenario's grid
    duration: float = 3.0  # [s] plant time
    mode: str = "lockstep"
    period: float = 1e-3  # [s]
    execution: str = "networked"  # where the law runs: networked | converter (dcmg up --execution)
    primary_steps: int = 10  # converter execution: firmware periods per control period (dcmg up --primary-steps)
    design: str | None = None  # design.json (default: the co-design of the scenario)
    keep_scenario_events: bool = True  # the scenario's own events (within duration) stay
    margin: int | None = None  # activation margin [ticks]
    redesign_initial: bool = True  # the manager re-chooses the operating point for the t = 0 loads
    sensor_noise: bool = True  # the plant's sensor model on every published measurement (dcmg up --sensor-noise)
    managers: int = 1  # managers to run (dcmg up --managers): 2 = a standby (services/manager/lease.py)
    faults: list[Union[LinkFault, ProcessFault]] = []
    events: list[Event] = []
    deferred: list[DeferredEvent] = []
    criteria: Criteria = msgspec.field(default_factory=Criteria)


def builtin_names() -> list[str]:
    d = resources.files("services") / "drills"
    return sorted(p.name[:-5] for p in d.iterdir() if p.name.endswith(".toml"))


def load_drill(name_or_file: str) -> Drill:
    import tomllib

    p = Path(name_or_file)
    if not p.is_file():
        cand = resources.files("services") / "drills" / f"{name_or_file}.toml"
        if not cand.is_file():
            raise ValueError(f"drill {name_or_file!r}: not a file nor a built-in "
                             f"({', '.join(builtin_names())})")
        text = cand.read_text()
        where = f"built-in drill {name_or_file}"
    else:
        text = p.read_text()
        where = str(p)
    try:
        raw = tomllib.loads(text)
        d = msgspec.convert(raw, Drill)
    except (tomllib.TOMLDecodeError, msgspec.ValidationError) as e:
        raise ValueError(f"{where}: {e}") from None
    check_drill(d, where)
    if d.grid is not None and not Path(d.grid).is_absolute():
        base = p.parent if p.is_file() else Path(str(resources.files("services") / "drills"))
        d.grid = str(base / d.grid)
    return d


def check_drill(d: Drill, where: str = "drill") -> None:
    if d.mode not in ("lockstep", "realtime"):
        raise ValueError(f"{where}: mode = {d.mode!r}, expected lockstep or realtime")
    if d.execution not in ("networked", "converter"):
        raise ValueError(f"{where}: execution = {d.execution!r}, expected networked or converter")
    if isinstance(d.primary_steps, bool) or not 1 <= d.primary_steps <= 1000:
        raise ValueError(f"{where}: primary_steps = {d.primary_steps!r}: expected 1..1000 firmware periods per "
                         "control period")
    if not 1 <= d.managers <= 4:
        raise ValueError(f"{where}: managers = {d.managers}: expected 1..4")
    if not d.duration > 0 or not d.period > 0:
        raise ValueError(f"{where}: duration = {d.duration}, period = {d.period} must be positive")
    for f in d.faults:
        if not 0 <= f.t < d.duration:
            raise ValueError(f"{where}: fault at t = {f.t} outside [0, duration = {d.duration})")
        if isinstance(f, LinkFault):
            if f.until is not None and f.until < f.t:
                raise ValueError(f"{where}: fault {f.kind} until = {f.until} < t = {f.t}")
        elif not (f.process == "manager" or f.process.startswith(("controller/", "manager/"))):
            raise ValueError(f"{where}: process = {f.process!r}: expected 'manager', 'manager/<m>' (a standby) "
                             "or 'controller/<i>'")
        elif f.process.startswith("manager/") and not (f.process[8:].isdigit() and 1 <= int(f.process[8:]) < d.managers):
            raise ValueError(f"{where}: process = {f.process!r}: the drill runs managers 0..{d.managers - 1} "
                             f"(managers = {d.managers}; 'manager' is manager 0)")
        elif f.restart_at is not None and not (f.restart and f.t < f.restart_at < d.duration):
            raise ValueError(f"{where}: {f.process} restart_at = {f.restart_at}: needs restart = true "
                             f"and t = {f.t} < restart_at < duration = {d.duration}")


def check_against(d: Drill, grid, where: str = "drill") -> None:
    """Everything the drill names exists in its grid (ValueError naming the entry, before
    any process starts): a process fault's controller/<i> is a DG of the grid, a link
    fault's dst/src are DGs (or -1), a deferred step's `after` is a process the drill
    restarts and its event's DG or line exists, every deferred delay >= 0."""
    from dcmg_model.model import PlantState, apply_event
    from dcmg_model.schema import GridError

    from .faults import Fault, check

    N = grid.N
    span = f"the grid {grid.name!r} has DGs 0..{N - 1} ({', '.join(g.name for g in grid.dgs)})"
    restarted = set()
    for n, f in enumerate(d.faults):
        at = f"{where}: faults[{n}]"
        if isinstance(f, ProcessFault):
            if f.process.startswith("controller/"):
                tail = f.process.split("/", 1)[1]
                if not tail.isdigit() or not 0 <= int(tail) < N:
                    raise ValueError(f"{at}: process = {f.process!r}: no such controller; {span}")
            if f.restart:
                restarted.add(f.process)
        else:
            try:
                check(Fault(f.kind, f.dst, f.src, f.p, f.delay_ticks, f.jitter_ticks, 0, -1, f.seed), N)
            except ValueError as e:
                raise ValueError(f"{at}: {e}; {span}") from None
    for n, de in enumerate(d.deferred):
        at = f"{where}: deferred[{n}]"
        if de.after not in restarted:
            raise ValueError(f"{at}: after = {de.after!r} is not a process this drill restarts "
                             f"(restarted: {sorted(restarted) or 'none'})")
        if not (de.delay >= 0):
            raise ValueError(f"{at}: delay = {de.delay!r} s must be >= 0")
        try:
            apply_event(grid, PlantState.nominal(grid), de.event)
        except GridError as e:
            raise ValueError(f"{at}: event: {e}") from None


def timeline(d: Drill) -> list[tuple[float, str]]:
    """(t, label) of every fault and event of the drill, sorted."""
    out = []
    for f in d.faults:
        if isinstance(f, LinkFault):
            lab = {"drop": f"drop link {f.src}->{f.dst}", "loss": f"loss p={f.p:g} {f.src}->{f.dst}",
                   "delay": f"delay {f.delay_ticks}+{f.jitter_ticks} ticks {f.src}->{f.dst}",
                   "isolate": f"isolate DG {f.dst}"}.get(f.kind, f.kind)
            out.append((f.t, lab))
            if f.until is not None:
                out.append((f.until, f"end of {lab}"))
        else:
            if f.restart_at is not None:
                out.append((f.t, f"kill {f.process}"))
                out.append((f.restart_at, f"start {f.process}"))
            else:
                out.append((f.t, f"kill {f.process}" + (" + restart" if f.restart else "")))
    for e in d.events:
        out.append((e.t, event_label(e)))
    return sorted(out, key=lambda x: x[0])


def fault_ends(d: Drill) -> dict[float, float]:
    """{t: when the faults and events at plant time t are over [s]}: t + ramp for a load
    switched through a soft start (the latest at that t), t for everything else (a link
    fault is a regime from t on, judged while it lasts)."""
    out: dict[float, float] = {}
    for t, _ in timeline(d):
        out.setdefault(t, t)
    for e in d.events:
        if isinstance(e, LoadEvent) and e.ramp > 0:
            out[e.t] = max(out.get(e.t, e.t), e.t + e.ramp)
    return out


def recoveries(d: Drill) -> dict[float, float]:
    """{t: when what happened at t is undone}: a link fault's `until`, a killed process's
    `restart_at`, a tripped or leaving DG's reclose, an opened line's reclose (the next such
    event of the same DG or line).  A fault whose handling and `after_s` run past its own
    recovery is judged with it (drill_judge.judge_faults)."""
    out: dict[float, float] = {}
    for f in d.faults:
        end = f.until if isinstance(f, LinkFault) else f.restart_at
        if end is not None:
            out[f.t] = min(out.get(f.t, end), end)
    evs = sorted(d.events, key=lambda e: e.t)
    for n, e in enumerate(evs):
        if isinstance(e, (DGTripEvent, DGLeaveEvent)) and not getattr(e, "reclose", False):
            back = next((x.t for x in evs[n + 1:] if isinstance(x, DGTripEvent) and x.reclose and x.dg == e.dg), None)
        elif isinstance(e, LineEvent) and not e.closed:
            back = next((x.t for x in evs[n + 1:] if isinstance(x, LineEvent) and x.closed and x.line == e.line), None)
        else:
            continue
        if back is not None:
            out[e.t] = min(out.get(e.t, back), back)
    return out


def event_label(e) -> str:
    """A plant event as a short label (timeline, report)."""
    if isinstance(e, LoadEvent):
        v = f"x{e.scale:g}" if e.scale is not None else f"={e.value:g}"
        return f"load {e.part} {v} at {e.dg}" + (f" (ramp {e.ramp:g} s)" if e.ramp > 0 else "")
    if isinstance(e, LineEvent):
        return f"line {e.line} {'closed' if e.closed else 'opened'}"
    if isinstance(e, DGLeaveEvent):
        return f"DG {e.dg} leaves (sheds its current, then its breaker opens)"
    return f"DG {e.dg} {'recloses (joins)' if e.reclose else 'trips'}"
