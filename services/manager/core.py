"""The manager's state machine, without Zenoh: events in, re-designs and configs out.

:class:`ManagerCore` owns the detectors, the book of epochs, the re-designer and the
contingency table; it is driven by :meth:`ManagerCore.handle` (one event at a time, on
the manager's worker thread) and publishes through two callables the service sets,
``send(configs)`` and ``say(status text)``.  Tests drive it with plain messages.

Events: a protocol.Telemetry; ``(ConfigAck, t)``; ``(Status, t)`` of a controller;
``(Telemetry, t)``, ``("alive", dg, put, t)`` (liveliness); contingency.CertDone / CertFailed.  ``t`` is the
monotonic arrival time [s] stamped by the Zenoh callback.

What the manager knows (issue 11): the grid (scenario.grid: its physical parameters and
nominal loads), the design (with the load states it declares, Design.load_states) and the
measured telemetry (V, I_t, I_load per DG, metered line currents, breakers, the commands
applied).  Never the scenario's events, the ZIP parameters in force or a noiseless
state: its view of the plant (``change.state``) is the load estimate of
services/manager/estimate.py with the breakers of the latest telemetry, and its first
configs carry no integrator state (v0 None: each controller starts bumplessly from its
own measurements).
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
from .detect import RESTORE_AFTER_TICKS, ChangeDetector, LostLinkDetector
from .epochs import STATE_FILE, EpochBook
from .reconfig import Reconfigurer
from .redesign import Redesigner, SolverProcess
from .sync import SyncCheck

RESUME_PRECOMPUTE_S = 1.0  # [s] a restarted manager's start-up table at most (the rest in the background)


class Trigger(msgspec.Struct):
    reason: str
    t: float  # monotonic [s]
    tick: int | None
    measured: bool = False  # from the change detector (it has re-based the load estimate)


class ManagerCore:
    """State and rules of the manager (see module doc).  Every method runs on the worker
    thread except config_key (the contingency thread) and what the service reads under
    `lock` (configs, design, the latest measurements) from its Zenoh callbacks."""

    def __init__(self, scenario, design: Design, opts: ManagerOptions, counters, name: str = "manager",
                 redesign_fn=None):
        from dcmg_model.network import arrays as grid_arrays

        self.counters, self.name = counters, name
        self.send = lambda configs: None  # publishes configs (the service's Zenoh publishers)
        self.say = lambda text: None  # publishes a status text
        self.send_permit = lambda permit: None  # publishes a synchronism check's Permit
        self.on_state = lambda: None  # after every saved state (the service publishes its lease)
        if not (opts.lead_tau >= 0 and math.isfinite(opts.lead_tau)):
            raise ValueError(f"lead_tau = {opts.lead_tau!r} s: expected a finite number >= 0 (0: no lead)")
        self.opts, self.grid, self.N = opts, scenario.grid, scenario.grid.N  # the grid only, never the events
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
        # the newest plant tick seen on the telemetry key, set by the subscriber before the event
        # queue (the worker's `tick` lags it while it is busy): activation ticks count from it
        self.tick_seen = -1
        self.live: set[int] = set()
        self.seen_ctl: set[int] = set()
        self.u_last = self.VI_last = self.Il_last = None  # the latest telemetry's u, (V, I_t), I_l
        # the trailing mean of the telemetry's u over HOLD_TAU (what the plant holds for a silent
        # controller: a held DG is modelled on it, not on the last, noisy, command); once the
        # telemetry says a converter holds (Telemetry.held), its entry is the held value itself -
        # the manager's mean of the few commands the telemetry carries is not the converter's mean
        # of all of them (a chaos seed: 0.73 V apart, the held bus predicted 0.23 V off)
        self.u_mean: list[float] | None = None
        self.held: list[bool] = []  # the latest Telemetry.held
        self.local_stages: list = []  # --local-stages dg: records.LocalStageRecord per DG (local_stages.adopt)
        self._u_tick = -1
        self.plant_done = False
        self._busy = threading.Event()  # the worker is re-designing (the table filler pauses)
        state_file = Path(opts.out) / STATE_FILE if opts.out else None
        resume = bool(opts.resume and state_file is not None and state_file.exists())
        # the view of the plant until the first telemetry: the design's nominal loads, every
        # breaker closed; the first configs carry no v0 (bumpless start at the controllers)
        self.change = ChangeDetector(self.grid, design, opts.threshold, opts.load_settle_ticks)
        st = self.change.state
        self._initial_pending = bool(opts.redesign_initial and not resume)  # once the first estimate is made
        self.lost = LostLinkDetector(self.N)
        # the synchronism check of a reclose between islands (services/manager/sync.py)
        self.sync = SyncCheck(self.grid, opts.period, opts.sync_dv, opts.sync_hold_s, opts.sync_timeout_s, name)
        self.dead: list[bool] = []  # the de-energised PCCs of the latest telemetry
        self.book = EpochBook(self.grid, design, opts.period, opts.stale_ticks)
        self.book.lost_of = lambda: self.lost.lost  # the links each config watches (Config.watch)
        self.book.start(self.book.make_configs(design, 1, 0, "initial", v0=None))
        self.lost.note_links(self.book.peers(), 0)
        self.rejected: dict[str, int] = {}  # bad telemetry per reason (also counters['rejected.telemetry'])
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
            ch = self.change  # the declared states' bands, as their estimates would have them (kind "loads")
            rd.anticipate(ch.threshold * ch.I_nom, ch.est.gamma_lo, ch.est.gamma_hi)
            if resume and rd.load_table(Path(opts.out) / TABLE_FILE):
                log(self.name, f"contingency table: {len(rd.cache)} certified designs taken from {TABLE_FILE}")
            self.table = Contingencies(rd, None, kinds(opts.background), self.config_key, self.events.put,
                                       lambda: self._busy.is_set() or bool(self.triggers), self.counters,
                                       out=opts.out, name=self.name)
            if opts.precompute_s > 0:  # every single contingency of the start, before declaring alive:
                # of the loads within the declared envelope (the union band) when it is anticipated
                k0 = self.config_key()
                if rd.anticipated and "loads" in kinds(opts.contingencies):
                    k0 = (*k0[:3], rd.anticipated[0])
                # a restarted manager (--resume) is back in control first: at most RESUME_PRECOMPUTE_S,
                # the rest in the background (chaos seed islands8-2: 14.5 s of start-up table on the
                # 8-DG grid, while two controllers were killed and came back unseen)
                budget = min(opts.precompute_s, RESUME_PRECOMPUTE_S) if resume else opts.precompute_s
                r = self.table.fill(budget_s=budget, kinds=kinds(opts.contingencies), key=k0,
                                    must=() if resume else ("splits",))  # islands get their design at once
                self.precomputed = r
                log(self.name, "contingency table at start{}: {solved} certified re-designs in {s:.1f} s, "
                               "{failed} without one, {left} left for the background".format(
                                   " (resumed)" if resume else "", **r))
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
            est = self.change.estimate
        return self.redesigner.key(st, lost, absent, est)

    def _resume(self, path):
        self.adopt(R.load_state(path))
        self.counters["resumed"] += 1
        log(self.name, f"resumed from {path}: epoch {self.epoch}, lost links {sorted(self.lost.lost)}")

    def adopt(self, doc: R.ManagerState) -> None:
        """Take over a manager's state (a saved file, or the active manager's lease message
        followed by a standby): the design and epoch in force, its configs, the lost links,
        the view of the plant the design was made for, the records."""
        self.lost.lost = {tuple(l) for l in doc.lost_links}
        ref = self.change.ref.copy()
        self.book.resume(doc, ref)
        self.change.resume(ref, doc.ref.estimate)
        if doc.ref.estimate is None:
            # killed before its first load estimate was designed for: the references in force
            # are still the design's nominal ones, so the first estimate re-designs, as at a start
            self._initial_pending = bool(self.opts.redesign_initial)
        self.lost.note_links(self.book.peers(), doc.activation_tick)

    def state_doc(self) -> R.ManagerState:
        """The state a restarted or standby manager takes over (records.ManagerState)."""
        with self.lock:
            est = self.change.estimate
            return self.book.state(self.change.ref, self.lost.lost, est.band if est is not None else None)

    def _save_state(self):
        if self.out:
            with self.lock:
                try:
                    est = self.change.estimate
                    self.book.save(self.out, self.change.ref, self.lost.lost, est.band if est is not None else None)
                except OSError as e:
                    log(self.name, f"could not save the state: {e}", "warning")
        self.on_state()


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
                late = {**ev.req.also, ev.req.trigger: ev.req.t_trig}
                rc = None if self.triggers else self.book.answer_superseded(late)
                if rc is not None:
                    log(self.name, f"certified re-design for '{ev.req.reason}' superseded by a later change: "
                                   f"answered by epoch {rc.epoch} in force (certified)")
                else:
                    log(self.name, f"certified re-design for '{ev.req.reason}' superseded by a later change")
                    self.orphans.update(late)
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

    def _trigger(self, reason: str, t: float, tick: int | None = None, measured: bool = False):
        if self.auto:
            self.triggers.append(Trigger(reason, t, tick, measured))

    def check_telemetry(self, msg: P.Telemetry) -> str:
        """'' for a usable sample, else what is wrong with it (the field, its size or value)."""
        N, L = self.N, self.grid.L
        for f, n in (("V", N), ("I_t", N), ("I_load", N), ("I_l", L), ("closed", L), ("tripped", N)):
            if len(getattr(msg, f)) != n:
                return f"{f} has {len(getattr(msg, f))} entries, expected {n}"
        if len(msg.leaving) not in (0, N):
            return f"leaving has {len(msg.leaving)} entries, expected 0 or {N}"
        if len(msg.reclose) not in (0, L):
            return f"reclose has {len(msg.reclose)} entries, expected 0 or {L}"
        if len(msg.dead) not in (0, N):
            return f"dead has {len(msg.dead)} entries, expected 0 or {N}"
        if len(msg.held) not in (0, N):
            return f"held has {len(msg.held)} entries, expected 0 or {N}"
        if msg.u and len(msg.u) != N:
            return f"u has {len(msg.u)} entries, expected {N}"
        for f in ("V", "I_t", "I_load"):  # an unmetered line's I_l is NaN by design
            bad = [i for i, x in enumerate(getattr(msg, f)) if not math.isfinite(x)]
            if bad:
                return f"{f}[{bad[0]}] = {getattr(msg, f)[bad[0]]!r} is not finite"
        if not isinstance(msg.tick, int) or msg.tick < 0:
            return f"tick = {msg.tick!r} is not a tick >= 0"
        return ""

    def on_telemetry(self, msg: P.Telemetry, t: float):
        bad = self.check_telemetry(msg)
        if bad:
            self.counters["rejected.telemetry"] += 1
            self.rejected[bad.split(" ")[0]] = self.rejected.get(bad.split(" ")[0], 0) + 1
            log(self.name, f"telemetry of tick {msg.tick} rejected: {bad}", "warning")
            return
        with self.lock:
            self.tick = msg.tick
            self.held = list(msg.held)
            if msg.u:
                self.u_last, self.VI_last = msg.u, (msg.V, msg.I_t)
                self._track_u(msg.tick, msg.u)
            self.Il_last = msg.I_l
            was = self.change.ready
            why = self.change.observe(msg.tick, msg.V, msg.I_load, msg.closed, msg.tripped, msg.leaving)
            if self.change.ready and not was:
                est = self.change.estimate
                log(self.name, "first load estimate at tick {}: {} A at {:g} V".format(
                    msg.tick, [round(x, 2) for x in est.level], self.change.V0))
                if self._initial_pending and not why:
                    why = "initial load estimate"
                self._initial_pending = False
                if self.table is not None:
                    self.table.wake.set()  # the contingencies of the configuration with its estimate
            permits, syncs = self.sync.observe(msg.tick, msg.V, msg.closed, msg.reclose, msg.dead)
            dead_was, self.dead = self.dead, list(msg.dead)
        if self.dead != dead_was:
            self._say_dead(msg)
        for p in permits:
            self.counters["permits_granted" if p.grant else "permits_refused"] += 1
            name = self.grid.lines[p.line].name
            log(self.name, f"reclose of line {name} {'permitted' if p.grant else 'refused'} at tick {msg.tick}: {p.reason}",
                "info" if p.grant else "warning")
            if not p.grant:
                self.say(f"reclose of line {name} refused by the synchronism check: {p.reason}")
            self.send_permit(p)
        for _, reason in syncs:
            self._trigger(reason, t, msg.tick)
        if why:
            self._trigger(why, t, msg.tick, measured=True)

    def _say_dead(self, msg: P.Telemetry) -> None:
        """The de-energised islands changed: said (status text) and logged."""
        from dcmg_model.islands import islands

        dead = set(i for i, d in enumerate(self.dead) if d)
        parts = [isl.names(self.grid) for isl in islands(self.grid, msg.closed) if set(isl.dgs) <= dead]
        text = ("de-energised: island " + "; island ".join(parts) + " (no DG in service: its loads are not "
                "supplied)") if parts else "every island energised"
        self.counters["deenergised_reports"] += 1
        log(self.name, f"tick {msg.tick}: {text}")
        self.say(text)

    def note_tick(self, msg: P.Telemetry) -> None:
        """(zenoh callback thread, no lock: one int store) the newest tick of a usable telemetry
        sample (the worker's own check decides what it does with the sample)."""
        if msg.tick > self.tick_seen and not self.check_telemetry(msg):
            self.tick_seen = msg.tick

    def _track_u(self, tick: int, u) -> None:
        """(lock held) u_mean += a (u - u_mean), a = 1 - exp(-dt / HOLD_TAU) for the dt since
        the last telemetry with commands (the telemetry comes every few ticks)."""
        if self.u_mean is None or len(self.u_mean) != len(u) or tick <= self._u_tick:
            self.u_mean = [float(x) for x in u]
        else:
            a = 1.0 - math.exp(-(tick - self._u_tick) * self.book.h / P.HOLD_TAU)
            self.u_mean = [m + a * (float(x) - m) for m, x in zip(self.u_mean, u)]
        for j, on in enumerate(self.held):
            if on:
                self.u_mean[j] = float(u[j])  # the held value, exactly
        self._u_tick = tick

    def awaiting_hold(self) -> bool:
        """(worker thread) A controller is absent (its DG not tripped) and the telemetry does not
        say its converter holds yet: the held value is not known (the networked execution; a
        converter of the converter execution keeps its local loop and holds no command)."""
        opts = getattr(self.design, "options", None)
        if opts is not None and opts.execution != "networked":
            return False
        with self.lock:
            if not self.seen_ctl or self.u_mean is None:
                return False
            tripped = self.change.state.tripped
            held = self.held
            # a controller never seen (not started yet) has no commands for its converter to hold
            return any(not tripped[j] and not (held and held[j]) for j in self.absent() & self.seen_ctl)

    def _lost(self, l, tick, t):
        i, j = l
        log(self.name, f"lost link {i}<-{j} (stale from tick {self.lost.stale_since[l]}, confirmed at tick {tick})")
        self._trigger(f"lost links [{l}]", t, tick)

    def on_status(self, msg: P.Status, t: float):
        if msg.role != "controller" or not 0 <= msg.dg < self.N or not self.auto:
            return
        with self.lock:
            new = self.lost.report(msg.dg, msg.tick, msg.stale_peers, self.live)
            back = self.lost.fresh(msg.dg, msg.tick, msg.fresh_peers, self.live) if msg.fresh_peers or \
                self.lost.fresh_since else set()
        for l in sorted(new):
            self._lost(l, msg.tick, t)
        if back:
            log(self.name, f"links restored {sorted(back)} (their shares fresh again for "
                           f"{RESTORE_AFTER_TICKS} ticks)")
            self.counters["links_restored"] += len(back)
            self._trigger(f"links restored {sorted(back)}", t, msg.tick)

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
                done = self.book.recheck(self.live)  # records that waited for its ack only
        if not put:
            for rc in done:
                log(self.name, f"epoch {rc.epoch} active at every live DG {rc.all_active_s * 1e3:.0f} ms after "
                               f"'{rc.reason}' (controller {i} left before it switched)")
            if done:
                self._save_state()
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
            self._save_state()  # a restarted manager keeps the record complete


    def redesign(self) -> None:
        """Re-design for the gathered triggers (Reconfigurer.redesign)."""
        self.reconf.redesign()
