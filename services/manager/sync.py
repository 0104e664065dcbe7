"""The manager's synchronism check of a reclose (docs/theory.md "Islands", docs/protocol.md
"Reclose").  No Zenoh, no threads: ManagerCore calls it with each telemetry sample (its
worker thread) and publishes what it returns.

What is modelled.  The plant's line breaker carries a synchronism interlock: a close whose
ends are in different islands is held (Telemetry.reclose) until the manager's Permit.  The
manager measures both end voltages (the 100 ms means, an exponential mean with
tau = SYNC_TAU of the telemetry's readings), and

* grants at once when one end's island is de-energised (Telemetry.dead: a dead-bus close,
  no voltage to match);
* grants when |V_from - V_to| <= limit (ManagerOptions.sync_dv x V_ref) has held for
  sync_hold_s of plant time;
* else brings the voltages together: the island with the smaller rating (sum of P_n) gets
  the operating point with its end at the other end's measured voltage (the fixed-node
  point of its curve of balanced points, dcmg_model.equilibrium.operating_point V_fix),
  published as an epoch of its own; after SETTLE_S a residual mismatch re-targets by the
  measured residual (at most MAX_SYNC epochs);
* refuses (Permit grant = False, reported in the status and in manager.json) when the
  check has not held within sync_timeout_s of the request.

A granted permit that the plant has not carried out (the request still shows after
RESEND_S) is sent again.  The request ends when the telemetry shows the line closed, or
the request gone.
"""

from __future__ import annotations

import math

import numpy as np

from .. import protocol as P
from .. import records as R

SYNC_TAU = 0.05  # [s] the mean of the end voltages (about a 100 ms window)
SETTLE_S = 0.5  # [s] after a synchronising epoch is asked, before its residual is corrected
MAX_SYNC = 3  # synchronising epochs per request
RESEND_S = 0.2  # [s] a permit not carried out is sent again after this


class _Req:
    def __init__(self, line: int, tick: int, rec: R.SyncRecord):
        self.line, self.t0, self.rec = line, tick, rec
        self.ok_since: int | None = None  # first tick of the current run of |dV| <= limit
        self.asked: int | None = None  # tick of the last synchronising epoch asked
        self.node: int | None = None  # the moved island's end DG
        self.other: int | None = None  # the other end
        self.target: float | None = None  # [V]
        self.sent: int | None = None  # tick a grant was sent


class SyncCheck:
    """The reclose requests and what to do about them (see the module doc)."""

    def __init__(self, grid, h: float, dv: float, hold_s: float, timeout_s: float, manager: str = "manager"):
        for name, v in (("sync_dv", dv), ("sync_hold_s", hold_s), ("sync_timeout_s", timeout_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} = {v!r}: expected a positive number")
        self.grid, self.h = grid, float(h)
        self.limit = float(dv) * grid.V_ref  # [V]
        self.hold = max(1, int(round(hold_s / h)))  # [ticks]
        self.timeout = max(1, int(round(timeout_s / h)))
        self.manager = manager
        self.ends = grid.endpoints()
        self.P_n = np.array([d.P_n for d in grid.dgs], float)
        self.V = None  # [V] the mean readings per DG
        self._tick = -1
        self.reqs: dict[int, _Req] = {}
        self.done: list[R.SyncRecord] = []

    # ------------------------------------------------------------ measurements
    def _mean(self, tick: int, V) -> None:
        V = np.asarray(V, float)
        if self.V is None or tick <= self._tick:
            self.V = V.copy()
        else:
            a = 1.0 - math.exp(-(tick - self._tick) * self.h / SYNC_TAU)
            self.V += a * (V - self.V)
        self._tick = tick

    def fix(self) -> dict[int, float]:
        """{DG: V [V]} the operating point must keep while a request is being synchronised."""
        return {r.node: r.target for r in self.reqs.values() if r.target is not None}

    # ------------------------------------------------------------ one sample
    def observe(self, tick: int, V, closed, reclose, dead) -> tuple[list[P.Permit], list[tuple[int, str]]]:
        """One telemetry sample: (permits to send, [(line, reason)] synchronising epochs to
        publish: the design in force at the point with fix())."""
        from dcmg_model.islands import labels

        self._mean(tick, V)
        permits, syncs = [], []
        pending = {l for l, r in enumerate(reclose or []) if r}
        for l in [l for l in self.reqs if l not in pending or closed[l]]:
            self._end(self.reqs.pop(l), tick, closed[l])
        if not pending:
            return permits, syncs
        lab = labels(self.grid, closed)
        for l in sorted(pending):
            if closed[l]:
                continue
            a, b = self.ends[l]
            r = self.reqs.get(l)
            if r is None:
                r = self.reqs[l] = _Req(l, tick, R.SyncRecord(line=self.grid.lines[l].name, requested_tick=tick,
                                                              limit=self.limit))
            if r.sent is not None:  # answered: sent again if the plant still holds the request
                if tick - r.sent >= RESEND_S / self.h:
                    permits.append(self._permit(r, tick, bool(r.rec.grant), r.rec.dV, r.rec.how))
                    r.sent = tick
                continue
            dead_ = list(dead or [])
            if dead_ and (dead_[a] or dead_[b]):
                side = a if dead_[a] else b
                names = "{" + ", ".join(self.grid.dgs[i].name for i in np.nonzero(lab == lab[side])[0]) + "}"
                permits.append(self._grant(r, tick, None, f"dead-bus close: island {names} is de-energised"))
                continue
            dV = abs(float(self.V[a] - self.V[b]))
            if dV <= self.limit:
                r.ok_since = tick if r.ok_since is None else r.ok_since
                if tick - r.ok_since >= self.hold:
                    how = "synchronised" if r.rec.sync_epochs else "in sync"
                    permits.append(self._grant(r, tick, dV, f"{how}: |dV| = {dV:.3f} V <= {self.limit:.3f} V "
                                                            f"for {self.hold * self.h:.2f} s"))
                continue
            r.ok_since = None
            if tick - r.t0 >= self.timeout:
                permits.append(self._refuse(r, tick, dV))
                continue
            settle = SETTLE_S / self.h if r.asked is not None else self.hold
            since = tick - (r.asked if r.asked is not None else r.t0)
            if since >= settle and r.rec.sync_epochs < MAX_SYNC:
                self._retarget(r, lab, a, b)
                r.asked = tick
                r.rec.sync_epochs += 1
                syncs.append((l, f"synchronism check of line {r.rec.line}: V at {self.grid.dgs[r.node].name} "
                                 f"to {r.target:.3f} V (|dV| = {dV:.3f} V > {self.limit:.3f} V)"))
        return permits, syncs

    def _retarget(self, r: _Req, lab, a: int, b: int) -> None:
        """The moved island (smaller rating) and its end's target: the other end's mean voltage
        at first, then corrected by the measured residual."""
        if r.node is None:
            ia, ib = lab == lab[a], lab == lab[b]
            r.node, r.other = (a, b) if self.P_n[ia].sum() < self.P_n[ib].sum() else (b, a)
            r.rec.moved = [int(i) for i in np.nonzero(lab == lab[r.node])[0]]
            r.target = float(self.V[r.other])
        else:
            r.target = float(r.target + (self.V[r.other] - self.V[r.node]))
        r.rec.target = r.target

    def _permit(self, r: _Req, tick: int, grant: bool, dV, reason: str) -> P.Permit:
        return P.Permit(P.SCHEMA_VERSION, r.line, grant, tick, math.nan if dV is None else float(dV), reason,
                        self.manager)

    def _grant(self, r: _Req, tick: int, dV, how: str) -> P.Permit:
        r.rec.answered_tick, r.rec.grant, r.rec.dV, r.rec.how = tick, True, dV, how
        r.sent = tick
        return self._permit(r, tick, True, dV, how)

    def _refuse(self, r: _Req, tick: int, dV: float) -> P.Permit:
        why = (f"|dV| = {dV:.3f} V > {self.limit:.3f} V after {(tick - r.t0) * self.h:.2f} s "
               f"({r.rec.sync_epochs} synchronising epochs)")
        r.rec.answered_tick, r.rec.grant, r.rec.dV, r.rec.how = tick, False, dV, why
        r.sent = tick
        return self._permit(r, tick, False, dV, why)

    def _end(self, r: _Req, tick: int, closed: bool) -> None:
        if r.rec.grant is None:
            r.rec.how = r.rec.how or ("closed without a permit" if closed else "request withdrawn")
        self.done.append(r.rec)

    def records(self) -> list[R.SyncRecord]:
        return list(self.done) + [r.rec for r in self.reqs.values()]
