"""Running a drill (docs/drills.md): its scenario with the drill's events, `dcmg up`
through the launcher with the `Injector` hook (the fault set on faults/set, process
kills and restarts at their plant ticks, deferred events), then the judge
(services/drill_judge.py) and the report (services/drill_report.py)."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec
from dcmg_model.schema import GridError

from . import faults as F
from . import protocol as P
from .drill_files import Drill, LinkFault, ProcessFault, check_against, event_label
from .drill_judge import analyse
from .drill_report import write_report
from .options import ScenarioOptions, UpOptions
from .runtime import log

ROLE = "drill"


class Injector:
    """The launcher hook: publishes the fault set (and answers faults/state), kills and
    restarts processes at their plant ticks (watched through the plant's telemetry)."""

    def __init__(self, drill: Drill, N: int):
        self.d = drill
        h = drill.period
        fl = []
        for f in drill.faults:
            if isinstance(f, LinkFault):
                fl.append(F.Fault(f.kind, f.dst, f.src, f.p, f.delay_ticks, f.jitter_ticks,
                                  int(round(f.t / h)), -1 if f.until is None else int(round(f.until / h)),
                                  f.seed, f.stream))
        for f in fl:
            F.check(f, N)
        self.fs = F.FaultSet(F.SCHEMA_VERSION, fl, 1, "drill")
        self.procs = sorted([f for f in drill.faults if isinstance(f, ProcessFault)], key=lambda f: f.t)
        self.tick = -1
        self.lock = threading.Lock()
        self.log: list[dict] = []
        self.deferred = list(drill.deferred)
        self.back: dict[str, int] = {}  # restarted process -> plant tick it was alive again
        self.later: list = []  # (plant tick, ProcessFault, log entry): restarts at restart_at

    def started(self, s, sup, keys):
        self.keys = keys
        payload = F.encode(self.fs)
        self.q = s.declare_queryable(F.state_key(keys), lambda q: q.reply(F.state_key(keys), payload))
        # the drill's one-shot messages through declared publishers, reliable (protocol.QOS)
        self.pub_faults = s.declare_publisher(F.set_key(keys), **P.qos("faults"))
        self.pub_events = s.declare_publisher(keys.events, **P.qos("events"))
        self.pub_faults.put(payload)

        def on_tel(sample):
            try:
                m = P.decode(sample.payload.to_bytes(), P.Telemetry)
            except P.ProtocolError:
                return
            with self.lock:
                self.tick = max(self.tick, m.tick)
        self.tsub = s.declare_subscriber(keys.telemetry, on_tel)
        self.waiting: dict[str, dict] = {}  # restarted process -> its log entry (until alive)
        import zenoh

        def on_alive(sample):
            if sample.kind != zenoh.SampleKind.PUT:
                return
            name = str(sample.key_expr).split("/alive/", 1)[-1]
            with self.lock:
                ent = self.waiting.pop(name, None)
                if ent is not None:
                    self.back[name] = self.tick
                    ent["back_tick"] = self.tick
                    ent["down_ticks"] = self.tick - ent["tick"]
                    ent["down_wall_s"] = time.monotonic() - ent["_t"]
        self.lsub = s.liveliness().declare_subscriber(f"{keys.base}/alive/**", on_alive)
        if self.fs.faults:
            self.log.append({"what": f"fault set published ({len(self.fs.faults)} faults)",
                             "tick": self.tick})

    def poll(self, s, sup):
        with self.lock:
            tick = self.tick
            back = dict(self.back)
        for de in list(self.deferred):
            if de.after in back:
                self.deferred.remove(de)
                at = back[de.after] + int(round(de.delay / self.d.period)) + 1
                self.pub_events.put(P.encode(P.EventMsg(P.SCHEMA_VERSION, de.event, at, "drill")))
                self.log.append({"what": event_label(de.event), "event_t": at * self.d.period, "tick": tick,
                                 "after": de.after, "ramp": getattr(de.event, "ramp", 0.0)})
                log(ROLE, f"tick {tick}: {event_label(de.event)} sent for tick {at}")
        for item in [x for x in self.later if tick >= x[0]]:
            self.later.remove(item)
            _, f, ent = item
            self._restart(sup, f, ent, time.monotonic())
            ent["restart_tick"] = tick
            log(ROLE, f"tick {tick}: started {f.process} again")
        while self.procs and tick >= int(round(self.procs[0].t / self.d.period)):
            f = self.procs.pop(0)
            t0 = time.monotonic()
            sup.kill(f.process)
            ent = {"what": f"killed {f.process}", "tick": tick, "wall_s": 0.0}
            log(ROLE, f"tick {tick}: killed {f.process}")
            if f.restart and f.restart_at is not None:
                self.later.append((int(round(f.restart_at / self.d.period)), f, ent))
                ent["restart_at"] = f.restart_at
            elif f.restart:
                self._restart(sup, f, ent, t0)
            ent["wall_s"] = time.monotonic() - t0
            self.log.append(ent)

    def _restart(self, sup, f, ent, t0):
        extra = ["--resume"] if f.process == "manager" or f.process.startswith("manager/") else []
        ent["_t"] = t0
        with self.lock:
            self.waiting[f.process] = ent
        sup.restart(f.process, extra)
        ent["restarted"] = True


def scenario_for(d: Drill, out: Path):
    """The drill's scenario (its events added) written to out/scenario.toml."""
    from dcmg_model import scenarios
    from dcmg_model.io import dumps_toml

    sc = scenarios.get(d.scenario)
    if d.grid is not None:
        from dcmg_model.io import load_grid

        sc.grid = load_grid(d.grid)
        sc.name = sc.grid.name
    sc.duration = float(d.duration)
    ev = [e for e in sc.events if e.t <= d.duration] if d.keep_scenario_events else \
        [e for e in sc.events if e.t == 0]
    sc.events = sorted([*ev, *d.events], key=lambda e: e.t)
    sc.name = sc.name  # the grid name keys the zenoh streams
    from dcmg_model.schema import validate_scenario

    validate_scenario(sc)  # bad events (a negative ramp, an unknown DG) before any process starts
    check_against(d, sc.grid, f"drill {d.name}")  # the processes, DGs and deferred steps it names
    path = out / "scenario.toml"
    path.write_text(dumps_toml(sc))
    return sc, path


def _check_rt_priority(d: Drill, rt_priority: int) -> None:
    if rt_priority and d.mode != "realtime":
        raise GridError(f"drill {d.name}: --rt-priority {rt_priority} is for --mode realtime only "
                        f"(mode is {d.mode!r})")


def sensor_noise(on: bool) -> tuple[dict, dict]:
    """The `dcmg up` option that sets the plant's sensor noise (`UpOptions.sensor_noise`,
    on|off or a bool) for a drill's `sensor_noise`, and what the report says of it:
    ({field: value}, {"requested", "applied", "option" | "note"}).  The one place that
    knows the option's form; a `dcmg up` without it runs a plant without sensors."""
    f = next((f for f in msgspec.structs.fields(UpOptions) if f.name == "sensor_noise"), None)
    if f is None:
        return {}, {"requested": bool(on), "applied": False,
                    "note": "this dcmg up has no --sensor-noise: its plant publishes noiseless measurements"}
    val = bool(on) if isinstance(f.default, bool) else ("on" if on else "off")
    return {"sensor_noise": val}, {"requested": bool(on), "applied": bool(on), "option": val}


def wall_limit(d: Drill) -> float:
    """The default wall-clock limit of a drill's run [s] after its start: the launcher's
    lockstep limit, 90 s plus three times its plant time (a loaded machine runs lockstep below
    real time; a 4-second drill gets 102 s).  A realtime drill ends sooner: the launcher's
    run_limit caps a realtime run at its duration + 30 s, stop included (issue 13 item 3)."""
    from .launcher import lockstep_wall_limit

    return lockstep_wall_limit(d.duration)


def up_options(d: Drill, sc_path: Path, out: Path, listen: str | None = None, timeout: float = 2.0,
               wall_timeout: float | None = None, rt_priority: int = 0, connect: str | None = None,
               wrap=()) -> UpOptions:
    """The `dcmg up` options of drill `d` (its scenario file `sc_path`, the run in out/run;
    the recorder keeps the essential streams; a free loopback port unless `listen`; the
    drill's sensor noise; the wall-clock limit `wall_timeout`, default wall_limit(d);
    `connect`, `wrap`: a deployment's router and the command prefix of each child,
    launcher.run_up)."""
    _check_rt_priority(d, rt_priority)
    if wall_timeout is None:
        wall_timeout = wall_limit(d)
    if not listen:
        from .zsession import free_port

        listen = f"tcp/127.0.0.1:{free_port()}"
    return UpOptions(scenario=ScenarioOptions(name=str(sc_path)), mode=d.mode, period=d.period,
                     execution=d.execution, primary_steps=d.primary_steps,
                     duration=d.duration, out=str(out / "run"), record="essential", timeout=timeout,
                     listen=listen, design=d.design, margin=d.margin, redesign_initial=d.redesign_initial,
                     wall_timeout=wall_timeout or None, rt_priority=int(rt_priority), managers=d.managers,
                     connect=connect or None, wrap=tuple(wrap or ()), **sensor_noise(d.sensor_noise)[0])


def run_drill(d: Drill, out: Path, listen: str | None = None, timeout: float = 2.0,
              wall_timeout: float | None = None, rt_priority: int = 0, connect: str | None = None,
              wrap=()) -> dict:
    """Run drill `d` as real processes (`dcmg up` with the Injector), judge it and write
    its report in `out`; returns the report.  `connect` and `wrap`: the run across a
    deployment's router, each child under its command prefix (docs/deploy.md)."""
    from . import launcher

    _check_rt_priority(d, rt_priority)  # before anything is written
    out.mkdir(parents=True, exist_ok=True)
    sc, sc_path = scenario_for(d, out)
    opts = up_options(d, sc_path, out, listen, timeout, wall_timeout, rt_priority, connect, wrap)
    inj = Injector(d, sc.grid.N)
    t0 = time.monotonic()
    rc = launcher.run_up(opts, hook=inj)
    wall = time.monotonic() - t0
    for e in inj.log:
        e.pop("_t", None)
    rep = analyse(d, sc, out / "run", injector_log=inj.log, sensor_noise=sensor_noise(d.sensor_noise)[1])
    rep["launcher_rc"] = rc
    rep["wall_s"] = wall
    if rc != 0:
        rep["criteria"].append({"name": "run completed", "value": rc, "limit": 0, "pass": False,
                                "note": "dcmg up exited non-zero (see run/logs)"})
        rep["passed"] = False
    write_report(rep, d, out)
    return rep

