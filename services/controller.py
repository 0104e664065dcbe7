"""`dcmg controller --dg I`: the controller of one DG.

On every measurement of tick k it publishes its share s_i = I_ti/P_ni (tick k) at
once, then computes u_i with :class:`dcmg_model.simulate.DiscreteController`
(the same math as the offline sample-and-hold simulation, Eq:Controller,
Eq:ControllerG, forward-Euler Eq:error) from its own measurement and the shares
of the peers its config names, and publishes the command.

* lockstep: u_i of tick k uses the peers' shares of tick k; it waits for them
  (they come a hop behind the measurement) up to `--peer-timeout` seconds.
* realtime: u_i is computed as soon as the measurement arrives, with the newest
  share of every peer, and published before the share.

The peers' shares wait in a ring buffer per peer subscriber on the zenoh side; the
measurement's thread takes them (docs/protocol.md, "The control path").  What the
controller publishes also goes to the recorder in ControllerLog batches.

Stale peer: a peer whose newest share is more than `stale_ticks` ticks old (none
within k ticks) has its term dropped from u_i (as if k_ij = 0 for that tick); the
command lists it and the status reports it (a lost link, for the manager).

Reconfiguration: a new Config (epoch e, activation tick a) is acknowledged at once
after subscribers for its new peers are declared; at the first tick >= a the
controller switches law and gains and undeclares the subscribers of peers it no
longer listens to, then acknowledges active.  Declarations and status run on an
I/O worker: the control path (callbacks) never waits on them.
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

import numpy as np

from . import faults as F
from . import protocol as P
from . import security
from .runtime import (Service, add_rt_args, common_args, log, scenario_from_args, service_cli,
                      set_rt_priority, zenoh_kw)


class Controller(Service):
    role = "controller"

    def __init__(self, scenario, dg: int, mode: str = "lockstep", connect: str | None = None,
                 peer_timeout: float = 0.5, listen: str | None = None, mesh=(), mesh_size=None,
                 log_every: int = 50, transfer: str = "feedforward", transfer_ticks: int = 50):
        super().__init__(scenario.grid.name, dg, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        grid = scenario.grid
        if transfer not in ("feedforward", "integrator"):
            raise ValueError(f"transfer = {transfer!r}: expected 'feedforward' or 'integrator'")
        if not 0 <= int(transfer_ticks) <= 100000:
            raise ValueError(f"transfer_ticks = {transfer_ticks!r}: expected 0..100000 ticks")
        if not 0 <= dg < grid.N:
            raise ValueError(f"--dg {dg} outside 0..{grid.N - 1} of grid {grid.name!r}")
        self.grid = grid
        self.N = grid.N
        self.mode = mode
        self.switch_interval = 0.0005  # Service.run: the GIL within 0.5 ms (default 5 ms)
        self.peer_timeout = peer_timeout
        self.lock = threading.RLock()
        self.config: P.Config | None = None  # active
        self.pending: list[P.Config] = []  # received, not yet active (sorted by activation tick)
        self.ctrl = None  # DiscreteController
        self.peer_subs: dict[int, object] = {}  # j -> subscriber
        self._rings: dict[int, tuple] = {}  # j -> (ring-buffer subscriber, its handler)
        self._blocked_on: int | None = None  # lockstep: the peer whose ring a wait blocks on
        self._built: dict[int, tuple] = {}  # epoch -> (DiscreteController, _LocalLaw, tripped mask)
        # per-peer state of the control path, plain Python lists (indexed by DG): the newest
        # delivered share s_j and its tick, and (below) the newest tick seen at all
        self.shares: list[float] = [math.nan] * self.N
        self.share_tick: list[int] = [-1] * self.N
        self.last_meas: P.Measurement | None = None
        self.done_tick = -1
        self.last_cmd: bytes | None = None
        self.last_share: bytes | None = None
        self.tripped_mask = 0
        self.stale_now: list[int] = []
        self.prepared = threading.Event()  # the first config's subscribers are declared
        self.wait_since = 0.0
        self.epoch = 0
        self.dead: set[int] = set()  # peers whose liveliness token went away
        # fault injection (services/faults.py): the receive-side filter of the share path;
        # seen_tick[j]: newest tick of j's share that arrived, delivered or not (lockstep
        # does not wait for a share that a fault removed)
        self.faults = F.FaultFilter(dg, self.N)
        # config authenticity (services/security.py): only the manager's identity, an epoch
        # newer than the last accepted one and, when a key is configured, a valid HMAC tag
        self.guard = security.ConfigGuard(security.expected_manager(), security.load_key(), dg=dg)
        self.seen_tick: list[int] = [-1] * self.N
        self.fast: _LocalLaw | None = None  # the plain-float form of self.ctrl (control path)
        self.peer_js: list[int] = []  # the peers of the config in force
        self._prev_ctrl = None  # the law before a switch (bumpless transfer, _try_compute)
        self.transfer, self.transfer_ticks = transfer, int(transfer_ticks)  # _bumpless
        self._ff, self._ff_left = 0.0, 0  # the transfer's feed-forward [V] and ticks left
        self._lead = None  # protocol.config_lead of the config in force
        self._prev_lead = None  # ... of the law before a switch (_bumpless)
        # the shares and commands published, sent to the recorder as a ControllerLog every
        # `log_every` commands (docs/protocol.md: the recorder gets one sample, not 2 per tick)
        self.log_every = max(1, int(log_every))
        self._log_shares: list = []
        self._log_cmds: list = []
        self._log_seq = 0

    # ------------------------------------------------------------ setup
    def setup(self):
        # import the model now: importing it at the first measurement would stall the
        # control path for about a second (scipy)
        from dcmg_model.model import HierarchicalLaw  # noqa: F401
        from dcmg_model.simulate import DiscreteController  # noqa: F401

        k, i = self.keys, self.dg
        self.pub_cmd = self.session.declare_publisher(k.cmd(i), express=True, congestion_control=_block())
        self.pub_share = self.session.declare_publisher(k.share(i), express=True,
                                                        congestion_control=_block())
        self.pub_ack = self.session.declare_publisher(k.ack(i), express=True, congestion_control=_block())
        self.pub_log = self.session.declare_publisher(k.log(i), congestion_control=_block())
        self.subscribe(k.config(i), P.Config, self.on_config)
        self.subscribe(k.meas(i), P.Measurement, self.on_meas)
        self.subscribe(F.set_key(k), F.FaultSet, self.on_faults)
        try:  # the fault set in force (a drill answers; nothing when no one injects faults)
            for reply in self.session.get(F.state_key(k), timeout=0.3):
                if reply.ok is not None:
                    self.on_faults(P.decode(reply.ok.payload.to_bytes(), F.FaultSet), None)
        except Exception as e:  # noqa: BLE001
            log(self.name, f"fault state query: {e}")
        # the current config from the manager (also after a restart)
        t0 = time.monotonic()
        while not self.stop.is_set() and self.config is None and not self.pending:
            try:
                for reply in self.session.get(k.config(i), timeout=1.0):
                    if reply.ok is not None:
                        try:
                            self.on_config(P.decode(reply.ok.payload.to_bytes(), P.Config), None)
                        except P.ProtocolError:
                            self.counters["malformed.config"] += 1
            except Exception as e:  # noqa: BLE001
                log(self.name, f"config query: {e}")
            if self.config is None and not self.pending:
                if time.monotonic() - t0 > 60:
                    raise RuntimeError(f"no config for DG {i} within 60 s")
                time.sleep(0.05)
        self.live_sub = self.session.liveliness().declare_subscriber(
            k.alive("controller", "*"), self.on_liveliness, history=True)
        if self.mode == "lockstep":
            threading.Thread(target=self._watchdog, name="watchdog", daemon=True).start()
        while not self.prepared.wait(0.05):
            if self.stop.is_set():
                return
        self.declare_alive()
        # warm-up of the log's route (see Plant.setup): an empty log with seq -1
        self._put_log(P.ControllerLog(P.SCHEMA_VERSION, self.dg, -1, [], [], False))

    def on_liveliness(self, sample):
        import zenoh

        try:
            j = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        blocked = None
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.dead.discard(j)
            else:
                self.dead.add(j)  # lockstep: do not wait for a peer that is gone
                self.counters["peer_left"] += 1
                blocked = self._blocked_on
        if blocked == j:
            self._wake(j)

    # ------------------------------------------------------------ config
    def _peer_cb(self, j):
        counters = self.counters
        decode, Share, isfinite = P.decode, P.Share, math.isfinite
        rx_key, fault_key = f"rx.share.{j}", f"fault.share.{j}"
        lock, seen, faults = self.lock, self.seen_tick, self.faults

        def on_share(sample):
            try:
                data = sample.payload.to_bytes()
                if not data and sample.attachment is not None and sample.attachment.to_bytes() == WAKE:
                    return  # the local wake-up of a wait (_wake), not a share
                msg = decode(data, Share)
                if msg.dg != j or not isfinite(msg.s):
                    raise P.ProtocolError(f"share on share/{j} names DG {msg.dg}, s = {msg.s!r}")
            except Exception:  # noqa: BLE001
                counters["malformed"] += 1
                counters["malformed.share"] += 1
                return
            counters[rx_key] += 1
            with lock:  # one hold: a compute must not see seen_tick before the share
                if msg.tick > seen[j]:
                    seen[j] = msg.tick
                deliver = faults.on_share(j, msg.tick, msg)
                if not deliver:
                    counters[fault_key] += 1
                    # lockstep: the removed share no longer holds up tick k
                    m = self.last_meas
                    if m is not None and m.tick > self.done_tick:
                        self._try_compute(final=False)
                for m in deliver:
                    self.on_share(m)
        return on_share

    def _declare_peers(self, js):
        for j in js:
            with self.lock:
                if j in self.peer_subs:
                    continue
            # the shares wait in a ring buffer on the zenoh side and the control path (the
            # measurement's thread) takes them there: realtime at the measurement (the newest
            # share of each peer), lockstep until the shares of tick k are in (_await_peers);
            # no Python thread wakes up for a share that is not waited for
            import zenoh

            cb = self._peer_cb(j)
            sub = self.session.declare_subscriber(self.keys.share(j), zenoh.handlers.RingChannel(SHARE_RING))
            with self.lock:
                if j in self.peer_subs:  # raced
                    sub.undeclare()
                else:
                    self.peer_subs[j] = sub
                    self._rings[j] = (sub, cb)
                    self.counters["subscribe"] += 1

    def _drain_shares(self):
        """Process the shares that arrived since the last look (lock held)."""
        for sub, cb in self._rings.values():
            while True:
                smp = sub.try_recv()
                if smp is None:
                    break
                cb(smp)

    def _undeclare_peers(self, keep):
        with self.lock:
            drop = [j for j in self.peer_subs if j not in keep]
            subs = [self.peer_subs.pop(j) for j in drop]
            for j in drop:
                self._rings.pop(j, None)
            for j in drop:
                self.shares[j] = math.nan
                self.share_tick[j] = -1
                self.seen_tick[j] = -1
        for s in subs:
            s.undeclare()
            self.counters["unsubscribe"] += 1

    def on_faults(self, msg, sample):
        with self.lock:
            if self.faults.update(msg):
                self.counters["fault_sets"] += 1
                log(self.name, f"fault set rev {msg.revision}: {len(msg.faults)} fault(s)")

    def _ack(self, cfg: P.Config, active: bool, tick: int):
        self.pub_ack.put(P.encode(P.ConfigAck(P.SCHEMA_VERSION, self.dg, cfg.epoch,
                                              cfg.activation_tick, active, tick)))

    def on_config(self, msg: P.Config, sample):
        if msg.dg != self.dg:
            raise P.ProtocolError(f"config for DG {msg.dg} on the key of DG {self.dg}")
        if len(msg.K0) != 3 or not all(math.isfinite(x) for x in msg.K0):
            raise P.ProtocolError(f"config K0 = {msg.K0!r}: expected 3 finite gains")
        for f in ("V_r", "u_s", "I_t_ref", "P_n", "period", "lead_V", "lead_I", "lead_u", "lead_tau"):
            if not math.isfinite(getattr(msg, f)):
                raise P.ProtocolError(f"config {f} = {getattr(msg, f)!r} is not finite")
        if msg.lead_tau < 0:
            raise P.ProtocolError(f"config lead_tau = {msg.lead_tau!r} s must be >= 0")
        for p in msg.peers:
            if not (0 <= p.j < self.N) or p.j == self.dg or not math.isfinite(p.k):
                raise P.ProtocolError(f"config peer j = {p.j}, k = {p.k!r} invalid for DG {self.dg}")
        with self.lock:
            known = {c.epoch for c in self.pending} | ({self.config.epoch} if self.config else set())
            if msg.epoch in known or (self.config is not None and msg.epoch < self.config.epoch):
                self.counters["config_duplicates"] += 1
                return
            ok, why = self.guard.accept(msg)
            if not ok:
                self.counters["config_rejected"] += 1
                log(self.name, f"config epoch {msg.epoch} from {msg.manager!r} rejected: {why}")
                return
            self.pending.append(msg)
            self.pending.sort(key=lambda c: (c.activation_tick, c.epoch))
        # declare the new peers' subscribers on the I/O worker (never inside a zenoh
        # callback), before the activation tick; then acknowledge receipt
        js = [p.j for p in msg.peers]

        def prepare():
            self._prebuild(msg)
            self._declare_peers(js)
            self._ack(msg, False, self.done_tick)
            self.prepared.set()

        self.defer(prepare)
        self.counters["configs"] += 1

    def _prebuild(self, cfg: P.Config) -> None:
        """Build the law of `cfg` on the I/O worker when it arrives (HierarchicalLaw takes
        ~15 ms to build: at the activation tick that would be a missed deadline); the
        activation then only sets the integrator state (and rebuilds if a DG tripped since)."""
        with self.lock:
            mask = self.tripped_mask
        try:
            dc = self._make_law(cfg, mask=mask, v0=0.0)
            fast = _LocalLaw(dc)
        except Exception:  # noqa: BLE001 - built again at the activation, which reports the error
            return
        with self.lock:
            self._built[cfg.epoch] = (dc, fast, mask)

    def _make_law(self, cfg: P.Config, mask: int | None = None, v0: float | None = None):
        from dcmg_model.model import HierarchicalLaw
        from dcmg_model.simulate import DiscreteController

        N, i = self.N, self.dg
        K0 = np.zeros((N, 3))
        K0[i] = cfg.K0
        k = np.zeros((N, N))
        for p in cfg.peers:
            k[i, p.j] = p.k
        V_r = np.full(N, cfg.V_r)
        u_s = np.full(N, cfg.u_s)
        I_ref = np.full(N, cfg.I_t_ref)
        law = HierarchicalLaw(self.grid, K0, k, V_r, u_s, I_ref)
        if abs(law.P_n[i] - cfg.P_n) > 1e-9 * max(1.0, abs(cfg.P_n)):
            raise P.ProtocolError(f"config P_n = {cfg.P_n} differs from the grid's {law.P_n[i]}")
        mask = self.tripped_mask if mask is None else mask
        active = np.array([not (mask >> j) & 1 for j in range(N)], bool)
        if not active.all():
            law.set_active(active)
        if v0 is None:
            v0 = self.ctrl.v if self.ctrl is not None else (cfg.v0 or 0.0)
        return DiscreteController(law, cfg.period, index=i, v0=v0)

    def _set_fast(self):
        """The plain-float form of self.ctrl (after a switch or an active-set change)."""
        self.fast = _LocalLaw(self.ctrl)

    def _activate_due(self, tick: int):
        """Switch to every pending config whose activation tick is <= tick (lock held); a
        controller (re)started mid-run takes the config in force at once."""
        switched = None
        while self.pending and (self.pending[0].activation_tick <= tick or self.config is None):
            cfg = self.pending.pop(0)
            if self.ctrl is not None and self._prev_ctrl is None:
                self._prev_ctrl = self.ctrl  # bumpless transfer at the next command
                self._prev_lead = self._lead  # ... from the old law with its lead
            built = self._built.pop(cfg.epoch, None)
            if built is not None and built[2] == self.tripped_mask:
                dc, fast, _ = built
                dc.v = self.ctrl.v if self.ctrl is not None else (cfg.v0 or 0.0)
                self.ctrl, self.fast = dc, fast
            else:  # not built yet (a config in force at a restart) or the active set changed
                self.ctrl = self._make_law(cfg)
                self._set_fast()
            self.config = cfg
            self._lead = P.config_lead(cfg)
            self.peer_js = [p.j for p in cfg.peers]
            self.epoch = cfg.epoch
            switched = cfg
            if cfg.activation_tick < tick:
                self.counters["late_switch"] += 1
        if switched is not None:
            keep = {p.j for p in switched.peers}
            self.defer(self._undeclare_peers, keep)
            self.defer(self._ack, switched, True, tick)
            self.counters["switches"] += 1

    def _lead_f(self, tick: int) -> float:
        """f of the lead in force at `tick` (0: none; protocol.config_lead); a decayed lead
        is dropped."""
        f = P.lead_factor(self._lead, tick)
        if self._lead is not None and f < 1e-6:
            self._lead = None  # decayed: the plain law from here on
            return 0.0
        return f

    # ------------------------------------------------------------ control path
    def on_meas(self, msg: P.Measurement, sample):
        if msg.dg != self.dg:
            raise P.ProtocolError(f"measurement of DG {msg.dg} on the key of DG {self.dg}")
        if not (math.isfinite(msg.V) and math.isfinite(msg.I_t)):
            raise P.ProtocolError(f"measurement V = {msg.V!r}, I_t = {msg.I_t!r} not finite")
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
            if self.config is None and not self.pending:
                self.counters["no_config"] += 1
                return
            if self.mode == "realtime" and self.config is not None:
                late = time.monotonic_ns() - msg.stamp
                if late > 1e9 * self.config.period:
                    # overload: the plant has moved on; answering would only add to the
                    # backlog.  Skip it (the plant holds the last command; the integrator
                    # misses this step) and count it.
                    self.counters["meas_skipped_late"] += 1
                    return
            if self._rings:
                self._drain_shares()
            for held in self.faults.due(msg.tick):  # delayed shares now due (faults.py)
                self.on_share(held)
            self._activate_due(msg.tick)
            if msg.tripped_mask != self.tripped_mask:
                self.tripped_mask = msg.tripped_mask
                active = np.array([not (msg.tripped_mask >> j) & 1 for j in range(self.N)], bool)
                self.ctrl.law.set_active(active)
                self._set_fast()
            self.last_meas = msg
            sh = P.Share(P.SCHEMA_VERSION, msg.tick, self.dg, msg.I_t / self.fast.P_n, self.epoch)
            self._log_shares.append(sh)
            share = P.encode(sh)
            self.last_share = share
            if self.mode == "realtime":
                # the command first (its deadline is the next tick); the peers take this share
                # as the newest one when it is there, as they do any share
                self._try_compute(final=True)
                self.pub_share.put(share)
                return
            self.pub_share.put(share)  # lockstep: the peers wait for it to compute tick k
            self.wait_since = time.monotonic()
            self._try_compute(final=False)
            if self.done_tick >= msg.tick:
                return
        self._await_peers(msg.tick)

    def _await_peers(self, k: int) -> None:
        """Lockstep: take the peers' shares from their ring buffers until u(k) is computed
        (by on_share -> _try_compute once every awaited share of tick k is in), blocking on
        the first one missing without holding the lock; a peer that is gone, tripped or
        whose share a fault removed is not waited for; after peer_timeout, u(k) is computed
        without the missing peers (the watchdog wakes this wait, see _wake)."""
        while not self.stop.is_set():
            with self.lock:
                m = self.last_meas
                if m is None or m.tick != k or self.done_tick >= k:
                    return
                self._drain_shares()
                if self.done_tick >= k:
                    return
                if time.monotonic() - self.wait_since > self.peer_timeout:
                    self.counters["peer_timeouts"] += 1
                    self._try_compute(final=True)
                    return
                j = self._awaited(k)
                if j is None:  # nothing awaited: every share of tick k is in (or not waited for)
                    self._try_compute(final=False)
                    return
                if self.stop.is_set():
                    # checked under the lock: the watchdog's last look at _blocked_on (after
                    # stop is set, under the lock) either sees this wait or comes before it,
                    # so no wait can start after its final wake and block the stop forever
                    return
                ring = self._rings.get(j)
                self._blocked_on = j if ring is not None else None
            if ring is None:  # its subscriber is being declared (I/O worker)
                time.sleep(0.001)
                continue
            try:
                smp = ring[0].recv()  # the GIL is released while it waits
            except Exception:  # noqa: BLE001 - the subscriber went away (reconfiguration, stop)
                smp = None
            with self.lock:
                self._blocked_on = None
                if smp is not None:
                    ring[1](smp)

    def _awaited(self, k: int):
        """The first peer whose share of tick k lockstep still waits for (lock held)."""
        share_tick, seen, tmask, dead = self.share_tick, self.seen_tick, self.tripped_mask, self.dead
        for j in self.peer_js:
            if share_tick[j] < k and seen[j] < k and not (tmask >> j) & 1 and j not in dead:
                return j
        return None

    def _wake(self, j: int) -> None:
        """Wake a wait blocked on peer j's ring buffer: an empty sample with the WAKE
        attachment, delivered to this session only (never on the wire)."""
        import zenoh

        self.session.put(self.keys.share(j), b"", attachment=WAKE,
                         allowed_destination=zenoh.Locality.SESSION_LOCAL)

    def on_share(self, msg: P.Share):
        with self.lock:
            j = msg.dg
            if msg.tick < self.share_tick[j]:
                self.counters["old_shares"] += 1
                return
            self.shares[j] = msg.s
            self.share_tick[j] = msg.tick
            m = self.last_meas
            if m is not None and m.tick > self.done_tick:
                self._try_compute(final=False)

    def _try_compute(self, final: bool):
        """Compute u for the measurement held if the peers' shares are in (lock held).
        final: compute now with what is there, dropping stale peers.  The per-tick path:
        plain floats and lists (services/controller._LocalLaw), no numpy."""
        m = self.last_meas
        k = m.tick
        share_tick = self.share_tick
        peers = self.peer_js
        if not final:
            seen, tmask, dead = self.seen_tick, self.tripped_mask, self.dead
            for j in peers:
                if (share_tick[j] < k and seen[j] < k and not (tmask >> j) & 1
                        and j not in dead):
                    return  # lockstep: wait for this peer's share of tick k
        stale = []
        k_stale = k - self.config.stale_ticks
        for j in peers:
            t = share_tick[j]
            if t < k_stale or t < 0:
                stale.append(j)
        if stale:
            self.counters["stale_terms"] += len(stale)
        if stale != self.stale_now:
            self.stale_now = stale
            # report a change of the stale set at once (detection tick = k), not only at 2 Hz
            self.defer(self.publish_status, self.status_msg(k, self.epoch, stale_peers=list(stale),
                                                            text="stale change"))
        if self._prev_ctrl is not None:
            self._bumpless(m, stale)
        ctrl = self.ctrl
        xi = ctrl.v
        # u_i(k) (Eq:Controller, Eq:ControllerG; the term k_ij (s_i - s_j) of a stale peer is
        # dropped), then v_i(k+1) = v_i(k) + h (V_i - V_r,i) (forward Euler, Eq:error)
        u, ctrl.v = self.fast.step(m.V, m.I_t, xi, self.shares, stale)
        if self._lead is not None:  # the reference lead of the config in force (config_lead)
            f = self._lead_f(k)
            if f:
                u += f * self._lead[3]
                ctrl.v -= self.fast.h * self.fast.a_i * f * self._lead[2]
        if self._ff_left > 0:  # feed-forward of the bumpless transfer, ramping out (_bumpless)
            u += self._ff * (self._ff_left / self.transfer_ticks)
            self._ff_left -= 1
        c = P.Command(P.SCHEMA_VERSION, k, self.dg, u, xi, self.epoch, m.stamp, stale)
        cmd = P.encode(c)
        self.pub_cmd.put(cmd)
        self.last_cmd = cmd
        self.done_tick = k
        self.counters["commands"] += 1
        log_cmds = self._log_cmds
        log_cmds.append(c)
        # (50 shares and commands are ~3 kB: well below a zenoh batch, 64 KiB, which the
        # low-latency transport cannot fragment; LOG_MAX caps a long --log-every)
        if len(log_cmds) >= min(self.log_every, LOG_MAX):
            self.defer(self._put_log, self._take_log(False))

    def _take_log(self, final: bool) -> P.ControllerLog:
        """The ControllerLog of what was published since the last one (lock held)."""
        msg = P.ControllerLog(P.SCHEMA_VERSION, self.dg, self._log_seq, self._log_shares,
                              self._log_cmds, final)
        self._log_seq += 1
        self._log_shares, self._log_cmds = [], []
        return msg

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
                           "thread stacks follow; the last controller log is not sent")
            import faulthandler

            faulthandler.dump_traceback(all_threads=True)
            return
        try:
            msg = self._take_log(True)
        finally:
            self.lock.release()
        self._put_log(msg)

    def _bumpless(self, m, stale):
        """Bumpless transfer (docs/drills.md, "Switch of law").  At the switch u_i must not
        step (a changed I_t_ref alone can step u by tens of V), and the integrator must not
        be left away from the new equilibrium either (the new operating point has v_i = 0;
        an integrator offset decays only through the slow circulating-current modes).  So
        (transfer 'feedforward', the default) v_i is reset to 0 and the difference
        d = u_old - u_new(v = 0) is added to u_i as a feed-forward that ramps linearly to 0
        over `transfer_ticks` ticks; with transfer 'integrator' (the former behaviour) v_i
        absorbs d instead.  Measured offline (paper-loads proxy, same design): sharing
        spread 1 s after the re-design 3.4 % -> 0.9 %, voltage deviation at the switch
        unchanged (0.8 %)."""
        old, self._prev_ctrl = self._prev_ctrl, None
        i, law = self.dg, self.ctrl.law
        own = m.I_t / float(law.P_n[i])
        shares = np.array(self.shares, float)
        if stale:
            shares[stale] = own  # the term k_ij (s_i - s_j) of a stale peer is dropped
        sh_old = np.where(np.isfinite(shares), shares, own)  # a peer no longer heard: term dropped
        u_old = old.law.u_local(i, m.V, m.I_t, old.v, sh_old)
        pl, self._prev_lead = self._prev_lead, None
        if pl is not None:
            u_old += P.lead_factor(pl, m.tick) * pl[3]  # the old law with what is left of its lead
        u_new = law.u_local(i, m.V, m.I_t, self.ctrl.v, shares)
        k_v = law.u_local(i, m.V, m.I_t, self.ctrl.v + 1.0, shares) - u_new
        f = self._lead_f(m.tick)  # (may end a lead that has decayed: read it first)
        if f:
            u_new += f * self._lead[3]  # the new law with its lead in force
        if abs(k_v) > 1e-12 and math.isfinite(u_old) and math.isfinite(u_new):
            if self.transfer == "feedforward" and self.transfer_ticks > 0:
                u_new0 = u_new - k_v * self.ctrl.v  # the new law at v_i = 0 (u is affine in v_i)
                self.ctrl.v = 0.0
                self._ff, self._ff_left = u_old - u_new0, self.transfer_ticks
            else:
                self.ctrl.v = self.ctrl.v + (u_old - u_new) / k_v
            self.counters["bumpless"] += 1

    def _watchdog(self):
        """Lockstep: a tick whose peer shares do not come within peer_timeout is computed
        with the missing peers' terms dropped (by _await_peers, which this wakes)."""
        while not self.stop.is_set():
            time.sleep(0.02)  # peer_timeout is 0.5 s: a coarse watch is enough
            with self.lock:
                j = self._blocked_on
                late = (j is not None and time.monotonic() - self.wait_since > self.peer_timeout)
            if late:
                self._wake(j)
        with self.lock:
            j = self._blocked_on
        if j is not None:  # stopping: let a blocked wait end
            self._wake(j)

    def loop_once(self):
        if not self.lock.acquire(timeout=FINISH_LOCK_S):  # see finish(): the main loop stays live
            self.counters["status_lock_timeout"] += 1
            return
        try:
            msg = self.status_msg(self.done_tick, self.epoch, stale_peers=list(self.stale_now),
                                  values={"v": float(self.ctrl.v) if self.ctrl is not None else 0.0},
                                  text=",".join(str(j) for j in sorted(self.peer_subs)))
        finally:
            self.lock.release()
        self.publish_status(msg)


FINISH_LOCK_S = 2.0  # [s] the main thread's longest wait for the control lock (finish, status)
SHARE_RING = 64  # shares kept per peer between two looks of the control path (newest kept)
WAKE = b"dcmg/wake"  # attachment of the local sample that wakes a blocked wait (_wake)
LOG_MAX = 200  # commands per ControllerLog at most (~12 kB with their shares and stale lists)


class _LocalLaw:
    """DiscreteController(law, h, index=i).step of one DG in plain floats (the per-tick path;
    numpy on scalars costs ~15 us a tick).  The same arithmetic as HierarchicalLaw.u_local /
    dv_local (Eq:Controller, Eq:ControllerG, forward-Euler Eq:error); checked against
    DiscreteController.step on a probe when built.  Should they ever differ (a law this
    does not know), it steps through DiscreteController itself (`exact`)."""

    __slots__ = ("kV", "kI", "kv", "u_s", "V_r", "I_ref", "P_n", "a_i", "h", "w", "exact", "N", "i")

    def __init__(self, dc):
        law, i = dc.law, dc.index
        self.exact, self.N, self.i = None, law.N, i
        self.P_n = float(law.P_n[i])
        try:
            K = law.K0[i]
            self.kV, self.kI, self.kv = float(K[0]), float(K[1]), float(K[2])
            self.u_s, self.V_r = float(law.u_s[i]), float(law.V_r[i])
            self.I_ref = float(law.I_t_ref[i])
            a = np.asarray(law._a, float)  # 1 in service, 0 tripped (HierarchicalLaw.set_active)
            self.a_i, self.h = float(a[i]), float(dc.h)
            row = law.k[i] * a * a[i]
            self.w = [(int(j), float(row[j])) for j in np.nonzero(row)[0]]  # (j, k_ij) in order
            ok = self._check(dc)
        except (AttributeError, IndexError, TypeError, ValueError):
            ok = False
        if not ok:
            self.exact = dc
            log("controller", f"DG {i}: the float path does not match DiscreteController.step; "
                              "stepping it instead")

    def step(self, V: float, I_t: float, v: float, shares, skip=()) -> tuple[float, float]:
        """(u_i, v_i of the next tick); shares[j] = s_j; the peers in `skip` are dropped."""
        s_i = I_t / self.P_n
        if self.exact is not None:
            dc = self.exact
            sh = np.array([s_i if j in skip else x for j, x in enumerate(shares)], float)
            dc.v = v
            u = float(dc.step(V, I_t, sh))
            return u, dc.v
        u_g = 0.0
        for j, w in self.w:
            if j not in skip:
                u_g += w * (s_i - shares[j])
        u = self.u_s + self.kV * (V - self.V_r) + self.kI * (I_t - self.I_ref) + self.kv * v + u_g
        return u, v + self.h * ((V - self.V_r) * self.a_i)

    def _check(self, dc) -> bool:
        N = dc.law.N
        V, I_t, v = self.V_r * 1.003 + 0.01, self.I_ref * 0.97 + 0.1, 0.0123
        sh = [I_t / self.P_n * (1.0 + 0.01 * (j + 1)) for j in range(N)]
        v_saved = dc.v
        try:
            dc.v = v
            u_ref = float(dc.step(V, I_t, np.array(sh)))
            v_ref = float(dc.v)
        finally:
            dc.v = v_saved
        u, v1 = self.step(V, I_t, v, sh)
        return abs(u - u_ref) <= 1e-9 * max(1.0, abs(u_ref)) and abs(v1 - v_ref) <= 1e-12 * max(1.0, abs(v_ref))


def _block():
    import zenoh

    return zenoh.CongestionControl.BLOCK


def _args(p):
    common_args(p)
    p.add_argument("--dg", type=int, required=True, help="0-based DG index")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--peer-timeout", type=float, default=0.5,
                   help="lockstep: wait at most this long for a peer's share [s]")
    p.add_argument("--log-every", type=int, default=50,
                   help="commands per ControllerLog sample to the recorder")
    p.add_argument("--transfer", choices=["feedforward", "integrator"], default="feedforward",
                   help="bumpless transfer at a switch of law: integrator reset + ramped "
                        "feed-forward (default) or the integrator absorbs the step (docs/drills.md)")
    p.add_argument("--transfer-ticks", type=int, default=50,
                   help="ticks over which the transfer's feed-forward ramps to 0")
    add_rt_args(p)




def run(ns) -> int:
    """Run with parsed arguments (`dcmg controller` calls this)."""
    sc = scenario_from_args(ns)
    if ns.rt_priority and ns.mode != "realtime":
        raise SystemExit("dcmg controller: --rt-priority is for --mode realtime only")
    set_rt_priority(ns.rt_priority, f"controller/{ns.dg}")
    return Controller(sc, ns.dg, mode=ns.mode, **zenoh_kw(ns), peer_timeout=ns.peer_timeout,
                      log_every=ns.log_every, transfer=ns.transfer,
                      transfer_ticks=ns.transfer_ticks).run()


add_parser, main = service_cli('controller', 'the controller of one DG (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
