"""The manager's state machine, without Zenoh: events in, re-designs and configs out.

:class:`ManagerCore` owns the detectors, the book of epochs, the re-designer and the
contingency table; it is driven by :meth:`ManagerCore.handle` (one event at a time, on
the manager's worker thread) and publishes through two callables the service sets,
``send(configs)`` and ``say(status text)``.  Tests drive it with plain messages.

Events: a protocol.Telemetry; ``(ConfigAck, t)``; ``(Status, t)`` of a controller;
``(Telemetry, t)``, ``("alive", dg, put, t)`` (liveliness); contingency.CertDone / CertFailed.  ``t`` is the
monotonic arrival time [s] stamped by the Zenoh callback.
"""

from __future__ import annotations

import math
import queue
import threading
import time
from pathlib import Path

import msgspec

from codesign.artifact import Design

from .. import protocol as P
from .. import records as R
from ..options import ManagerOptions, kinds
from ..runtime import log
from .contingency import TABLE_FILE, CertDone, CertFailed, Contingencies
from .detect import ChangeDetector, LostLinkDetector
from .epochs import STATE_FILE, EpochBook
from .reconfig import Reconfigurer
from .redesign import Redesigner, SolverProcess


class Trigger(msgspec.Struct):
    reason: str
    t: float  # monotonic [s]
    tick: int | None


class ManagerCore:
    """State and rules of the manager (see module doc).  Every method runs on the worker
    thread except config_key (the contingency thread) and what the service reads under
    `lock` (configs, design, the latest measurements) from its Zenoh callbacks."""

    def __init__(self, scenario, design: Design, opts: ManagerOptions, counters, name: str = "manager",
                 redesign_fn=None):
        from dcmg_model.model import PlantState, steady_state
        from dcmg_model.network import arrays as grid_arrays

        self.counters, self.name = counters, name
        self.send = lambda configs: None  # publishes configs (the service's Zenoh publishers)
        self.say = lambda text: None  # publishes a status text
        if not (opts.lead_tau >= 0 and math.isfinite(opts.lead_tau)):
            raise ValueError(f"lead_tau = {opts.lead_tau!r} s: expected a finite number >= 0 (0: no lead)")
        self.opts, self.scenario, self.grid, self.N = opts, scenario, scenario.grid, scenario.grid.N
        self.P_n = grid_arrays(self.grid).P_n
        self.auto = opts.redesign
        self.out = opts.out
        self.redesigner = Redesigner(scenario, design) if redesign_fn is None else None
        self.redesign_fn = redesign_fn or self.redesigner
        self.lock = threading.RLock()
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.triggers: list[Trigger] = []
        self.cert_done: list[CertDone] = []
        self.orphans: dict[int, float] = {}  # triggers whose certification was superseded -> clock
        self.tick = -1
        self.live: set[int] = set()
        self.seen_ctl: set[int] = set()
        self.u_last = self.VI_last = self.Il_last = None  # the latest telemetry's u, (V, I_t), I_l
        self.plant_done = False
        self._busy = threading.Event()  # the worker is re-designing (the table filler pauses)
        st = PlantState.initial(scenario)
        state_file = Path(opts.out) / STATE_FILE if opts.out else None
        resume = bool(opts.resume and state_file is not None and state_file.exists())
        if opts.redesign_initial and not resume:
            design = self.redesign_fn(self.grid, st, design)
        self.lost = LostLinkDetector(self.N)
        self.book = EpochBook(self.grid, design, opts.period, opts.stale_ticks)
        law = design.law(self.grid)
        law.set_active(st.active)
        self.x0 = steady_state(self.grid, st, law)
        self.book.start(self.book.make_configs(design, 1, 0, "initial", v0=self.x0[2 * self.N:3 * self.N]))
        self.lost.note_links(self.book.peers(), 0)
        self.change = ChangeDetector(self.grid, st, opts.threshold, opts.load_settle_ticks)
        if resume:
            self._resume(state_file)
        self.solver = self.table = None
        self.precomputed: dict = {}
        self.reconf = Reconfigurer(self)
        rd = self.redesigner
        if self.auto:
            try:  # warm up (imports, caches) so that the first re-design is fast
                self.redesign_fn(self.grid, st.copy(), design)
            except Exception:  # noqa: BLE001 - a failing warm-up is reported when it matters
                pass
        if self.auto and rd is not None and rd.enabled:
            if resume and rd.load_table(Path(opts.out) / TABLE_FILE):
                log(self.name, f"contingency table: {len(rd.cache)} certified designs taken from {TABLE_FILE}")
            self.table = Contingencies(rd, None, kinds(opts.background), self.config_key, self.events.put,
                                       lambda: self._busy.is_set() or bool(self.triggers), self.counters,
                                       out=opts.out, name=self.name)
            if opts.precompute_s > 0:  # every single contingency of the start, before declaring alive
                r = self.table.fill(budget_s=opts.precompute_s, kinds=kinds(opts.contingencies))
                self.precomputed = r
                log(self.name, "contingency table at start: {solved} certified re-designs in {s:.1f} s, "
                               "{failed} without one, {left} left for the background".format(**r))
            self.solver = self.table.solver = SolverProcess(rd)  # the solves while the system runs


    # ------------------------------------------------------------ state
    @property
    def design(self) -> Design:
        return self.book.design

    @property
    def epoch(self) -> int:
        return self.book.epoch

    def absent(self) -> set[int]:
        return (set(range(self.N)) - self.live) if self.seen_ctl else set()

    def config_key(self):
        with self.lock:
            st, lost, absent = self.change.state.copy(), set(self.lost.lost), self.absent()
        return self.redesigner.key(st, lost, absent)

    def _resume(self, path):
        doc = R.load_state(path)
        self.lost.lost = {tuple(l) for l in doc.lost_links}
        self.book.resume(doc, self.change.ref)
        self.change.state = self.change.ref.copy()
        self.lost.note_links(self.book.peers(), doc.activation_tick)
        self.counters["resumed"] += 1
        log(self.name, f"resumed from {path}: epoch {self.epoch}, lost links {sorted(self.lost.lost)}")

    def _save_state(self):
        if self.out:
            with self.lock:
                try:
                    self.book.save(self.out, self.change.ref, self.lost.lost)
                except OSError as e:
                    log(self.name, f"could not save the state: {e}")


    # ------------------------------------------------------------ events
    def handle(self, ev) -> None:
        """One event (worker thread): update the state, note triggers."""
        if isinstance(ev, P.Telemetry):
            self.on_telemetry(ev, time.monotonic())
        elif isinstance(ev, tuple) and isinstance(ev[0], P.Telemetry):
            self.on_telemetry(*ev)
        elif isinstance(ev, CertDone):
            if ev.current:
                self.cert_done.append(ev)
            else:
                log(self.name, f"certified re-design for '{ev.req.reason}' superseded by a later change")
                self.orphans.update(ev.req.also)
                self.orphans[ev.req.trigger] = ev.req.t_trig
        elif isinstance(ev, CertFailed):
            self.counters["redesign_failed"] += 1
            log(self.name, f"no certified re-design after '{ev.req.reason}' ({ev.why}); the immediate "
                           f"reaction (epoch {self.epoch}, not re-certified) stays in force")
            self.say((
                f"certified redesign failed ({ev.why}); epoch {self.epoch} (the last certified gains "
                "less the lost/absent links) stays in force, not re-certified"))
        elif isinstance(ev, tuple) and ev[0] == "alive":
            self.on_alive(*ev[1:])
        elif isinstance(ev, tuple) and isinstance(ev[0], P.ConfigAck):
            self.on_ack(*ev)
        elif isinstance(ev, tuple) and isinstance(ev[0], P.Status):
            self.on_status(*ev)

    def _trigger(self, reason: str, t: float, tick: int | None = None):
        if self.auto:
            self.triggers.append(Trigger(reason, t, tick))

    def on_telemetry(self, msg: P.Telemetry, t: float):
        N, L = self.N, self.grid.L
        if (len(msg.Y) != N or len(msg.closed) != L or len(msg.tripped) != N
                or len(msg.leaving) not in (0, N) or len(msg.I_l) != L):
            self.counters["rejected.telemetry"] += 1
            log(self.name, f"telemetry sizes Y {len(msg.Y)}, closed {len(msg.closed)}, tripped {len(msg.tripped)}, "
                           f"leaving {len(msg.leaving)}, I_l {len(msg.I_l)} do not match N = {N}, L = {L}")
            return
        with self.lock:
            self.tick = msg.tick
            for l in self.lost.tick(msg.tick, self.live) if self.auto else ():
                self._lost(l, msg.tick, t)
            if msg.u:
                self.u_last, self.VI_last = msg.u, (msg.V, msg.I_t)
            self.Il_last = msg.I_l
            why = self.change.observe(msg.tick, msg.Y, msg.I, msg.P, msg.closed, msg.tripped, msg.leaving)
        if why:
            self._trigger(why, t, msg.tick)

    def _lost(self, l, tick, t):
        i, j = l
        log(self.name, f"lost link {i}<-{j} (stale from tick {self.lost.stale_since[l]}, confirmed at tick {tick})")
        self._trigger(f"lost links [{l}]", t, tick)

    def on_status(self, msg: P.Status, t: float):
        if msg.role != "controller" or not 0 <= msg.dg < self.N or not self.auto:
            return
        with self.lock:
            new = self.lost.report(msg.dg, msg.tick, msg.stale_peers, self.live)
        for l in sorted(new):
            self._lost(l, msg.tick, t)

    def on_alive(self, i: int, put: bool, t: float):
        with self.lock:
            if put:
                rejoin = i in self.seen_ctl and i not in self.live
                self.live.add(i)
                self.seen_ctl.add(i)
                self.counters["controller_joined"] += 1
            else:
                self.live.discard(i)
                self.counters["controller_left"] += 1
        if put and rejoin:
            self._trigger(f"controller {i} joined", t)
        elif not put:
            log(self.name, f"controller {i} left (liveliness)")
            self._trigger(f"controller {i} left", t)

    def on_ack(self, msg: P.ConfigAck, t: float):
        with self.lock:
            rc, late = self.book.ack(msg, self.live, t)
        if late:
            self.counters["late_switches"] += 1
        if rc is not None:
            log(self.name, f"epoch {msg.epoch} active at every DG {rc.all_active_s * 1e3:.0f} ms after '{rc.reason}'")


    def redesign(self) -> None:
        """Re-design for the gathered triggers (Reconfigurer.redesign)."""
        self.reconf.redesign()
