"""`dcmg controller --dg I`: the controller of one DG.

On every measurement of tick k it publishes its share s_i = I_ti/P_ni (tick k) at
once, then steps the :class:`dcmg_model.local_law.LocalLaw` its config carries (the
same object the design builds and the offline sample-and-hold simulation steps:
Eq:Controller, Eq:ControllerG, forward-Euler Eq:error and Eq:secondary, the reference
lead and the bumpless transfer) on its own measurement and the shares of the peers the
law names (consensus and secondary), and publishes the command (with v_i and delta_i).

* lockstep: u_i of tick k uses the peers' shares of tick k; it waits for them
  (they come a hop behind the measurement) up to `--peer-timeout` seconds.
* realtime: u_i is computed as soon as the measurement arrives, with the newest
  share of every peer, and published before the share.

The peers' shares wait in a ring buffer per peer subscriber on the zenoh side; the
measurement's thread takes them (docs/protocol.md, "The control path").  What the
controller publishes also goes to the recorder in ControllerLog batches.

Stale peer: a peer whose newest share is more than `stale_ticks` ticks old has its
terms dropped from u_i and from d delta_i (as if k_ij = kappa_ij = 0 for that tick); the
command lists it and the status
reports it (a lost link, for the manager).  Tripped DGs (Measurement.tripped_mask): the law
in force is ``cfg.law.without(tripped peers).in_service(own DG not tripped)``.

Reconfiguration: a new Config (epoch e, activation tick a) is acknowledged at once
after subscribers for its new peers are declared; at the first tick >= a the
controller switches law (bumpless: LocalLaw.bumpless from the old law's command of
that tick) and undeclares the subscribers of peers it no longer listens to, then
acknowledges active.  Declarations and status run on an I/O worker: the control path
(callbacks) never waits on them.  Pieces: :class:`PeerLinks` (share intake, lockstep wait),
:class:`services.controller_law.ConfigIntake` (configs up to the law in force, the law's
state v_i, delta_i, bumpless switch and start), :class:`LogBatch` (the recorder's
ControllerLog), wired by :class:`Controller` (its docstring: the thread model).
"""

from __future__ import annotations

import os

# one BLAS thread: OpenBLAS worker threads spin after every call, even for the plant's
# 12 x 20 products, and took ~5 % of the plant's CPU on 2 cores (measured); set before
# numpy is first imported (`python -m services.<name>`)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import math
import sys
import threading
import time

from . import faults as F
from . import protocol as P
from .controller_law import ConfigIntake
from .options import ControllerOptions, validate
from .runtime import Service, log, scenario_from_args, service_cli, set_rt_priority, zenoh_kw

FINISH_LOCK_S = 2.0  # [s] the main thread's longest wait for the control lock (finish, status)
SHARE_RING = 64  # shares kept per peer between two looks of the control path (newest kept)
WAKE = b"dcmg/wake"  # attachment of the local sample that wakes a blocked wait (PeerLinks.wake)
LOG_MAX = 200  # commands per ControllerLog at most (~12 kB with their shares and stale lists)


class PeerLinks:
    """The peers' shares: one ring-buffer subscriber per peer (declared and undeclared on
    the I/O worker), the newest delivered share s_j and its tick, the newest tick seen at
    all (a share a fault removed still counts, services/faults.py), the peers whose
    liveliness token is present (`alive`), those of them whose shares have reached this
    session since their token came (`proven`), and the lockstep wait for the shares of tick
    k: it waits only for a peer whose token this session sees (a dcmg session sees a peer's
    token over the same link as its shares, a direct mesh link or the router of every
    client: docs/protocol.md "Sessions"), so a peer with no live session is never waited for,
    whether its token went away or never came (a peer still starting, restarted); and after
    the run's first tick only for a proven one: a peer that comes (back) mid-run is waited for
    from its first share here on, so that a share it published before its route to this
    session was complete (the declarations of two processes restarted at once cross their
    tokens) never holds up a tick for the peer timeout.  Tick 0 waits for every live peer (the
    launcher starts the run once every process is linked and alive: lockstep stays
    deterministic).

    `pending()` (the tick of the measurement awaiting its command, or None) and
    `compute(final)` (that command's compute) are the owner's; every method but declare,
    undeclare, watchdog and await_tick is called with `lock` held."""

    def __init__(self, svc: Service, N: int, lock, peer_timeout: float, pending, compute):
        self.svc, self.lock, self.counters = svc, lock, svc.counters
        self.peer_timeout = peer_timeout
        self.pending, self.compute = pending, compute
        self.subs: dict[int, object] = {}  # j -> its ring-buffer subscriber
        self.rings: dict[int, tuple] = {}  # j -> (subscriber, its sample handler)
        # plain lists indexed by DG (the per-tick path)
        self.shares: list[float] = [math.nan] * N
        self.share_tick: list[int] = [-1] * N
        self.seen_tick: list[int] = [-1] * N
        self.alive: set[int] = set()  # peers whose liveliness token this session sees
        self.proven: set[int] = set()  # alive peers whose shares reached us since their token came
        self.faults = F.FaultFilter(svc.dg, N)  # the receive-side filter of the share path
        self.peers: list[int] = []  # the peers of the config in force (tripped ones included)
        self.tmask = 0  # tripped DGs (bit j): not waited for
        self.blocked_on: int | None = None  # the peer whose ring a wait blocks on
        self.wait_since = 0.0  # [s] monotonic: when the wait for the current tick began

    # ------------------------------------------------------------ intake
    def handler(self, j: int):
        """The handler of a sample taken from peer j's ring (lock held)."""
        counters, decode, Share, isfinite = self.counters, P.decode, P.Share, math.isfinite
        rx_key, fault_key = f"rx.share.{j}", f"fault.share.{j}"
        seen, faults = self.seen_tick, self.faults

        def on_sample(sample):
            try:
                data = sample.payload.to_bytes()
                if not data and sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                    return  # the local wake-up of a wait (wake), not a share
                msg = decode(data, Share)
                if msg.dg != j or not isfinite(msg.s):
                    raise P.ProtocolError(f"share on share/{j} names DG {msg.dg}, s = {msg.s!r}")
            except Exception:  # noqa: BLE001
                counters["malformed"] += 1
                counters["malformed.share"] += 1
                return
            counters[rx_key] += 1
            with self.lock:  # one hold: a compute must not see seen_tick before the share
                if j in self.alive:
                    self.proven.add(j)  # its session's shares reach us: waited for from now on
                if msg.tick > seen[j]:
                    seen[j] = msg.tick
                deliver = faults.on_share(j, msg.tick, msg)
                if not deliver:
                    counters[fault_key] += 1
                    if self.pending() is not None:  # the removed share no longer holds up tick k
                        self.compute(False)
                for m in deliver:
                    self.on_share(m)
        return on_sample

    def on_share(self, msg: P.Share) -> None:
        with self.lock:
            j = msg.dg
            if msg.tick < self.share_tick[j]:
                self.counters["old_shares"] += 1
                return
            self.shares[j] = msg.s
            self.share_tick[j] = msg.tick
            if self.pending() is not None:
                self.compute(False)

    def drain(self) -> None:
        """Process the shares that arrived since the last look (lock held)."""
        for sub, cb in self.rings.values():
            while True:
                smp = sub.try_recv()
                if smp is None:
                    break
                cb(smp)

    def declare(self, js) -> None:
        """Ring-buffer subscribers for the peers `js` (I/O worker, never in a zenoh callback):
        no Python thread wakes up for a share that is not waited for."""
        import zenoh

        for j in js:
            with self.lock:
                if j in self.subs:
                    continue
            cb = self.handler(j)
            sub = self.svc.session.declare_subscriber(self.svc.keys.share(j),
                                                      zenoh.handlers.RingChannel(SHARE_RING))
            with self.lock:
                if j in self.subs:  # raced
                    sub.undeclare()
                else:
                    self.subs[j] = sub
                    self.rings[j] = (sub, cb)
                    self.counters["subscribe"] += 1

    def undeclare(self, keep) -> None:
        """Undeclare the subscribers of the peers not in `keep` (I/O worker)."""
        with self.lock:
            drop = [j for j in self.subs if j not in keep]
            subs = [self.subs.pop(j) for j in drop]
            for j in drop:
                self.rings.pop(j, None)
                self.shares[j], self.share_tick[j], self.seen_tick[j] = math.nan, -1, -1
        for s in subs:
            s.undeclare()
            self.counters["unsubscribe"] += 1

    def on_liveliness(self, sample) -> None:
        import zenoh

        try:
            j = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        blocked = None
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                if j not in self.alive:  # a new session of peer j: waited for once a share of it came
                    self.proven.discard(j)
                self.alive.add(j)
            else:
                self.alive.discard(j)  # lockstep: do not wait for a peer that is gone
                self.proven.discard(j)
                self.counters["peer_left"] += 1
                blocked = self.blocked_on
        if blocked == j:
            self.wake(j)

    # ------------------------------------------------------------ lockstep wait
    def awaited(self, k: int):
        """The first peer whose share of tick k lockstep still waits for (lock held): not
        in, not removed by a fault, not tripped, its liveliness token seen and (after tick 0) its
        shares reaching us; None when none is."""
        share_tick, seen, tmask = self.share_tick, self.seen_tick, self.tmask
        live = self.alive if k == 0 else self.proven
        for j in self.peers:
            if share_tick[j] < k and seen[j] < k and not (tmask >> j) & 1 and j in live:
                return j
        return None

    def await_tick(self, k: int) -> None:
        """Lockstep: take the peers' shares from their ring buffers until u(k) is computed
        (on_share -> compute once every awaited share of tick k is in), blocking on the
        first one missing without holding the lock; after peer_timeout u(k) is computed
        without the missing peers (the watchdog wakes this wait, see wake)."""
        stop = self.svc.stop
        while not stop.is_set():
            with self.lock:
                if self.pending() != k:
                    return
                self.drain()
                if self.pending() != k:
                    return
                if time.monotonic() - self.wait_since > self.peer_timeout:
                    self.counters["peer_timeouts"] += 1
                    self.compute(True)
                    return
                j = self.awaited(k)
                if j is None:  # nothing awaited: every share of tick k is in (or not waited for)
                    self.compute(False)
                    return
                if stop.is_set():
                    # checked under the lock: the watchdog's last look at blocked_on (after
                    # stop is set, under the lock) either sees this wait or comes before it,
                    # so no wait can start after its final wake and block the stop forever
                    return
                ring = self.rings.get(j)
                self.blocked_on = j if ring is not None else None
            if ring is None:  # its subscriber is being declared (I/O worker)
                time.sleep(0.001)
                continue
            try:
                smp = ring[0].recv()  # the GIL is released while it waits
            except Exception:  # noqa: BLE001 - the subscriber went away (reconfiguration, stop)
                smp = None
            with self.lock:
                self.blocked_on = None
                if smp is not None:
                    ring[1](smp)

    def wake(self, j: int) -> None:
        """Wake a wait blocked on peer j's ring buffer: an empty sample with the WAKE
        attachment, delivered to this session only (never on the wire)."""
        import zenoh

        self.svc.session.put(self.svc.keys.share(j), b"", attachment=WAKE,
                             allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def watchdog(self) -> None:
        """Lockstep: a tick whose peer shares do not come within peer_timeout is computed
        with the missing peers' terms dropped (by await_tick, which this wakes)."""
        stop = self.svc.stop
        while not stop.is_set():
            time.sleep(0.02)  # peer_timeout is 0.5 s: a coarse watch is enough
            with self.lock:
                j = self.blocked_on
                late = j is not None and time.monotonic() - self.wait_since > self.peer_timeout
            if late:
                self.wake(j)
        with self.lock:
            j = self.blocked_on
        if j is not None:  # stopping: let a blocked wait end
            self.wake(j)


class LogBatch:
    """The shares and commands published, sent to the recorder as a ControllerLog every
    `every` commands (docs/protocol.md: the recorder gets one sample, not 2 per tick).
    50 shares and commands are ~3 kB: well below a zenoh batch, 64 KiB, which the
    low-latency transport cannot fragment; LOG_MAX caps a long --log-every."""

    def __init__(self, dg: int, every: int):
        self.dg, self.every = dg, min(max(1, int(every)), LOG_MAX)
        self.shares: list[P.Share] = []
        self.commands: list[P.Command] = []
        self.seq = 0

    def take(self, final: bool) -> P.ControllerLog:
        """The ControllerLog of what was published since the last one (lock held)."""
        msg = P.ControllerLog(P.SCHEMA_VERSION, self.dg, self.seq, self.shares, self.commands, final)
        self.seq += 1
        self.shares, self.commands = [], []
        return msg


class Controller(Service):
    """The controller service of DG `dg` (see the module doc).

    Thread model:

    * zenoh callback threads (zenoh may run them concurrently): ``on_meas`` (meas/<i>,
      the control path: share, law, command), ``on_config`` (config/<i>), ``on_faults``
      (faults/set), ``PeerLinks.on_liveliness`` (alive/controller/*) and Service.on_control
      (ctl: stop).  The peers' shares have no callback: they wait in zenoh ring buffers
      (one per peer) and are taken by the measurement's thread (``PeerLinks.drain``), which
      in lockstep may then block in ``PeerLinks.await_tick`` on one ring's ``recv``
      without the lock.
    * the I/O worker (Service.defer): declares and undeclares the peer subscribers, sends
      acks, status on a change of the stale set and the ControllerLog samples; the control
      path never waits on it.
    * the watchdog (lockstep only, ``PeerLinks.watchdog``): wakes a wait blocked past
      `peer_timeout` (and at the stop) with a session-local WAKE sample.
    * the main thread (Service.run): ``setup`` (the config query), ``loop_once`` (status
      every status period), ``finish`` (the last ControllerLog); it waits at most
      FINISH_LOCK_S for the lock.

    One re-entrant lock, ``self.lock`` (PeerLinks takes it too; ConfigIntake and LogBatch
    are only called under it; re-entrant: a share taken under it is delivered through
    PeerLinks.on_share, which takes it again), protects all the state of the control path: the configs and the law in force, the integrator
    state, the tripped mask (ConfigIntake); the peer subscribers and rings, shares, share
    and seen ticks, the live peers, the blocked peer and wait start, the fault filter
    (PeerLinks); the held measurement, last command and share, done tick, stale set and
    the log buffers (here).  Commands and shares are published under it (in tick order).
    zenoh declarations, undeclarations and a blocking ``recv`` run without it.  The
    counters are updated without it (statistics: increments under the GIL).
    """

    role = "controller"

    def __init__(self, scenario, opts: ControllerOptions | int, **kw):
        """`opts`: the ControllerOptions; or the DG index with the options as keywords."""
        if not isinstance(opts, ControllerOptions):
            opts = ControllerOptions(dg=int(opts), **kw)
        elif kw:
            raise TypeError("Controller(scenario, opts): options as keywords only with a DG index")
        grid, dg = scenario.grid, opts.dg
        if not 0 <= dg < grid.N:
            raise ValueError(f"--dg {dg} outside 0..{grid.N - 1} of grid {grid.name!r}")
        super().__init__(grid.name, dg, **zenoh_kw(opts))
        from dcmg_model.network import arrays

        arr = arrays(grid)
        self.cfgs = ConfigIntake(dg, grid.N, float(arr.P_n[dg]), opts.transfer, opts.transfer_ticks,
                                 self.counters, self.name, R_t=float(arr.R_t[dg]))
        validate(opts)  # (after ConfigIntake: its messages name the transfer options as before)
        self.opts, self.grid, self.N, self.mode = opts, grid, grid.N, opts.mode
        self.scenario = scenario  # the design card (its own local stage, --local-stages dg)
        self.q_local = self.local_msg = None
        # the converter execution: the network part only, as set-points (LocalLaw.setpoint)
        self.converter = self.cfgs.converter = opts.execution == "converter"
        self.reset = (0.0, 0)  # (dv, id) of the last integrator correction (SetPoint.reset)
        self.switch_interval = 0.0005  # Service.run: the GIL within 0.5 ms (default 5 ms)
        self.lock = threading.RLock()
        self.links = PeerLinks(self, self.N, self.lock, opts.peer_timeout, self._pending, self._try_compute)
        self.batch = LogBatch(dg, opts.log_every)
        self.last_meas: P.Measurement | None = None  # the latest, and the tick last answered
        self.done_tick = -1
        self.last_cmd = self.last_share = None  # the encoded command and share of it
        self.stale_now: list[int] = []
        self.stale_from: dict[int, int] = {}  # stale peer -> the first tick of its present stale run
        self.stale_again: set[int] = set()  # stale peers reported "still stale" in this run
        self.fresh_now: list[int] = []  # watched peers (Config.watch) whose shares are fresh
        self.watch: list[int] = []  # the watched peers of the config in force
        self.prepared = threading.Event()  # the first config's subscribers are declared
        self.reack = False  # acknowledge the pending configs again with the next measurement (prepare)

    config = property(lambda self: self.cfgs.config)  # (ConfigIntake's, for the tests)
    pending = property(lambda self: self.cfgs.pending)
    epoch = property(lambda self: self.cfgs.epoch)

    # ------------------------------------------------------------ setup
    def declare_publishers(self):
        """cmd, share, ack and log, each with its stream's QoS in this mode (protocol.QOS)."""
        k, i, pub, q, m = self.keys, self.dg, self.session.declare_publisher, P.qos, self.mode
        self.pub_cmd = pub(k.cmd(i), **q("cmd", m))
        self.pub_share = pub(k.share(i), **q("share", m))
        self.pub_ack = pub(k.ack(i), **q("ack", m))
        self.pub_log = pub(k.log(i), **q("log", m))

    def setup(self):
        k, i = self.keys, self.dg
        self.declare_publishers()
        self.subscribe(k.config(i), P.Config, self.on_config)
        self.subscribe(k.meas(i), P.Measurement, self.on_meas)
        self.subscribe_faults(self.on_faults)
        if self.opts.local_stages == "dg":  # this DG's own local stage, published before the config
            from . import security
            from .local_stages import publish_own

            self.q_local, self.local_msg = publish_own(self.session, k, self.scenario, i, security.load_key(),
                                                       lambda text, lvl="info": log(self.name, text, lvl))
        # the current config from the manager (also after a restart)
        t0 = time.monotonic()
        while not self.stopping() and self.config is None and not self.pending:
            try:
                for reply in self.session.get(k.config(i), timeout=1.0):
                    if reply.ok is not None:
                        try:
                            self.on_config(P.decode(reply.ok.payload.to_bytes(), P.Config), None)
                        except P.ProtocolError:
                            self.counters["malformed.config"] += 1
            except Exception as e:  # noqa: BLE001
                log(self.name, f"config query: {e}", "warning")
            if self.config is None and not self.pending:
                if time.monotonic() - t0 > 60:
                    raise RuntimeError(f"no config for DG {i} within 60 s")
                time.sleep(0.05)
        self.live_sub = self.session.liveliness().declare_subscriber(
            k.alive("controller", "*"), self.links.on_liveliness, history=True)
        if self.mode == "lockstep":
            threading.Thread(target=self.links.watchdog, name="watchdog", daemon=True).start()
        while not self.prepared.wait(0.05):
            if self.stopping():
                return
        self.declare_alive()
        # warm-up of the log's route (see Plant.setup): an empty log with seq -1
        self._put_log(P.ControllerLog(P.SCHEMA_VERSION, self.dg, -1, [], [], False))

    def on_faults(self, msg, sample):
        with self.lock:
            if self.links.faults.update(msg):
                self.counters["fault_sets"] += 1
                log(self.name, f"fault set rev {msg.revision}: {len(msg.faults)} fault(s)")

    # ------------------------------------------------------------ config
    def _ack(self, cfg: P.Config, active: bool, tick: int):
        self.pub_ack.put(P.encode(P.ConfigAck(P.SCHEMA_VERSION, self.dg, cfg.epoch,
                                              cfg.activation_tick, active, tick)))

    def on_config(self, msg: P.Config, sample):
        self.cfgs.check(msg)  # ProtocolError naming the field (counted by Service.subscribe)
        with self.lock:
            if not self.cfgs.offer(msg):
                return
        # declare the new peers' subscribers on the I/O worker (never inside a zenoh
        # callback), before the activation tick; then acknowledge receipt
        js = sorted(set(msg.law.peer_js()) | set(msg.watch))  # the law's peers and the watched ones

        def prepare():
            self.links.declare(js)
            self._ack(msg, False, self.done_tick)
            # acknowledged once more with the next measurement answered: an ack put before this
            # session knew the plant's subscriber (a restarted controller's first config, from
            # the query, before its link to the plant is up) reaches no one, and lockstep waited
            # its ack timeout (2 s) at the activation tick.  A measurement comes after the
            # plant's declarations on the same link, so the second ack has a route.
            self.reack = True
            self.prepared.set()
            log(self.name, f"config epoch {msg.epoch} ({msg.reason}) received: peers {list(js)}, "
                           f"activation tick {msg.activation_tick}", "debug")

        self.defer(prepare)
        self.counters["configs"] += 1

    # ------------------------------------------------------------ control path
    def on_meas(self, msg: P.Measurement, sample):
        if msg.dg != self.dg:
            raise P.ProtocolError(f"measurement of DG {msg.dg} on the key of DG {self.dg}")
        if not (math.isfinite(msg.V) and math.isfinite(msg.I_t)):
            raise P.ProtocolError(f"measurement V = {msg.V!r}, I_t = {msg.I_t!r} not finite")
        if self.converter and not (msg.xi is not None and math.isfinite(msg.xi)):
            raise P.ProtocolError(f"measurement xi = {msg.xi!r} (the converter's integrator state) is not a "
                                  "finite value: the controller runs the converter execution (is the plant "
                                  "started with --execution converter?)")
        if self.converter and not (msg.u_now is not None and math.isfinite(msg.u_now)):
            raise P.ProtocolError(f"measurement u_now = {msg.u_now!r} (the converter's command) is not a finite "
                                  "value: the controller runs the converter execution")
        if not self.converter and msg.xi is not None:
            raise P.ProtocolError(f"measurement carries xi = {msg.xi!r} (a converter's integrator state): the "
                                  "plant runs the converter execution, this controller the networked one "
                                  "(start it with --execution converter)")
        cfgs, links = self.cfgs, self.links
        with self.lock:
            if msg.tick <= self.done_tick:
                # a re-sent measurement of a tick already answered: repeat the answer
                if msg.tick == self.done_tick and self.last_cmd is not None:
                    self.counters["repeats"] += 1
                    self.pub_share.put(self.last_share)
                    self.pub_cmd.put(self.last_cmd)
                return
            if self.last_meas is not None and msg.tick == self.last_meas.tick:
                if self.last_share is not None:
                    self.pub_share.put(self.last_share)  # our share may have been lost
                return
            if cfgs.config is None and not cfgs.pending:
                self.counters["no_config"] += 1
                return
            if self.mode == "realtime" and cfgs.config is not None:
                if time.monotonic_ns() - msg.stamp > 1e9 * cfgs.config.law.h:
                    # overload: the plant has moved on; answering would only add to the
                    # backlog.  Skip it (the plant holds the last command; the integrator
                    # misses this step) and count it.
                    self.counters["meas_skipped_late"] += 1
                    return
            if links.rings:
                links.drain()
            for held in links.faults.due(msg.tick):  # delayed shares now due (faults.py)
                links.on_share(held)
            if self.reack:
                self.reack = False
                for c in cfgs.pending:
                    self.defer(self._ack, c, False, self.done_tick)
            switched = cfgs.activate_due(msg.tick)
            if switched is not None:
                links.peers = switched.law.peer_js()
                self.watch = [j for j in switched.watch if j != self.dg and j not in links.peers]
                # keep the subscribers of the configs still pending too: their peers were
                # declared when they were offered (prepare, maybe before this switch) and are
                # never declared again; dropping them here left a later epoch without a
                # subscriber for a peer it waits for (lockstep: every tick waited peer_timeout)
                keep = set(links.peers).union(self.watch, *(c.law.peer_js() for c in cfgs.pending),
                                              *(c.watch for c in cfgs.pending))
                self.defer(links.undeclare, keep)
                self.defer(self._ack, switched, True, msg.tick)
                self.defer(log, self.name, f"epoch {switched.epoch} active at tick {msg.tick}", "debug")
            if msg.tripped_mask != cfgs.tmask:
                cfgs.set_tripped(msg.tripped_mask, msg.tick)
                links.tmask = msg.tripped_mask
            elif msg.tick >= cfgs.hold_end:
                cfgs.refresh(msg.tick)
            self.last_meas = msg
            sh = P.Share(P.SCHEMA_VERSION, msg.tick, self.dg, msg.I_t / cfgs.law.P_n, cfgs.epoch)
            self.batch.shares.append(sh)
            share = self.last_share = P.encode(sh)
            if self.mode == "realtime":
                # the command first (its deadline is the next tick); the peers take this share
                # as the newest one when it is there, as they do any share
                self._try_compute(final=True)
                self.pub_share.put(share)
                return
            self.pub_share.put(share)  # lockstep: the peers wait for it to compute tick k
            links.wait_since = time.monotonic()
            self._try_compute(final=False)
            if self.done_tick >= msg.tick:
                return
        links.await_tick(msg.tick)

    def _pending(self):
        """The tick of the measurement held that still awaits its command, or None."""
        m = self.last_meas
        return m.tick if m is not None and m.tick > self.done_tick else None

    def _try_compute(self, final: bool):
        """Compute u for the measurement held if the peers' shares are in (lock held).
        final: compute now with what is there, dropping stale peers.  The per-tick path:
        plain floats and lists, LocalLaw.step."""
        m, links, cfgs = self.last_meas, self.links, self.cfgs
        k = m.tick
        if not final and links.awaited(k) is not None:
            return  # lockstep: wait for this peer's share of tick k
        share_tick, k_stale = links.share_tick, k - cfgs.config.stale_ticks
        stale = [j for j in links.peers if share_tick[j] < k_stale or share_tick[j] < 0]
        if stale:
            self.counters["stale_terms"] += len(stale)
        fresh = [j for j in self.watch if share_tick[j] >= k_stale] if self.watch else []
        again = self._stale_runs(k, stale) if stale or self.stale_from else False
        if stale != self.stale_now or fresh != self.fresh_now or again:
            self.stale_now, self.fresh_now = stale, fresh
            # report a change of the stale (or fresh watched) set at once (detection tick = k),
            # not only at 2 Hz; a peer still stale STALE_CONFIRM_TICKS later once more (the
            # manager confirms a lost link on that report's tick)
            self.defer(self.publish_status, self.status_msg(k, cfgs.epoch, stale_peers=list(stale),
                                                            fresh_peers=list(fresh),
                                                            text="stale change" if not again else "still stale"))
        if self.converter:
            cfgs.v = m.xi  # the converter's integrator is the state (dcmg_model/firmware.py)
        xi_meas = cfgs.v
        if cfgs.prev is not None:
            cfgs.bumpless(m, links.shares, share_tick, stale)
        elif cfgs.starting:
            cfgs.start(m, links.shares, stale)
        if k >= cfgs.settle_at:
            cfgs.settle(k)
        xi, dl = cfgs.v, cfgs.delta
        if self.converter:
            # the network part of tick k as the converter's set-point (its integrator corrected
            # once by what a bumpless start or switch changed), delta_i(k+1); u: the command the
            # firmware gives at this tick's readings
            if xi != xi_meas:  # a bumpless start or switch: a new correction, repeated until the next
                self.reset = (xi - xi_meas, k + 1)
            sp, cfgs.delta = cfgs.law.setpoint(m.I_t, links.shares, stale, k, dl, *self.reset)
            u = sp.a + sp.k_V * m.V + sp.k_I * m.I_t + sp.k_v * xi
        else:
            # u_i(k) (the terms k_ij, kappa_ij of a stale peer dropped), v_i(k+1), delta_i(k+1)
            u, cfgs.v, cfgs.delta = cfgs.law.step(m.V, m.I_t, xi, links.shares, stale, k, dl)
            sp = None
        c = P.Command(P.SCHEMA_VERSION, k, self.dg, u, xi, cfgs.epoch, m.stamp, stale, dl, sp)
        cmd = self.last_cmd = P.encode(c)
        self.pub_cmd.put(cmd)
        self.done_tick = k
        self.counters["commands"] += 1
        batch = self.batch
        batch.commands.append(c)
        if len(batch.commands) >= batch.every:
            self.defer(self._put_log, batch.take(False))

    def _stale_runs(self, k: int, stale: list[int]) -> bool:
        """(lock held) Track each stale peer's run (from its first stale tick); True when a
        peer has been stale for STALE_CONFIRM_TICKS and was not reported "still stale" in
        this run yet.  A peer fresh again ends its run."""
        sf, again = self.stale_from, self.stale_again
        for j in [j for j in sf if j not in stale]:
            del sf[j]
            again.discard(j)
        out = False
        for j in stale:
            if k - sf.setdefault(j, k) >= P.STALE_CONFIRM_TICKS and j not in again:
                again.add(j)
                out = True
        return out

    def _put_log(self, msg: P.ControllerLog) -> None:
        self.pub_log.put(P.encode(msg))

    def finish(self):
        """The last ControllerLog (the recorder stops after every other process)."""
        if getattr(self, "pub_log", None) is None:
            return
        # bounded: a control-path thread that holds the lock and never returns (a put that
        # blocks on a peer's closing transport) must not keep the process from stopping;
        # then the stacks go to the log and the last log is skipped (the plant's trace holds
        # every command anyway)
        if not self.lock.acquire(timeout=FINISH_LOCK_S):
            self.counters["finish_lock_timeout"] += 1
            log(self.name, f"stop: the control lock is held for more than {FINISH_LOCK_S} s; "
                           "thread stacks follow; the last controller log is not sent", "warning")
            import faulthandler

            faulthandler.dump_traceback(all_threads=True)
            return
        try:
            msg = self.batch.take(True)
        finally:
            self.lock.release()
        self._put_log(msg)

    def loop_once(self):
        if not self.lock.acquire(timeout=FINISH_LOCK_S):  # see finish(): the main loop stays live
            self.counters["status_lock_timeout"] += 1
            return
        try:
            msg = self.status_msg(self.done_tick, self.cfgs.epoch, stale_peers=list(self.stale_now),
                                  fresh_peers=list(self.fresh_now),
                                  values={"v": float(self.cfgs.v) if self.cfgs.law is not None else 0.0,
                                          "delta": float(self.cfgs.delta)},
                                  text=",".join(str(j) for j in sorted(self.links.subs)))
        finally:
            self.lock.release()
        # on the I/O worker, behind the stale-change reports queued there: the manager reads one
        # controller's reports in the order of their ticks (services/manager/detect.py)
        self.defer(self.publish_status, msg)


def run(opts: ControllerOptions) -> int:
    """Run with its options (`dcmg controller` calls this)."""
    sc = scenario_from_args(opts)
    if opts.rt_priority and opts.mode != "realtime":
        raise SystemExit("dcmg controller: --rt-priority is for --mode realtime only")
    set_rt_priority(opts.rt_priority, f"controller/{opts.dg}")
    return Controller(sc, opts).run()


add_parser, main = service_cli('controller', 'the controller of one DG (a Zenoh service)', __doc__,
                               ControllerOptions, run)


if __name__ == "__main__":
    sys.exit(main())
