"""`dcmg manager`: the topology manager, which owns the design, sends each DG its config and re-designs on change.

Triggers of a re-design: a load change measured in the load currents (ChangeDetector:
their window mean at V_ref beyond --threshold of the DG's nominal load current or 5 sigma
of the noise, designed for once it has been steady --load-settle-ticks ticks; the load
estimate of services/manager/estimate.py), a line switched or a DG tripped/reclosed/
leaving, a controller joining or leaving (liveliness `alive/controller/<i>`), a lost
link (LostLinkDetector on the controllers' stale reports).  A configuration in the
contingency table gets its certified design at once; any other an immediate reaction
(the design in force less the lost/absent links, not re-certified) and the contingency
thread certifies it, published as the next epoch.  Configs of epoch e+1 activate at
tick (latest plant tick) + --margin; every controller acknowledges receipt, then its
switch; the time from the trigger to the last 'active' ack is recorded
(docs/architecture.md; docs/drills.md "Decided behaviour").
"""

from __future__ import annotations

import os
import queue
import threading
import time
from pathlib import Path

import msgspec

from codesign.artifact import Design, dumps as design_dumps

from .. import protocol as P
from .. import records as R
from .. import security
from ..options import ManagerOptions
from ..runtime import Service, log
from .core import ManagerCore
from .epochs import REPORT_FILE, sign_config
from .lease import Lease

GATHER_S = 0.002  # [s] simultaneous changes are gathered this long into one re-design
# [s] a controller gone: the re-design waits at most this long for the telemetry that says its
# converter holds (Telemetry.held: the held value, not the manager's estimate of it)
HELD_WAIT_S = 0.1
LEASE_PERIOD_S = 1.0  # [s] a manager's lease message at least this often (lease.py)


def _manager_id(key_expr) -> int:
    """The manager id of a liveliness key alive/manager (0) or alive/manager/<id>."""
    tail = str(key_expr).rsplit("/", 2)
    if tail[-1] == "manager":
        return 0
    if tail[-2] == "manager" and tail[-1].isdigit():
        return int(tail[-1])
    raise P.ProtocolError(f"not a manager's liveliness key: {key_expr}")


class Manager(Service):
    """The topology manager: Zenoh wiring around a :class:`ManagerCore`.  Thread model:

    * zenoh callback threads: the subscribers (telemetry, acks, controller status,
      liveliness) only decode and put an event on `core.events`, stamped with its
      arrival time; the plant's 'done' status sets one flag; the queryables (design,
      config) reply from the core's state under `core.lock`.  (There is no `init`
      queryable: the plant computes its own initial state, the manager knows none.)
    * the worker thread ("manager"): the only one that changes the core's state (holding
      `core.lock` while it does): it drains the events, gathers simultaneous triggers
      (GATHER_S) and makes and publishes the re-designs.
    * the contingency thread (contingency.Contingencies): fills the table through the
      forked solver process (redesign.SolverProcess); its results come back as events.
    * the main thread (Service.run): a status every 0.5 s, read under `core.lock`.
    """

    role = "manager"

    def __init__(self, scenario, design: Design, opts: ManagerOptions | None = None, redesign_fn=None):
        opts = opts or ManagerOptions()
        z = opts.zenoh
        mid = opts.manager_id
        super().__init__(scenario.grid.name, None if mid == 0 else mid, z.connect, listen=z.listen, mesh=z.mesh,
                         mesh_size=z.mesh_size, client=z.client)
        self.core = ManagerCore(scenario, design, opts, self.counters, self.name, redesign_fn)
        self.mid = mid
        # the configs' manager field: the deployment's identity (its certificate CN) or manager[-<id>]
        self.identity = os.environ.get("DCMG_IDENTITY") or security.manager_identity(mid)
        self.core.book.identity = self.identity
        # a fresh start takes the lease at once when it is the lowest id; a restarted manager
        # (--resume) follows the active one for standby_grace_s first (lease.py)
        self.lease = Lease(mid, opts.standby_grace_s if opts.resume else 0.0, time.monotonic())
        self._adopted: tuple[int, int] | None = None  # (term, epoch) of the last state followed
        self._lease_next = 0.0

    # ------------------------------------------------------------ setup and queries
    def setup(self):
        import zenoh

        k, s, core = self.keys, self.session, self.core
        self._zenoh = zenoh
        self.q_design = s.declare_queryable(k.design, self.on_query_design)
        self.q_config = s.declare_queryable(f"{k.base}/config/*", self.on_query_config)
        pub = {i: s.declare_publisher(k.config(i), **P.qos("config")) for i in range(core.N)}  # protocol.QOS
        # only the manager holding the lease speaks to the plant and the controllers
        core.send = lambda cfgs: [pub[c.dg].put(P.encode(c)) for c in cfgs.values()] if self.lease.active else None
        core.say = lambda text: (self.publish_status(self.status_msg(core.tick, core.epoch, text=text))
                                 if self.lease.active else None)
        pub_permit = s.declare_publisher(k.permit, **P.qos("permit"))
        core.send_permit = lambda p: pub_permit.put(P.encode(p)) if self.lease.active else None
        self.pub_lease = s.declare_publisher(k.manager_state, **P.qos("manager"))
        core.on_state = self.publish_lease
        put = core.events.put
        self.subscribe(k.manager_state, P.ManagerLease, lambda m, _s: put(("lease", m, time.monotonic())))
        self.mgr_sub = s.liveliness().declare_subscriber(k.alive("manager", "**"), self.on_manager_alive,
                                                        history=True)
        for r in s.liveliness().get(k.alive("manager", "**"), timeout=0.5):  # who is there now
            if r.ok is not None:
                self.lease.alive(_manager_id(r.ok.key_expr), True)
        self.subscribe(k.telemetry, P.Telemetry, lambda m, _s: (core.note_tick(m), put((m, time.monotonic()))))
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, lambda m, _s: put((m, time.monotonic())))
        self.subscribe(f"{k.base}/status/controller/*", P.Status, lambda m, _s: put((m, time.monotonic())))
        self.subscribe(k.status("plant"), P.Status, self.on_plant_status)
        self.live_sub = s.liveliness().declare_subscriber(k.alive("controller", "*"), self.on_liveliness,
                                                         history=True)
        self._lease_decide(time.monotonic(), starting=True)  # manager 0 alone: active now
        self.worker = threading.Thread(target=self._work, name="manager", daemon=True)
        self.worker.start()
        if core.table is not None:
            core.table.start()
        core.send(core.book.configs)
        core._save_state()
        self.declare_alive()

    # ------------------------------------------------------------ the lease (services/manager/lease.py)
    def on_manager_alive(self, sample):
        try:
            mid = _manager_id(sample.key_expr)
        except P.ProtocolError:
            return
        self.core.events.put(("manager_alive", mid, sample.kind == self._zenoh.SampleKind.PUT, time.monotonic()))

    def publish_lease(self) -> None:
        """This manager's lease message: the active one with its state (a standby follows it)."""
        core, lease = self.core, self.lease
        state = msgspec.json.encode(core.state_doc()) if lease.active else b""
        msg = P.ManagerLease(P.SCHEMA_VERSION, self.identity, self.mid, lease.term, core.epoch, lease.active, state)
        self.pub_lease.put(P.encode(msg))
        self._lease_next = time.monotonic() + LEASE_PERIOD_S

    def _on_lease_event(self, ev) -> None:
        """A lease message or a manager's liveliness (worker thread)."""
        core, lease = self.core, self.lease
        if ev[0] == "manager_alive":
            _, mid, up, _t = ev
            lease.alive(mid, up)
            if mid != self.mid:
                log(self.name, f"manager {mid} {'is alive' if up else 'left (liveliness)'}")
            return
        _, msg, t = ev
        if msg.mid == self.mid:
            return
        lease.lease(msg.mid, msg.term, msg.epoch, msg.active, t)
        if lease.active or not msg.active or not msg.state or (msg.term, msg.epoch) == self._adopted:
            return
        if msg.term < lease.max_term:
            return  # a manager that lost the lease: not followed
        try:
            doc = msgspec.json.decode(msg.state, type=R.ManagerState)
            with core.lock:
                core.adopt(doc)
                core.triggers, core.cert_done = [], []  # the active manager handles those
        except (msgspec.DecodeError, msgspec.ValidationError, ValueError, KeyError) as e:
            self.counters["rejected.lease"] += 1
            log(self.name, f"lease state of manager {msg.mid} (term {msg.term}) not followed: {e}", "warning")
            return
        self._adopted = (msg.term, msg.epoch)
        self.counters["lease_followed"] += 1

    def _lease_decide(self, now: float, starting: bool = False) -> None:
        core, lease = self.core, self.lease
        what = lease.decide(now)
        if what is None:
            if now >= self._lease_next and not starting:
                self.publish_lease()
            return
        with core.lock:
            core.book.term = lease.term
            core.book.epoch = max(core.book.epoch, lease.max_epoch)
        if what == "yield":
            log(self.name, f"manager {min(lease.live)} is alive with a lower id: standby (term {lease.term} given up)")
            self.counters["lease_yielded"] += 1
        elif starting:
            log(self.name, f"holds the lease (term {lease.term})", "debug")
        else:
            why = "took over" if what == "take" else "renewed the lease after a split brain"
            self.counters[f"lease_{what}"] += 1
            log(self.name, f"{why}: term {lease.term}, from epoch {core.epoch}")
            if core.auto:
                core._trigger(f"manager {self.mid} {why} (term {lease.term})", now, core.tick)
            else:  # no re-design: the configs in force, re-issued in the new term
                with core.lock:
                    core.book.configs = {i: sign_config(msgspec.structs.replace(c, term=lease.term, sig=b""))
                                         for i, c in core.book.configs.items()}
                core.send(core.book.configs)
        if not starting:
            self.publish_lease()

    def on_query_design(self, query):
        if not self.lease.active:
            return  # the active manager answers
        with self.core.lock:
            payload = design_dumps(self.core.design)
        query.reply(self.keys.design, payload)

    def on_query_config(self, query):
        """The config in force; a restarted controller (seen before, not live now) gets it
        with the v0 that continues the command the plant holds for it (bumpless restart)."""
        if not self.lease.active:
            return  # the active manager answers
        try:
            i = P.Keys.last_index(query.key_expr)
        except P.ProtocolError:
            return
        core = self.core
        with core.lock:
            c = core.book.configs.get(i)
            if (c is not None and i in core.seen_ctl and i not in core.live and core.u_last is not None
                    and core.VI_last is not None):
                V, I_t = core.VI_last
                r = core.book.restart_config(i, core.tick, core.u_last[i], V[i], I_t, core.P_n)
                if r is not None:
                    c = r
                    self.counters["bumpless_restarts"] += 1
                    log(self.name, f"controller {i} restarts: config epoch {c.epoch} with v0 = {c.v0:.4g} V s "
                                   f"(continues the held command {core.u_last[i]:.3f} V)")
        if c is not None:
            query.reply(self.keys.config(i), P.encode(c))

    def on_liveliness(self, sample):
        try:
            i = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        self.core.events.put(("alive", i, sample.kind == self._zenoh.SampleKind.PUT, time.monotonic()))

    def on_plant_status(self, msg: P.Status, sample):
        if msg.text == "done":
            self.core.plant_done = True  # the run is over: leaving controllers are no news (one flag)

    # ------------------------------------------------------------ the worker
    def _work(self):
        core = self.core
        while not self.stop.is_set():
            self._lease_decide(time.monotonic())
            try:
                ev = core.events.get(timeout=0.1)
            except queue.Empty:
                continue
            if isinstance(ev, tuple) and ev[0] in ("lease", "manager_alive"):
                self._on_lease_event(ev)
                continue
            core.handle(ev)
            if not self.lease.active:  # a standby follows: the active manager re-designs
                core.triggers, core.cert_done = [], []
                continue
            if not (core.triggers or core.cert_done):
                continue
            t0 = time.monotonic()
            t_end = t0 + GATHER_S  # gather simultaneous changes
            while (left := t_end - time.monotonic()) > 0 or (
                    not core.plant_done and not self.stop.is_set() and core.awaiting_hold()
                    and (left := t0 + HELD_WAIT_S - time.monotonic()) > 0):
                try:
                    core.handle(core.events.get(timeout=min(left, 0.005)))
                except queue.Empty:
                    continue
            if not core.plant_done and not self.stop.is_set() and core.awaiting_hold():
                core.counters["held_unknown"] += 1
                log(core.name, f"no telemetry of the held commands within {HELD_WAIT_S:g} s; the absent "
                               "DGs modelled on the mean of the commands seen")
            if core.plant_done or self.stop.is_set():
                core.triggers, core.cert_done = [], []
                continue
            core._busy.set()
            try:
                core.redesign()
            finally:
                core._busy.clear()

    # ------------------------------------------------------------ status, end
    def loop_once(self):
        core = self.core
        with core.lock:
            last = core.book.reconfigs[-1] if core.book.reconfigs else None
            vals = {"reconfig_s": float(last.all_active_s if last and last.all_active_s is not None else -1.0),
                    "live": float(len(core.live))}
            text = f"epoch {core.epoch}, lost links {sorted(core.lost.lost)}"
            if not self.lease.active:
                text = f"standby (manager {self.mid}): following, {text}"
            msg = self.status_msg(core.tick, core.epoch, values=vals, text=text)
        self.publish_status(msg)

    def finish(self):
        # a solve still running must end before the interpreter does (a thread killed inside
        # the solver's native code aborts the process)
        self.stop.set()
        core = self.core
        if core.solver is not None:
            core.solver.close()  # a solve still running is not waited for
        if core.table is not None:
            core.table.close()
        w = getattr(self, "worker", None)
        if w is not None and w.is_alive():
            w.join(4.0)
        if core.out:
            d = Path(core.out)
            with core.lock:
                R.write_atomic(d / REPORT_FILE, core.book.report(self.counters, core.lost.lost, core.sync.records(),
                                                                 core.local_stages))
                (d / "design.json").write_bytes(design_dumps(core.design))
