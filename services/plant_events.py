"""What changes the plant between ticks apart from the commands: its events (the
scenario's timeline, live EventMsg samples, ramps, leaving DGs) and the config epochs
whose activation tick waits for the controllers' acknowledgements (lockstep).

Neither class locks: the plant calls them with its lock held."""

from __future__ import annotations

import math

from . import protocol as P


class PlantEvents:
    """The plant's event queue.

    * the scenario's events apply at the first tick at or after their time (as offline);
    * a live EventMsg (events key) applies at its `at_tick`, else at the next tick;
    * a ramped load event is expanded when it starts, from the loads then in force, into
      one step per tick (the same staircase as offline, dcmg_model.model.expand_ramps),
      live ramps included;
    * a leaving DG (DGLeaveEvent) has its breaker opened (a DGTripEvent) once its current
      is below I_open or at its timeout, whichever comes first.
    """

    def __init__(self, grid, h: float, counters):
        self.grid = grid
        self.h = h
        self.counters = counters
        self.pending: list[P.EventMsg] = []  # live events not yet applied
        self.timeline: dict[int, list] = {}  # tick -> the scenario's events (and ramp steps)
        self.leave: dict[int, tuple[int, float]] = {}  # leaving DG -> (tick its breaker opens at the latest, I_open)
        self.applied: list[str] = []  # "t=...s: <description>" of every event applied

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
        from dcmg_model.schema import DGLeaveEvent, DGTripEvent, LoadEvent

        if not self.pending and k not in self.timeline and not self.leave:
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
        if not evs:
            return None
        descr = []
        for e in evs:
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
        self.applied += [f"t={k * h:.4f}s: {d}" for d in descr]
        self.counters["events_applied"] += len(descr)
        return descr


class ConfigAcks:
    """The config epochs the plant has seen (config/<i>) and their acknowledgements
    (ack/<i>): in lockstep the activation tick of an epoch is published once every live
    controller named by that epoch has acknowledged it."""

    def __init__(self):
        self.epochs: dict[int, dict] = {}  # epoch -> {"tick": a, "dgs": set, "acked": set}

    def _epoch(self, epoch: int, tick: int) -> dict:
        return self.epochs.setdefault(epoch, {"tick": tick, "dgs": set(), "acked": set()})

    def config(self, msg: P.Config) -> None:
        """A config of DG msg.dg (only its envelope is read: epoch, activation tick, DG)."""
        c = self._epoch(msg.epoch, msg.activation_tick)
        c["tick"] = msg.activation_tick
        c["dgs"].add(msg.dg)

    def ack(self, msg: P.ConfigAck) -> None:
        self._epoch(msg.epoch, msg.activation_tick)["acked"].add(msg.dg)

    def missing(self, k: int, live) -> list[int]:
        """The epochs activating at tick k that a live controller has not acknowledged."""
        return [e for e, c in self.epochs.items() if c["tick"] == k and not (c["dgs"] & live) <= c["acked"]]
