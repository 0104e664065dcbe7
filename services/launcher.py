"""`dcmg up`: start the whole system on one host, run a scenario, stop, write results.

Processes (each its own OS process, `python -m services.<name>`): recorder,
manager, one controller per DG, plant (and `--monitor`, `--dashboard HOST:PORT`: the live
web page, a zenoh client of the router, outside the mesh).  The launcher's own
Zenoh session is a router listening on `--listen` (default tcp/127.0.0.1:7447);
the children connect to it explicitly (no multicast) and to each other (`--links`: unix
sockets in a directory of the launcher's, the default, or loopback ports, each child's kept
for the run so that any set of children may restart at once; or `router`: every child a
client of this router; docs/protocol.md "Sessions").  With `--connect` the
launcher joins an existing router instead and the children connect there.

A deployment (docs/deploy.md, "Several hosts on one machine"): with `--connect` and
$DCMG_ZENOH_CONFIG (a client configuration: mutual TLS, the launcher's own identity
`launcher`), the launcher and every child are Zenoh *clients* of that router (no direct
links between the children, so the router's ACL sees every message), and `--wrap
ROLE=COMMAND` runs child ROLE under a command prefix, e.g. in its own network namespace
with its own credentials: ``--wrap "controller/2=ip netns exec host-b env
DCMG_ZENOH_CONFIG=/etc/b/client.json5 DCMG_CONFIG_KEY_FILE=/etc/b/config.key"``.  The
prefix must exec the child (ip netns exec, env, nice, taskset, chrt do), so that the
launcher's signals reach it; a restarted child (drills) gets the same prefix.

Sequence: spawn; wait for every liveliness token (alive/<role>[/<i>]); send
`start`; wait for the plant to finish the scenario; stop the others (SIGTERM, then
SIGKILL after a grace period); build the trace from the recorder's streams (the plant's
`truth` rows: the physics, noiseless) and
write trace.parquet, metrics.json, figures (as `dcmg simulate`), run.json.
SIGINT/SIGTERM on the launcher stops every child the same way.  Children also get
PR_SET_PDEATHSIG so that they die if the launcher is killed outright.  Exit code
0 when every child ended cleanly, 1 if one failed, the run hit its wall-clock limit
(run_limit: a realtime run ends within start-up + duration + 30 s), a realtime run fell
behind the wall clock (Behind: said while it runs, the figures at the end) or the trace
misses ticks (the gaps named), 2 on bad input.

Threads: the main thread runs the sequence and polls (every 20 ms) the children, the hook,
the limits and the plant's status; zenoh's callback threads only update `alive` and
`plant_status` (a set and a dict: single operations under the GIL).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import tempfile
import sys
import threading
import time
from pathlib import Path

import numpy as np

import msgspec

from codesign.cli_support import progress_wanted

from . import protocol as P
from .options import (ControllerOptions, DashboardOptions, ManagerOptions, MonitorOptions, PlantOptions,
                      OptionsError, RecorderOptions, ScenarioOptions, UpOptions, ZenohOptions,
                      add_arguments, from_namespace, parser_for, to_argv, validate)
from .runtime import log, set_pdeathsig, service_cli
from .zsession import ENV_CONFIG, open_session, router_config

ROLE = "launcher"


class Child:
    """A child process; `opts` and `module`: a dcmg service started from its options."""

    def __init__(self, name: str, argv: list[str], log_path: Path, env: dict, opts=None,
                 module: str | None = None):
        self.name = name
        self.argv = argv
        self.opts = opts
        self.module = module
        self.log_path = log_path
        self._log = open(log_path, "wb")
        self.proc = subprocess.Popen(argv, stdout=self._log, stderr=subprocess.STDOUT, env=env,
                                     preexec_fn=set_pdeathsig, start_new_session=True)
        self.stopped_by_us = False
        # a dcmg service (python -m services.<name>) dumps its thread stacks on SIGUSR1
        # (services/runtime.py); any other child would be killed by it
        self.dumps_stacks = any(a.startswith("services.") for a in argv)

    @property
    def pid(self) -> int:
        return self.proc.pid

    def poll(self):
        return self.proc.poll()

    def terminate(self):
        if self.proc.poll() is None:
            self.stopped_by_us = True
            try:
                self.proc.send_signal(signal.SIGTERM)
            except ProcessLookupError:
                pass

    def kill(self):
        if self.proc.poll() is None:
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                self.proc.kill()

    def close(self):
        try:
            self._log.close()
        except Exception:  # noqa: BLE001
            pass

    def tail(self, n: int = 5) -> str:
        try:
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
            return "\n".join(lines[-n:])
        except OSError:
            return ""


class Supervisor:
    """Starts children, stops them all (SIGTERM, grace, SIGKILL), reports failures."""

    def __init__(self, log_dir: Path, env: dict | None = None, wrap: dict[str, list[str]] | None = None):
        self.children: list[Child] = []
        self.wrap = dict(wrap or {})  # child name -> command prefix (--wrap)
        self.retired: list[Child] = []  # killed on purpose (drills), no longer supervised
        self.restarts: list[dict] = []
        self.log_dir = log_dir
        log_dir.mkdir(parents=True, exist_ok=True)
        self.env = dict(os.environ if env is None else env)
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        from .zsession import SMALL_RUNTIME

        self.env.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)

    def spawn(self, name: str, argv: list[str]) -> Child:
        c = Child(name, [*self.wrap.get(name, ()), *argv], self.log_dir / f"{name.replace('/', '-')}.log", self.env)
        self.children.append(c)
        return c

    def spawn_service(self, name: str, module: str, opts) -> Child:
        """Start ``python -m services.<module>`` with the command line of its options Struct."""
        c = Child(name, [*self.wrap.get(name, ()), *child_argv(module, to_argv(validate(opts)))],
                  self.log_dir / f"{name.replace('/', '-')}.log", self.env, opts, module)
        self.children.append(c)
        return c

    def _endpoint(self, c: Child) -> str | None:
        """The --listen endpoint of child `c` (None: not a mesh member)."""
        z = getattr(c.opts, "zenoh", None)
        if z is not None:
            return None if z.client else z.listen
        return c.argv[c.argv.index("--listen") + 1] if "--listen" in c.argv else None

    def get(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        raise KeyError(f"no child named {name!r} (children: {[c.name for c in self.children]})")

    def kill(self, name: str, sig: int = signal.SIGKILL, wait: float = 10.0) -> Child:
        """Kill child `name` (a crash: SIGKILL by default) and wait for it; it is no longer
        supervised (not counted as failed)."""
        c = self.get(name)
        c.stopped_by_us = True
        if c.proc.poll() is None:
            try:
                os.killpg(c.proc.pid, sig)
            except (ProcessLookupError, PermissionError):
                c.proc.send_signal(sig)
        c.proc.wait(wait)
        c.close()
        self.children.remove(c)
        self.retired.append(c)
        return c

    def restart(self, name: str, extra: list[str] = ()) -> Child:
        """(Re)start child `name` with its original arguments (killing it first if it still
        runs): the same endpoint (`--listen`, a unix socket or loopback port the launcher keeps
        for the run) and the same `--mesh` (the children before it in the start order).  Each
        pair of mesh children is linked by the later one, which zenoh keeps reconnecting to
        the earlier one's endpoint whenever the link is lost, so the children after it link
        to the new process by themselves and no pair is ever opened from both ends (any set
        of children may restart at once).  Its `--mesh-size` becomes the number of other mesh
        children running now (one killed for good is not waited for).  A service started by
        spawn_service is restarted from its options (`extra`, e.g. ["--resume"], parsed as
        more of its flags); any other child from its argv."""
        try:
            old = self.get(name)
            self.kill(name)
        except KeyError:
            old = next(c for c in reversed(self.retired) if c.name == name)
        peers = sum(1 for c in self.children if c.poll() is None and self._endpoint(c))
        opts = old.opts
        if opts is not None:  # a service: its options, `extra` parsed as more of its flags
            z = getattr(opts, "zenoh", None)
            if z is not None and z.listen and not z.client:
                opts = msgspec.structs.replace(opts, zenoh=msgspec.structs.replace(z, mesh_size=peers))
            if extra:
                cls = type(opts)
                opts = from_namespace(cls, parser_for(cls).parse_args([*to_argv(opts), *extra]))
            argv = [*self.wrap.get(name, ()), *child_argv(old.module, to_argv(opts))]
        else:
            argv = list(old.argv)  # (its --wrap prefix included)
            if "--mesh-size" in argv:
                argv[argv.index("--mesh-size") + 1] = str(peers)
            argv += [a for a in extra if a not in argv]
        n = sum(1 for c in self.retired if c.name == name)
        c = Child(name, argv, self.log_dir / f"{name.replace('/', '-')}.restart{n}.log", self.env,
                  opts, old.module)
        self.children.append(c)
        self.restarts.append({"name": name, "pid": c.pid, "t": time.monotonic()})
        return c

    def failed(self) -> list[Child]:
        """Children that exited with a non-zero code not caused by our stop."""
        out = []
        for c in self.children:
            rc = c.poll()
            if rc is not None and rc != 0 and not (c.stopped_by_us and rc in (-signal.SIGTERM, 143)):
                out.append(c)
        return out

    def stop_all(self, grace: float = 10.0, order=None) -> None:
        kids = order or self.children
        for c in kids:
            c.terminate()
        t_end = time.monotonic() + grace
        for c in kids:
            try:
                c.proc.wait(max(0.0, t_end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log(ROLE, f"{c.name} (pid {c.pid}) did not stop in {grace} s: SIGKILL"
                          + (" (its thread stacks first: SIGUSR1, in its log)" if c.dumps_stacks else ""), "warning")
                if c.dumps_stacks:
                    try:
                        os.kill(c.pid, signal.SIGUSR1)
                        c.proc.wait(0.5)
                    except (ProcessLookupError, PermissionError, subprocess.TimeoutExpired):
                        pass
                c.kill()
                c.proc.wait(5)
        for c in kids:
            c.close()


def mesh_endpoints(names: list[str], links: str, sock_dir: str | None) -> dict[str, str] | None:
    """The listen endpoint of each child for the run (kept across its restarts): --links unix,
    a unix socket `sock_dir/<name>.sock`; tcp, a distinct free loopback port; router: None
    (every child a client of the launcher's router)."""
    if links == "router":
        return None
    if links == "unix":
        return {n: f"unixsock-stream/{sock_dir}/{n.replace('/', '-')}.sock" for n in names}
    if links != "tcp":
        raise ValueError(f"--links {links!r}: expected unix, tcp or router")
    from .zsession import free_port

    ports: set[int] = set()
    while len(ports) < len(names):  # distinct: two children never get the same port
        ports.add(free_port())
    return {n: f"tcp/127.0.0.1:{p}" for n, p in zip(names, sorted(ports))}


def child_argv(module: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", f"services.{module}", *args]


def parse_wrap(items, names) -> dict[str, list[str]]:
    """--wrap ROLE=COMMAND items -> {child name: command prefix (shell words)}; a ValueError
    names an item without '=', an empty command, a role that is not a child of this run
    (`names`) or a role given twice."""
    import shlex

    out: dict[str, list[str]] = {}
    for item in items or ():
        role, sep, cmd = item.partition("=")
        role = role.strip()
        if not sep or not role:
            raise ValueError(f"--wrap {item!r}: expected ROLE=COMMAND, e.g. 'plant=ip netns exec h1'")
        if role not in names:
            raise ValueError(f"--wrap {item!r}: no child {role!r} in this run (children: {', '.join(names)})")
        if role in out:
            raise ValueError(f"--wrap: child {role!r} given twice")
        words = shlex.split(cmd)
        if not words:
            raise ValueError(f"--wrap {item!r}: empty command")
        out[role] = words
    return out


# honest overload (issue 13 item 3): how long a run may last, when a realtime run is behind
OVERRUN_S = 30.0  # [s] a realtime run ends within start-up + duration + this, its stop included
STOP_RESERVE_S = 12.0  # [s] of OVERRUN_S kept for the stop (the graces shrink to fit) and the trace
BEHIND_SLIP_S = 0.5  # [s] realtime: the plant's schedule slipped by more than this: behind
BEHIND_MISS_RATE = 0.05  # realtime: more than this share of the commands missed their deadline: behind
BEHIND_EVERY_S = 2.0  # [s] between two "falling behind" lines while it is


def lockstep_wall_limit(duration: float) -> float:
    """[s] the default wall-clock limit of a lockstep run after its start: 90 s plus three
    times its plant time (a loaded machine runs lockstep below real time; a 4-second drill
    gets 102 s).  drill_run.wall_limit is this."""
    return 90.0 + 3.0 * float(duration)


def run_limit(mode: str, duration: float, wall_timeout: float | None) -> tuple[float, float]:
    """(the run loop's limit, the hard end of the stop) [s] after the start of a run: realtime,
    duration + OVERRUN_S - STOP_RESERVE_S and duration + OVERRUN_S - 3 (3 s left for the trace);
    lockstep, lockstep_wall_limit(duration) and 30 s more; `wall_timeout` (--wall-timeout, a
    drill's limit) shortens the loop, never lengthens it."""
    if mode == "realtime":
        loop, hard = duration + OVERRUN_S - STOP_RESERVE_S, duration + OVERRUN_S - 3.0
    else:
        loop = lockstep_wall_limit(duration)
        hard = loop + 30.0
    if wall_timeout:
        hard -= max(0.0, loop - wall_timeout)
        loop = min(loop, wall_timeout)
    return loop, hard


class Behind:
    """Realtime: whether the run keeps up with the wall clock, judged on the plant's status
    (its schedule slip so far, the commands that missed their deadline of those expected) and,
    at the end, on its statistics; `behind` is set at the first report that is, and stays."""

    def __init__(self):
        self.behind = False
        self.next_line = 0.0
        self.figures: dict = {}

    @staticmethod
    def judge(slip_s: float, misses: float, expected: float) -> tuple[bool, dict]:
        rate = misses / expected if expected > 0 else 0.0
        fig = {"slip_s": float(slip_s), "deadline_misses": int(misses), "commands_expected": int(expected),
               "deadline_miss_rate": float(rate)}
        return (slip_s > BEHIND_SLIP_S or (expected >= 1000 and rate > BEHIND_MISS_RATE)), fig

    def update(self, values: dict, now: float, t_wall: float) -> str | None:
        """A "falling behind" line to log now (at most every BEHIND_EVERY_S), or None."""
        if not values:
            return None
        bad, fig = self.judge(values.get("slip_s", 0.0), values.get("deadline_misses", 0.0),
                              values.get("commands_expected", 0.0))
        if not bad:
            return None
        self.behind, self.figures = True, {**fig, "t": float(values.get("t", 0.0))}
        if now < self.next_line:
            return None
        self.next_line = now + BEHIND_EVERY_S
        return (f"realtime run falling behind: plant t = {fig_t(values)} s at wall {t_wall:.1f} s, schedule "
                f"slipped {fig['slip_s']:.2f} s, deadline misses {fig['deadline_misses']} of "
                f"{fig['commands_expected']} commands ({100 * fig['deadline_miss_rate']:.1f} %), step overruns "
                f"{int(values.get('step_overruns', 0))}")


def fig_t(values: dict) -> str:
    return f"{float(values.get('t', 0.0)):.2f}"


def trace_gaps(ticks, n_expected: int) -> list[tuple[int, int]]:
    """The ranges [a, b] of the ticks 0..n_expected-1 missing from `ticks` (sorted, distinct)."""
    have = np.zeros(n_expected, bool)
    k = np.asarray(ticks, np.int64)
    have[k[(k >= 0) & (k < n_expected)]] = True
    miss = np.flatnonzero(~have)
    if miss.size == 0:
        return []
    cut = np.flatnonzero(np.diff(miss) > 1)
    starts = np.concatenate([[miss[0]], miss[cut + 1]])
    ends = np.concatenate([miss[cut], [miss[-1]]])
    return [(int(a), int(b)) for a, b in zip(starts, ends)]


def gaps_text(gaps: list[tuple[int, int]], h: float, limit: int = 3) -> str:
    """ "ticks 4000..10000 (t = 4.000..10.000 s), ..." naming the first `limit` gaps."""
    parts = [f"ticks {a}..{b} (t = {a * h:.3f}..{b * h:.3f} s)" if a != b else f"tick {a} (t = {a * h:.3f} s)"
             for a, b in gaps[:limit]]
    more = f" and {len(gaps) - limit} more gaps" if len(gaps) > limit else ""
    return ", ".join(parts) + more


def run_up(opts: UpOptions, hook=None) -> int:
    """`dcmg up` with its options (an argparse Namespace of the same flags is accepted).
    hook (drills): an object with .started(session, sup, keys) called once the run has
    started and .poll(session, sup) called about every 20 ms while it runs."""
    from dcmg_model.schema import GridError

    from .manager import initial_design

    if isinstance(opts, argparse.Namespace):
        opts = from_namespace(UpOptions, opts)
    validate(opts)
    sc = opts.scenario.load()
    record = opts.record
    if record == "essential":
        from .recorder import ESSENTIAL

        record = ESSENTIAL
    if opts.rt_priority and opts.mode != "realtime":
        raise GridError(f"--rt-priority {opts.rt_priority}: a SCHED_FIFO priority 1..99, for "
                        f"--mode realtime only (lockstep never sleeps: it would take the machine)")
    if opts.dashboard is not None:
        from .dashboard.server import parse_listen

        import socket

        host, port = parse_listen(opts.dashboard, "--dashboard")  # ValueError naming the value, before anything starts
        with socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_STREAM) as so:
            so.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            try:
                so.bind((host, port))
            except OSError as e:
                raise GridError(f"--dashboard {opts.dashboard}: cannot listen there ({e})") from None
    if opts.duration is not None:
        sc.duration = float(opts.duration)
    N = sc.grid.N
    managers = ["manager", *(f"manager/{m}" for m in range(1, opts.managers))]  # standbys: lease.py
    names = ["recorder", *managers, *(f"controller/{i}" for i in range(N)), "plant"]
    if opts.monitor:
        names.append("monitor")
    wrap = parse_wrap(opts.wrap, names)
    clients = bool(opts.connect and os.environ.get(ENV_CONFIG))  # a deployment's router: all clients
    if os.environ.get(ENV_CONFIG) and not opts.connect:
        raise ValueError(f"${ENV_CONFIG} is set (a deployment's client configuration): give --connect "
                         "ENDPOINT, the router the launcher and every child are clients of")
    out = Path(opts.out)
    out.mkdir(parents=True, exist_ok=True)
    design = initial_design(sc, opts.design, opts.execution, opts.period, opts.primary_steps)
    if isinstance(design, dict):
        (out / "design.json").write_text(json.dumps(design, indent=2))
    else:  # a codesign.artifact.Design
        from codesign.artifact import save_design

        save_design(design, out / "design.json")
    endpoint = opts.connect or opts.listen
    scen = opts.scenario
    if scen.name == "random":  # the children see the same random scenario
        scen = ScenarioOptions(name="random", n=scen.n or 4, seed=scen.seed or 0)
    keys = P.Keys(sc.grid.name)
    N = sc.grid.N
    stop = threading.Event()
    got_signal = []

    def on_signal(signum, frame):
        # a flag only (no lock in a signal handler: the main thread may be inside
        # stop.wait(), holding the Event's lock; Event.set() here would deadlock)
        got_signal.append(signum)

    def stopping() -> bool:
        return stop.is_set() or bool(got_signal)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    env = None
    if opts.managers > 1 and "DCMG_MANAGER_ID" not in os.environ:
        # the controllers take configs from every manager of the pair (the newest term wins:
        # services/security.py ConfigGuard; a deployment sets DCMG_MANAGER_ID itself)
        from .security import manager_identity

        env = {**os.environ, "DCMG_MANAGER_ID": ",".join(manager_identity(m) for m in range(opts.managers))}
    sup = Supervisor(out / "logs", env, wrap=wrap)
    behind = Behind()
    cut_short = False  # the run loop ended at its wall-clock limit
    startup_s = None
    # the children's unix sockets (--links unix): a directory of this launcher's, short enough
    # for a socket's name (108 bytes), removed at the end
    sock_dir = tempfile.mkdtemp(prefix="dcmg-mesh-", dir="/tmp") if opts.links == "unix" and not clients else None
    alive: set[str] = set()
    plant_status = {}
    wall0 = time.perf_counter()
    rc = 0
    try:
        with open_session(router_config(opts.listen, opts.connect)) as s:
            import zenoh

            def on_alive(sample):
                k = str(sample.key_expr).split("/alive/", 1)[-1]
                if sample.kind == zenoh.SampleKind.PUT:
                    alive.add(k)
                else:
                    alive.discard(k)

            def on_plant_status(sample):
                try:
                    m = P.decode(sample.payload.to_bytes(), P.Status)
                    plant_status.update({"text": m.text, "tick": m.tick, "values": dict(m.values)})
                except P.ProtocolError:
                    pass

            lsub = s.liveliness().declare_subscriber(f"{keys.base}/alive/**", on_alive, history=True)
            ssub = s.declare_subscriber(keys.status("plant"), on_plant_status)
            pub_ctl = s.declare_publisher(keys.ctl, **P.qos("ctl"))  # start / stop (protocol.QOS)
            mode = opts.mode
            stats_path = out / "plant_stats.json"
            eps = mesh_endpoints(names, opts.links, sock_dir)

            def base(name) -> dict:
                """The scenario and zenoh options of child `name`: its own endpoint (kept for the
                run: a restart gets it again); it connects to the children before it in `names`
                (each pair linked by the later one, which zenoh keeps reconnecting: no
                simultaneous-open race, a restarted peer is linked again) and waits for links
                to all the others.  --links router: a client of the launcher's router."""
                before = names[:names.index(name)]
                if clients:  # every child a client of the deployment's router (its own config file)
                    return {"scenario": scen, "zenoh": ZenohOptions(connect=endpoint)}
                if eps is None:
                    return {"scenario": scen, "zenoh": ZenohOptions(connect=endpoint, client=True)}
                return {"scenario": scen, "zenoh": ZenohOptions(
                    connect=endpoint, listen=eps[name], mesh=",".join(eps[n] for n in before),
                    mesh_size=len(names) - 1)}

            sup.spawn_service("recorder", "recorder", RecorderOptions(
                **base("recorder"), out=str(out / "raw"), streams=record))
            margin = {} if opts.margin is None else {"margin": opts.margin}
            for m, name in enumerate(managers):  # manager 0 in out/, a standby m in out/manager-m/
                m_out = out if m == 0 else out / f"manager-{m}"
                m_out.mkdir(parents=True, exist_ok=True)
                sup.spawn_service(name, "manager", ManagerOptions(
                    **base(name), design=str(out / "design.json"), period=opts.period, out=str(m_out),
                    redesign=opts.redesign, redesign_initial=opts.redesign_initial, manager_id=m,
                    local_stages=opts.local_stages, **margin))
            for i in range(N):
                sup.spawn_service(f"controller/{i}", "controller", ControllerOptions(
                    **base(f"controller/{i}"), dg=i, mode=mode, rt_priority=opts.rt_priority,
                    execution=opts.execution, local_stages=opts.local_stages))
            plant = sup.spawn_service("plant", "plant", PlantOptions(
                **base("plant"), mode=mode, period=opts.period, duration=sc.duration,
                execution=opts.execution, primary_steps=opts.primary_steps, stats_out=str(stats_path), timeout=opts.timeout, rt_priority=opts.rt_priority,
                sensor_noise=opts.sensor_noise, sensor_seed=opts.sensor_seed, design=str(out / "design.json")))
            if opts.monitor:
                sup.spawn_service("monitor", "monitor", MonitorOptions(**base("monitor")))
            if opts.dashboard is not None:  # a client of the router (not a mesh peer: nobody waits for it)
                sup.spawn_service("dashboard", "dashboard", DashboardOptions(
                    scenario=scen, listen=opts.dashboard, connect=endpoint))
            expected = {"recorder", *managers, "plant", *(f"controller/{i}" for i in range(N))}
            t0 = time.monotonic()
            while not stopping() and not expected <= alive:
                if sup.failed():
                    raise RuntimeError("a process failed during start-up")
                if time.monotonic() - t0 > opts.start_timeout:
                    for c in sup.children:  # stacks of the missing ones into their logs
                        if c.name in expected - alive and c.poll() is None:
                            os.kill(c.pid, signal.SIGUSR1)
                    time.sleep(0.5)
                    raise RuntimeError(f"not every process came up within {opts.start_timeout} s; "
                                       f"missing {sorted(expected - alive)}")
                time.sleep(0.02)
            t_up = time.monotonic() - t0
            if not stopping():
                log(ROLE, f"all {len(expected)} processes alive after {t_up:.2f} s; starting {mode} run "
                          f"of {sc.name} ({sc.duration:g} s)")
            time.sleep(0.1)  # let the last declarations settle
            t_start = time.monotonic()
            startup_s = time.perf_counter() - wall0
            loop_limit, hard_limit = run_limit(mode, sc.duration, opts.wall_timeout)
            nxt = 0.0
            reported: set[str] = set()
            if hook is not None:
                hook.started(s, sup, keys)
            progress = Progress(f"dcmg up {sc.name} ({mode})", sc.duration, opts.period)
            while not stopping():
                if hook is not None:
                    hook.poll(s, sup)
                now = time.monotonic()
                progress.show(plant_status.get("tick"), now - t_start)
                if plant_status.get("text") in (None, "waiting") and now >= nxt:
                    pub_ctl.put(P.encode(P.Control(P.SCHEMA_VERSION, "start")))
                    nxt = now + 0.25
                if plant.poll() is not None:
                    break
                bad = sup.failed()
                # a controller may die (the manager re-designs), the page too, a manager that has a
                # standby (it takes over); the others may not
                may = ("controller/", "dashboard", "manager") if len(managers) > 1 else ("controller/", "dashboard")
                if any(not c.name.startswith(may) for c in bad):
                    break
                for c in bad:
                    if c.name not in reported:
                        reported.add(c.name)
                        log(ROLE, f"{c.name} exited with code {c.poll()}; the run goes on", "warning")
                if mode == "realtime":
                    line = behind.update(plant_status.get("values") or {}, now, now - t_start)
                    if line:
                        log(ROLE, line, "warning")
                if now - t_start > loop_limit:
                    log(ROLE, f"wall-clock limit: the run was stopped {loop_limit:.1f} s after its start "
                              f"(plant t = {max(plant_status.get('tick') or 0, 0) * opts.period:.2f} of "
                              f"{sc.duration:g} s; {mode}: run_limit)", "warning")
                    rc = 1
                    cut_short = True
                    break
                stop.wait(0.02)
            progress.done()
            # stop: recorder last so that it holds every sample; the graces shrink so that the
            # stop ends by the run's hard limit (run_limit)
            pub_ctl.put(P.encode(P.Control(P.SCHEMA_VERSION, "stop")))
            others = [c for c in sup.children if c.name != "recorder"]
            rec = [c for c in sup.children if c.name == "recorder"]
            left = t_start + hard_limit - time.monotonic()
            sup.stop_all(grace=min(10.0, max(1.0, 0.5 * left)), order=others)
            time.sleep(0.05)
            sup.stop_all(grace=min(20.0, max(1.0, t_start + hard_limit - time.monotonic())), order=rec)
            lsub.undeclare()
            ssub.undeclare()
    except RuntimeError as e:
        log(ROLE, f"error: {e}", "error")
        rc = 1
    finally:
        sup.stop_all(grace=5.0)
        for sgn, h in old.items():
            signal.signal(sgn, h)
        if sock_dir is not None:
            shutil.rmtree(sock_dir, ignore_errors=True)
    failed = sup.failed()
    for c in failed:
        log(ROLE, f"{c.name} failed with exit code {c.poll()}:\n{c.tail()}", "error")
    if failed:
        rc = 1
    wall = time.perf_counter() - wall0
    run = {"scenario": sc.name, "mode": opts.mode, "execution": opts.execution, "duration_s": sc.duration,
           "wall_s": wall,
           "signal": got_signal[0] if got_signal else None,
           "children": {c.name: c.poll() for c in sup.children},
           "restarts": [{k: v for k, v in r.items() if k != "t"} for r in sup.restarts]}
    # the children's records (a child stopped hard at the run's limit may have left one cut
    # short: named in the log and in run.json's `unreadable`, never a crash before run.json)
    stats_path = out / "plant_stats.json"
    for key, path in (("plant", stats_path), ("manager", out / "manager.json")):
        try:
            if key == "manager":
                _newest_manager_record(out, opts.managers)
            if path.exists():
                run[key] = json.loads(path.read_text())
        except (OSError, ValueError) as e:
            log(ROLE, f"could not read {path}: {type(e).__name__}: {e}", "error")
            run.setdefault("unreadable", []).append(str(path))
            rc = rc or 1
    streams = out / "raw" / "streams.parquet"
    trace_ticks = None  # the plant ticks of the trace built below
    if not streams.exists() and (out / "raw" / "streams.parts").is_dir():
        from .recorder import combine_parts

        try:  # the recorder died before it combined its parts: the trace up to its last flush
            s_ = combine_parts(out / "raw")
            log(ROLE, f"the recorder did not finish: {s_['samples']} samples recovered from its parts")
        except Exception as e:  # noqa: BLE001 - reported, the run's result is what it is
            log(ROLE, f"could not recover the recorder's parts: {e}", "warning")
    if streams.exists() and not got_signal:
        try:
            res = build_result(streams, sc, run)
            from dcmg_model.figures import write_figures
            from dcmg_model.metrics import metrics
            from dcmg_model.simulate import write_trace

            write_trace(res, out / "trace.parquet")
            m = metrics(res)
            m["services"] = {k: run.get(k) for k in ("plant", "manager")}
            (out / "metrics.json").write_text(json.dumps(m, indent=2, default=_jd))
            write_figures(res, out)
            run["trace_ticks"] = int(res.t.size)
            trace_ticks = np.rint(res.t / opts.period).astype(np.int64)
            print(f"dcmg up {sc.name} ({opts.mode}): {res.t.size} ticks, wall {wall:.1f} s; wrote "
                  f"{out / 'trace.parquet'}, {out / 'metrics.json'}, figures")
        except Exception as e:  # noqa: BLE001
            log(ROLE, f"could not build the trace: {type(e).__name__}: {e}", "error")
            rc = rc or 1
    rc = max(rc, _honest_figures(run, opts, sc, trace_ticks, behind, cut_short, startup_s, got_signal))
    (out / "run.json").write_text(json.dumps(run, indent=2, default=_jd))
    return rc


def _honest_figures(run: dict, opts, sc, trace_ticks, behind: Behind, cut_short: bool, startup_s,
                    got_signal) -> int:
    """run.json's figures of every run (issue 13 item 3) - execution, N, deadline_miss_rate,
    primary_overruns, trace_complete, trace_ticks_missing - and the verdicts that make the exit
    non-zero, each logged with its figures: a realtime run behind the wall clock (Behind), a
    trace that misses ticks (the gaps named).  Returns the exit code they call for (0 or 1)."""
    rc = 0
    plant = run.get("plant") or {}
    expected = float(plant.get("commands_expected") or 0)
    misses = float(plant.get("deadline_misses") or 0)
    n_expected = int(round(sc.duration / opts.period)) + 1
    # primary_overruns: the secondary periods whose primary periods the emulated converters
    # computed late (the plant's step overruns, converter execution); none in the networked one
    conv = opts.execution == "converter"
    run.update({"execution": opts.execution, "N": int(sc.grid.N),
                "deadline_miss_rate": misses / expected if expected else 0.0,
                "primary_overruns": int(plant.get("step_overruns") or 0) if conv else 0, "startup_s": startup_s})
    if opts.mode == "realtime" and not got_signal:
        if plant:
            bad, fig = Behind.judge(float(plant.get("slip_s") or 0.0), misses, expected)
            fig["step_overruns"] = int(plant.get("step_overruns") or 0)
        else:
            bad, fig = True, dict(behind.figures)
        bad = bad or cut_short
        run["behind"] = {"behind": bool(bad), "cut_short": bool(cut_short), **fig}
        if bad:
            log(ROLE, f"realtime run fell behind: {plant.get('ticks', 0)} of {n_expected} ticks"
                      f"{' (stopped at its wall-clock limit)' if cut_short else ''}, schedule slipped "
                      f"{fig.get('slip_s', float('nan')):.2f} s, deadline misses {fig.get('deadline_misses', 0)} of "
                      f"{fig.get('commands_expected', 0)} commands ({100 * fig.get('deadline_miss_rate', 0.0):.1f} %), "
                      f"step overruns {fig.get('step_overruns', 0)}, primary overruns {run['primary_overruns']}", "error")
            rc = 1
    gaps = trace_gaps(np.unique(trace_ticks) if trace_ticks is not None else [], n_expected)
    missing = sum(b - a + 1 for a, b in gaps)
    run.update({"trace_complete": not gaps, "trace_ticks_missing": int(missing),
                "trace_gaps": [list(g) for g in gaps[:20]]})
    if gaps and not got_signal:
        log(ROLE, f"the trace misses {missing} of {n_expected} ticks: {gaps_text(gaps, opts.period)}", "error")
        rc = 1
    return rc


def _jd(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, set):
        return sorted(o)
    raise TypeError(type(o).__name__)


def _newest_manager_record(out: Path, managers: int) -> None:
    """With standby managers: out/manager.json becomes the record of the manager whose epoch is
    the newest (the one active at the end, whose record holds the adopted history of the
    others: services/manager/lease.py); each manager's own stays in out/manager-<m>/.  A killed
    manager wrote no manager.json: its manager_state.json stands for it."""
    if managers <= 1:
        return
    from .records import load_report, load_state

    best = None
    for m in range(managers):
        d = out if m == 0 else out / f"manager-{m}"
        for name, load in (("manager.json", load_report), ("manager_state.json", load_state)):
            p = d / name
            if not p.exists():
                continue
            try:
                doc = load(p)
            except (ValueError, OSError):
                continue
            if best is None or doc.epoch > best[0]:
                best = (doc.epoch, p, name)
            break
    if best is None or best[1] == out / best[2]:
        return
    if (out / "manager.json").exists():
        (out / "manager.json").replace(out / "manager-0.json")  # manager 0's own record, kept
    if best[2] == "manager.json":
        (out / "manager.json").write_bytes(best[1].read_bytes())
    else:  # only a state (that manager was killed): the judge reads manager_state.json
        (out / "manager_state.json").write_bytes(best[1].read_bytes())


def build_result(streams_path, scenario, run: dict | None = None):
    """A dcmg_model SimResult from a recorder's streams: per plant tick, the ground truth
    (the plant's TruthRows on `truth`: noiseless V, I_t, I_l, the events), v (integrator),
    u and delta (when the controllers send it) from the commands the plant applied.  The
    streams are read a row group at a time and each truth batch becomes arrays at once, so
    memory is the trace's arrays, whatever the length of the run."""
    from dcmg_model.model import StateIndex
    from dcmg_model.network import arrays as grid_arrays
    from dcmg_model.simulate import SimResult

    from .recorder import iter_stream

    grid = scenario.grid
    N, L = grid.N, grid.L
    tick_b, t_b, V_b, It_b, Il_b = [], [], [], [], []  # per truth batch: its non-final rows
    ck_b, u_b, xi_b, d_b = [], [], [], []  # per batch: every row's applied commands (NaN where absent)
    marks: dict[int, tuple] = {}  # tick -> (t, events, tripped, closed) of rows with events, and the first
    first = None
    S = 0
    nan = np.full(N, np.nan)
    for _, b in iter_stream(streams_path, ["truth"]):
        rows = b.rows
        if not rows:
            continue
        live = [m for m in rows if not m.final]
        if live:
            tick_b.append(np.array([m.tick for m in live], np.int64))
            t_b.append(np.array([m.t for m in live]))
            V_b.append(np.array([m.V for m in live], float).reshape(len(live), N))
            It_b.append(np.array([m.I_t for m in live], float).reshape(len(live), N))
            Il_b.append(np.array([m.I_l for m in live], float).reshape(len(live), L))
        ck_b.append(np.array([m.cmd_tick for m in rows], np.int64))
        u_b.append(np.array([m.u if len(m.u) == N else nan for m in rows], float))
        xi_b.append(np.array([m.xi if len(m.u) == N and len(m.xi) == N else nan for m in rows], float))
        d_b.append(np.array([m.delta if len(m.u) == N and len(m.delta) == N else nan for m in rows], float))
        S = S or (N if any(len(m.delta) == N for m in rows) else 0)
        for m in live:
            if m.events or first is None or m.tick < first:
                marks[m.tick] = (m.t, list(m.events), list(m.tripped), list(m.closed))
                if first is None or m.tick < first:
                    first = m.tick
    if not tick_b:
        raise RuntimeError(f"{streams_path}: no truth rows recorded (the plant's `truth` stream)")
    idx = StateIndex(N, L, S) if S else StateIndex(N, L)
    all_ticks = np.concatenate(tick_b)
    # one row per tick, the last received where a tick came twice (as a dict by tick would)
    rev = all_ticks[::-1]
    ticks, pos_rev = np.unique(rev, return_index=True)
    take = all_ticks.size - 1 - pos_rev
    T = ticks.size
    x = np.full((T, idx.n), np.nan)
    u = np.full((T, N), np.nan)
    t = np.concatenate(t_b)[take]
    x[:, idx.V] = np.concatenate(V_b)[take]
    x[:, idx.I_t] = np.concatenate(It_b)[take]
    x[:, idx.I_l] = np.concatenate(Il_b)[take]
    # u, v, delta: the commands the plant applied (carried by the next truth row) ...
    ck = np.concatenate(ck_b)
    n_of = np.searchsorted(ticks, ck)
    ok = (ck >= 0) & (n_of < T)
    ok[ok] &= ticks[n_of[ok]] == ck[ok]
    U, XI, D = np.concatenate(u_b), np.concatenate(xi_b), np.concatenate(d_b)
    ok &= ~np.isnan(U).any(axis=1)
    u[n_of[ok]] = U[ok]  # in arrival order: a later row of the same tick wins
    x[n_of[ok], idx.v] = XI[ok]
    if S:
        dd = ok & ~np.isnan(D).any(axis=1)
        x[n_of[dd], idx.delta] = D[dd]
    # ... or, where that is missing, the command stream (or the controllers' logs of it)
    if np.isnan(u).any():
        pos = {int(k): n for n, k in enumerate(ticks)}

        def fill(c) -> None:
            n = pos.get(c.tick)
            if n is not None and 0 <= c.dg < N and np.isnan(u[n, c.dg]):
                x[n, 2 * N + c.dg] = c.xi
                u[n, c.dg] = c.u
                if S and getattr(c, "delta", None) is not None:
                    x[n, idx.delta.start + c.dg] = c.delta

        seen = False
        for _, c in iter_stream(streams_path, ["cmd"]):
            seen = True
            fill(c)
        if not seen:
            for _, lg in iter_stream(streams_path, ["log"]):
                for c in lg.commands:
                    fill(c)
    tel = {k: marks[k] for k in sorted(marks)}
    V_dc = grid_arrays(grid).V_dc
    u = np.minimum(np.maximum(u, 0.0), V_dc)
    # events and stages; V_r of a stage: the one in force at its end (after any re-design)
    cfgs = sorted({(c.epoch, c.dg): c for _, c in iter_stream(streams_path, ["config"])}.values(),
                  key=lambda c: (c.activation_tick, c.epoch))

    def V_r_at(tick):
        V_r = np.full(N, grid.V_ref)
        for c in cfgs:
            if c.activation_tick <= tick:
                V_r[c.dg] = c.law.V_r
        return V_r
    h = (t[1] - t[0]) if T > 1 else 1e-3
    events, bounds = [], [(0, "initial", tel[first])]
    for k, m in tel.items():  # (t, events, tripped, closed), in tick order
        for d in m[1]:
            events.append({"t": m[0], "kind": "event", "description": d})
        if m[1] and k > first:
            bounds.append((k, "; ".join(m[1]), m))
    stages = []
    for b, (k, label, m) in enumerate(bounds):
        k1 = bounds[b + 1][0] if b + 1 < len(bounds) else int(ticks[-1]) + 1
        stages.append({"t0": float(k * h), "t1": float(min(k1 * h, t[-1])) if b + 1 < len(bounds) else float(t[-1]),
                       "V_r": V_r_at(k1 - 1).tolist(), "active": [not x for x in m[2]],
                       "closed": list(m[3]), "label": label})
    meta = {"scenario": scenario.name, "controller": "hierarchical (services)",
            "mode": f"services-{(run or {}).get('mode', '')}", "control_period": float(h),
            "wall_time_s": (run or {}).get("wall_s"), "duration_s": float(t[-1]),
            "speed_ratio": (float(t[-1]) / run["wall_s"]) if run and run.get("wall_s") else None,
            "missing_commands": int(np.isnan(u).sum()), "ticks": int(T)}
    u = np.nan_to_num(u, nan=0.0)
    return SimResult(t=t, x=x, u=u, events=events, grid=grid, meta=meta, stages=stages)


def _args(p):
    """The `dcmg up` arguments (options.UpOptions) on parser `p`."""
    add_arguments(p, UpOptions)


class Progress:
    """A progress line on a terminal (stderr a TTY): plant time against the duration, the
    wall time and the rate, rewritten in place at most twice a second; nothing when stderr
    is not a terminal (logs and CI stay as they are)."""

    def __init__(self, label: str, duration: float, period: float, stream=None):
        self.label, self.T, self.h = label, float(duration), float(period)
        self.stream = sys.stderr if stream is None else stream
        self.on = progress_wanted(self.stream)
        self._next = 0.0
        self.shown = 0

    def show(self, tick, wall: float) -> None:
        if not self.on or tick is None or wall < self._next:
            return
        self._next = wall + 0.5
        t = max(int(tick), 0) * self.h
        pct = min(100, int(100 * t / self.T)) if self.T > 0 else 100
        rate = t / wall if wall > 0 else 0.0
        self.stream.write(f"\r{self.label}: t = {t:6.2f} / {self.T:g} s ({pct:3d} %), wall {wall:5.1f} s, "
                          f"{rate:4.2f}x real time ")
        self.stream.flush()
        self.shown += 1

    def done(self) -> None:
        if self.on and self.shown:
            self.stream.write("\n")
            self.stream.flush()


class UpResult(msgspec.Struct, kw_only=True):
    """What :func:`up` ran: the exit code, the output directory and its files."""

    rc: int
    out: str

    def trace(self):
        """trace.parquet as a pandas DataFrame (one row per plant tick)."""
        import pandas as pd

        return pd.read_parquet(Path(self.out) / "trace.parquet")

    def metrics(self) -> dict:
        return json.loads((Path(self.out) / "metrics.json").read_text())

    def streams(self, kinds=None) -> dict:
        """The recorded streams, decoded: {stream: DataFrame} (services.stream_frames)."""
        from .stream_frames import frames

        return frames(Path(self.out) / "raw" / "streams.parquet", kinds)

    def manager(self):
        """manager.json as its typed record (services.records.ManagerReport)."""
        from .records import load_report

        return load_report(Path(self.out) / "manager.json")


def up(scenario="paper", **options) -> UpResult:
    """The live system from Python (a notebook, a script): `dcmg up` with `scenario` (a
    built-in name, a TOML path or a dcmg_model.schema.Scenario, written to <out>/scenario.toml)
    and the UpOptions fields as keywords (out, duration, mode, design, sensor_noise, ...);
    blocks until the run ends.  A free loopback port unless `listen` is given.  Raises
    ValueError (an OptionsError) naming a bad option."""
    from dcmg_model.io import dumps_toml
    from dcmg_model.schema import Scenario

    from .zsession import free_port

    out = Path(options.pop("out", "out/up"))
    if isinstance(scenario, Scenario):
        out.mkdir(parents=True, exist_ok=True)
        p = out / "scenario.toml"
        p.write_text(dumps_toml(scenario))
        scenario = str(p)
    options.setdefault("listen", f"tcp/127.0.0.1:{free_port()}")
    bad = sorted(set(options) - set(UpOptions.__struct_fields__))
    if bad:
        raise OptionsError(f"up(): unknown option(s) {bad}; the options are {sorted(UpOptions.__struct_fields__)}")
    opts = UpOptions(scenario=ScenarioOptions(name=str(scenario)), out=str(out), **options)
    return UpResult(rc=run_up(opts), out=str(out))


def run(opts: UpOptions) -> int:
    """Run with its options (`dcmg up` calls this)."""
    try:
        return run_up(opts)
    except (ValueError, OSError) as e:
        print(f"dcmg up: error: {e}", file=sys.stderr)
        return 2


add_parser, main = service_cli('up', 'run the whole multi-process system on one host', __doc__,
                               UpOptions, run)


if __name__ == "__main__":
    sys.exit(main())
