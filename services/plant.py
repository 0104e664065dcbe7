"""`dcmg plant`: the plant emulator.

Integrates the nonlinear model of :mod:`dcmg_model` with the control period h
(1 ms default) by the same sample-and-hold propagator as the offline simulation
(:class:`dcmg_model.simulate.ZOHPlant`, ETD2RK with `--substeps` steps per
period), publishes a Measurement per DG every tick, a Telemetry sample every
`--telemetry-every` ticks and at events, and the Telemetry of every tick to the
recorder in TelemetryBatch samples (docs/protocol.md), holds the commands
(zero-order hold) and applies the scenario's events at the first tick at or after
their time, and live EventMsg samples at the next tick.

Timing modes
  lockstep  tick k+1 is computed once the commands of tick k of every live
            controller are in (deterministic, as fast as the machine allows).
            A missing command is waited for `--timeout` seconds (the
            measurement is re-sent every `--resend` seconds meanwhile), then the
            last command is held and the timeout counted.  Before publishing
            the activation tick of a new config epoch, the plant waits until
            every live controller of that epoch has acknowledged it.
  realtime  tick k is computed at wall time t0 + k h.  The command of tick k
            must arrive before the deadline of tick k+1; otherwise the
            previous command is held (a deadline miss) and the command, if it
            comes, is counted late.

What the plant does when a command stops coming: it holds the last command it
received from that controller (zero-order hold) and counts the tick.
"""

from __future__ import annotations

import os

# one BLAS thread: OpenBLAS worker threads spin after every call, even for the plant's
# 12 x 20 products, and took ~5 % of the plant's CPU on 2 cores (measured); set before
# numpy is first imported (`python -m services.<name>`)
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import json
import math
import sys
import threading
import time
from array import array
from pathlib import Path

import numpy as np
from msgspec import Raw

from . import protocol as P
from .runtime import (Service, add_rt_args, common_args, log, scenario_from_args, service_cli,
                      set_rt_priority, zenoh_kw)


class Plant(Service):
    role = "plant"

    def __init__(self, scenario, mode: str = "lockstep", period: float = 1e-3,
                 duration: float | None = None, substeps: int = 1, timeout: float = 2.0,
                 resend: float = 0.05, connect: str | None = None, wait_start: bool = True,
                 stats_out: str | None = None, telemetry_every: int = 5, exit_after: bool = True,
                 listen: str | None = None, mesh=(), mesh_size=None, trace_batch: int = 50,
                 rt_priority: int = 0):
        super().__init__(scenario.grid.name, None, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode {mode!r}: expected lockstep or realtime")
        self.realtime = mode == "realtime"
        if not (period > 0):
            raise ValueError(f"period = {period!r} s must be positive")
        self.scenario = scenario
        self.grid = scenario.grid
        self.mode = mode
        self.switch_interval = 0.0005  # Service.run: the GIL within 0.5 ms (default 5 ms)
        self.h = float(period)
        self.T = float(scenario.duration if duration is None else duration)
        self.n_steps = int(round(self.T / self.h))
        self.substeps = substeps
        self.timeout = timeout
        self.resend = resend
        self.wait_start = wait_start
        self.stats_out = stats_out
        self.telemetry_every = max(1, int(telemetry_every))
        self.trace_batch = max(1, int(trace_batch))
        self.rt_priority = rt_priority  # SCHED_FIFO priority in force (0: normal), reported
        self._rows: list = []  # Telemetry of the ticks not yet sent in a TelemetryBatch
        self._rows_bytes = 0
        self._batch_seq = 0
        self.exit_after = exit_after
        N = self.grid.N
        self.N = N
        self.lock = threading.RLock()
        self.cmd_event = threading.Event()
        self.finished = threading.Event()
        self.ls_state = "idle"
        self.t_pub = self.t_last_send = self.t_block = 0.0
        self.started = threading.Event()
        self.tick = -1
        # per-DG state of the control path as plain lists (no numpy on scalars per tick)
        self.u = [0.0] * N
        self.cmd_tick = [-1] * N  # latest tick with a command, per DG
        self.xi = [0.0] * N  # integrator states reported with the commands
        self.applied = None  # (tick, u, xi) of the last step, for the next telemetry
        self.live: set[int] = set()  # controllers with a liveliness token
        self.pending_events: list = []
        self.configs: dict[int, dict] = {}  # epoch -> {"tick": a, "dgs": set, "acked": set}
        self.meas_stamp = 0  # [ns] publication stamp of the current tick
        # measurement-to-command latency [ns] of tick k, DG i at [k * N + i]; publication
        # stamp of each tick (flat int64 arrays: cheap item access on the control path)
        self._lat = array("q", bytes(8 * (self.n_steps + 1) * N))
        self._stamp = array("q", bytes(8 * (self.n_steps + 1)))
        self.x0 = None
        self.done = threading.Event()
        self.phase = "waiting"

    # ------------------------------------------------------------ subscriptions
    def setup(self):
        k = self.keys
        self.pub_meas = [self.session.declare_publisher(k.meas(i), express=True,
                                                        congestion_control=_block())
                         for i in range(self.N)]
        self.pub_tel = self.session.declare_publisher(k.telemetry, express=True,
                                                      congestion_control=_block())
        self.pub_batch = self.session.declare_publisher(k.trace, congestion_control=_block())
        # one subscriber for the N command keys cmd/<i> (one callback thread instead of N);
        # on_command checks that the key of each sample is the key of the DG it names
        self._cmd_keys = [k.cmd(i) for i in range(self.N)]
        self.subscribe(f"{k.base}/cmd/*", P.Command, self.on_command)
        self.subscribe(k.events, P.EventMsg, self.on_event)
        self.subscribe(f"{k.base}/config/*", P.Config, self.on_config)
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, self.on_ack)
        import zenoh  # noqa: F401

        self.live_sub = self.session.liveliness().declare_subscriber(
            k.alive("controller", "*"), self.on_liveliness, history=True)
        self.declare_alive()
        # warm-up: the first sample on a key costs zenoh its route (measured: a ~10 ms stall of
        # the loop at the first batch); an empty batch with seq -1 (no rows; the recorder's
        # completeness checks count seq >= 0 only) takes that cost before the run
        self.pub_batch.put(P.encode(P.TelemetryBatchRaw(P.SCHEMA_VERSION, -1, [])))
        self.thread = threading.Thread(target=self._main, name="plant", daemon=True)
        self.thread.start()

    def on_liveliness(self, sample):
        import zenoh

        try:
            i = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.live.add(i)
            else:
                self.live.discard(i)
                self.counters[f"controller_lost.{i}"] += 1
        self.cmd_event.set()

    def on_control(self, msg, sample):
        if msg.cmd == "start":
            self.started.set()
        elif msg.cmd == "stop":
            self.stop.set()
            self.cmd_event.set()

    def on_command(self, msg: P.Command, sample):
        now = time.monotonic_ns()
        i = msg.dg
        N = self.N
        if not 0 <= i < N:
            raise P.ProtocolError(f"command for DG {i} outside 0..{N - 1}")
        if sample is not None and str(sample.key_expr) != self._cmd_keys[i]:
            raise P.ProtocolError(f"command for DG {i} on {sample.key_expr}")
        if not math.isfinite(msg.u):
            raise P.ProtocolError(f"command u = {msg.u!r} of DG {i} is not finite")
        with self.lock:
            k = self.tick
            tick = msg.tick
            cmd_tick = self.cmd_tick
            if tick < cmd_tick[i] or tick > k:
                self.counters["stale_commands"] += 1
                return
            if tick == cmd_tick[i]:
                self.counters["duplicate_commands"] += 1
                return
            # measurement-to-command latency of every first answer (late ones included)
            if 0 <= tick < len(self._stamp) and msg.meas_stamp == self._stamp[tick]:
                self._lat[tick * N + i] = now - msg.meas_stamp
            cmd_tick[i] = tick
            if self.realtime and tick < k:
                self.counters["late_commands"] += 1  # arrived after its deadline: not applied
                return
            self.u[i] = msg.u
            self.xi[i] = msg.xi
            if not self.realtime and self.ls_state == "cmds" and self._all_in(k):
                self._ls_complete()  # step and publish the next tick from this callback

    def _all_in(self, k) -> bool:
        cmd_tick = self.cmd_tick
        for j in self.live:
            if cmd_tick[j] < k:
                return False
        return True

    def on_event(self, msg: P.EventMsg, sample):
        from dcmg_model.model import PlantState, apply_event

        from dcmg_model.schema import DGLeaveEvent, LoadEvent, check_leave, check_ramp

        e = msg.event
        if isinstance(e, LoadEvent):
            check_ramp(e, live=True)
        elif isinstance(e, DGLeaveEvent):
            check_leave(self.grid, e)
        apply_event(self.grid, PlantState.nominal(self.grid), msg.event)  # validates (raises)
        with self.lock:
            self.pending_events.append(msg)
        self.counters["events_received"] += 1

    def on_config(self, msg: P.Config, sample):
        with self.lock:
            c = self.configs.setdefault(msg.epoch, {"tick": msg.activation_tick, "dgs": set(),
                                                    "acked": set()})
            c["tick"] = msg.activation_tick
            c["dgs"].add(msg.dg)

    def on_ack(self, msg: P.ConfigAck, sample):
        with self.lock:
            c = self.configs.setdefault(msg.epoch, {"tick": msg.activation_tick, "dgs": set(),
                                                    "acked": set()})
            c["acked"].add(msg.dg)
            if self.ls_state == "acks" and not self._acks_missing(self.pend_tick):
                self._ls_publish(self.pend_tick)

    # ------------------------------------------------------------ the loop
    def _get_initial(self):
        """x0 (closed-loop, [V, I_t, v, I_l]) from the manager's `init` queryable."""
        deadline = time.monotonic() + 60.0
        while not self.stop.is_set() and time.monotonic() < deadline:
            try:
                for reply in self.session.get(self.keys.init, timeout=1.0):
                    if reply.ok is not None:
                        msg = P.decode(reply.ok.payload.to_bytes(), P.InitialState)
                        return np.array(msg.x0, float)
            except P.ProtocolError as e:
                log(self.name, f"bad initial state: {e}")
                self.counters["malformed.init"] += 1
            time.sleep(0.1)
        raise RuntimeError("no initial state from the manager (queryable "
                           f"{self.keys.init!r}) within 60 s")

    def _main(self):
        try:
            self._run_loop()
        except Exception as e:  # noqa: BLE001
            import traceback

            traceback.print_exc()
            self.errors.append(f"{type(e).__name__}: {e}")
        finally:
            self.done.set()
            if self.exit_after:
                self.stop.set()

    def _run_loop(self):
        from dcmg_model.model import PlantState, StateIndex
        from dcmg_model.network import arrays as grid_arrays
        from dcmg_model.simulate import ZOHPlant, _event_groups

        grid, N, L, h = self.grid, self.N, self.grid.L, self.h
        self.idx = idx = StateIndex(N, L)
        self.arr = grid_arrays(grid)
        x = self._get_initial()
        if x.size != idx.n:
            raise RuntimeError(f"initial state has {x.size} entries, expected {idx.n}")
        self.xp = idx.plant(x)
        if self.mode == "realtime":  # until the first commands arrive, hold the initial state's input
            self.u = [float(v) for v in x[:N] + self.arr.R_t * x[N:2 * N]]  # u = V + R_t I_t (dI_t/dt = 0)
        self.state = PlantState.initial(self.scenario)
        # timeline: events at the first sample at or after their time (as offline)
        self.timeline: dict[int, list] = {}
        # ramped load events are expanded when they start (_apply_events), from the loads then
        # in force: the same staircase as offline (expand_ramps), live events included
        for t, evs in _event_groups(self.scenario, h, expand=False):
            if t > self.T + 1e-12:
                continue  # beyond a shortened run
            k = min(self.n_steps, int(math.ceil(t / h - 1e-9)))
            self.timeline.setdefault(k, []).extend(evs)
        self.zoh = _FastZOH(ZOHPlant(self.arr, self.state, h, self.xp[:N], self.substeps), self.xp)
        self._state_lists()
        self.applied_events: list[str] = []
        self.leave: dict[int, tuple[int, float]] = {}  # leaving DG -> (tick its breaker opens at the latest, I_open)
        self.misses = 0
        self.slip_ns = 0
        self.timeouts = 0
        self.step_overruns = 0
        # wait for the start (launcher) and for every controller to be alive
        self.phase = "waiting"
        t_wait = time.monotonic()
        while not self.stop.is_set():
            if (self.started.is_set() or not self.wait_start) and len(self.live) >= N:
                break
            if time.monotonic() - t_wait > 120:
                raise RuntimeError(f"not started within 120 s (live controllers {sorted(self.live)})")
            time.sleep(0.005)
        if self.stop.is_set():
            return
        self.phase = "running"
        self.wall0 = time.perf_counter()
        if self.mode == "realtime":
            self._realtime()
        else:
            self._lockstep()
        wall = time.perf_counter() - self.wall0
        self.counters["ticks"] = self.tick + 1
        self.counters["deadline_misses"] = self.misses
        self.counters["timeouts"] = self.timeouts
        self.counters["step_overruns"] = self.step_overruns
        lat_ns = np.frombuffer(self._lat, np.int64).reshape(-1, N)[: self.tick + 1]
        lat = lat_ns[lat_ns > 0] / 1e3
        self.stats = {
            "mode": self.mode, "ticks": int(self.tick + 1), "n_steps": self.n_steps,
            "period_s": h, "wall_s": wall, "ticks_per_s": (self.tick + 1) / wall if wall > 0 else None,
            "deadline_misses": self.misses, "late_commands": int(self.counters["late_commands"]),
            "commands_expected": int((self.tick + 1) * N),
            "timeouts": self.timeouts, "step_overruns": self.step_overruns,
            "slip_s": self.slip_ns / 1e9,
            "latency_us": _pct(lat), "events": self.applied_events, "N": N,
            "rt_priority": self.rt_priority,
            "counters": dict(self.counters),
        }
        log(self.name, f"{self.mode}: {self.tick + 1} ticks in {wall:.2f} s "
                       f"({self.stats['ticks_per_s']:.0f} ticks/s), misses {self.misses}, "
                       f"timeouts {self.timeouts}")
        if self.stats_out:
            Path(self.stats_out).write_text(json.dumps(self.stats, indent=2))
            np.save(str(Path(self.stats_out).with_suffix(".latency_ns.npy")), lat_ns)
            np.save(str(Path(self.stats_out).with_suffix(".stamp_ns.npy")),
                    np.frombuffer(self._stamp, np.int64)[: self.tick + 1])  # publication of each tick
        self.publish_status(self.status_msg(self.tick, text="done", values={
            "ticks_per_s": float(self.stats["ticks_per_s"] or 0.0), "wall_s": wall}))

    # ------------------------------------------------------------ one tick
    def _apply_events(self, k):
        """Events of tick k: the scenario's timeline, then live events (lock held)."""
        from dcmg_model.model import apply_event, ramp_steps
        from dcmg_model.schema import DGLeaveEvent, DGTripEvent, LoadEvent
        from dcmg_model.simulate import ZOHPlant

        N = self.N
        if not self.pending_events and k not in self.timeline and not self.leave:
            return []
        evs = list(self.timeline.get(k, []))
        for i, (deadline, I_open) in list(self.leave.items()):  # a leaving DG's breaker (DGLeaveEvent)
            if abs(self.xp[N + i]) < I_open or k >= deadline:
                del self.leave[i]
                evs.append(DGTripEvent(t=k * self.h, dg=i))
                self.counters["leave_opened_at_timeout" if k >= deadline else "leave_opened_shed"] += 1
        if self.pending_events:
            live_ev = [m for m in self.pending_events if m.at_tick is None or m.at_tick <= k]
            self.pending_events = [m for m in self.pending_events if m not in live_ev]
            evs += [m.event for m in live_ev]
        if not evs:
            return []
        descr = []
        for e in evs:
            if isinstance(e, LoadEvent) and e.ramp > 0:  # a live ramp: its staircase from now
                steps = ramp_steps(self.grid, self.state, e, self.h)  # step h: one per tick
                e = steps[0]
                for j, s in enumerate(steps[1:], start=1):
                    self.timeline.setdefault(k + j, []).append(s)
            d = apply_event(self.grid, self.state, e)
            if isinstance(e, DGLeaveEvent) and self.state.leaving[self.grid.dg_index(e.dg)]:
                self.leave[self.grid.dg_index(e.dg)] = (k + max(1, int(math.ceil(e.timeout / self.h - 1e-9))),
                                                        float(e.I_open))
            elif isinstance(e, DGTripEvent):
                self.leave.pop(self.grid.dg_index(e.dg), None)
            if d:
                descr.append(d)
        st, xp = self.state, self.xp
        xp[N:2 * N] = np.where(st.tripped, 0.0, xp[N:2 * N])  # breaker opens: current 0
        xp[2 * N:] = np.where(st.closed, xp[2 * N:], 0.0)
        self.zoh = _FastZOH(ZOHPlant(self.arr, st, self.h, xp[:N], self.substeps), xp)
        self._state_lists()
        self.applied_events += [f"t={k * self.h:.4f}s: {d}" for d in descr]
        self.counters["events_applied"] += len(descr)
        return descr

    def _state_lists(self):
        """Plain-list copies of the plant state that only events change (lock held)."""
        st = self.state
        self._Y, self._I, self._P = st.loads.Y.tolist(), st.loads.I.tolist(), st.loads.P.tolist()
        self._closed, self._tripped = st.closed.tolist(), st.tripped.tolist()
        self._leaving = st.leaving.tolist() if st.leaving.any() else []  # (Telemetry.leaving)
        self.tmask = sum(1 << j for j, t in enumerate(self._tripped) if t)

    def _publish(self, k, descr, resend=False, only=None, final=False):
        """Measurements of tick k, its Telemetry row (every `telemetry_every` ticks, at
        events and at the end also on `telemetry`) and, every `trace_batch` ticks, the
        TelemetryBatch of the recorder (lock held).  Plain floats: one tolist() per tick."""
        N = self.N
        xl = self.xp.tolist()
        V, I_t = xl[:N], xl[N:2 * N]
        Y, I, Pw = self._Y, self._I, self._P
        try:
            I_load = [Y[i] * V[i] + I[i] + Pw[i] / V[i] for i in range(N)]  # Loads.current
        except ZeroDivisionError:
            I_load = self.state.loads.current(self.xp[:N]).tolist()
        t_k = k * self.h
        enc, V_ = P.encode, P.SCHEMA_VERSION
        if not resend and not final:
            self.tick = k
            stamp = time.monotonic_ns()
            self.meas_stamp = stamp
            if k < len(self._stamp):
                self._stamp[k] = stamp
            self.t_pub = time.monotonic()
        stamp = self.meas_stamp
        if not final:
            tmask, Meas, pubs = self.tmask, P.Measurement, self.pub_meas
            for i in (range(N) if only is None else only):
                pubs[i].put(enc(Meas(V_, k, t_k, i, V[i], I_t[i], I_load[i], tmask, stamp, resend)))
        if resend:
            return
        ct, uu, xi = self.applied if self.applied is not None else (-1, [], [])
        row = enc(P.Telemetry(V_, k, t_k, V, I_t, I_load, xl[2 * N:], self._closed, self._tripped,
                              Y, I, Pw, stamp, descr, ct, uu, xi, final, self._leaving))
        if k % self.telemetry_every == 0 or descr or final:
            self.pub_tel.put(row)
        rows = self._rows
        rows.append(Raw(row))  # held as bytes: no objects for the garbage collector to walk
        self._rows_bytes += len(row)
        if len(rows) >= self.trace_batch or self._rows_bytes >= TRACE_BATCH_BYTES or final:
            self._flush_rows()

    def _flush_rows(self):
        """Send the Telemetry rows held as one TelemetryBatch (lock held), from the I/O
        worker: a large sample must not hold up the next tick."""
        if self._rows:
            self.defer(self._put_batch, P.TelemetryBatchRaw(P.SCHEMA_VERSION, self._batch_seq, self._rows))
            self._batch_seq += 1
            self._rows = []
            self._rows_bytes = 0

    def _put_batch(self, msg: P.TelemetryBatchRaw) -> None:
        self.pub_batch.put(P.encode(msg))

    def _acks_missing(self, k) -> list:
        return [e for e, c in self.configs.items()
                if c["tick"] == k and not (c["dgs"] & self.live) <= c["acked"]]

    # ------------------------------------------------------------ lockstep
    def _lockstep(self):
        """Tick k+1 is computed in the callback that brings the last command of tick k
        (no thread hand-off); this thread only watches timeouts and pending acks."""
        with self.lock:
            self.ls_state = "idle"
            self._ls_begin(0)
        while not self.stop.is_set() and not self.finished.is_set():
            # a fallback only (timeouts, re-sends, acks): ticks are stepped in the callbacks
            self.cmd_event.wait(0.01)
            self.cmd_event.clear()
            with self.lock:
                if self.finished.is_set():
                    break
                now = time.monotonic()
                if self.ls_state == "acks":
                    if not self._acks_missing(self.pend_tick) or now - self.t_block > self.timeout:
                        if self._acks_missing(self.pend_tick):
                            self.counters["ack_timeouts"] += 1
                            log(self.name, f"tick {self.pend_tick}: config not acknowledged by all")
                        self._ls_publish(self.pend_tick)
                elif self.ls_state == "cmds":
                    k = self.tick
                    if self._all_in(k):
                        self._ls_complete()
                        continue
                    missing = [j for j in self.live if self.cmd_tick[j] < k]
                    if now - self.t_pub > self.timeout:
                        self.counters["command_timeouts"] += len(missing)
                        self.timeouts += len(missing)
                        log(self.name, f"tick {k}: no command from {missing} within "
                                       f"{self.timeout} s; holding the last one")
                        self._ls_complete()
                    elif now - self.t_last_send > self.resend:
                        self.counters["resends"] += len(missing)
                        self._publish(k, [], resend=True, only=missing)
                        self.t_last_send = now

    def _ls_begin(self, k):
        """Start tick k: events, then (if a config activates at k) wait for its acks."""
        self.pend_descr = self._apply_events(k)
        self.pend_tick = k
        if self._acks_missing(k):
            self.ls_state = "acks"
            self.t_block = time.monotonic()
            return
        self._ls_publish(k)

    def _ls_publish(self, k):
        self._publish(k, self.pend_descr)
        self.t_last_send = time.monotonic()
        self.ls_state = "cmds"
        if self._all_in(k):  # no live controller
            self.cmd_event.set()

    def _ls_complete(self):
        """All commands of the current tick are in (lock held): step and start the next."""
        k = self.tick
        u = self.u[:]
        self.applied = (k, u, self.xi[:])
        if k >= self.n_steps:
            self._publish(k, [], final=True)  # the commands of the last tick
            self.ls_state = "done"
            self.finished.set()
            self.cmd_event.set()
            return
        self.xp = self.zoh.step(self.xp, u)
        self._ls_begin(k + 1)

    # ------------------------------------------------------------ realtime
    def _realtime(self):
        N = self.N
        _timer_slack(1000)  # [ns] wake-ups of this thread within ~1 us of the target (default 50 us)
        h_ns = int(round(self.h * 1e9))
        t0_ns = time.monotonic_ns()
        with self.lock:
            descr = self._apply_events(0)
            self._publish(0, descr)
        for k in range(1, self.n_steps + 1):
            if self.stop.is_set():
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
                self.step_overruns += 1
                self.slip_ns += now - target
                t0_ns += now - target
            with self.lock:
                missing = [j for j in self.live if self.cmd_tick[j] < k - 1]
                self.misses += len(missing)
                u = self.u[:]
                self.applied = (k - 1, u, self.xi[:])
                self.xp = self.zoh.step(self.xp, u)
                descr = self._apply_events(k)
                self._publish(k, descr)
        time.sleep(self.h)
        with self.lock:
            self.applied = (self.tick, self.u[:], self.xi[:])
            self._publish(self.tick, [], final=True)
        self.finished.set()

    def loop_once(self):
        k, N = self.tick - 1, self.N
        lat = max(self._lat[k * N:(k + 1) * N]) / 1e3 if 0 <= k < len(self._stamp) else 0.0
        self.publish_status(self.status_msg(self.tick, text=self.phase, values={
            "t": max(self.tick, 0) * self.h, "latency_us": lat}))

    def exit_code(self) -> int:
        return 1 if self.errors else 0


# a TelemetryBatch is sent before its rows reach this size: the low-latency transport does
# not fragment, and a sample larger than a zenoh batch (64 KiB) is dropped (measured: one
# batch of 50 rows of a 16-DG grid lost, caught by the recorder's completeness check)
TRACE_BATCH_BYTES = 32 * 1024


class _FastZOH:
    """ZOHPlant.step (dcmg_model.simulate, the offline propagator: ETD2RK with the CPL
    linearised at V0) with its matrices folded so that a step is two small matrix products.

    With r(V) = a/V + b + c V (a = -P/C_t, b = 2P/(V0 C_t), c = g0/C_t, as ZOHPlant._r):
      x_a  = E x + F1b + F1I (g_u V_t) + F1V r(V)   = [E + F1V c | F1V a | F1I g_u] [x; 1/V; V_t] + (F1b + F1V b)
      x'   = x_a + F2V (r(V_a) - r(V))              = x_a + [F2V a | F2V c] [1/V_a - 1/V; V_a - V]
    The same mathematics as ZOHPlant.step (rounding aside); checked against it when built.
    Below CPL_V_MIN (the CPL becomes a resistor) ZOHPlant.step itself runs."""

    def __init__(self, z, xp):
        from dcmg_model.model import CPL_V_MIN

        self.z = z
        N, n = z.N, z.E.shape[0]
        self.N, self.substeps, self.V_min = N, z.substeps, CPL_V_MIN
        a = -z.P * z.invC  # r(V) = -(P/V - 2P/V0 - g0 V)/C = a/V + b + c V
        b = 2.0 * z.P / z.V0 * z.invC
        c = z.g0 * z.invC
        E1 = z.E.copy()
        E1[:, :N] += z.F1V * c[None, :]
        self.M1 = np.ascontiguousarray(np.hstack([E1, z.F1V * a[None, :], z.F1I * z.gu[None, :]]))
        self.k1 = z.F1b + z.F1V @ b
        self.M2 = np.ascontiguousarray(np.hstack([z.F2V * a[None, :], z.F2V * c[None, :]]))
        self.V_dc = z.a.V_dc
        self.V_dc_l = [float(x) for x in self.V_dc]
        self.n = n
        self.z1 = np.empty(n + 2 * N)  # [x; 1/V; V_t]
        self.z2 = np.empty(2 * N)  # [1/V_a - 1/V; V_a - V]
        self.ok = True
        self._check(np.asarray(xp, float))

    def _check(self, xp):
        u = np.asarray(self.V_dc, float) * 0.5 + 0.0
        ref = self.z.step(xp, u)
        got = self.step(xp, u.tolist())
        if not np.allclose(got, ref, rtol=1e-11, atol=1e-9 * max(1.0, float(np.max(np.abs(ref))))):
            self.ok = False  # keep the reference propagator

    def step(self, xp, u):
        N = self.N
        if not self.ok or self.substeps != 1:
            return self.z.step(xp, np.asarray(u, float))
        V = xp[:N]
        if min(V.tolist()) < self.V_min:
            return self.z.step(xp, np.asarray(u, float))
        n = self.n
        z1, z2 = self.z1, self.z2
        z1[:n] = xp
        iV = z1[n:n + N]
        np.divide(1.0, V, out=iV)
        z1[n + N:] = [0.0 if x < 0.0 else (d if x > d else x) for x, d in zip(u, self.V_dc_l)]  # V_t
        xa = self.M1 @ z1
        xa += self.k1
        Va = xa[:N]
        if min(Va.tolist()) < self.V_min:
            return self.z.step(xp, np.asarray(u, float))
        np.divide(1.0, Va, out=z2[:N])
        z2[:N] -= iV
        np.subtract(Va, V, out=z2[N:])
        xa += self.M2 @ z2
        return xa


def _timer_slack(ns: int) -> None:
    """Linux PR_SET_TIMERSLACK of the calling thread (no-op elsewhere)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(29, int(ns), 0, 0, 0)
    except Exception:  # noqa: BLE001
        pass


def _block():
    import zenoh

    return zenoh.CongestionControl.BLOCK


def _pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}



def _args(p):
    common_args(p)
    p.add_argument("--mode", choices=["lockstep", "realtime"], default="lockstep")
    p.add_argument("--period", type=float, default=1e-3, help="control period h [s]")
    p.add_argument("--duration", type=float, default=None, help="[s] (default: the scenario's)")
    p.add_argument("--substeps", type=int, default=1, help="ETD2RK steps per period")
    p.add_argument("--timeout", type=float, default=2.0, help="lockstep command timeout [s]")
    p.add_argument("--no-wait-start", action="store_true", help="start once every controller is alive")
    p.add_argument("--stats-out", default=None, help="write timing statistics JSON here")
    p.add_argument("--telemetry-every", type=int, default=5,
                   help="the `telemetry` key every n ticks (and at events); the recorder gets every "
                        "tick in TelemetryBatch samples")
    p.add_argument("--trace-batch", type=int, default=50, help="ticks per TelemetryBatch sample")
    add_rt_args(p)



def run(ns) -> int:
    """Run with parsed arguments (`dcmg plant` calls this)."""
    sc = scenario_from_args(ns)
    if ns.rt_priority and ns.mode != "realtime":
        raise SystemExit("dcmg plant: --rt-priority is for --mode realtime only")
    prio = set_rt_priority(ns.rt_priority, "plant")
    return Plant(sc, rt_priority=prio, mode=ns.mode, period=ns.period, duration=ns.duration, substeps=ns.substeps,
                 timeout=ns.timeout, **zenoh_kw(ns), wait_start=not ns.no_wait_start,
                 stats_out=ns.stats_out, telemetry_every=ns.telemetry_every,
                 trace_batch=ns.trace_batch).run()


add_parser, main = service_cli('plant', 'plant emulator (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
