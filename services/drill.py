"""`dcmg drill NAME|FILE --out DIR`: a scripted fault drill of the whole multi-process
system (docs/drills.md).

A drill file (TOML) names a scenario, a timeline of faults and events and the pass
criteria.  The drill runs `dcmg up` (lockstep by default) with the drill's plant
events in the scenario's timeline, injects the message-path faults
(services/faults.py, ``dcmg/<grid>/faults/set``) and the process faults (kill and
restart of a controller or the manager, through the launcher's supervisor) at their
plant times, then judges the recorded run against the criteria and writes
report.json, report.md and figures with the faults marked.  Exit code 0 when every
criterion holds, 1 when one fails, 2 on bad input.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from importlib import resources
from pathlib import Path
from typing import Union

import msgspec
import numpy as np

from dcmg_model.schema import DGLeaveEvent, Event, GridError, LineEvent, LoadEvent

from . import faults as F
from . import protocol as P
from .runtime import log

ROLE = "drill"


# ---------------------------------------------------------------- drill files
class LinkFault(msgspec.Struct, tag="link", tag_field="type", forbid_unknown_fields=True):
    """A message-path fault (services/faults.py) from plant time t to `until` [s]."""

    t: float  # [s]
    kind: str  # drop | loss | delay | isolate
    dst: int = -1  # listening DG (the isolated DG for isolate); -1 every DG
    src: int = -1  # sending DG; -1 every DG
    p: float = 0.0  # loss probability
    delay_ticks: int = 0
    jitter_ticks: int = 0
    until: float | None = None  # [s] end of the fault (None: to the end of the run)
    seed: int = 0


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
    design: str | None = None  # design.json (default: the co-design of the scenario)
    keep_scenario_events: bool = True  # the scenario's own events (within duration) stay
    margin: int | None = None  # activation margin [ticks]
    redesign_initial: bool = True  # the manager re-chooses the operating point for the t = 0 loads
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
    if not p.exists():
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
        base = p.parent if p.exists() else Path(str(resources.files("services") / "drills"))
        d.grid = str(base / d.grid)
    return d


def check_drill(d: Drill, where: str = "drill") -> None:
    if d.mode not in ("lockstep", "realtime"):
        raise ValueError(f"{where}: mode = {d.mode!r}, expected lockstep or realtime")
    if not d.duration > 0 or not d.period > 0:
        raise ValueError(f"{where}: duration = {d.duration}, period = {d.period} must be positive")
    for f in d.faults:
        if not 0 <= f.t < d.duration:
            raise ValueError(f"{where}: fault at t = {f.t} outside [0, duration = {d.duration})")
        if isinstance(f, LinkFault):
            if f.until is not None and f.until < f.t:
                raise ValueError(f"{where}: fault {f.kind} until = {f.until} < t = {f.t}")
        elif not (f.process == "manager" or f.process.startswith("controller/")):
            raise ValueError(f"{where}: process = {f.process!r}: expected 'manager' or 'controller/<i>'")
        elif f.restart_at is not None and not (f.restart and f.t < f.restart_at < d.duration):
            raise ValueError(f"{where}: {f.process} restart_at = {f.restart_at}: needs restart = true "
                             f"and t = {f.t} < restart_at < duration = {d.duration}")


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
        out.append((e.t, _event_label(e)))
    return sorted(out, key=lambda x: x[0])


def _event_label(e) -> str:
    if isinstance(e, LoadEvent):
        v = f"x{e.scale:g}" if e.scale is not None else f"={e.value:g}"
        return f"load {e.part} {v} at {e.dg}"
    if isinstance(e, LineEvent):
        return f"line {e.line} {'closed' if e.closed else 'opened'}"
    if isinstance(e, DGLeaveEvent):
        return f"DG {e.dg} leaves (sheds its current, then its breaker opens)"
    return f"DG {e.dg} {'recloses (joins)' if e.reclose else 'trips'}"


# ---------------------------------------------------------------- the run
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
                                  f.seed))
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
        s.put(F.set_key(keys), payload)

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
                s.put(self.keys.events, P.encode(P.EventMsg(P.SCHEMA_VERSION, de.event, at, "drill")))
                self.log.append({"what": _event_label(de.event), "event_t": at * self.d.period, "tick": tick,
                                 "after": de.after})
                log(ROLE, f"tick {tick}: {_event_label(de.event)} sent for tick {at}")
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
        extra = ["--resume"] if f.process == "manager" else []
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
    path = out / "scenario.toml"
    path.write_text(dumps_toml(sc))
    return sc, path


def run_drill(d: Drill, out: Path, listen: str | None = None, timeout: float = 2.0,
              wall_timeout: float | None = 90.0, rt_priority: int = 0) -> dict:
    from . import launcher

    out.mkdir(parents=True, exist_ok=True)
    sc, sc_path = scenario_for(d, out)
    p = argparse.ArgumentParser()
    launcher._args(p)
    argv = ["--scenario", str(sc_path), "--mode", d.mode, "--period", str(d.period),
            "--duration", str(d.duration), "--out", str(out / "run"), "--record", "essential",
            "--timeout", str(timeout)]
    if listen:
        argv += ["--listen", listen]
    else:
        from .zsession import free_port

        argv += ["--listen", f"tcp/127.0.0.1:{free_port()}"]
    if d.design:
        argv += ["--design", d.design]
    if d.margin is not None:
        argv += ["--margin", str(d.margin)]
    if d.redesign_initial:
        argv.append("--redesign-initial")
    if wall_timeout:
        argv += ["--wall-timeout", str(wall_timeout)]
    if rt_priority:
        if d.mode != "realtime":
            raise GridError(f"drill {d.name}: --rt-priority {rt_priority} is for --mode realtime only "
                            f"(mode is {d.mode!r})")
        argv += ["--rt-priority", str(int(rt_priority))]
    ns = p.parse_args(argv)
    inj = Injector(d, sc.grid.N)
    t0 = time.monotonic()
    rc = launcher.run_up(ns, hook=inj)
    wall = time.monotonic() - t0
    for e in inj.log:
        e.pop("_t", None)
    rep = analyse(d, sc, out / "run", injector_log=inj.log)
    rep["launcher_rc"] = rc
    rep["wall_s"] = wall
    if rc != 0:
        rep["criteria"].append({"name": "run completed", "value": rc, "limit": 0, "pass": False,
                                "note": "dcmg up exited non-zero (see run/logs)"})
        rep["passed"] = False
    write_report(rep, d, out)
    return rep


# ---------------------------------------------------------------- judging
def _crit(name, value, limit, ok, note=""):
    return {"name": name, "value": value, "limit": limit, "pass": bool(ok), "note": note}


def analyse(d: Drill, sc, run_dir: Path, injector_log=()) -> dict:
    """Measure the recorded run against the drill's criteria."""
    import pandas as pd

    from .recorder import load_streams

    grid = sc.grid
    N = grid.N
    h = d.period
    c = d.criteria
    rep: dict = {"drill": d.name, "scenario": sc.name, "mode": d.mode, "duration_s": d.duration,
                 "timeline": [{"t": t, "what": w} for t, w in timeline(d)], "injector": list(injector_log),
                 "criteria": [], "faults": []}
    trace = run_dir / "trace.parquet"
    streams = run_dir / "raw" / "streams.parquet"
    if not trace.exists() or not streams.exists():
        rep["criteria"].append(_crit("trace written", False, True, False, f"{trace} missing"))
        rep["passed"] = False
        return rep
    tr = pd.read_parquet(trace)
    st = load_streams(streams)
    tel = sorted((m for m in st.get("telemetry", []) if not m.final), key=lambda m: m.tick)
    ticks = np.array([m.tick for m in tel])
    n_exp = int(round(d.duration / h)) + 1
    if not tel:
        rep["ticks"] = {"expected": n_exp, "telemetry": 0, "trace_rows": int(len(tr)), "contiguous": False}
        rep["criteria"].append(_crit("every plant tick recorded", 0, n_exp, False, "no telemetry recorded"))
        rep["passed"] = False
        return rep
    uniq = np.unique(ticks)
    rep["ticks"] = {"expected": n_exp, "telemetry": int(uniq.size), "trace_rows": int(len(tr)),
                    "contiguous": bool(uniq.size > 0 and uniq[0] == 0 and np.all(np.diff(uniq) == 1)),
                    "missing_commands": int(np.isnan(tr[[f"u_{g.name}" for g in grid.dgs]].to_numpy()).sum())
                    if all(f"u_{g.name}" in tr for g in grid.dgs) else None}
    ok_ticks = uniq.size == n_exp == len(tr) and rep["ticks"]["contiguous"]
    rep["criteria"].append(_crit("every plant tick recorded", int(uniq.size), n_exp, ok_ticks))
    # V and V_r in force per tick
    V = np.array([m.V for m in tel])
    It = np.array([m.I_t for m in tel])
    tripped = np.array([m.tripped for m in tel], bool)
    gone = tripped | np.array([m.leaving or [False] * N for m in tel], bool)  # out of the sharing
    t = ticks * h
    cfgs = sorted({(m.epoch, m.dg): m for m in st.get("config", [])}.values(),
                  key=lambda m: (m.activation_tick, m.epoch))
    Vr = np.full((ticks.size, N), np.nan)
    for m in cfgs:
        Vr[ticks >= m.activation_tick, m.dg] = m.V_r
    Vr = np.where(np.isnan(Vr), grid.V_ref, Vr)
    dev = np.abs(V - Vr) / Vr
    dev = np.where(tripped, 0.0, dev)
    devmax = dev.max(axis=1)
    P_n = np.array([g.P_n for g in grid.dgs])
    share = It / P_n
    # during
    mask = np.ones(ticks.size, bool)
    for w in c.ignore_during:
        mask &= ~((t >= w[0]) & (t < w[1]))
    during = float(devmax[mask].max()) if mask.any() else 0.0
    rep["band_during"] = {"max": during, "max_all": float(devmax.max()), "t_at_max": float(t[np.argmax(devmax)])}
    if c.band_during is not None:
        rep["criteria"].append(_crit("band during (max |V-V_r|/V_r)", during, c.band_during,
                                     during <= c.band_during,
                                     f"excluding {c.ignore_during}" if c.ignore_during else ""))
    # the manager's record
    man = {}
    for name in ("manager.json", "manager_state.json"):
        p = run_dir / name
        if p.exists():
            man = json.loads(p.read_text())
            break
    recs = man.get("reconfigs", [])
    rep["reconfigs"] = recs
    acts = sorted(r["activation_tick"] for r in recs if r.get("activation_tick") is not None)
    # per fault: handled time, window, settling, sharing
    tl = sorted(timeline(d) + [(e["event_t"], e["what"]) for e in injector_log if "event_t" in e],
                key=lambda x: x[0])
    rep["timeline"] = [{"t": tt, "what": w} for tt, w in tl]
    times = sorted({tt for tt, _ in tl if tt > 0})
    for n, tf in enumerate(times):
        t_next = times[n + 1] if n + 1 < len(times) else t[-1] + h
        labels = [w for tt, w in tl if tt == tf]
        k_f = int(round(tf / h))
        k_next = int(round(t_next / h))
        handled = [a for a in acts if k_f <= a < k_next]
        t_h = (max(handled) * h) if handled else tf
        w0 = t_h + c.after_s
        win = (t >= w0) & (t < t_next)
        ent = {"t": tf, "what": labels, "handled_t": t_h, "redesigns": len(handled), "window": [w0, t_next]}
        if win.any():
            ent["band_after"] = float(devmax[win].max())
            act = ~gone[win][-1]
            # the sharing is among the DGs under control: not those whose controller is gone
            # (the manager's `absent` of the epoch in force; the plant holds their command)
            k_end = int(ticks[win][-1])
            in_force = [r for r in recs if r.get("activation_tick") is not None and r["activation_tick"] <= k_end]
            if in_force:
                act[[j for j in in_force[-1].get("absent", []) if 0 <= j < N]] = False
            sh = share[win][-max(1, int(0.1 * win.sum())):].mean(axis=0)[act]
            ent["sharing_spread"] = float(np.max(np.abs(sh - sh.mean())) / sh.mean()) if sh.mean() > 0 else 0.0
        else:
            ent["band_after"] = None
            ent["sharing_spread"] = None
        # settling: from the fault, the first time after which V stays in band_after until t_next
        seg = (t >= tf) & (t < t_next)
        if c.band_after is not None and seg.any():
            bad = np.nonzero(devmax[seg] > c.band_after)[0]
            ts = t[seg]
            ent["settling_s"] = 0.0 if bad.size == 0 else (float(ts[bad[-1]] + h - tf)
                                                           if bad[-1] + 1 < ts.size else None)
        rep["faults"].append(ent)
    if c.band_after is not None:
        vals = [f["band_after"] for f in rep["faults"] if f["band_after"] is not None]
        empty = [f["t"] for f in rep["faults"] if f["band_after"] is None]
        worst = max(vals) if vals else None
        rep["criteria"].append(_crit(f"band {c.after_s:g} s after each fault is handled", worst, c.band_after,
                                     worst is not None and worst <= c.band_after and not empty,
                                     f"no window after the faults at {empty} (the next one came "
                                     f"before {c.after_s:g} s after it was handled)" if empty else ""))
    if c.settling_s is not None:
        vals = [f.get("settling_s") for f in rep["faults"]]
        worst = None if any(v is None for v in vals) else max(vals, default=0.0)
        rep["criteria"].append(_crit("settling time [s]", worst, c.settling_s,
                                     worst is not None and worst <= c.settling_s))
    if c.sharing_after is not None:
        vals = [f["sharing_spread"] for f in rep["faults"] if f["redesigns"] and f["sharing_spread"] is not None]
        if not vals:  # no re-design: judge the end of the run
            vals = [f["sharing_spread"] for f in rep["faults"][-1:] if f["sharing_spread"] is not None]
        worst = max(vals) if vals else None
        unjudged = [f["t"] for f in rep["faults"] if f["redesigns"] and f["sharing_spread"] is None]
        rep["criteria"].append(_crit("sharing spread after re-design", worst, c.sharing_after,
                                     worst is not None and worst <= c.sharing_after and not unjudged,
                                     f"not judged after the re-designs of the faults at {unjudged} "
                                     "(no window)" if unjudged else ""))
    # detection: link faults that cut a designed link -> first stale report naming it
    def links_at(k):  # the links of the configs in force at tick k (listener i -> {j})
        out = {}
        for m in cfgs:  # sorted by activation tick
            if m.activation_tick <= k:
                out[m.dg] = {p.j for p in m.peers}
        return out
    det = []
    stats = [m for m in st.get("status", []) if m.role == "controller"]
    for f in d.faults:
        if not isinstance(f, LinkFault) or f.kind not in ("drop", "isolate"):
            continue
        k_f = int(round(f.t / h))
        in_force = links_at(k_f)
        pairs = [(i, j) for i in range(N) for j in in_force.get(i, ())
                 if (f.kind == "drop" and f.dst in (-1, i) and f.src in (-1, j))
                 or (f.kind == "isolate" and f.dst in (i, j))]
        for i, j in pairs:
            hits = [m.tick for m in stats if m.dg == i and j in m.stale_peers and m.tick >= k_f]
            det.append({"link": [i, j], "fault_tick": k_f,
                        "detected_tick": min(hits) if hits else None,
                        "ticks": (min(hits) - k_f) if hits else None})
    # detection -> the re-design without that link active (plant ticks, and wall time from
    # the plant's stamps of those ticks)
    stamp = {m.tick: m.stamp for m in tel}
    for x in det:
        if x["detected_tick"] is None:
            continue
        without = [r for r in recs if x["link"] in [list(l) for l in r.get("lost_links", [])]
                   and r.get("activation_tick", -1) >= x["detected_tick"]]
        for tag, r in (("", next(iter(without), None)),
                       ("certified_", next((r for r in without if r.get("certified")), None))):
            if r is None:
                continue
            a = r["activation_tick"]
            x[f"{tag}active_tick"] = a
            x[f"detect_to_{tag}active_ticks"] = a - x["detected_tick"]
            if a in stamp and x["detected_tick"] in stamp:
                x[f"detect_to_{tag}active_s"] = (stamp[a] - stamp[x["detected_tick"]]) * 1e-9
            if not tag:
                x["certified"] = bool(r.get("certified"))
    rep["detection"] = det
    # the manager's triggers: one or two epochs each (an immediate reaction, then the
    # certified re-design, when the configuration was not in its contingency table)
    trig: dict = {}
    for n, r in enumerate(x for x in recs if x.get("reason") != "initial"):
        for tid in r.get("answers") or [r.get("trigger", f"r{n}")]:
            trig.setdefault(tid, []).append(r)

    def _active_for(r, tid):
        by = r.get("all_active_s_by_trigger") or {}
        return by.get(str(tid), r.get("all_active_s"))
    rep["triggers"] = [{"reason": rs[0]["reason"], "epochs": [r["epoch"] for r in rs],
                        "react_s": rs[0].get("all_active_s"),
                        "certified": bool(rs[-1].get("certified")),
                        "certified_s": next((_active_for(r, tid) for r in rs if r.get("certified")), None),
                        "certify_s": next((r.get("certify_s") for r in rs if r.get("certified")), None),
                        "method": rs[-1].get("method"), "covers": rs[-1].get("covers"),
                        "max_real_eig_actual": (rs[-1].get("actual") or {}).get("max_real_eig")}
                       for tid, rs in trig.items()]
    if c.detection_ticks is not None:
        vals = [x["ticks"] for x in det]
        worst = None if (not vals or any(v is None for v in vals)) else max(vals)
        rep["criteria"].append(_crit("detection time [ticks]", worst, c.detection_ticks,
                                     worst is not None and worst <= c.detection_ticks,
                                     "" if vals else "no designed link cut"))
    rs = [t_["react_s"] for t_ in rep["triggers"]]
    rep["redesign_s"] = rs
    if c.redesign_s is not None:
        worst = None if (not rs or any(v is None for v in rs)) else max(rs)
        rep["criteria"].append(_crit("re-design active at every DG [s wall]", worst, c.redesign_s,
                                     worst is not None and worst <= c.redesign_s,
                                     "trigger -> first epoch of each trigger active"))
    if c.redesign_s is not None and det:
        f = "detect_to_certified_active_s" if c.certified else "detect_to_active_s"
        vals = [x.get(f) for x in det]
        worst = None if any(v is None for v in vals) else max(vals)
        rep["criteria"].append(_crit("detection -> " + ("certified " if c.certified else "")
                                     + "re-design without the link active [s wall]", worst,
                                     c.redesign_s, worst is not None and worst <= c.redesign_s))
    if c.min_redesigns:
        rep["criteria"].append(_crit("re-designs", len(recs), c.min_redesigns, len(recs) >= c.min_redesigns))
    if c.certified:
        cert = [t_["certified"] for t_ in rep["triggers"]]
        bad = [t_["reason"] for t_ in rep["triggers"] if not t_["certified"]]
        rep["criteria"].append(_crit("every re-design ends certified", sum(cert), len(cert),
                                     bool(cert) and all(cert), f"not certified after {bad}" if bad else ""))
    rep["manager"] = {k: man.get(k) for k in ("epoch", "lost_links", "counters")}
    rep["passed"] = all(x["pass"] for x in rep["criteria"])
    rep["_series"] = {"t": t, "dev": devmax, "V": V, "Vr": Vr, "share": share}
    return rep


def write_report(rep: dict, d: Drill, out: Path) -> None:
    ser = rep.pop("_series", None)
    (out / "report.json").write_text(json.dumps(rep, indent=2, default=_jd))
    lines = [f"# drill {d.name}: {'PASS' if rep['passed'] else 'FAIL'}", "", d.description.strip(), "",
             f"scenario `{rep['scenario']}`, {rep['mode']}, {d.duration:g} s, wall {rep.get('wall_s', 0):.1f} s",
             "", "| criterion | value | limit | result | note |", "|---|---|---|---|---|"]
    for c in rep["criteria"]:
        v = c["value"]
        vs = f"{v:.4g}" if isinstance(v, float) else str(v)
        lines.append(f"| {c['name']} | {vs} | {c['limit']} | {'pass' if c['pass'] else 'FAIL'} | {c['note']} |")
    lines += ["", "## Timeline", ""] + [f"* t = {x['t']:g} s: {x['what']}" for x in rep["timeline"]]
    lines += ["", "## Per fault", ""]
    for f in rep["faults"]:
        lines.append(f"* t = {f['t']:g} s {', '.join(f['what'])}: handled at {f['handled_t']:.3f} s "
                     f"({f['redesigns']} re-design(s)); max dev after {f['band_after']}, "
                     f"sharing spread {f['sharing_spread']}, settling {f.get('settling_s')} s")
    if rep.get("detection"):
        lines += ["", "## Detection", ""] + [
            f"* link {x['link'][0]}<-{x['link'][1]}: detected {x['ticks']} ticks after the fault; "
            f"re-design without it active {x.get('detect_to_active_ticks')} ticks "
            f"({_s(x.get('detect_to_active_s'))} s wall) after detection, certified {x.get('certified')}; "
            f"the certified one {x.get('detect_to_certified_active_ticks')} ticks "
            f"({_s(x.get('detect_to_certified_active_s'))} s wall)" for x in rep["detection"]]
    if rep.get("triggers"):
        lines += ["", "## Re-designs", "", "| trigger | epochs | active [s] | certified | certified active [s] "
                  "| certify solve [s] | max Re eig as run [1/s] | how |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {t['reason']} | {t['epochs']} | {_s(t['react_s'])} | {t['certified']} | "
                  f"{_s(t['certified_s'])} | {_s(t['certify_s'])} | {_s(t['max_real_eig_actual'])} | "
                  f"{t['method']}; covers: {t['covers']} |" for t in rep["triggers"]]
    lines += ["", "![voltages](drill_voltages.png)", ""]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    if ser is not None:
        try:
            _figure(ser, rep, out / "drill_voltages.png")
        except Exception as e:  # noqa: BLE001
            log(ROLE, f"figure failed: {e}")


def _s(v) -> str:
    return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))


def _figure(ser, rep, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = ser["t"]
    fig, ax = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for i in range(ser["V"].shape[1]):
        ax[0].plot(t, ser["V"][:, i], lw=0.8, label=f"V {i}")
    ax[0].plot(t, ser["Vr"][:, 0], "k--", lw=0.6, label="V_r (DG 0)")
    ax[0].set_ylabel("V [V]")
    ax[1].plot(t, 100 * ser["dev"], lw=0.8)
    ax[1].axhline(5, color="r", lw=0.6)
    ax[1].axhline(1, color="orange", lw=0.6)
    ax[1].set_ylabel("max |V-V_r|/V_r [%]")
    ax[1].set_xlabel("t [s]")
    for x in rep["timeline"]:
        for a in ax:
            a.axvline(x["t"], color="grey", ls=":", lw=0.8)
        ax[0].annotate(x["what"], (x["t"], ax[0].get_ylim()[1]), rotation=90, fontsize=6, va="top")
    for r in rep.get("reconfigs", []):
        if r.get("activation_tick") is not None and r.get("reason") != "initial":
            ax[1].axvline(r["activation_tick"] * 1e-3, color="g", lw=0.6)
    ax[0].legend(fontsize=6, loc="lower right")
    fig.suptitle(f"drill {rep['drill']} ({'PASS' if rep['passed'] else 'FAIL'}); green: re-design active")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _jd(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(type(o).__name__)


# ---------------------------------------------------------------- CLI
def _args(p):
    p.add_argument("drill", nargs="?", default=None, help="built-in drill name or drill TOML file")
    p.add_argument("--out", default=None, help="output directory (default out/drill/<name>)")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default=None, help="override the drill's mode")
    p.add_argument("--period", type=float, default=None, help="override the drill's control period [s]")
    p.add_argument("--listen", default=None, help="the launcher's endpoint (default: a free loopback port)")
    p.add_argument("--timeout", type=float, default=2.0, help="plant: lockstep command timeout [s]")
    p.add_argument("--rt-priority", type=int, default=0, metavar="P",
                   help="realtime: SCHED_FIFO priority of plant and controllers (dcmg up --rt-priority)")
    p.add_argument("--list", action="store_true", help="list the built-in drills and exit")


def add_parser(subparsers):
    f = subparsers.add_parser("fault", help="inject message-path faults into a running system (faults/set)")
    _fault_args(f)
    f.set_defaults(_func=run_fault, _name="fault")
    p = subparsers.add_parser("drill", help="run a fault drill of the whole system and judge it")
    _args(p)
    p.set_defaults(_func=run)
    return p


def _fault_args(p):
    from .zsession import DEFAULT_ENDPOINT

    p.add_argument("kind", choices=[*F.KINDS, "clear"], help="the fault (clear: remove every fault)")
    p.add_argument("--grid", default="paper", help="grid name (the key chunk of dcmg/<grid>/...)")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help="the launcher's router endpoint")
    p.add_argument("--dst", type=int, default=-1, help="listening DG (0-based; -1 every DG)")
    p.add_argument("--src", type=int, default=-1, help="sending DG (-1 every DG)")
    p.add_argument("--p", type=float, default=0.0, help="loss probability")
    p.add_argument("--delay-ticks", type=int, default=0)
    p.add_argument("--jitter-ticks", type=int, default=0)
    p.add_argument("--from-tick", type=int, default=0, help="first plant tick (0: at once)")
    p.add_argument("--until-tick", type=int, default=-1, help="end tick (-1: open ended)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--n", type=int, default=64, help="number of DGs of the grid (bounds check)")
    p.add_argument("--revision", type=int, default=None, help="FaultSet revision (default: wall clock ms)")


def run_fault(ns) -> int:
    """Publish one FaultSet (replacing the set in force) on dcmg/<grid>/faults/set."""
    from .zsession import client_config, open_session

    faults = [] if ns.kind == "clear" else [F.Fault(ns.kind, ns.dst, ns.src, ns.p, ns.delay_ticks,
                                                       ns.jitter_ticks, ns.from_tick, ns.until_tick, ns.seed)]
    try:
        for f in faults:
            F.check(f, ns.n)
    except ValueError as e:
        print(f"dcmg fault: error: {e}", file=sys.stderr)
        return 2
    rev = ns.revision if ns.revision is not None else int(time.time() * 1e3) % (1 << 40)
    fs = F.FaultSet(F.SCHEMA_VERSION, faults, rev, "dcmg fault")
    keys = P.Keys(ns.grid)
    with open_session(client_config(ns.connect)) as s:
        s.put(F.set_key(keys), F.encode(fs))
        time.sleep(0.2)  # let it leave before the session closes
    print(f"dcmg fault: published {ns.kind} on {F.set_key(keys)} (revision {rev})")
    return 0


def run(ns) -> int:
    if ns.list:
        for n in builtin_names():
            print(n)
        return 0
    if ns.drill is None:
        print("dcmg drill: error: give a drill name or file (--list shows the built-in ones)",
              file=sys.stderr)
        return 2
    try:
        d = load_drill(ns.drill)
        if ns.mode:
            d.mode = ns.mode
        if ns.period is not None:
            d.period = ns.period
            check_drill(d, f"drill {d.name} with --period {ns.period}")
        out = Path(ns.out or f"out/drill/{d.name}")
        rep = run_drill(d, out, listen=ns.listen, timeout=ns.timeout, rt_priority=ns.rt_priority)
    except (ValueError, OSError) as e:
        print(f"dcmg drill: error: {e}", file=sys.stderr)
        return 2
    for c in rep["criteria"]:
        v = c["value"]
        print(f"  {'ok  ' if c['pass'] else 'FAIL'} {c['name']}: {v:.4g}" if isinstance(v, float)
              else f"  {'ok  ' if c['pass'] else 'FAIL'} {c['name']}: {v}", f"(limit {c['limit']})")
    print(f"dcmg drill {d.name}: {'PASS' if rep['passed'] else 'FAIL'}; wrote {out / 'report.md'}")
    return 0 if rep["passed"] else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dcmg drill", description=__doc__.split("\n")[0])
    _args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
