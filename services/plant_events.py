"""What changes the plant between ticks apart from the commands: its events (the
scenario's timeline, live EventMsg samples, ramps, leaving DGs) and the config epochs
whose activation tick waits for the controllers' acknowledgements (lockstep).

Neither class locks: the plant calls them with its lock held."""

from __future__ import annotations

import math

from . import protocol as P


SHED_V = 0.05  # the resistive part of a dead bus's load is shed below this fraction of V_ref
PRECHARGE_I = 0.05  # the pre-charge current at most this fraction of the smallest DG's rated current
BYPASS_DV = 0.01  # the pre-charge resistor is bypassed once |dV| across it is below this fraction of V_ref
PRECHARGE_TAUS = 10.0  # ... or, at the latest, after this many time constants R_pc C
PICKUP_S = 0.3  # [s] a shed load waits this long with its bus in the voltage window
PICKUP_RAMP_S = 0.2  # [s] ... and comes back over this ramp


class PlantEvents:
    """The plant's event queue.

    * the scenario's events apply at the first tick at or after their time (as offline);
    * a live EventMsg (events key) applies at its `at_tick`, else at the next tick;
    * a ramped load event is expanded when it starts, from the loads then in force, into
      one step per tick (the same staircase as offline, dcmg_model.model.expand_ramps),
      live ramps included;
    * a leaving DG (DGLeaveEvent) has its breaker opened (a DGTripEvent) once its current
      is below I_open or at its timeout, whichever comes first;
    * a line close whose ends are in different islands (a reclose that merges two islands,
      docs/theory.md "Islands") is held by the breaker's synchronism interlock (`reclose`,
      published in the Telemetry) until the manager's Permit: granted, the line closes at
      the next tick (the true |dV| at the close is recorded in `recloses`); refused, the
      request is dropped and reported.  A later open of that line drops the request too;
    * every change of the de-energised islands (no DG breaker closed) is an event of its
      own in the trace ("island {...} de-energised", "re-energised");
    * load shedding and pickup (docs/theory.md "Islands"): when an island is de-energised
      its converter loads (I and P parts) drop out at once (undervoltage lockout) and the
      resistive part once its bus is below SHED_V of V_ref (the feeder's undervoltage
      relay); a dead-bus close energises the island through the breaker's pre-charge
      resistor R_pc (the larger of 2 sqrt(L_l / C_island), a critically damped charge, and
      V_ref / (PRECHARGE_I x the smallest DG's rated current): the energising current is a
      small load step for the live end), bypassed once |dV| across the line is below
      BYPASS_DV of V_ref (at the latest after PRECHARGE_TAUS time constants R_pc C_island);
      a shed load is picked up again once its bus has been within the voltage window for
      PICKUP_S, over a ramp of PICKUP_RAMP_S (a soft start), to the values it had.
    """

    def __init__(self, grid, h: float, counters):
        self.grid = grid
        self.ends = grid.endpoints()  # (from, to) DG indices per line
        self.h = h
        self.counters = counters
        self.pending: list[P.EventMsg] = []  # live events not yet applied
        self.timeline: dict[int, list] = {}  # tick -> the scenario's events (and ramp steps)
        self.leave: dict[int, tuple[int, float]] = {}  # leaving DG -> (tick its breaker opens at the latest, I_open)
        self.applied: list[str] = []  # "t=...s: <description>" of every event applied
        self.reclose: dict[int, int] = {}  # line held by the synchronism interlock -> tick requested
        self.permits: list[P.Permit] = []  # the manager's answers, not yet applied
        self.recloses: list[dict] = []  # every answered request: line, ticks, grant, dV measured / true
        self.dead = [False] * grid.N  # per DG: its island is de-energised (the last events')
        self._granted: set[int] = set()  # lines whose close a Permit of this tick lets through
        self.shed: dict[int, dict] = {}  # DG (PCC) -> its shed load {Y, I, P}, whether Y is still on, pickup clock
        self.precharge: dict[int, int] = {}  # line energising a dead bus -> tick its pre-charge resistor is bypassed

    def check_live(self, msg: P.EventMsg) -> None:
        """Raise (GridError naming the field) for a live event the plant cannot apply."""
        from dcmg_model.model import PlantState, apply_event
        from dcmg_model.schema import DGLeaveEvent, LoadEvent, check_leave, check_ramp

        e = msg.event
        if isinstance(e, LoadEvent):
            check_ramp(e, live=True)
        elif isinstance(e, DGLeaveEvent):
            check_leave(self.grid, e)
        apply_event(self.grid, PlantState.nominal(self.grid), msg.event)  # validates (raises)

    def load_scenario(self, scenario, T: float, n_steps: int) -> None:
        """The scenario's events within [0, T] at their ticks (ramps expanded when they start)."""
        from dcmg_model.simulate import _event_groups

        h = self.h
        for t, evs in _event_groups(scenario, h, expand=False):
            if t > T + 1e-12:
                continue  # beyond a shortened run
            k = min(n_steps, int(math.ceil(t / h - 1e-9)))
            self.timeline.setdefault(k, []).extend(evs)

    def apply(self, k: int, state, xp) -> list[str] | None:
        """Apply the events of tick k to `state` (the plant state xp decides when a leaving
        DG's breaker opens): their descriptions, or None when no event is due at k."""
        from dcmg_model.model import apply_event, ramp_steps
        from dcmg_model.schema import DGLeaveEvent, DGTripEvent, LineEvent, LoadEvent

        if (not self.pending and k not in self.timeline and not self.leave and not self.permits
                and not self.shed and not self.precharge):
            return None
        N, h, grid = self.grid.N, self.h, self.grid
        evs = list(self.timeline.get(k, []))
        for i, (deadline, I_open) in list(self.leave.items()):  # a leaving DG's breaker (DGLeaveEvent)
            if abs(xp[N + i]) < I_open or k >= deadline:
                del self.leave[i]
                evs.append(DGTripEvent(t=k * h, dg=i))
                self.counters["leave_opened_at_timeout" if k >= deadline else "leave_opened_shed"] += 1
        if self.pending:
            live_ev = [m for m in self.pending if m.at_tick is None or m.at_tick <= k]
            self.pending = [m for m in self.pending if m not in live_ev]
            evs += [m.event for m in live_ev]
        descr = self._answers(k, state, xp, evs) + self._supply(k, state, xp)
        if not evs and not descr:
            return None
        for e in evs:
            if isinstance(e, LineEvent) and self._interlocked(k, state, e, descr):
                continue
            if isinstance(e, LoadEvent) and e.ramp > 0:  # a live ramp: its staircase from now
                steps = ramp_steps(grid, state, e, h)  # step h: one per tick
                e = steps[0]
                for j, s in enumerate(steps[1:], start=1):
                    self.timeline.setdefault(k + j, []).append(s)
            d = apply_event(grid, state, e)
            if isinstance(e, DGLeaveEvent) and state.leaving[grid.dg_index(e.dg)]:
                self.leave[grid.dg_index(e.dg)] = (k + max(1, int(math.ceil(e.timeout / h - 1e-9))),
                                                   float(e.I_open))
            elif isinstance(e, DGTripEvent):
                self.leave.pop(grid.dg_index(e.dg), None)
            if d:
                descr.append(d)
        descr += self._islands(state)
        self.applied += [f"t={k * h:.4f}s: {d}" for d in descr]
        self.counters["events_applied"] += len(descr)
        return descr

    # ------------------------------------------------------------ islands and reclose
    def _interlocked(self, k: int, state, e, descr: list) -> bool:
        """Whether the line event e is held by (or drops a request of) the synchronism
        interlock: a close of an open line whose ends are in different islands is held."""
        from dcmg_model.islands import labels

        l = self.grid.line_index(e.line)
        name = self.grid.lines[l].name
        if not e.closed:
            if self.reclose.pop(l, None) is not None:
                descr.append(f"line {name}: the held close request dropped (opened)")
            return False
        if state.closed[l] or l in self._granted:
            return False
        a, b = self.ends[l]
        lab = labels(self.grid, state.closed)
        if lab[a] == lab[b]:
            return False  # both ends in one island: an ordinary close
        if l not in self.reclose:
            self.reclose[l] = k
            self.counters["reclose_held"] += 1
            descr.append(f"line {name} close requested: held by the synchronism interlock until the "
                         "manager's permit (its ends are in different islands)")
        return True

    def _answers(self, k: int, state, xp, evs: list) -> list[str]:
        """The manager's Permits for held closes: a grant adds the close to `evs` (applied
        with the tick's events) and records the true |dV| now; a refusal drops the request."""
        from dcmg_model.schema import LineEvent

        out = []
        self._granted = set()
        permits, self.permits = self.permits, []
        for p in permits:
            if p.line not in self.reclose:
                self.counters["permit_unexpected"] += 1
                continue
            t_req = self.reclose.pop(p.line)
            ln = self.grid.lines[p.line]
            a, b = self.ends[p.line]
            dV = abs(float(xp[a]) - float(xp[b]))
            rec = {"line": ln.name, "requested_tick": t_req, "answered_tick": k, "grant": bool(p.grant),
                   "dV_measured": None if math.isnan(p.dV) else float(p.dV), "dV_true": dV,
                   "V_ref": float(self.grid.V_ref), "reason": p.reason}
            self.recloses.append(rec)
            if p.grant:
                self.counters["reclose_granted"] += 1
                evs.append(LineEvent(t=k * self.h, line=p.line, closed=True))
                self._granted.add(p.line)
                dead_end = a if self.dead[a] else (b if self.dead[b] else None)
                if dead_end is not None:  # a dead-bus close: through the pre-charge resistor
                    rec["precharge_ohm"] = self._precharge(k, state, p.line, dead_end)
                out.append(f"line {ln.name} close permitted by the synchronism check ({p.reason}): |dV| = "
                           f"{dV:.4f} V true at the close")
            else:
                self.counters["reclose_refused"] += 1
                out.append(f"line {ln.name} close refused by the synchronism check: {p.reason}")
        return out

    def _islands(self, state) -> list[str]:
        """The islands that became de-energised or energised again (trace events); the
        converter loads of a newly de-energised bus drop out (shed)."""
        from dcmg_model.islands import deenergised, islands

        dead = deenergised(self.grid, state.closed, ~state.tripped).tolist()
        if dead == self.dead:
            return []
        out = []
        for isl in islands(self.grid, state.closed):
            now, was = dead[isl.dgs[0]], any(self.dead[i] for i in isl.dgs)
            if now and not all(self.dead[i] for i in isl.dgs):
                out.append(f"island {isl.names(self.grid)} de-energised: no DG in service; its converter loads "
                           "drop out, its resistive loads once the bus has collapsed")
                ld = state.loads
                for i in isl.dgs:
                    if i not in self.shed:
                        self.shed[i] = {"Y": float(ld.Y[i]), "I": float(ld.I[i]), "P": float(ld.P[i]),
                                        "Y_on": True, "ok_since": None}
                        ld.I[i] = ld.P[i] = 0.0
            elif not now and was:
                out.append(f"island {isl.names(self.grid)} re-energised")
        self.dead = dead
        return out

    def _precharge(self, k: int, state, l: int, dead_end: int) -> float:
        """Close line l onto the dead island of `dead_end` through the pre-charge resistor R_pc
        (class doc; C the island's PCC capacitance); its latest bypass tick is noted."""
        from dcmg_model.islands import labels

        g = self.grid
        lab = labels(g, state.closed)
        C = sum(g.dgs[i].C_t for i in range(g.N) if lab[i] == lab[dead_end])
        I_rated = min(1000.0 * d.P_n / g.V_ref for d in g.dgs)  # [A]
        R_pc = max(2.0 * math.sqrt(g.lines[l].L / C), g.V_ref / (PRECHARGE_I * I_rated))
        if state.R_extra is None:
            import numpy as np

            state.R_extra = np.zeros(g.L)
        state.R_extra[l] = R_pc
        self.precharge[l] = k + max(2, int(math.ceil(PRECHARGE_TAUS * R_pc * C / self.h)))
        return R_pc

    def _supply(self, k: int, state, xp) -> list[str]:
        """Per tick while a bus is shed or a pre-charge runs: the resistive part of a collapsed
        bus shed, a shed load picked up (ramped) once its bus has been in the window for
        PICKUP_S, a pre-charge resistor bypassed at its time."""
        from dcmg_model.model import ramp_steps
        from dcmg_model.schema import LoadEvent

        out, g = [], self.grid
        for l, t_by in list(self.precharge.items()):
            a, b = self.ends[l]
            dV = abs(float(xp[a]) - float(xp[b]))
            if dV <= BYPASS_DV * g.V_ref or k >= t_by:
                del self.precharge[l]
                state.R_extra[l] = 0.0
                out.append(f"line {g.lines[l].name}: pre-charge resistor bypassed (|dV| = {dV:.3f} V)")
        for i, sh in list(self.shed.items()):
            V = float(xp[i])
            if sh["Y_on"] and V < SHED_V * g.V_ref:
                sh["Y_on"] = False
                state.loads.Y[i] = 0.0
                out.append(f"load at {g.dgs[i].name}: resistive part shed (bus at {V:.2f} V)")
            if self.dead[i] or self.precharge or not (g.V_min <= V <= g.V_max):  # pickup after the bypass
                sh["ok_since"] = None
                continue
            sh["ok_since"] = k if sh["ok_since"] is None else sh["ok_since"]
            if (k - sh["ok_since"]) * self.h >= PICKUP_S:
                del self.shed[i]
                for part, f in (("Z", "Y"), ("I", "I"), ("P", "P")):
                    steps = ramp_steps(g, state, LoadEvent(t=(k + 1) * self.h, dg=i, part=part, value=sh[f],
                                                           ramp=PICKUP_RAMP_S), self.h)
                    for j, st_ in enumerate(steps):
                        self.timeline.setdefault(k + 1 + j, []).append(st_)
                self.counters["loads_picked_up"] += 1
                out.append(f"load at {g.dgs[i].name} picked up again (cold-load pickup over "
                           f"{PICKUP_RAMP_S:g} s, its bus in the window for {PICKUP_S:g} s)")
        return out

    def check_permit(self, msg: P.Permit) -> None:
        """ProtocolError naming the field of a Permit the plant cannot use."""
        if not 0 <= msg.line < self.grid.L:
            raise P.ProtocolError(f"permit line = {msg.line}: outside 0..{self.grid.L - 1}")
        if not (math.isnan(msg.dV) or (math.isfinite(msg.dV) and msg.dV >= 0)):
            raise P.ProtocolError(f"permit dV = {msg.dV!r} V: expected >= 0 (nan: not measured)")

    def contacts(self) -> tuple[list, list]:
        """(Telemetry.reclose, Telemetry.dead): [] when none is set (a small sample)."""
        rc = [l in self.reclose for l in range(self.grid.L)] if self.reclose else []
        return rc, (list(self.dead) if any(self.dead) else [])


class ConfigAcks:
    """The config epochs the plant has seen (config/<i>) and their acknowledgements
    (ack/<i>): in lockstep the activation tick of an epoch is published once every live
    controller named by that epoch has acknowledged it."""

    def __init__(self):
        self.epochs: dict[int, dict] = {}  # epoch -> {"tick": a, "dgs": set, "acked": set, "term": t}
        self.term = 0  # the newest manager term seen (Config.term): older terms' configs are refused
        # by the controllers (services/security.py), so the plant does not wait for their acks

    def _epoch(self, epoch: int, tick: int) -> dict:
        # term None: only acks seen so far (an ack can overtake its config: other publishers)
        return self.epochs.setdefault(epoch, {"tick": tick, "dgs": set(), "acked": set(), "term": None})

    def config(self, msg: P.Config) -> None:
        """A config of DG msg.dg (only its envelope is read: term, epoch, activation tick, DG)."""
        if msg.term < self.term:
            return  # a manager that lost the lease: no controller takes it
        if msg.term > self.term:
            self.term = msg.term
            # (an epoch known from acks only is kept: dropping it lost an ack that overtook the
            # new term's config, and the plant waited its ack timeout, 2 s, at the takeover)
            self.epochs = {e: c for e, c in self.epochs.items() if c["term"] is None or c["term"] >= msg.term}
        c = self._epoch(msg.epoch, msg.activation_tick)
        c["tick"] = msg.activation_tick
        c["term"] = msg.term
        c["dgs"].add(msg.dg)

    def ack(self, msg: P.ConfigAck) -> None:
        self._epoch(msg.epoch, msg.activation_tick)["acked"].add(msg.dg)

    def missing(self, k: int, live) -> list[int]:
        """The epochs activating at tick k that a live controller has not acknowledged."""
        return [e for e, c in self.epochs.items() if c["tick"] == k and not (c["dgs"] & live) <= c["acked"]]
