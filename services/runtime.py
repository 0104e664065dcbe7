"""What every dcmg service process shares: its session, liveliness token, decoding of
subscribed samples (malformed ones counted and dropped), status reports, stop on
SIGINT/SIGTERM, and a small I/O worker so that the control path never waits on
declarations or status publication."""

from __future__ import annotations

import collections
import gc
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback

from . import protocol as P
from .zsession import client_config, peer_config


import faulthandler

try:
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: thread stacks
except (OSError, ValueError, AttributeError):  # stderr without a file descriptor (pytest capture)
    pass


def set_rt_priority(prio: int, role: str = "service") -> int:
    """Run this process under SCHED_FIFO with priority `prio` (1..99; 0: leave it alone), for
    realtime mode: the threads created afterwards (zenoh's, the I/O worker) inherit it, so
    call it before the session is opened.  The kernel's RT throttling (95 % of each second
    by default) bounds what these processes can take from the others.  Returns the priority
    in force (0 when not permitted, logged)."""
    if not prio:
        return 0
    if not 1 <= int(prio) <= 99:
        raise ValueError(f"--rt-priority {prio}: expected 1..99 (SCHED_FIFO) or 0 (off)")
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(prio)))
    except (OSError, AttributeError) as e:
        log(role, f"SCHED_FIFO priority {prio} not permitted ({e}); running at normal priority")
        return 0
    return int(prio)


def pids_with(marker: str) -> list[int]:
    """pids of the processes (not this one) whose command line contains `marker`, e.g. a
    run's loopback endpoint: how the tests and benchmarks find what a run left behind."""
    from pathlib import Path

    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if marker in cmd:
            out.append(int(d.name))
    return out


LOG_ENV = "DCMG_LOG"  # the services' log level: debug | info (default) | warning | error
_LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40}


class _StderrHandler(logging.Handler):
    """One line per record on the *current* sys.stderr (a test's capture, a redirected
    stream): ``[role pid] message``, ``[role pid] warning: message`` above info."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            pre = "" if record.levelno <= logging.INFO else f"{record.levelname.lower()}: "
            sys.stderr.write(f"[{getattr(record, 'role', 'dcmg')} {record.process}] {pre}{record.getMessage()}\n")
            sys.stderr.flush()
        except Exception:  # noqa: BLE001 - logging must never break a service
            self.handleError(record)


def logger() -> logging.Logger:
    """The services' logger ("dcmg"): level from $DCMG_LOG (default info), one line per
    record with the role and the pid (_StderrHandler)."""
    lg = logging.getLogger("dcmg")
    if not lg.handlers:
        lg.addHandler(_StderrHandler())
        lg.propagate = False
        name = os.environ.get(LOG_ENV, "info").strip().lower()
        lg.setLevel(_LEVELS.get(name, logging.INFO))
    return lg


def add_log_flags(p) -> None:
    """-v/--verbose (debug) and -q/--quiet (warnings and errors only, no progress line) on a
    (sub)command's parser; they set $DCMG_LOG, so the processes a command starts inherit them."""
    g = p.add_argument_group("logging")
    x = g.add_mutually_exclusive_group()
    x.add_argument("-v", "--verbose", action="store_true", default=None,
                   help=f"debug messages too (sets {LOG_ENV}=debug for this command and its processes)")
    x.add_argument("-q", "--quiet", action="store_true", default=None,
                   help=f"warnings and errors only, no progress line (sets {LOG_ENV}=warning)")


def show_defaults(p) -> None:
    """Append "(default: X)" to the help of every option of `p` that has a default its help
    does not name yet (store-true flags and options without a default are left alone)."""
    import argparse

    for a in p._actions:
        if not a.option_strings or a.help in (None, argparse.SUPPRESS) or any(a.default is x for x in (None, False, argparse.SUPPRESS)):
            continue
        if isinstance(a, (argparse._StoreTrueAction, argparse._StoreFalseAction)) or "default" in a.help.lower():
            continue
        a.help = f"{a.help} (default: {a.default})" if a.help else f"(default: {a.default})"


def apply_log_flags(ns):
    """Apply -v/-q of a parsed command line (add_log_flags); without either, $DCMG_LOG (or info)
    stays.  Returns a function that restores the previous level (for in-process callers of
    `cli.main`, e.g. tests and notebooks)."""
    level = "debug" if getattr(ns, "verbose", None) else "warning" if getattr(ns, "quiet", None) else None
    before, lvl = os.environ.get(LOG_ENV), logger().level

    def restore() -> None:
        if before is None:
            os.environ.pop(LOG_ENV, None)
        else:
            os.environ[LOG_ENV] = before
        logger().setLevel(lvl)

    if level is not None:
        os.environ[LOG_ENV] = level
        logger().setLevel(_LEVELS[level])
    return restore


def log(role: str, msg: str, level: str = "info") -> None:
    """A log line of `role` at `level` (debug, info, warning, error; DCMG_LOG filters)."""
    logger().log(_LEVELS.get(level, logging.INFO), msg, extra={"role": role})


def set_pdeathsig() -> None:
    """Linux: ask the kernel to SIGTERM this process when its parent dies (no orphans
    even if the launcher is killed with SIGKILL).  Used as Popen(preexec_fn=...)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: BLE001 - not Linux: the launcher's own cleanup still applies
        pass


class Service:
    """Base of a service process.  Subclasses declare subscriptions in `setup`, then
    `run()` loops until `stop` is set (by a signal, a 'stop' Control or the subclass)."""

    role = "service"
    switch_interval: float | None = None  # [s] sys.setswitchinterval for this process, if set

    def __init__(self, grid_name: str, dg: int | None = None, connect: str | None = None,
                 status_period: float = 0.5, listen: str | None = None, mesh=(),
                 mesh_size: int | None = None, client: bool = False):
        self.keys = P.Keys(grid_name)
        self.dg = dg
        self.connect = connect
        self.listen = listen
        self.mesh = [m for m in (mesh.split(",") if isinstance(mesh, str) else mesh) if m]
        self.mesh_size = len(self.mesh) if mesh_size is None else int(mesh_size)
        self.client = bool(client)  # a client of `connect` (dcmg up --links router), no mesh
        if self.client:
            self.mesh, self.mesh_size = [], 0
        self.counters: collections.Counter = collections.Counter()
        self.stop = threading.Event()
        self.status_period = status_period
        self.session = None
        self.token = None
        self._io: queue.SimpleQueue = queue.SimpleQueue()
        self._io_thread: threading.Thread | None = None
        self.errors: list[str] = []
        self.name = self.role if dg is None else f"{self.role}/{dg}"

    # ------------------------------------------------------------ plumbing
    def open(self):
        import zenoh

        zenoh.try_init_log_from_env()  # zenoh's own log (TLS, ACL, transport) from RUST_LOG, as the router's
        cfg = client_config(self.connect) if self.client else peer_config(self.connect, self.listen, self.mesh)
        self.session = zenoh.open(cfg)
        self._pub_status = self.session.declare_publisher(self.keys.status(self.role, self.dg),
                                                          **P.qos("status"))  # protocol.QOS
        self._io_thread = threading.Thread(target=self._io_loop, name="io", daemon=True)
        self._io_thread.start()
        return self.session

    def close(self, timeout: float = 5.0):
        """Undeclare the liveliness token and close the session, bounded by `timeout`: the
        service's results are already written (finish()), and a transport teardown that hangs
        while its peers close at the same moment must not keep the process alive until the
        launcher's SIGKILL; it is logged (with the thread stacks) instead."""
        self._io.put(None)
        if self._io_thread is not None:
            self._io_thread.join(timeout=2.0)
        token, session = self.token, self.session
        self.token = self.session = None

        def teardown():
            for fn in ((token.undeclare if token is not None else None),
                       (session.close if session is not None else None)):
                if fn is not None:
                    try:
                        fn()
                    except Exception:  # noqa: BLE001
                        pass

        t = threading.Thread(target=teardown, name="zenoh-close", daemon=True)
        t.start()
        t.join(timeout)
        if t.is_alive():
            log(self.name, f"zenoh session close did not return in {timeout} s; exiting without it", "warning")
            faulthandler.dump_traceback(all_threads=True)

    def wait_mesh(self, timeout: float = 30.0) -> None:
        """Until linked to every --mesh endpoint (the peers it must reach directly)."""
        if not self.mesh_size:
            return
        t_end = time.monotonic() + timeout
        while True:
            n = len(list(self.session.info.peers_zid()))
            if n >= self.mesh_size:
                return
            if time.monotonic() > t_end:
                raise RuntimeError(f"linked to {n} of {self.mesh_size} mesh peers after {timeout} s")
            if self.stop.wait(0.01) or self.stopping():
                return

    def stopping(self) -> bool:
        """The stop is asked for: `stop` set, or SIGTERM/SIGINT received (run's flag; a setup
        that waits, e.g. a restarted controller for its config while the manager is away,
        must end on it too, not only on the launcher's stop message)."""
        return self.stop.is_set() or getattr(self, "_signalled", False)

    def declare_alive(self):
        self.wait_mesh()
        self.token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.dg))

    def defer(self, fn, *args) -> None:
        """Run fn(*args) on the I/O worker (off the control path)."""
        self._io.put((fn, args))

    def _io_loop(self):
        while True:
            item = self._io.get()
            if item is None:
                return
            fn, args = item
            try:
                fn(*args)
            except Exception as e:  # noqa: BLE001
                self.counters["io_errors"] += 1
                log(self.name, f"I/O task {getattr(fn, '__name__', fn)} failed: {e}", "warning")

    def subscribe(self, key: str, typ: type, handler, raw: bool = False):
        """Declare a subscriber whose samples are decoded as `typ`; malformed payloads
        are counted under malformed[<category>] and dropped; handler errors are counted."""
        cat = key.split("/")[2] if key.count("/") >= 2 else key
        counters = self.counters

        def cb(sample):
            try:
                data = sample.payload.to_bytes()
                msg = P.decode(data, typ)
            except P.ProtocolError:
                counters["malformed"] += 1
                counters[f"malformed.{cat}"] += 1
                return
            except Exception:  # noqa: BLE001 - e.g. a payload that is not bytes
                counters["malformed"] += 1
                counters[f"malformed.{cat}"] += 1
                return
            try:
                handler(msg, sample)
            except Exception as e:  # noqa: BLE001 - a bad message must not kill the service
                counters["handler_errors"] += 1
                counters[f"rejected.{cat}"] += 1
                if counters["handler_errors"] <= 5:
                    log(self.name, f"{cat}: {type(e).__name__}: {e}", "warning")
                    if os.environ.get("DCMG_DEBUG"):
                        traceback.print_exc()

        return self.session.declare_subscriber(key, cb)

    def subscribe_faults(self, on_faults) -> None:
        """The fault sets (services/faults.py): faults/set from now on, and the set in force
        now from faults/state (a drill answers it; nothing when no one injects faults)."""
        from . import faults as F

        k = self.keys
        self.subscribe(F.set_key(k), F.FaultSet, on_faults)
        try:
            for reply in self.session.get(F.state_key(k), timeout=0.3):
                if reply.ok is not None:
                    on_faults(P.decode(reply.ok.payload.to_bytes(), F.FaultSet), None)
        except Exception as e:  # noqa: BLE001
            log(self.name, f"fault state query: {e}", "warning")

    def status_msg(self, tick: int = -1, epoch: int = 0, **kw) -> P.Status:
        return P.Status(v=P.SCHEMA_VERSION, role=self.role, dg=-1 if self.dg is None else self.dg,
                        tick=tick, epoch=epoch, counters=dict(self.counters), **kw)

    def publish_status(self, msg: P.Status | None = None) -> None:
        msg = msg or self.status_msg()
        pub = getattr(self, "_pub_status", None)
        if pub is not None:
            pub.put(P.encode(msg))
        else:  # a session opened elsewhere (tests): a put with the stream's QoS
            self.session.put(self.keys.status(self.role, self.dg), P.encode(msg), **P.qos("status"))

    def on_control(self, msg: P.Control, sample) -> None:
        if msg.cmd == "stop":
            log(self.name, "stop requested (control message)")
            self.stop.set()

    # ------------------------------------------------------------ lifecycle
    def setup(self) -> None:  # pragma: no cover - overridden
        pass

    def loop_once(self) -> None:
        """Called about every status period from the main thread."""
        self.publish_status()

    def finish(self) -> None:
        """Called once after stop (before the session closes)."""

    def run(self) -> int:
        def on_signal(signum, frame):
            # a flag only: no lock in a signal handler.  The handler runs in the main thread,
            # which may be inside self.stop.wait() holding the Event's own (non-reentrant)
            # lock; Event.set() here then deadlocks (seen: a controller hung at its stop, the
            # stacks showed on_signal -> Event.set inside Event.wait).  The loop below polls it.
            self._signalled = True

        self._signalled = False

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        rc = 0
        try:
            self.open()
            self.subscribe(self.keys.ctl, P.Control, self.on_control)
            self.setup()
            # the objects of the imports and the setup (numpy, scipy, zenoh, the model) go to
            # the permanent generation: a full collection would otherwise walk them all (about
            # 10 ms, measured) every few seconds, a stall of the control path
            gc.collect()
            gc.freeze()
            if self.switch_interval:
                # realtime: a thread waiting for the GIL gets it within this (default 5 ms),
                # so that work on the I/O worker (building a law, encoding a status) delays
                # a callback of the control path by at most that
                sys.setswitchinterval(self.switch_interval)
            nxt = time.monotonic()
            while not self.stop.is_set() and not self._signalled:
                now = time.monotonic()
                if now >= nxt:
                    try:
                        self.loop_once()
                    except Exception as e:  # noqa: BLE001
                        self.counters["loop_errors"] += 1
                        log(self.name, f"loop: {type(e).__name__}: {e}", "error")
                    nxt = now + self.status_period
                self.stop.wait(min(0.05, max(0.0, nxt - time.monotonic())))
            self.stop.set()  # (a signal's flag: every thread sees the stop from here)
            rc = self.exit_code()
        except Exception as e:  # noqa: BLE001
            log(self.name, f"failed: {type(e).__name__}: {e}", "error")
            traceback.print_exc()
            rc = 1
        finally:
            # shutting down: a second SIGTERM/SIGINT must not kill the process halfway through
            # writing its results (the launcher escalates to SIGKILL after a grace period)
            signal.signal(signal.SIGTERM, signal.SIG_IGN)
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                self.finish()
            except Exception as e:  # noqa: BLE001
                log(self.name, f"finish failed: {e}", "warning")
                rc = rc or 1
            self.close()
        return rc

    def exit_code(self) -> int:
        return 0


def service_cli(name: str, help: str, doc: str, args, run):
    """The two entry points of a service module: ``add_parser(subparsers)`` (the ``dcmg NAME``
    subcommand) and ``main(argv)`` (``python -m services.NAME``).  `args` is the service's
    options Struct (services/options.py): the parsers are built from it and `run(opts)` gets
    the validated options (a bad value: exit 2 naming the flag); or (older services) a function
    `args(parser)` adding the arguments, and `run(namespace)`."""
    import argparse

    from .options import Options, OptionsError, add_arguments, from_namespace

    description = doc.split("\n")[0]
    typed = isinstance(args, type) and issubclass(args, Options)
    build = (lambda p: add_arguments(p, args)) if typed else args

    def call(p, ns) -> int:
        if not typed:
            return run(ns)
        try:
            opts = from_namespace(args, ns)
        except OptionsError as e:
            p.error(str(e))
        return run(opts)

    def add_parser(subparsers):
        p = subparsers.add_parser(name, help=help, description=description)
        build(p)
        add_log_flags(p)
        p.set_defaults(_func=lambda ns: call(p, ns))
        return p

    def main(argv=None) -> int:
        p = argparse.ArgumentParser(prog=f"dcmg {name}", description=description)
        build(p)
        add_log_flags(p)
        show_defaults(p)
        ns = p.parse_args(argv)
        apply_log_flags(ns)
        return call(p, ns)

    return add_parser, main


def common_args(p, dg: bool = False) -> None:
    """--scenario, --n, --seed and the zenoh options (options.ServiceOptions)."""
    from .options import ServiceOptions, add_arguments

    add_arguments(p, ServiceOptions)


def add_rt_args(p) -> None:
    from .options import RT_PRIORITY_HELP

    p.add_argument("--rt-priority", type=int, default=0, metavar="P", help=RT_PRIORITY_HELP)


def zenoh_kw(ns) -> dict:
    """Service(...) keyword arguments from options.ZenohOptions, a Struct holding one
    (.zenoh) or an argparse Namespace."""
    z = getattr(ns, "zenoh", ns)
    return {"connect": z.connect, "listen": z.listen, "mesh": z.mesh, "mesh_size": z.mesh_size,
            "client": bool(getattr(z, "client", False))}


def scenario_from_args(ns):
    """The scenario of options.ScenarioOptions, a Struct holding one (.scenario) or an
    argparse Namespace (--scenario, --n, --seed)."""
    from .options import ScenarioOptions

    sc = getattr(ns, "scenario", ns)
    if isinstance(sc, ScenarioOptions):
        return sc.load()
    return ScenarioOptions(name=ns.scenario, n=ns.n, seed=ns.seed).load()
