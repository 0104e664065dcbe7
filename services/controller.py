"""`dcmg controller --dg I`: the controller of one DG.

On every measurement of tick k it publishes its share s_i = I_ti/P_ni (tick k) at
once, then computes u_i with :class:`dcmg_model.simulate.DiscreteController`
(the same math as the offline sample-and-hold simulation, Eq:Controller,
Eq:ControllerG, forward-Euler Eq:error) from its own measurement and the shares
of the peers its config names, and publishes the command.

* lockstep: u_i of tick k uses the peers' shares of tick k; it waits for them
  (they come a hop behind the measurement) up to `--peer-timeout` seconds.
* realtime: u_i is computed as soon as the measurement arrives, with the newest
  share of every peer.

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

import math
import sys
import threading
import time

import numpy as np

from . import faults as F
from . import protocol as P
from . import security
from .runtime import Service, common_args, log, scenario_from_args, zenoh_kw, service_cli


class Controller(Service):
    role = "controller"

    def __init__(self, scenario, dg: int, mode: str = "lockstep", connect: str | None = None,
                 peer_timeout: float = 0.5, listen: str | None = None, mesh=(), mesh_size=None):
        super().__init__(scenario.grid.name, dg, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        grid = scenario.grid
        if not 0 <= dg < grid.N:
            raise ValueError(f"--dg {dg} outside 0..{grid.N - 1} of grid {grid.name!r}")
        self.grid = grid
        self.N = grid.N
        self.mode = mode
        self.peer_timeout = peer_timeout
        self.lock = threading.RLock()
        self.config: P.Config | None = None  # active
        self.pending: list[P.Config] = []  # received, not yet active (sorted by activation tick)
        self.ctrl = None  # DiscreteController
        self.peer_subs: dict[int, object] = {}  # j -> subscriber
        self.shares = np.full(self.N, np.nan)
        self.share_tick = np.full(self.N, -1, np.int64)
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
        self.seen_tick = np.full(self.N, -1, np.int64)
        self._prev_ctrl = None  # the law before a switch (bumpless transfer, _try_compute)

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

    def on_liveliness(self, sample):
        import zenoh

        try:
            j = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.dead.discard(j)
            else:
                self.dead.add(j)  # lockstep: do not wait for a peer that is gone
                self.counters["peer_left"] += 1
                if self.last_meas is not None and self.last_meas.tick > self.done_tick:
                    self._try_compute(final=False)

    # ------------------------------------------------------------ config
    def _peer_cb(self, j):
        counters = self.counters

        def on_share(sample):
            try:
                msg = P.decode(sample.payload.to_bytes(), P.Share)
                if msg.dg != j or not math.isfinite(msg.s):
                    raise P.ProtocolError(f"share on share/{j} names DG {msg.dg}, s = {msg.s!r}")
            except Exception:  # noqa: BLE001
                counters["malformed"] += 1
                counters["malformed.share"] += 1
                return
            counters[f"rx.share.{j}"] += 1
            with self.lock:  # one hold: a compute must not see seen_tick before the share
                if msg.tick > self.seen_tick[j]:
                    self.seen_tick[j] = msg.tick
                deliver = self.faults.on_share(j, msg.tick, msg)
                if not deliver:
                    counters[f"fault.share.{j}"] += 1
                    # lockstep: the removed share no longer holds up tick k
                    if self.last_meas is not None and self.last_meas.tick > self.done_tick:
                        self._try_compute(final=False)
                for m in deliver:
                    self.on_share(m)
        return on_share

    def _declare_peers(self, js):
        for j in js:
            with self.lock:
                if j in self.peer_subs:
                    continue
            sub = self.session.declare_subscriber(self.keys.share(j), self._peer_cb(j))
            with self.lock:
                if j in self.peer_subs:  # raced
                    sub.undeclare()
                else:
                    self.peer_subs[j] = sub
                    self.counters["subscribe"] += 1

    def _undeclare_peers(self, keep):
        with self.lock:
            drop = [j for j in self.peer_subs if j not in keep]
            subs = [self.peer_subs.pop(j) for j in drop]
            for j in drop:
                self.shares[j] = np.nan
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
        for f in ("V_r", "u_s", "I_t_ref", "P_n", "period"):
            if not math.isfinite(getattr(msg, f)):
                raise P.ProtocolError(f"config {f} = {getattr(msg, f)!r} is not finite")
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
            self._declare_peers(js)
            self._ack(msg, False, self.done_tick)
            self.prepared.set()

        self.defer(prepare)
        self.counters["configs"] += 1

    def _make_law(self, cfg: P.Config):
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
        active = np.array([not (self.tripped_mask >> j) & 1 for j in range(N)], bool)
        if not active.all():
            law.set_active(active)
        v0 = self.ctrl.v if self.ctrl is not None else (cfg.v0 or 0.0)
        return DiscreteController(law, cfg.period, index=i, v0=v0)

    def _activate_due(self, tick: int):
        """Switch to every pending config whose activation tick is <= tick (lock held); a
        controller (re)started mid-run takes the config in force at once."""
        switched = None
        while self.pending and (self.pending[0].activation_tick <= tick or self.config is None):
            cfg = self.pending.pop(0)
            if self.ctrl is not None and self._prev_ctrl is None:
                self._prev_ctrl = self.ctrl  # bumpless transfer at the next command
            self.ctrl = self._make_law(cfg)
            self.config = cfg
            self.epoch = cfg.epoch
            switched = cfg
            if cfg.activation_tick < tick:
                self.counters["late_switch"] += 1
        if switched is not None:
            keep = {p.j for p in switched.peers}
            self.defer(self._undeclare_peers, keep)
            self.defer(self._ack, switched, True, tick)
            self.counters["switches"] += 1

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
            for held in self.faults.due(msg.tick):  # delayed shares now due (faults.py)
                self.on_share(held)
            self._activate_due(msg.tick)
            if msg.tripped_mask != self.tripped_mask:
                self.tripped_mask = msg.tripped_mask
                active = np.array([not (msg.tripped_mask >> j) & 1 for j in range(self.N)], bool)
                self.ctrl.law.set_active(active)
            self.last_meas = msg
            P_n = float(self.ctrl.law.P_n[self.dg])
            share = P.encode(P.Share(P.SCHEMA_VERSION, msg.tick, self.dg, msg.I_t / P_n, self.epoch))
            self.last_share = share
            self.pub_share.put(share)
            self.wait_since = time.monotonic()
            self._try_compute(final=self.mode == "realtime")

    def on_share(self, msg: P.Share):
        with self.lock:
            j = msg.dg
            if msg.tick < self.share_tick[j]:
                self.counters["old_shares"] += 1
                return
            self.shares[j] = msg.s
            self.share_tick[j] = msg.tick
            if self.last_meas is not None and self.last_meas.tick > self.done_tick:
                self._try_compute(final=False)

    def _try_compute(self, final: bool):
        """Compute u for the measurement held if the peers' shares are in (lock held).
        final: compute now with what is there, dropping stale peers."""
        m = self.last_meas
        k = m.tick
        cfg = self.config
        if not final:
            for p in cfg.peers:
                if (max(self.share_tick[p.j], self.seen_tick[p.j]) < k and not (self.tripped_mask >> p.j) & 1
                        and p.j not in self.dead):
                    return  # lockstep: wait for this peer's share of tick k
        stale = []
        shares = self.shares
        for p in cfg.peers:
            if self.share_tick[p.j] < k - cfg.stale_ticks or self.share_tick[p.j] < 0:
                stale.append(p.j)
        if stale:
            shares = shares.copy()
            own = m.I_t / float(self.ctrl.law.P_n[self.dg])
            shares[stale] = own  # the term k_ij (s_i - s_j) of a stale peer is dropped
            self.counters["stale_terms"] += len(stale)
        if stale != self.stale_now:
            self.stale_now = stale
            # report a change of the stale set at once (detection tick = k), not only at 2 Hz
            self.defer(self.publish_status, self.status_msg(k, self.epoch, stale_peers=list(stale),
                                                            text="stale change"))
        if self._prev_ctrl is not None:
            # bumpless transfer (docs/drills.md): at the switch the integrator v_i is
            # re-initialised so that the new law's u_i equals the old law's for this same
            # measurement; the new reference is then reached through the closed loop
            # instead of as a step of u (a changed I_t_ref alone can step u by tens of V)
            old, self._prev_ctrl = self._prev_ctrl, None
            i, law = self.dg, self.ctrl.law
            sh_old = np.where(np.isfinite(shares), shares, m.I_t / float(law.P_n[i]))  # a peer
            u_old = old.law.u_local(i, m.V, m.I_t, old.v, sh_old)  # no longer heard: term dropped
            u_new = law.u_local(i, m.V, m.I_t, self.ctrl.v, shares)
            k_v = law.u_local(i, m.V, m.I_t, self.ctrl.v + 1.0, shares) - u_new
            if abs(k_v) > 1e-12 and math.isfinite(u_old) and math.isfinite(u_new):
                self.ctrl.v = self.ctrl.v + (u_old - u_new) / k_v
                self.counters["bumpless"] += 1
        xi = self.ctrl.v
        u = self.ctrl.step(m.V, m.I_t, shares)
        cmd = P.encode(P.Command(P.SCHEMA_VERSION, k, self.dg, float(u), float(xi), self.epoch,
                                 m.stamp, stale))
        self.pub_cmd.put(cmd)
        self.last_cmd = cmd
        self.done_tick = k
        self.counters["commands"] += 1

    def _watchdog(self):
        """Lockstep: a tick whose peer shares do not come within peer_timeout is computed
        with the stale peers' terms dropped."""
        while not self.stop.is_set():
            time.sleep(0.005)
            with self.lock:
                m = self.last_meas
                if m is None or m.tick <= self.done_tick:
                    continue
                if time.monotonic() - self.wait_since > self.peer_timeout:
                    self.counters["peer_timeouts"] += 1
                    self._try_compute(final=True)

    def loop_once(self):
        with self.lock:
            msg = self.status_msg(self.done_tick, self.epoch, stale_peers=list(self.stale_now),
                                  values={"v": float(self.ctrl.v) if self.ctrl is not None else 0.0},
                                  text=",".join(str(j) for j in sorted(self.peer_subs)))
        self.publish_status(msg)


def _block():
    import zenoh

    return zenoh.CongestionControl.BLOCK


def _args(p):
    common_args(p)
    p.add_argument("--dg", type=int, required=True, help="0-based DG index")
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--peer-timeout", type=float, default=0.5,
                   help="lockstep: wait at most this long for a peer's share [s]")




def run(ns) -> int:
    """Run with parsed arguments (`dcmg controller` calls this)."""
    sc = scenario_from_args(ns)
    return Controller(sc, ns.dg, mode=ns.mode, **zenoh_kw(ns), peer_timeout=ns.peer_timeout).run()


add_parser, main = service_cli('controller', 'the controller of one DG (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
