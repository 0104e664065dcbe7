"""The plant's two timing modes (services/plant.py): :class:`Lockstep` collects the
commands of every live controller before the next tick, :class:`Realtime` steps on the
wall clock.  Both act on the plant through its lock, state and `_publish`/`_step`."""

from __future__ import annotations

import time

from .runtime import log


class Lockstep:
    """Tick k+1 is computed once the commands of tick k of every live controller are in,
    in the zenoh callback that brings the last one (:meth:`on_command`, no thread
    hand-off); before the activation tick of a config epoch is published, its acks are
    awaited (:meth:`on_ack`).  :meth:`run` (the plant thread) only watches the timeouts:
    a missing command is waited for `timeout` s, its measurement re-sent every `resend`
    s meanwhile, then the last command is held; missing acks are waited for `timeout` s.

    States: idle -> acks (tick `pend_tick` waits for config acks) -> cmds (tick
    `plant.tick` published, waiting for commands) -> ... -> done.  Every method but
    :meth:`run` is called with the plant's lock held."""

    def __init__(self, plant):
        self.p = plant
        self.state = "idle"
        self.pend_tick = 0  # the tick being started
        self.pend_descr: list[str] = []  # its events, published with it
        self.t_block = 0.0  # when it began to wait for acks (monotonic [s])
        self.t_last_send = 0.0  # last (re-)send of the measurements

    def all_in(self, k: int) -> bool:
        """Every live controller's command of tick k is in."""
        cmd_tick = self.p.cmd_tick
        for j in self.p.live:
            if cmd_tick[j] < k:
                return False
        return True

    def on_command(self, k: int) -> None:
        """A command of tick k was applied: step and publish the next tick if it was the last."""
        if self.state == "cmds" and self.all_in(k):
            self.complete()

    def on_ack(self) -> None:
        if self.state == "acks" and not self.p.acks.missing(self.pend_tick, self.p.live):
            self.publish(self.pend_tick)

    def run(self) -> None:
        """The plant thread in lockstep: a fallback only (timeouts, re-sends, acks)."""
        p = self.p
        with p.lock:
            self.state = "idle"
            self.begin(0)
        while not p.stop.is_set() and not p.finished.is_set():
            # a fallback only (timeouts, re-sends, acks): ticks are stepped in the callbacks
            p.cmd_event.wait(0.01)
            p.cmd_event.clear()
            with p.lock:
                if p.finished.is_set():
                    break
                now = time.monotonic()
                if self.state == "acks":
                    missing = p.acks.missing(self.pend_tick, p.live)
                    if not missing or now - self.t_block > p.timeout:
                        if missing:
                            p.counters["ack_timeouts"] += 1
                            log(p.name, f"tick {self.pend_tick}: config not acknowledged by all", "warning")
                        self.publish(self.pend_tick)
                elif self.state == "cmds":
                    k = p.tick
                    if self.all_in(k):
                        self.complete()
                        continue
                    missing = [j for j in p.live if p.cmd_tick[j] < k]
                    if now - p.t_pub > p.timeout:
                        p.counters["command_timeouts"] += len(missing)
                        p.timeouts += len(missing)
                        log(p.name, f"tick {k}: no command from {missing} within "
                                    f"{p.timeout} s; holding their mean command (HOLD_TAU)", "warning")
                        for j in missing:
                            p.hold(j)
                        self.complete()
                    elif now - self.t_last_send > p.resend:
                        p.counters["resends"] += len(missing)
                        p._publish(k, [], resend=True, only=missing)
                        self.t_last_send = now

    def begin(self, k: int) -> None:
        """Start tick k: events, then (if a config activates at k) wait for its acks."""
        p = self.p
        p.release_commands(k)
        self.pend_descr = p._apply_events(k)
        self.pend_tick = k
        if p.acks.missing(k, p.live):
            self.state = "acks"
            self.t_block = time.monotonic()
            return
        self.publish(k)

    def publish(self, k: int) -> None:
        p = self.p
        p._publish(k, self.pend_descr)
        self.t_last_send = time.monotonic()
        self.state = "cmds"
        if self.all_in(k):  # no live controller
            p.cmd_event.set()

    def complete(self) -> None:
        """All commands of the current tick are in: step and start the next."""
        p = self.p
        k = p.tick
        if k >= p.n_steps:
            p.applied = p.snapshot_now(k)
            p._publish(k, [], final=True)  # the commands of the last tick
            self.state = "done"
            p.finished.set()
            p.cmd_event.set()
            return
        p.advance(k)
        self.begin(k + 1)


class Realtime:
    """Tick k is computed at wall time t0 + k h with the commands of tick k-1 that came
    before it (a missing one: the previous command held, a deadline miss).  When the plant
    itself is more than h/2 late it counts a step overrun and slips its schedule."""

    def __init__(self, plant):
        self.p = plant

    def run(self) -> None:
        p = self.p
        _timer_slack(1000)  # [ns] wake-ups of this thread within ~1 us of the target (default 50 us)
        h_ns = int(round(p.h * 1e9))
        t0_ns = time.monotonic_ns()
        with p.lock:
            descr = p._apply_events(0)
            p._publish(0, descr)
        for k in range(1, p.n_steps + 1):
            if p.stop.is_set():
                break
            # integrate [t_{k-1}, t_k) with the commands of tick k-1, at wall t0 + k h
            target = t0_ns + k * h_ns
            now = time.monotonic_ns()
            if now < target:
                time.sleep((target - now) * 1e-9)
            elif now - target > h_ns // 2:
                # the plant itself is late (the machine was busy): count it and slip the
                # schedule instead of stepping back to back, which would leave the
                # controllers no time and turn one late tick into a burst of misses
                p.step_overruns += 1
                p.slip_ns += now - target
                t0_ns += now - target
            with p.lock:
                p.release_commands(k - 1)
                missing = [j for j in p.live if p.cmd_tick[j] < k - 1]
                p.misses += len(missing)
                for j in missing:
                    p.missed(j)  # the policy for a command not in by its deadline
                p.advance(k - 1)
                descr = p._apply_events(k)
                p._publish(k, descr)
        time.sleep(p.h)
        with p.lock:
            p.applied = p.snapshot_now(p.tick)
            p._publish(p.tick, [], final=True)
        p.finished.set()


def _timer_slack(ns: int) -> None:
    """Linux PR_SET_TIMERSLACK of the calling thread (no-op elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(29, int(ns), 0, 0, 0)
    except Exception:  # noqa: BLE001
        pass
