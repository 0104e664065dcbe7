"""The law path of a controller (services/controller.py): the configs from the manager up
to the law in force, the switch at the activation tick with its bumpless transfer, the
tripped DGs, and the law's state - the integrator v_i and the secondary state delta_i
(dcmg_model.local_law, Eq:secondary).

State across a switch of law: v_i follows the bumpless transfer (LocalLaw.bumpless);
delta_i is kept (the new law is evaluated with it): the manager's new references
pre-position, delta keeps correcting what they miss, and since every DG switches at the
same activation tick, sum delta is unchanged (docs/theory.md "Secondary layer").  A first
config with v0 = None starts bumplessly from the first measurement: v_i such that
u_i = V_i + R_t,i I_ti, the filter's equilibrium command (dI_t/dt = 0); a config's delta0
(None: 0) is the secondary state a controller (re)starts with, and a config with delta_reset
(the manager's epoch of a split or a merge of islands) restarts delta_i at 0 at its
activation tick (every DG of the epoch at the same tick: the sum over each new island is 0).
"""

from __future__ import annotations

import math

import msgspec

from dcmg_model.local_law import LawError, LocalLaw

from . import protocol as P
from . import security
from .runtime import log

NEVER = 1 << 62  # a tick that never comes (ConfigIntake.settle_at without a transient)
JOIN_HOLD_S = 0.5  # [s] a DG whose breaker has just closed stays out of the secondary sums this long


class ConfigIntake:
    """The configs from the manager up to the law in force: checks, the authenticity guard,
    the pending configs (sorted by activation tick), the switch at the activation tick, the
    bumpless transfer at the first command after it, the tripped DGs, and the law's state:
    the integrator v_i and the secondary state delta_i (see the module doc).  R_t [ohm] is
    the DG's filter resistance (the bumpless start).  Called with the controller's lock held
    (check: without)."""

    def __init__(self, dg: int, N: int, P_n: float, transfer: str, transfer_ticks: int, counters,
                 name: str, R_t: float = 0.0):
        if transfer not in ("feedforward", "integrator"):
            raise ValueError(f"transfer = {transfer!r}: expected 'feedforward' or 'integrator'")
        if not 0 <= int(transfer_ticks) <= 100000:
            raise ValueError(f"transfer_ticks = {transfer_ticks!r}: expected 0..100000 ticks")
        if not (math.isfinite(R_t) and R_t >= 0.0):
            raise ValueError(f"R_t = {R_t!r} ohm: expected a finite resistance >= 0")
        self.dg, self.N, self.P_n, self.counters, self.name = dg, N, P_n, counters, name
        self.R_t = float(R_t)
        self.transfer, self.transfer_ticks = transfer, int(transfer_ticks)
        # config authenticity (services/security.py): only the manager's identity, an epoch
        # newer than the last accepted one and, when a key is configured, a valid HMAC tag
        self.guard = security.ConfigGuard(security.expected_manager(), security.load_key(), dg=dg)
        self.config: P.Config | None = None  # in force
        self.pending: list[P.Config] = []  # received, not yet in force
        self.epoch = 0
        self.base: LocalLaw | None = None  # config.law, with the Transfer of its switch
        self.law: LocalLaw | None = None  # the law stepped: base less tripped peers, own DG in/out
        self.v = 0.0  # [V s] the integrator state v_i of the next command
        self.delta = 0.0  # [V] the secondary state delta_i of the next command (Eq:secondary)
        self.starting = False  # the first config had no v0: v_i from the first measurement
        self.tmask = 0  # tripped DGs (bit j)
        self.prev: tuple[LocalLaw, int] | None = None  # (base, stale_ticks) before a switch
        self.settle_at = NEVER  # the tick to look whether the lead / transfer are over
        # DGs whose breaker closed less than JOIN_HOLD_S ago (j -> the tick their hold ends):
        # out of the secondary sums (their current is not up yet, a share of ~0 would drive
        # every delta on their links), this DG's own delta frozen while it is one of them
        self.join_hold: dict[int, int] = {}
        self.hold_end = NEVER  # the first tick at which a hold ends (refresh)
        self.converter = False  # the converter execution (services/controller.py sets it)

    def check(self, msg: P.Config) -> None:
        """ProtocolError naming the field of a config that is not a valid law of this DG."""
        if msg.dg != self.dg:
            raise P.ProtocolError(f"config for DG {msg.dg} on the key of DG {self.dg}")
        msg.check(self.N)
        if abs(msg.law.P_n - self.P_n) > 1e-9 * max(1.0, abs(self.P_n)):
            raise P.ProtocolError(f"config law P_n = {msg.law.P_n} differs from the grid's {self.P_n}")

    def offer(self, msg: P.Config) -> bool:
        """Take a checked config as pending unless a duplicate, stale or not authentic.
        Configs are ordered by (term, epoch): a config of a newer term (a standby manager
        that took over) drops the pending ones of older terms, so that no switch to a config
        of a manager that lost the lease happens."""
        order = (msg.term, msg.epoch)
        known = {(c.term, c.epoch) for c in self.pending} | ({(self.config.term, self.config.epoch)}
                                                             if self.config else set())
        if order in known or (self.config is not None and order < (self.config.term, self.config.epoch)):
            self.counters["config_duplicates"] += 1
            return False
        ok, why = self.guard.accept(msg)
        if not ok:
            self.counters["config_rejected"] += 1
            log(self.name, f"config epoch {msg.epoch} from {msg.manager!r} rejected: {why}")
            return False
        old = [c for c in self.pending if c.term < msg.term]
        if old:
            self.pending = [c for c in self.pending if c.term >= msg.term]
            self.counters["config_dropped_old_term"] += len(old)
        self.pending.append(msg)
        self.pending.sort(key=lambda c: (c.activation_tick, c.epoch))
        return True

    def activate_due(self, tick: int) -> P.Config | None:
        """Switch to every pending config whose activation tick is <= tick; a controller
        (re)started mid-run takes the config in force at once.  The last one switched to."""
        switched = None
        while self.pending and (self.pending[0].activation_tick <= tick or self.config is None):
            cfg = self.pending.pop(0)
            if self.config is None:
                self.v = cfg.v0 if cfg.v0 is not None else 0.0
                # the converter execution: always from the converter's present command (its
                # integrator has a state of its own, reported in the measurement)
                self.starting = cfg.v0 is None or self.converter
                self.delta = cfg.delta0 if cfg.delta0 is not None else 0.0
            elif self.prev is None:  # bumpless transfer at the next command, from this law
                self.prev = (self.base, self.config.stale_ticks)
            if cfg.delta_reset and self.config is not None:  # the islands changed: each island's sum 0
                self.delta = 0.0
                self.counters["delta_reset"] += 1
            self.config, self.epoch = cfg, cfg.epoch
            self._put(cfg.law)
            switched = cfg
            if cfg.activation_tick < tick:
                self.counters["late_switch"] += 1
        if switched is not None:
            self.counters["switches"] += 1
        return switched

    def in_force(self, base: LocalLaw) -> LocalLaw:
        """`base` less the links to tripped peers, out of service if this DG is tripped, less
        the secondary links to DGs that have just joined (join_hold)."""
        m = self.tmask
        law = base.without([j for j in base.peer_js() if (m >> j) & 1]) if m else base
        if self.join_hold:
            law = law.without_sec(self.join_hold)
        return law.in_service(not (m >> self.dg) & 1)

    def _put(self, base: LocalLaw) -> None:
        self.base, self.law = base, self.in_force(base)
        end = base.transient_end()
        self.settle_at = NEVER if end is None else end

    def set_tripped(self, mask: int, tick: int = 0) -> None:
        """The breaker states of this tick (bit j: DG j tripped).  A DG whose breaker closed
        (its bit cleared) is held out of the secondary sums for JOIN_HOLD_S."""
        closed = self.tmask & ~mask
        self.tmask = mask
        if closed and self.base is not None:
            end = tick + max(1, int(round(JOIN_HOLD_S / self.base.h)))
            for j in range(self.N):
                if (closed >> j) & 1:
                    self.join_hold[j] = end
            self.hold_end = min(self.join_hold.values())
        if self.base is not None:
            self.law = self.in_force(self.base)

    def refresh(self, tick: int) -> None:
        """End the join holds that are over at `tick` (called when tick >= hold_end)."""
        self.join_hold = {j: t for j, t in self.join_hold.items() if t > tick}
        self.hold_end = min(self.join_hold.values()) if self.join_hold else NEVER
        if self.base is not None:
            self.law = self.in_force(self.base)

    def settle(self, tick: int) -> None:
        """Drop the lead / transfer that are over (the plain law's cost from here on)."""
        base = self.base.settle(tick)
        if base is self.base:
            self.settle_at = tick + 1  # not over yet (f is checked, not assumed)
        else:
            self._put(base)

    def start(self, m: P.Measurement, shares, stale) -> None:
        """The bumpless start of a first config without v0, at its first measurement: v_i
        such that u_i = V_i + R_t I_ti, the command that holds the filter current (L_t
        dI_t/dt = u - V - R_t I_t = 0), with delta_i as it is; in the converter execution
        such that u_i is the converter's present command (Measurement.u_now: the converter
        kept running on its set-point while no controller was there).  v_i stays as it is
        when k_v = 0."""
        self.starting = False
        target = m.u_now if m.u_now is not None else m.V + self.R_t * m.I_t
        try:
            self.v = self.law.v_for(target, m.V, m.I_t, shares, stale, m.tick, self.delta)
        except LawError:
            return
        self.counters["bumpless_start"] += 1

    def bumpless(self, m: P.Measurement, shares, share_tick, stale) -> None:
        """Bumpless transfer (docs/drills.md, "Switch of law") at the first command after a
        switch: the new law matches u_old, the old law's command of this tick (with what is
        left of its lead and transfer), by LocalLaw.bumpless: 'feedforward' (v_i = 0, d =
        u_old - u_new(v = 0) ramped out over `transfer_ticks`; measured offline: sharing
        spread 1 s after a re-design 3.4 % -> 0.9 %) or 'integrator' (v_i absorbs d)."""
        (old_base, old_stale), self.prev = self.prev, None
        k, V, I_t = m.tick, m.V, m.I_t
        old = self.in_force(old_base)
        skip = [j for j in old.peer_js() if share_tick[j] < k - old_stale or share_tick[j] < 0]
        u_old = old.u(V, I_t, self.v, shares, skip, k, self.delta)
        new = self.law
        if new.K0[2] == 0.0 or not math.isfinite(u_old):
            return  # no integrator to match u_old with (k_v = 0), or no old command
        try:
            law, v = new.bumpless(u_old, V, I_t, self.v, shares, stale, k, ticks=self.transfer_ticks,
                                  how=self.transfer, delta=self.delta)
        except LawError:  # no finite integrator state matches u_old: no transfer
            return
        if self.transfer == "feedforward" and self.transfer_ticks > 0 and law.transfer is None:
            return  # d not finite
        self.v = v
        self._put(msgspec.structs.replace(self.base, transfer=law.transfer))
        self.counters["bumpless"] += 1
