"""The wire protocol of the dcmg services (see docs/protocol.md).

Every payload is one msgspec Struct encoded as MessagePack.  Each Struct is a
positional array (``array_like``) whose first element is the schema version
``v`` (:data:`SCHEMA_VERSION`) and whose tag names the message kind, so that a
sample on the wrong key, of an older/newer schema, truncated or garbage is
rejected by :func:`decode` with :class:`ProtocolError` (never a crash).

Key expressions (all under ``dcmg/<grid>/``; ``<i>`` is the 0-based DG index):

===========================  ==================  ============================================
key                          message             from -> to
===========================  ==================  ============================================
meas/<i>                     Measurement         plant -> controller i (every tick)
cmd/<i>                      Command             controller i -> plant (every tick)
share/<i>                    Share               controller i -> the controllers that listen
config/<i>                   Config              manager -> controller i (also a queryable)
ack/<i>                      ConfigAck           controller i -> manager, plant
telemetry                    Telemetry           plant -> manager, monitor (every few ticks: the readings)
truth                        TruthBatch          plant -> recorder (the ground truth of every tick, batched)
log/<i>                      ControllerLog       controller i -> recorder (its shares, commands, batched)
events                       EventMsg            anyone (manager, launcher, drills) -> plant
permit                       Permit              manager -> plant (the synchronism check of a reclose)
status/<role>[/<i>]          Status              every process -> manager, recorder, monitor
ctl                          Control             launcher -> all (start / stop)
design                       (queryable)         manager: replies with design.json bytes (the plant's x0)
alive/<role>[/<i>]           (liveliness token)  every process
faults/set, faults/state     FaultSet            fault injection (services/faults.py, drills)
===========================  ==================  ============================================

Units: V [V], I_t, I_load, I_l [A], shares s = I_t/P_n [A/kW], t [s], stamps [ns]
(``time.monotonic_ns`` of the host: all processes run on one host).

The observation boundary (docs/protocol.md): Measurement and Telemetry carry what the
instruments read (dcmg_model/sensors.py: noise, quantisation; NaN for an unmetered
line), the status contacts (breakers) and the commands the controllers sent - never a
load-model parameter or an event description.  The ground truth (noiseless states, ZIP
loads, events) is TruthRow on `truth`, for the recorder and the drill judge only; the
router's ACL (services/security.py) denies it to the manager, the controllers and the
monitor.
"""

from __future__ import annotations

import re
from typing import Union

import math

import msgspec

from dcmg_model.local_law import LawError, Lead, LocalLaw, Peer, SetPoint  # noqa: F401 (Config's law, Command's set-point)
from dcmg_model.schema import Event

# a silent controller's converter (the plant) holds the trailing mean of its commands over this
# time constant, not the last sample (services/plant.py); the manager models a held DG on the
# same mean of the commands it sees in the telemetry (services/manager/core.py)
HOLD_TAU = 0.05  # [s]
# a controller reports a peer stale at once (the detecting tick) and, if it is still stale this
# many ticks later, once more ("still stale"): the manager confirms a lost link on that report's
# own tick (services/manager/detect.py), never on telemetry that may run ahead of a queued clearing report
STALE_CONFIRM_TICKS = 10  # [ticks]

SCHEMA_VERSION = 6  # 6: Command.sp, Measurement.xi (the converter execution, docs/protocol.md);
# 5: Config.term and ManagerLease (the standby manager, docs/protocol.md "Managers");
# 4: the observation boundary (Telemetry without Y/I/P/events, TruthRow on `truth`);
# also 4: LocalLaw.sec (the secondary links, Config.law), Config.delta0, Command.delta (issue 11 item 3);
# 3: Config carries the LocalLaw (2026-12-17); 2: Config.lead_*, Telemetry.leaving, dg_leave
ROOT = "dcmg"


class ProtocolError(ValueError):
    """A payload that is not a valid message of the expected kind and schema version."""


_S = dict(array_like=True, tag_field="kind", forbid_unknown_fields=True)


class Measurement(msgspec.Struct, tag="meas", **_S):
    """Plant -> controller i at tick k: the readings of the PCC voltage, converter and load
    currents (dcmg_model/sensors.py; the same readings as that tick's Telemetry)."""

    v: int
    tick: int
    t: float  # [s] plant time k h
    dg: int
    V: float  # [V] reading
    I_t: float  # [A] reading
    I_load: float  # [A] load meter reading at this DG
    tripped_mask: int  # bit j set: DG j is tripped (the consensus drops it)
    stamp: int  # [ns] plant monotonic clock when published
    resend: bool = False  # a repeat of a lost tick (lockstep)
    # [V s] the converter execution: the firmware's integrator state v_i at tick k (the
    # converter reports it; None in the networked execution, where the controller keeps v_i)
    xi: float | None = None
    # [V] the converter execution: the converter's command at this tick's readings on the
    # set-point it holds (a (re)started controller starts bumplessly from it)
    u_now: float | None = None


class Command(msgspec.Struct, tag="cmd", **_S):
    """Controller i -> plant: u_i for tick k (held over [t_k, t_k+1))."""

    v: int
    tick: int
    dg: int
    u: float  # [V] converter voltage command (the plant clips to [0, V_dc])
    xi: float  # [V s] the integrator state v_i used for this tick
    epoch: int  # config epoch in force
    meas_stamp: int  # [ns] stamp of the measurement this answers (latency)
    stale: list[int] = []  # peers whose term was dropped this tick (stale share)
    delta: float = 0.0  # [V] the secondary state delta_i used for this tick (its reference V_r + delta)
    # the converter execution: the set-point the converter's firmware holds from this tick on
    # (dcmg_model.local_law.SetPoint; u is then the command it gives at the tick's readings)
    sp: SetPoint | None = None


class Share(msgspec.Struct, tag="share", **_S):
    """Controller i -> peers: s_i = I_ti / P_ni of tick k."""

    v: int
    tick: int
    dg: int
    s: float  # [A/kW]
    epoch: int


class Config(msgspec.Struct, tag="config", **_S):
    """Manager -> controller i: the law of DG i from `activation_tick` on, in an envelope.

    `law` is the DG's dcmg_model.local_law.LocalLaw (its gains, references, peers and
    their k_ij, control period, reference lead): the same object the design builds
    (codesign.artifact.Design.local_law) and the controller steps per tick.  The envelope:
    epoch, activation tick, stale-share limit, the initial integrator state of a first
    config, the design it comes from, and its authenticity (services/security.py).
    """

    v: int
    epoch: int
    dg: int
    law: LocalLaw
    activation_tick: int
    stale_ticks: int  # a peer share older than this many ticks is dropped
    v0: float | None = None  # [V s] initial integrator state (first config of a run only)
    design_id: str = ""
    reason: str = ""
    # config authenticity (services/security.py, ConfigGuard): the identity of the issuing
    # manager and an HMAC-SHA256 tag over the message with sig = b"" (empty when no key is set)
    manager: str = "manager"
    sig: bytes = b""
    delta0: float | None = None  # [V] initial secondary state delta_i (a (re)started controller; None: 0)
    # the islands changed (a split or a merge, docs/theory.md "Islands"): at the activation tick
    # delta_i restarts at 0 (every DG of the epoch at the same tick: each island's sum of delta is 0)
    delta_reset: bool = False
    # the term of the issuing manager (services/manager/lease.py): a controller takes configs of the
    # newest term it has seen only, ordered by (term, epoch); unique per manager (term % TERM_SLOTS = id)
    term: int = 0
    # the peers of the links into this DG the manager counts as lost: the controller keeps listening
    # to their shares (not used by the law) and reports them in Status.fresh_peers while they are
    # fresh again, so that the manager can restore the link (docs/drills.md "Restored links")
    watch: list[int] = []

    def check(self, N: int) -> "Config":
        """ProtocolError naming the field when the config is not a valid law of DG `dg`."""
        if self.law.dg != self.dg:
            raise ProtocolError(f"config for DG {self.dg} carries the law of DG {self.law.dg}")
        if self.stale_ticks < 0:
            raise ProtocolError(f"config stale_ticks = {self.stale_ticks} must be >= 0")
        if self.v0 is not None and not math.isfinite(self.v0):
            raise ProtocolError(f"config v0 = {self.v0!r} is not finite")
        if self.delta0 is not None and not math.isfinite(self.delta0):
            raise ProtocolError(f"config delta0 = {self.delta0!r} is not finite")
        if self.law.lead is not None and self.law.lead.tick != self.activation_tick:
            raise ProtocolError(f"config lead.tick = {self.law.lead.tick} is not its activation_tick "
                                f"= {self.activation_tick}")
        try:
            self.law.check(N)
        except LawError as e:
            raise ProtocolError(f"config: {e}") from None
        return self


class ConfigAck(msgspec.Struct, tag="ack", **_S):
    """Controller i: received (active = False) or switched to (active = True) an epoch."""

    v: int
    dg: int
    epoch: int
    activation_tick: int
    active: bool
    tick: int  # controller's latest tick when sending


class Telemetry(msgspec.Struct, tag="telemetry", **_S):
    """Plant -> manager, monitor, drills: what the instruments give at tick k.

    V, I_t, I_load per DG and I_l per line are sensor readings (dcmg_model/sensors.py:
    noise, quantisation, saturation; the same readings the Measurements of tick k carry);
    I_l is NaN for a line without a meter (schema Line.meter).  closed, tripped, leaving
    are status contacts (breakers); u, xi the commands the controllers sent and the plant
    applied.  No load-model parameter, no event description (TruthRow has those)."""

    v: int
    tick: int
    t: float  # [s] plant time k h
    V: list[float]  # [V] readings per DG
    I_t: list[float]  # [A] readings per DG
    I_load: list[float]  # [A] load meter readings per DG
    I_l: list[float]  # [A] line current readings (NaN: no meter on that line)
    closed: list[bool]  # line breakers
    tripped: list[bool]  # DG breakers open
    stamp: int  # [ns] publication of tick k
    cmd_tick: int = -1  # the tick of the commands below (-1: none)
    u: list[float] = []  # [V] commands applied over [t_cmd_tick, t_cmd_tick + h), per DG
    xi: list[float] = []  # [V s] the controllers' integrator states v_i of cmd_tick
    final: bool = False  # the closing sample: only the commands of the last tick
    leaving: list[bool] = []  # DGs announced as leaving, breaker still closed (DGLeaveEvent)
    # per line: a close requested and held by the breaker's synchronism interlock (the ends are
    # in different islands): it closes on the manager's Permit (docs/protocol.md "Reclose")
    reclose: list[bool] = []
    # per DG: its PCC is de-energised (its island has no DG breaker closed: status contacts)
    dead: list[bool] = []
    # per DG: its converter holds a command (its controller is silent, the networked execution):
    # u is the held value, the trailing mean of the controller's commands (HOLD_TAU) - the
    # converter's own status, as a hold indicator on a real one; [] when none holds
    held: list[bool] = []


class Permit(msgspec.Struct, tag="permit", **_S):
    """Manager -> plant on `permit`: the answer of the synchronism check to the close of
    `line` that the plant holds (Telemetry.reclose): grant = True closes it at the plant's
    next tick, False drops the request (both reported in the trace).  dV [V] the measured
    |V_from - V_to| (100 ms means) the check decided on (nan: a dead-bus close, not measured)."""

    v: int
    line: int
    grant: bool
    tick: int  # the manager's latest telemetry tick when deciding
    dV: float  # [V]
    reason: str = ""
    manager: str = "manager"


class ManagerLease(msgspec.Struct, tag="lease", **_S):
    """Manager -> the other managers on `manager/state`: the active manager's term and epoch,
    and its state (`state`: the JSON of services.records.ManagerState, what a restarted manager
    resumes from) for a standby to follow; published at every epoch and once a second.  A
    standby publishes it with active = False and no state (its liveliness says it is there)."""

    v: int
    manager: str  # identity (Config.manager)
    mid: int  # manager id (the lowest live id holds the lease)
    term: int
    epoch: int
    active: bool
    state: bytes = b""  # records.ManagerState as JSON (active only)


class TruthRow(msgspec.Struct, tag="truth", **_S):
    """Plant -> recorder (in TruthBatch on `truth`): the ground truth of tick k, for the
    recorder, the trace and the drill judge only (never the control side): the noiseless
    states, the ZIP load parameters in force, the breakers, the commands applied and the
    events applied at this tick."""

    v: int
    tick: int
    t: float  # [s]
    V: list[float]  # [V] noiseless PCC voltages
    I_t: list[float]  # [A] noiseless converter currents
    I_load: list[float]  # [A] load currents Y V + I + P / V
    I_l: list[float]  # [A] every line's current
    closed: list[bool]
    tripped: list[bool]
    Y: list[float]  # present ZIP load parts per DG: [S], [A], [W]
    I: list[float]
    P: list[float]
    stamp: int  # [ns]
    events: list[str] = []  # descriptions of events applied at this tick
    cmd_tick: int = -1  # the tick of the commands below (-1: none)
    u: list[float] = []  # [V] commands applied over [t_cmd_tick, t_cmd_tick + h), per DG
    xi: list[float] = []  # [V s] the controllers' integrator states v_i of cmd_tick
    final: bool = False  # the closing row: only the commands of the last tick
    leaving: list[bool] = []  # DGs announced as leaving, breaker still closed
    delta: list[float] = []  # [V] the controllers' secondary states of cmd_tick (when they send one)


class TruthBatch(msgspec.Struct, tag="truth_batch", **_S):
    """Plant -> recorder: the TruthRows of consecutive ticks (every tick of the run, in
    order, `seq` = 0, 1, 2, ... so that a lost batch shows as a gap); the last batch ends
    with the closing row (final = true)."""

    v: int
    seq: int
    rows: list[TruthRow]


class TruthBatchRaw(msgspec.Struct, tag="truth_batch", **_S):
    """The plant's encoder of a TruthBatch (the same wire form): rows already encoded, so
    that held rows are bytes, not objects."""

    v: int
    seq: int
    rows: list[msgspec.Raw]


class ControllerLog(msgspec.Struct, tag="ctllog", **_S):
    """Controller i -> recorder: the shares and commands it published since its last log
    (each exactly as sent on share/<i> and cmd/<i>; repeats of a re-sent tick excluded),
    `seq` = 0, 1, 2, ... per controller process; `final` on the last one before it stops."""

    v: int
    dg: int
    seq: int
    shares: list[Share]
    commands: list[Command]
    final: bool = False


class EventMsg(msgspec.Struct, tag="event", **_S):
    """Into the plant: apply `event` (its t is ignored) at the next tick or at `at_tick`."""

    v: int
    event: Event
    at_tick: int | None = None
    source: str = ""


class Status(msgspec.Struct, tag="status", **_S):
    """Periodic report of a process: counters and latencies, stale peers (lost links)."""

    v: int
    role: str
    dg: int  # -1 for roles without a DG
    tick: int
    epoch: int
    counters: dict[str, int]
    stale_peers: list[int] = []  # controller: peers whose share is stale now (lost links)
    values: dict[str, float] = {}
    text: str = ""
    fresh_peers: list[int] = []  # controller: watched peers (Config.watch) whose shares are fresh again


class LocalStageMsg(msgspec.Struct, tag="local", **_S):
    """Controller i -> manager on `local/<i>` (a put at start and the answer of its queryable):
    the local stage DG i solved for itself (codesign.local_stage.solve_dg) - its gains K0 and
    the certificate of Th:Local_CPL they meet (storage P, sector multiplier tau, local gain
    gamma) - and the figures it solved with (its load sector [a, b] and gain window, for the
    record: the manager re-checks against its own model of the DG, codesign.local_stage.check).
    Signed like a Config (services/security.py), with DG i's own key: the identity
    `controller` and an HMAC-SHA256 tag `sig` over the message with sig = b""."""

    v: int
    dg: int
    K0: list[float]  # [k_V, k_I, k_v]
    P: list[list[float]]  # 3 x 3 storage
    tau: float
    gamma: float
    a: float  # [S] the load sector the DG solved for
    b: float  # [S]
    head: float  # [V] the converter headroom it solved with
    solve_s: float  # [s] wall time of its solve
    grid_digest: str  # the blake2b digest of the grid the DG solved for (a stale design card shows)
    controller: str = ""  # identity (security.controller_identity)
    sig: bytes = b""
    # non-empty: the DG found no local controller of its own (the DesignError's text; K0, P empty):
    # the manager keeps its own for that DG at once instead of waiting for one
    why: str = ""


class Control(msgspec.Struct, tag="ctl", **_S):
    """Launcher -> all: 'start' (begin ticking) or 'stop'."""

    v: int
    cmd: str
    tick: int = 0


Message = Union[Measurement, Command, Share, Config, ConfigAck, Telemetry, TruthBatch,
                ControllerLog, EventMsg, Status, Control, Permit, LocalStageMsg]

_ENC = msgspec.msgpack.Encoder()
_DECODERS: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg) -> bytes:
    return _ENC.encode(msg)


def decode(data, typ: type):
    """Decode `data` (bytes-like) as a `typ` message of this schema version.

    Raises ProtocolError naming the expected kind and the problem."""
    dec = _DECODERS.get(typ)
    if dec is None:
        dec = _DECODERS[typ] = msgspec.msgpack.Decoder(typ)
    try:
        msg = dec.decode(data)
    except (msgspec.DecodeError, msgspec.ValidationError) as e:
        raise ProtocolError(f"bad {typ.__name__} payload ({len(data)} bytes): {e}") from None
    if msg.v != SCHEMA_VERSION:
        raise ProtocolError(f"{typ.__name__}: schema version v = {msg.v}, expected {SCHEMA_VERSION}")
    return msg


# ---------------------------------------------------------------- QoS per stream
# (docs/protocol.md "QoS"): the stream (the key's category) -> (priority, congestion control in
# realtime, in lockstep, express, the message kind of its payloads).  The control path
# (meas, cmd, share, telemetry) goes express at a real-time priority and, in realtime, is
# dropped under congestion (a stale sample is worthless there and BLOCK can park the
# publisher); in lockstep nothing is dropped.  Configurations, acks, permits and the one-shot
# control messages are reliable (BLOCK) at an interactive priority through declared
# publishers; the ground truth and the controllers' logs go at the lowest priority.  Every
# payload carries an Encoding naming its message and schema version (generic Zenoh tools see
# what it is).  Priorities take effect on a QoS transport (the deployment's router); the
# low-latency transport of `dcmg up` (zsession.ENV_LOWLATENCY) has one lane.
QOS = {
    "meas": ("REAL_TIME", "DROP", "BLOCK", True, "Measurement"),
    "cmd": ("REAL_TIME", "DROP", "BLOCK", True, "Command"),
    "share": ("REAL_TIME", "DROP", "BLOCK", True, "Share"),
    "telemetry": ("DATA_HIGH", "DROP", "BLOCK", True, "Telemetry"),
    "config": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", False, "Config"),
    "local": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", False, "LocalStageMsg"),
    "ack": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", True, "ConfigAck"),
    "permit": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", True, "Permit"),
    "events": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", False, "EventMsg"),
    "ctl": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", False, "Control"),
    "faults": ("INTERACTIVE_HIGH", "BLOCK", "BLOCK", False, "FaultSet"),
    "status": ("DATA", "BLOCK", "BLOCK", False, "Status"),
    "manager": ("INTERACTIVE_LOW", "BLOCK", "BLOCK", False, "ManagerLease"),
    "truth": ("BACKGROUND", "BLOCK", "BLOCK", False, "TruthBatch"),
    "log": ("BACKGROUND", "BLOCK", "BLOCK", False, "ControllerLog"),
}


def encoding_name(stream: str) -> str:
    """The Encoding of a stream's payloads: MessagePack, the message kind and schema version."""
    return f"application/msgpack;dcmg.{QOS[stream][4]}/{SCHEMA_VERSION}"


def qos(stream: str, mode: str = "lockstep") -> dict:
    """The keyword arguments of ``session.declare_publisher`` (or ``session.put``) for a stream
    in a timing mode (QOS); ValueError for an unknown stream or mode."""
    import zenoh

    if stream not in QOS:
        raise ValueError(f"stream {stream!r}: no QoS policy (known: {', '.join(QOS)})")
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"mode {mode!r}: expected lockstep or realtime")
    prio, cc_rt, cc_ls, express, _ = QOS[stream]
    return {"priority": getattr(zenoh.Priority, prio),
            "congestion_control": getattr(zenoh.CongestionControl, cc_rt if mode == "realtime" else cc_ls),
            "express": express, "encoding": zenoh.Encoding(encoding_name(stream))}


# ---------------------------------------------------------------- key expressions
_BAD = re.compile(r"[^A-Za-z0-9_.\-]")


def grid_key(name: str) -> str:
    """A grid name as a key-expression chunk (characters other than [A-Za-z0-9_.-] -> '_')."""
    s = _BAD.sub("_", name)
    if not s:
        raise ValueError(f"grid name {name!r} gives an empty key chunk")
    return s


class Keys:
    """Key-expression builders under dcmg/<grid>/."""

    def __init__(self, grid: str):
        self.grid = grid_key(grid)
        self.base = f"{ROOT}/{self.grid}"

    def meas(self, i) -> str:
        return f"{self.base}/meas/{i}"

    def cmd(self, i) -> str:
        return f"{self.base}/cmd/{i}"

    def share(self, i) -> str:
        return f"{self.base}/share/{i}"

    def config(self, i) -> str:
        return f"{self.base}/config/{i}"

    def ack(self, i) -> str:
        return f"{self.base}/ack/{i}"

    def local(self, i) -> str:
        """DG i's own local stage (LocalStageMsg)."""
        return f"{self.base}/local/{i}"

    @property
    def telemetry(self) -> str:
        return f"{self.base}/telemetry"

    @property
    def truth(self) -> str:
        """The ground truth (TruthBatch): recorder and drill judge only (the ACL)."""
        return f"{self.base}/truth"

    def log(self, i) -> str:
        return f"{self.base}/log/{i}"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    def status(self, role: str, i=None) -> str:
        return f"{self.base}/status/{role}" + ("" if i is None else f"/{i}")

    @property
    def permit(self) -> str:
        """The synchronism check's answers (Permit): manager -> plant."""
        return f"{self.base}/permit"

    @property
    def ctl(self) -> str:
        return f"{self.base}/ctl"

    @property
    def manager_state(self) -> str:
        """The managers' lease and state (ManagerLease): manager -> manager."""
        return f"{self.base}/manager/state"

    @property
    def design(self) -> str:
        return f"{self.base}/design"

    def alive(self, role: str, i=None) -> str:
        return f"{self.base}/alive/{role}" + ("" if i is None else f"/{i}")

    def faults(self, rest: str = "**") -> str:
        return f"{self.base}/faults/{rest}"

    @property
    def all(self) -> str:
        return f"{self.base}/**"

    @staticmethod
    def last_index(key: str) -> int:
        """The trailing DG index of a key like dcmg/g/meas/3 (ProtocolError if absent)."""
        tail = str(key).rsplit("/", 1)[-1]
        if not tail.isdigit():
            raise ProtocolError(f"key {key!r} does not end in a DG index")
        return int(tail)
