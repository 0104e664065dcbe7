"""The options of every dcmg service, once: one msgspec Struct per service.

Each field of an options Struct carries its default and its help text; the command line
is built from it and a launcher builds a child's command line from an instance::

    class MonitorOptions(Options):
        every: opt(float, "refresh period [s]", gt=0) = 0.5
        once: opt(bool, "print one frame and exit") = False

    p = argparse.ArgumentParser(); add_arguments(p, MonitorOptions)
    opts = from_namespace(MonitorOptions, p.parse_args(argv))   # validated, OptionsError if not
    argv = to_argv(MonitorOptions(once=True))                   # ["--once"]

Rules of the mapping (field -> argparse):

* the flag is ``--field-name`` (``opt(..., flag="--other")`` overrides it); a ``bool``
  field defaulting to False is ``store_true``; one defaulting to True is ``--no-field-name``
  (``store_false``, its help says what the flag does); a ``tuple[str, ...]`` field is a repeatable flag; ``Literal[...]`` gives
  the choices; a field without a default is required; ``positional=True``: a positional;
* the constraints (``gt``, ``ge``, ``le``, ``pattern``, ...) are msgspec.Meta's, checked by
  :func:`from_namespace` / :func:`validate` (a Struct built in Python is not checked until then);
* a field whose type is an Options Struct is a group of options (flattened: its flags
  have no prefix), e.g. ``zenoh: ZenohOptions`` and ``scenario: ScenarioOptions``;
* ``hidden=True``: accepted but not shown in ``--help`` (the internal flags of ``dcmg up``).
"""

import argparse
import typing
from typing import Annotated, Literal, Optional

import msgspec

from .zsession import DEFAULT_ENDPOINT, ENV_CONNECT


class OptionsError(ValueError):
    """A bad option value; the message names the flag and the value."""


class Options(msgspec.Struct, kw_only=True, forbid_unknown_fields=True):
    """Base of the option Structs (a subclass repeats kw_only=True: msgspec does not inherit it)."""


def opt(tp, help: str, *, flag: str | None = None, metavar: str | None = None,
        hidden: bool = False, positional: bool = False, expect: str | None = None, **limits):
    """The annotation of an option field of type `tp` (``X | None`` allowed) with its help
    text and argparse details; `limits` are msgspec.Meta constraints (gt, ge, le, pattern...),
    `expect` what an error message says is expected instead of msgspec's text.  The help of
    a bool defaulting to True says what its flag ``--no-x`` does."""
    if limits:
        args = typing.get_args(tp)
        if type(None) in args:
            (inner,) = [a for a in args if a is not type(None)]
            tp = Optional[Annotated[inner, msgspec.Meta(**limits)]]
        else:
            tp = Annotated[tp, msgspec.Meta(**limits)]
    extra = {k: v for k, v in (("flag", flag), ("metavar", metavar), ("hidden", hidden),
                               ("positional", positional), ("expect", expect)) if v}
    return Annotated[tp, msgspec.Meta(description=help, extra=extra)]


def group(cls):
    """The default of a group field: ``zenoh: ZenohOptions = group(ZenohOptions)``."""
    return msgspec.field(default_factory=cls)


# ---------------------------------------------------------------- shared values
Mode = Literal["lockstep", "realtime"]
MODE: Mode = "lockstep"
OnOff = Literal["on", "off"]
SENSOR_NOISE_HELP = ("the plant's instruments (dcmg_model/sensors.py): 'on' = a 16-bit chain with "
                     "Gaussian noise of 0.1 % (voltages) / 0.5 % (currents) of full scale; "
                     "'off' = ideal readings")
SensorNoise = opt(OnOff, SENSOR_NOISE_HELP)
SensorSeed = opt(int, "seed of the sensors' noise (a function of seed, channel, index, tick)",
                 ge=0, le=2 ** 63 - 1)
PERIOD = 1e-3  # [s] the control period h
Execution = Literal["networked", "converter"]
LocalStages = Literal["manager", "dg"]
LOCAL_STAGES_HELP = ("who solves each DG's local stage (K0 and its local certificate): 'manager' (the "
                     "starting design's), or 'dg': every controller solves its own at start and publishes "
                     "it signed on local/<i>; the manager re-checks each (numpy, never on trust), refuses a "
                     "forged or wrong one and runs only the global stage on the accepted gains "
                     "(services/local_stages.py)")
EXECUTION_HELP = ("where the law runs (docs/theory.md \"Two executions\"): networked (the whole law in the "
                  "controller process, per control period) or converter (the local PI in the emulated "
                  "converter at the primary rate, the network part in the controller as set-points per "
                  "control period)")
PRIMARY_STEPS = 10  # primary periods of the converter firmware per control period (10 kHz at 1 ms)
PrimarySteps = opt(int, "converter execution: primary periods of the converters' firmware per control "
                        "period (the primary rate is this / the control period)", ge=1, le=1000)
PLANT_TIMEOUT = 2.0  # [s] the plant's lockstep command timeout
RT_PRIORITY_HELP = ("realtime mode: run under SCHED_FIFO priority P (1..99; 0 = normal "
                    "scheduling); dcmg up / drill: the plant and the controllers")
RtPriority = opt(int, RT_PRIORITY_HELP, metavar="P", ge=0, le=99)
WRAP_HELP = ("run child ROLE (recorder, manager, plant, monitor, controller/<i>) under COMMAND, "
             "shell words that exec the child's own command line, e.g. 'ip netns exec host-b env "
             "DCMG_ZENOH_CONFIG=/etc/b/client.json5' (repeatable; docs/deploy.md, \"Several hosts on one "
             "machine\")")
Links = Literal["unix", "tcp", "router"]
LINKS_HELP = ("how the children reach each other: 'unix' = direct peer links over unix sockets with "
              "stable names in a directory the launcher owns, 'tcp' = direct peer links over loopback "
              "ports the launcher keeps for the run, 'router' = every child a zenoh client of the "
              "launcher's router (two hops; benchmarks/mesh.py).  Any child may die and restart: it gets "
              "the same endpoint and links again to every live child (docs/protocol.md, \"Sessions\")")
CONTINGENCY_KINDS = ("splits", "links", "dgs", "lines", "loads")
_KINDS_EXPECT = "a comma list of splits, links, dgs, lines, loads; or none"
_KINDS_RE = r"^\s*((none|splits|links|dgs|lines|loads)\s*(,\s*(none|splits|links|dgs|lines|loads)\s*)*)?$"


def kinds(text: str) -> tuple[str, ...]:
    """--contingencies / --background text -> the kinds ('none' and blanks dropped)."""
    out = tuple(k for k in (x.strip() for x in text.split(",")) if k and k != "none")
    bad = [k for k in out if k not in CONTINGENCY_KINDS]
    if bad:
        raise OptionsError(f"{text!r}: unknown {bad} (splits, links, dgs, lines, loads, none)")
    return out


# ---------------------------------------------------------------- groups
class ZenohOptions(Options, kw_only=True):
    """zenoh session"""

    connect: opt(str | None, f"zenoh endpoint to connect to (default ${ENV_CONNECT} or "
                             f"{DEFAULT_ENDPOINT})", metavar="ENDPOINT") = None
    listen: opt(str | None, "this process's own loopback endpoint (default: an ephemeral port)",
                metavar="ENDPOINT") = None
    mesh: opt(str, "endpoints of other dcmg processes to link to directly (set by `dcmg up`)",
              metavar="EP,EP,...", hidden=True) = ""
    mesh_size: opt(int | None, "wait for direct links to N peers before declaring liveliness "
                               "(default: the number of --mesh endpoints)",
                   metavar="N", hidden=True, ge=0) = None
    client: opt(bool, "a zenoh client of --connect (the launcher's router) instead of a peer "
                      "(set by `dcmg up --links router`)", hidden=True) = False


class ScenarioOptions(Options, kw_only=True):
    """scenario"""

    name: opt(str, "built-in name or scenario TOML file", flag="--scenario") = "paper"
    n: opt(int | None, "number of DGs (random scenario; default 4)", ge=1) = None
    seed: opt(int | None, "seed (random scenario; default 0)") = None

    def load(self):
        """The scenario (dcmg_model.scenarios)."""
        from dcmg_model import scenarios

        if self.name == "random":
            return scenarios.get("random", N=self.n or 4, seed=self.seed or 0)
        return scenarios.get(self.name)


class ServiceOptions(Options, kw_only=True):
    """What every service on the bus takes: its scenario and its zenoh session."""

    scenario: ScenarioOptions = group(ScenarioOptions)
    zenoh: ZenohOptions = group(ZenohOptions)


# ---------------------------------------------------------------- services
class PlantOptions(ServiceOptions, kw_only=True):
    mode: opt(Mode, "timing mode") = MODE
    period: opt(float, "control period h [s]", gt=0) = PERIOD
    duration: opt(float | None, "[s] (default: the scenario's)", gt=0) = None
    substeps: opt(int, "ETD2RK steps per period", ge=1) = 1
    execution: opt(Execution, EXECUTION_HELP) = "networked"
    primary_steps: PrimarySteps = PRIMARY_STEPS
    timeout: opt(float, "lockstep command timeout [s]", gt=0) = PLANT_TIMEOUT
    wait_start: opt(bool, "start once every controller is alive (no `start` command)") = True
    stats_out: opt(str | None, "write timing statistics JSON here") = None
    telemetry_every: opt(int, "the `telemetry` key every n ticks (and when a breaker changes); "
                              "the recorder gets the truth of every tick in TruthBatch samples",
                         ge=1) = 5
    trace_batch: opt(int, "ticks per TruthBatch sample", ge=1) = 50
    rt_priority: RtPriority = 0
    sensor_noise: SensorNoise = "on"
    sensor_seed: SensorSeed = 0
    design: opt(str | None, "design.json the converters start on (the launcher's; default: ask the "
                            "manager's `design` queryable)") = None


class ControllerOptions(ServiceOptions, kw_only=True):
    dg: opt(int, "0-based DG index", ge=0)
    mode: opt(Mode, "timing mode") = MODE
    execution: opt(Execution, EXECUTION_HELP) = "networked"
    peer_timeout: opt(float, "lockstep: wait at most this long for a peer's share [s]", gt=0) = 0.5
    log_every: opt(int, "commands per ControllerLog sample to the recorder", ge=1) = 50
    transfer: opt(Literal["feedforward", "integrator"],
                  "bumpless transfer at a switch of law: integrator reset + ramped feed-forward "
                  "or the integrator absorbs the step (docs/drills.md)") = "feedforward"
    transfer_ticks: opt(int, "ticks over which the transfer's feed-forward ramps to 0", ge=0) = 50
    rt_priority: RtPriority = 0
    local_stages: opt(LocalStages, LOCAL_STAGES_HELP) = "manager"


class ManagerOptions(ServiceOptions, kw_only=True):
    design: opt(str | None, "design.json (schema dcmg.design/1; default: run the co-design)") = None
    period: opt(float, "control period h [s]", gt=0) = PERIOD
    margin: opt(int, "activation tick margin [ticks]", ge=0) = 50
    threshold: opt(float, "load change that triggers a re-design, relative to the DG's nominal load "
                          "current: the measured load current at V_ref (mean of 20 ticks) against the "
                          "reference, or 5 sigma of the sensor noise if larger", ge=0) = 0.05
    lead_tau: opt(float, "[s] reference lead of a re-design: the line currents move to the new "
                         "equilibrium with this time constant instead of the lines' L/R (0: off)",
                  ge=0) = 0.2
    load_settle_ticks: opt(int, "a load change triggers a re-design once the measured loads have "
                                "been steady this many plant ticks (a ramped load at its end; at most "
                                "500 ticks after it began); a step is designed for about this + 10 "
                                "ticks after it; 0: at the first sample beyond the threshold",
                           ge=0) = 50
    stale_ticks: opt(int, "a share older than this is stale", ge=1) = 3
    redesign_initial: opt(bool, "re-choose the operating point once the first load estimate is "
                                "made (100 ticks of telemetry)") = False
    redesign: opt(bool, "never re-design (fixed design)") = True
    out: opt(str | None, "write manager.json and the last design.json here") = None
    precompute_s: opt(float, "[s] at start, before declaring itself alive, spent on the "
                             "contingency table (certified re-designs of every single "
                             "contingency; the rest in the background)", ge=0) = 20.0
    contingencies: opt(str, "the single contingencies certified before the manager declares "
                            "itself alive: comma-separated of splits (a line outage that splits "
                            "the grid into islands, first), links (a designed link lost), dgs "
                            "(a DG gone or back), lines (a line open or reclosed), loads (the "
                            "loads at each load state the design declares, as a load estimate's "
                            "band); 'none'",
                       pattern=_KINDS_RE, expect=_KINDS_EXPECT) = "splits,links,loads"
    background: opt(str, "the single contingencies certified on the low-priority solver "
                         "process after every certified re-design (same names; 'none')",
                    pattern=_KINDS_RE, expect=_KINDS_EXPECT) = "splits,links,dgs,lines,loads"
    resume: opt(bool, "take over from manager_state.json in --out if it exists "
                      "(a restarted manager)") = False
    sync_dv: opt(float, "synchronism check of a reclose between two energised islands: the largest "
                        "|V_from - V_to| (100 ms means) that permits the close, as a fraction of V_ref",
                 gt=0, le=0.1) = 0.005
    sync_hold_s: opt(float, "[s] plant time the check must hold before the permit", gt=0) = 0.1
    sync_timeout_s: opt(float, "[s] plant time after the request within which the check must hold, "
                               "else the close is refused", gt=0) = 5.0
    local_stages: opt(LocalStages, LOCAL_STAGES_HELP) = "manager"
    local_timeout_s: opt(float, "[s] --local-stages dg: wait at most this long for every DG's local stage "
                                "(a DG without one keeps the manager's own; below the launcher's --start-timeout)", gt=0) = 30.0
    manager_id: opt(int, "this manager's id: with a standby (dcmg up --managers 2) the lowest live id "
                         "is active, the others follow its state and take over when it goes "
                         "(services/manager/lease.py); identity 'manager' for 0, 'manager-<id>' else",
                    ge=0, le=15) = 0
    standby_grace_s: opt(float, "[s] a restarted manager (--resume) that starts while another manager "
                                "is alive follows it this long (adopting its state) before it may take "
                                "the lease", ge=0) = 1.0


class RecorderOptions(ServiceOptions, kw_only=True):
    out: opt(str, "output directory")
    streams: opt(str, "'all' (every key under dcmg/<grid>/) or a comma list of categories, "
                      "e.g. truth,log,config,ack,events,status,ctl,faults (the plant's truth "
                      "holds every tick's states and commands)") = "all"


class MonitorOptions(ServiceOptions, kw_only=True):
    every: opt(float, "refresh period [s]", gt=0) = 0.5
    once: opt(bool, "print one frame and exit") = False
    wait: opt(float, "with --once: wait this long first [s]", ge=0) = 2.0


DASHBOARD_LISTEN = "127.0.0.1:8050"
HOST_PORT_RE = r"^\s*(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.\-]+):[0-9]{1,5}\s*$"
HOST_PORT_EXPECT = f"HOST:PORT, e.g. {DASHBOARD_LISTEN}"


class DashboardOptions(Options, kw_only=True):
    scenario: ScenarioOptions = group(ScenarioOptions)
    listen: opt(str, "serve the page on HOST:PORT (a loopback address keeps it on this host)",
                metavar="HOST:PORT", pattern=HOST_PORT_RE, expect=HOST_PORT_EXPECT) = DASHBOARD_LISTEN
    connect: opt(str | None, f"the zenoh router to join as a client (default ${ENV_CONNECT} or "
                             f"{DEFAULT_ENDPOINT})", metavar="ENDPOINT") = None
    every: opt(float, "[s] period of the frames sent to the page", gt=0, le=5) = 0.1


class RouterOptions(Options, kw_only=True):
    config: opt(str | None, "Zenoh 1.x JSON5 configuration (e.g. docker/zenoh/router.json5)",
                metavar="FILE") = None
    listen: opt(tuple[str, ...], "listen on ENDPOINT, e.g. tls/0.0.0.0:7447 (repeatable; "
                                 "replaces the file's)", metavar="ENDPOINT") = ()
    connect: opt(tuple[str, ...], "connect to another router (repeatable; a router mesh)",
                 metavar="ENDPOINT") = ()
    probe: opt(bool, "health check: open a client session and exit 0 if a router answers") = False
    liveliness: opt(str | None, "with --probe: also require a live token matching KEYEXPR "
                                "(default $DCMG_HEALTH_LIVELINESS)", metavar="KEYEXPR") = None
    timeout: opt(float, "with --probe: seconds", gt=0) = 3.0


# ---------------------------------------------------------------- launcher commands
class UpOptions(Options, kw_only=True):
    scenario: ScenarioOptions = group(ScenarioOptions)
    design: opt(str | None, "design.json (default: run the co-design)") = None
    mode: opt(Mode, "timing mode") = MODE
    duration: opt(float | None, "[s] (default: the scenario's)", gt=0) = None
    period: opt(float, "control period [s]", gt=0) = PERIOD
    execution: opt(Execution, EXECUTION_HELP) = "networked"
    local_stages: opt(LocalStages, LOCAL_STAGES_HELP) = "manager"
    primary_steps: PrimarySteps = PRIMARY_STEPS
    out: opt(str, "output directory") = "out/up"
    listen: opt(str, "the launcher's zenoh router endpoint", metavar="ENDPOINT") = DEFAULT_ENDPOINT
    connect: opt(str | None, "join an existing zenoh router instead of listening (with "
                             "$DCMG_ZENOH_CONFIG: a deployment's router; every child is then its "
                             "client, see docs/deploy.md)", metavar="ENDPOINT") = None
    wrap: opt(tuple[str, ...], WRAP_HELP, metavar="ROLE=COMMAND") = ()
    links: opt(Links, LINKS_HELP) = "unix"
    monitor: opt(bool, "also start `dcmg monitor`") = False
    dashboard: opt(str | None, "also start `dcmg dashboard` (the live web page) serving on HOST:PORT, "
                               f"e.g. {DASHBOARD_LISTEN} (default: no dashboard)",
                   metavar="HOST:PORT", pattern=HOST_PORT_RE, expect=HOST_PORT_EXPECT) = None
    record: opt(str, "recorder streams: 'all' or 'essential' (truth, controller logs, configs, "
                     "acks, events, status, ctl, faults) or a comma list") = "all"
    redesign: opt(bool, "the manager keeps the initial design") = True
    redesign_initial: opt(bool, "the manager re-chooses the operating point for the initial "
                                "loads") = False
    margin: opt(int | None, "activation margin [ticks] (default: the manager's)", ge=0) = None
    managers: opt(int, "managers to start: 2 runs a standby that follows the active one and takes "
                       "over when it goes (services/manager/lease.py)", ge=1, le=4) = 1
    timeout: opt(float, "plant: lockstep command timeout [s]", gt=0) = PLANT_TIMEOUT
    start_timeout: opt(float, "[s] to wait for every process", gt=0) = 60.0
    wall_timeout: opt(float | None, "[s] abort the run after this", gt=0) = None
    rt_priority: RtPriority = 0
    sensor_noise: SensorNoise = "on"
    sensor_seed: SensorSeed = 0


class DrillOptions(Options, kw_only=True):
    drill: opt(str | None, "built-in drill name or drill TOML file", positional=True) = None
    out: opt(str | None, "output directory (default out/drill/<name>)") = None
    mode: opt(Mode | None, "override the drill's mode") = None
    period: opt(float | None, "override the drill's control period [s]", gt=0) = None
    execution: opt(Execution | None, "override the drill's execution: " + EXECUTION_HELP) = None
    primary_steps: opt(int | None, "override the drill's primary_steps (converter execution: firmware "
                                   "periods per control period)", ge=1, le=1000) = None
    listen: opt(str | None, "the launcher's endpoint (default: a free loopback port)") = None
    connect: opt(str | None, "join an existing zenoh router instead of listening (with "
                             "$DCMG_ZENOH_CONFIG: a deployment's router, see docs/deploy.md)",
                 metavar="ENDPOINT") = None
    wrap: opt(tuple[str, ...], WRAP_HELP, metavar="ROLE=COMMAND") = ()
    timeout: opt(float, "plant: lockstep command timeout [s]", gt=0) = PLANT_TIMEOUT
    rt_priority: RtPriority = 0
    sensor_noise: opt(OnOff | None, "override the drill's sensor noise (the plant's instruments, "
                                    "dcmg_model/sensors.py): on or off") = None
    list: opt(bool, "list the built-in drills and exit") = False
    all: opt(bool, "run every built-in drill (each in <out>/<name>, default out/drill) and print "
                   "a summary; exits 1 when one fails") = False
    chaos: opt(int | None, "draw a random fault schedule with this seed (services/chaos.py), write it as "
                           "<out>/chaos-<seed>.toml (replayable: dcmg drill FILE) and run it", ge=0,
               metavar="SEED") = None
    faults: opt(int, "--chaos: number of faults", ge=1) = 4
    grid: opt(str | None, "--chaos: the grid, a grid TOML file or a built-in grid of services/drills/grids "
                          "(paper5, islands8; default: the paper grid)") = None


# ---------------------------------------------------------------- the mapping
class _Leaf(typing.NamedTuple):
    path: tuple[str, ...]  # field names from the top Struct
    tp: object  # the field's type, Annotated and Optional removed
    optional: bool
    default: object  # msgspec.NODEFAULT: required
    help: str
    extra: dict
    flag: str  # "--x" (a positional: its dest)
    dest: str


def _unwrap(tp):
    """(type, optional, metas) of an annotation: Annotated and Optional removed."""
    metas, optional = [], False
    while True:
        args = typing.get_args(tp)
        if typing.get_origin(tp) is Annotated:
            tp = args[0]
            metas += [m for m in args[1:] if isinstance(m, msgspec.Meta)]
        elif type(None) in args and len(args) == 2:
            tp, optional = next(a for a in args if a is not type(None)), True
        else:
            return tp, optional, metas


def _is_group(tp) -> bool:
    return isinstance(tp, type) and issubclass(tp, Options)


def leaves(cls, path: tuple = ()) -> list[_Leaf]:
    """Every option of `cls` (groups flattened), in declaration order."""
    out = []
    for f in msgspec.structs.fields(cls):
        tp, optional, metas = _unwrap(f.type)
        if _is_group(tp):
            out += leaves(tp, (*path, f.name))
            continue
        help_ = next((m.description for m in metas if m.description), "")
        extra = {k: v for m in metas if m.extra for k, v in m.extra.items()}
        default = f.default if f.default_factory is msgspec.NODEFAULT else f.default_factory()
        if extra.get("positional"):
            flag = dest = f.name
        elif tp is bool and default is True:
            flag, dest = extra.get("flag") or "--no-" + f.name.replace("_", "-"), f.name
        else:
            flag = extra.get("flag") or "--" + f.name.replace("_", "-")
            dest = flag.lstrip("-").replace("-", "_")
        out.append(_Leaf((*path, f.name), tp, optional, default, help_, extra, flag, dest))
    return out


def _groups(cls, path: tuple = ()):
    """{path of a group: its title} of the nested option Structs."""
    out = {}
    for f in msgspec.structs.fields(cls):
        tp = _unwrap(f.type)[0]
        if _is_group(tp):
            out[(*path, f.name)] = (tp.__doc__ or f.name).strip().split("\n")[0]
            out.update(_groups(tp, (*path, f.name)))
    return out


def add_arguments(parser: argparse.ArgumentParser, cls) -> argparse.ArgumentParser:
    """Add the options of Struct `cls` to `parser` (groups as argument groups)."""
    groups = {p: parser.add_argument_group(t) for p, t in _groups(cls).items()}
    for lf in leaves(cls):
        target = groups.get(lf.path[:-1], parser)
        text = lf.help.replace("%", "%%")
        required = lf.default is msgspec.NODEFAULT
        kw: dict = {"dest": lf.dest}
        if lf.tp is bool:
            kw["action"] = "store_false" if lf.default is True else "store_true"
        else:
            if lf.extra.get("metavar"):
                kw["metavar"] = lf.extra["metavar"]
            if typing.get_origin(lf.tp) is Literal:
                kw["choices"] = list(typing.get_args(lf.tp))
            elif typing.get_origin(lf.tp) is tuple:
                kw["action"] = "append"
            else:
                kw["type"] = lf.tp
            if not required and lf.default not in (None, "", ()):
                text += f" (default: {lf.default})"
            kw["default"] = None if required or lf.default == () else lf.default
        if lf.extra.get("positional"):
            kw.pop("dest")
            if not required:
                kw["nargs"] = "?"
            target.add_argument(lf.dest, help=argparse.SUPPRESS if lf.extra.get("hidden") else text, **kw)
            continue
        if required:
            kw["required"] = True
        target.add_argument(lf.flag, help=argparse.SUPPRESS if lf.extra.get("hidden") else text, **kw)
    return parser


def _nest(pairs) -> dict:
    d: dict = {}
    for path, value in pairs:
        cur = d
        for k in path[:-1]:
            cur = cur.setdefault(k, {})
        cur[path[-1]] = value
    return d


def _convert(cls, data: dict):
    try:
        return msgspec.convert(data, cls)
    except msgspec.ValidationError as e:
        text, _, where = str(e).partition(" - at `$.")
        path = tuple(p.split("[")[0] for p in where.rstrip("`").split(".")) if where else ()
        lf = next((x for x in leaves(cls) if x.path == path), None)
        if lf is None:
            raise OptionsError(str(e)) from None
        value = data
        for k in lf.path:
            value = value.get(k) if isinstance(value, dict) else None
        text = f"expected {lf.extra['expect']}" if lf.extra.get("expect") else text[:1].lower() + text[1:]
        raise OptionsError(f"argument {lf.flag}: invalid value {value!r} ({text})") from None


def from_namespace(cls, ns: argparse.Namespace):
    """The validated `cls` from an argparse Namespace (of add_arguments(p, cls), or of an
    older hand-written parser with the same flags: absent attributes take their defaults;
    ``no_x`` stands for ``x`` of a negated bool).  Raises OptionsError naming the flag."""
    pairs = []
    for lf in leaves(cls):
        if hasattr(ns, lf.dest):
            v = getattr(ns, lf.dest)
        elif lf.tp is bool and lf.default is True and hasattr(ns, "no_" + lf.path[-1]):
            v = not getattr(ns, "no_" + lf.path[-1])
        else:
            continue
        if typing.get_origin(lf.tp) is tuple:
            v = tuple(v or ())
        pairs.append((lf.path, v))
    return _convert(cls, _nest(pairs))


def validate(opts):
    """`opts` checked against its constraints (a Struct built in Python is not); returns it."""
    _convert(type(opts), msgspec.to_builtins(opts))
    return opts


def _get(opts, path):
    for k in path:
        opts = getattr(opts, k)
    return opts


def _fmt(v) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def to_argv(opts) -> list[str]:
    """The command line that reproduces `opts` (options that differ from their defaults)."""
    pos, out = [], []
    for lf in leaves(type(opts)):
        v = _get(opts, lf.path)
        if lf.default is not msgspec.NODEFAULT and v == lf.default:
            continue
        if lf.tp is bool:
            out.append(lf.flag)
        elif v is None:
            raise OptionsError(f"{lf.flag}: None cannot be given on a command line "
                               f"(default {lf.default!r})")
        elif lf.extra.get("positional"):
            pos.append(_fmt(v))
        else:
            for item in (v if typing.get_origin(lf.tp) is tuple else (v,)):
                s = _fmt(item)
                out += [f"{lf.flag}={s}"] if s.startswith("-") else [lf.flag, s]
    return [*pos, *out]


def parser_for(cls, prog: str | None = None, description: str | None = None):
    """A new ArgumentParser of the options of `cls`."""
    return add_arguments(argparse.ArgumentParser(prog=prog, description=description), cls)


def parse(cls, argv: list[str] | None = None, prog: str | None = None):
    """`cls` from a command line (argparse errors and OptionsError: exit 2 with the message)."""
    p = parser_for(cls, prog)
    try:
        return from_namespace(cls, p.parse_args(argv))
    except OptionsError as e:
        p.error(str(e))
