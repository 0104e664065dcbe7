"""Typed records of the manager (msgspec Structs): what it writes to manager.json and
manager_state.json, and what the drill judge, the launcher and the tests read back.

One schema, many uses: the manager builds these objects, encodes them to JSON with
:func:`dumps`, and every reader decodes them with :func:`load_report` /
:func:`load_state` (unknown fields are refused, so a renamed field fails loudly).
Times named ``t_*`` are the manager host's monotonic clock [s] and never leave the
process (they are not in the Structs); durations are [s]; ticks are plant ticks.
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from codesign.artifact import Design, EstimateBand

_S = dict(forbid_unknown_fields=True, omit_defaults=False)


class LeadRecord(msgspec.Struct, **_S):
    tau: float  # [s]
    V: list[float]  # [V] per DG
    I: list[float]  # [A] per DG
    residual: float


class ActualCheck(msgspec.Struct, **_S):
    """Linearised check of what the plant actually runs (services.manager.redesign.actual_check)."""

    max_real_eig: float | None = None  # [1/s]
    held: list[int] = []  # DGs on their held command (controller gone)
    V_min: float | None = None  # [V]
    V_max: float | None = None  # [V]
    sharing_spread: float | None = None  # relative
    note: str = ""  # why it could not be computed


class Reconfig(msgspec.Struct, **_S):
    """One published epoch: why, when it activates, how it was made, when every DG had it."""

    epoch: int
    reason: str
    activation_tick: int | None
    certified: bool = False
    phase: str = "initial"  # initial | single | reaction | certified
    trigger: int = 0  # the trigger it answers (a trigger may publish a reaction, then a certified epoch)
    answers: list[int] = []  # every trigger it answers (a certified design can answer several)
    solve_s: float = 0.0  # [s] to make it (the table look-up, or the solve)
    dgs: list[int] = []  # DGs expected to switch
    lost_links: list[list[int]] = []  # [i, j]: DG i no longer hears DG j
    absent: list[int] = []  # DGs whose controller is gone
    tick_trigger: int | None = None  # plant tick of the trigger
    stale_since_tick: dict[str, int | None] = {}  # "i<-j" -> first tick reported stale
    method: str | None = None
    covers: str | None = None  # Certificate.covers.text() of the design
    certify_s: float | None = None  # [s] the certified solve behind it
    table_solve_s: float | None = None  # [s] that solve when it was made for the table
    actual: ActualCheck | None = None
    lead: LeadRecord | None = None
    all_active_s: float | None = None  # [s] trigger -> the last DG's 'active' ack
    all_active_s_by_trigger: dict[str, float] = {}  # the same per answered trigger
    active_after_redesign_s: float | None = None  # [s] made -> active everywhere
    ticks: int | None = None  # plant tick of the last 'active' ack
    islands: str = ""  # the islands of its operating point (dcmg_model.islands.describe; "" for one)
    delta_reset: bool = False  # the islands changed: the secondary states restart at 0


class SyncRecord(msgspec.Struct, **_S):
    """One reclose request the manager's synchronism check answered (services/manager/sync.py)."""

    line: str
    requested_tick: int  # the first telemetry tick that showed the request
    answered_tick: int | None = None  # the tick of the answer (None: unanswered)
    grant: bool | None = None
    dV: float | None = None  # [V] |V_from - V_to| of the 100 ms means when answered (None: dead bus)
    limit: float = 0.0  # [V]
    how: str = ""  # "dead-bus", "in sync", "synchronised", or why refused
    sync_epochs: int = 0  # epochs published to bring the end voltages together
    moved: list[int] = []  # the DGs of the island whose operating point was moved
    target: float | None = None  # [V] the voltage asked at the moved island's end


class HistoryEntry(msgspec.Struct, **_S):
    epoch: int
    activation_tick: int
    reason: str
    V_r: list[float]
    certified: bool | None = None


class LocalStageRecord(msgspec.Struct, **_S):
    """manager.json `local_stages` (--local-stages dg, services/local_stages.py): a DG's published
    local stage and the manager's re-check of it."""

    dg: int
    accepted: bool
    why: str = ""  # why it was refused ('' when accepted)
    K0: list[float] = []
    gamma: float | None = None
    solve_s: float | None = None  # [s] the DG's own solve
    controller: str = ""  # the identity it was signed as
    max_eig_F: float | None = None  # the re-check: scaled max eig of the local LMI matrix (< 0)
    min_eig_P: float | None = None  # scaled min eig of the storage (> 0)
    gain_used_V: float | None = None
    headroom_V: float | None = None
    kept: str = ""  # a refused or missing one: what the design uses instead
    global_s: float | None = None  # [s] the manager's global stage on the accepted gains


class ManagerReport(msgspec.Struct, **_S):
    """manager.json: the run as the manager saw it."""

    epoch: int
    reconfigs: list[Reconfig]
    history: list[HistoryEntry]
    counters: dict[str, int]
    lost_links: list[list[int]]
    syncs: list[SyncRecord] = []  # the synchronism check's answers to reclose requests
    local_stages: list[LocalStageRecord] = []  # --local-stages dg: each DG's, re-checked


class RefState(msgspec.Struct, **_S):
    """The manager's view of the plant the design in force was made for: the estimated
    loads as their equivalent ZIP load (services/manager/estimate.py; never the plant's
    true ZIP parameters), the breakers, and the band of the load estimate it covers."""

    Y: list[float]  # [S] per DG
    I: list[float]  # [A]
    P: list[float]  # [W]
    closed: list[bool]
    tripped: list[bool]
    leaving: list[bool]
    estimate: EstimateBand | None = None  # None: no estimate yet (or an older file)


class ManagerState(msgspec.Struct, **_S):
    """manager_state.json: what a restarted manager takes over."""

    epoch: int
    activation_tick: int
    reason: str
    design: Design
    lost_links: list[list[int]]
    ref: RefState
    history: list[HistoryEntry]
    reconfigs: list[Reconfig]
    peers: dict[int, list[int]]  # DG -> the peers its config in force names


def dumps(obj) -> bytes:
    return msgspec.json.format(msgspec.json.encode(obj), indent=2)


def write_atomic(path, obj) -> None:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_bytes(dumps(obj))
    tmp.replace(p)


def _load(path, typ):
    p = Path(path)
    try:
        return msgspec.json.decode(p.read_bytes(), type=typ)
    except (msgspec.ValidationError, msgspec.DecodeError) as e:
        raise ValueError(f"{p}: not a {typ.__name__}: {e}") from None


def load_report(path) -> ManagerReport:
    return _load(path, ManagerReport)


def load_state(path) -> ManagerState:
    return _load(path, ManagerState)
