"""`dcmg plant`: the plant emulator.

Integrates the nonlinear model of :mod:`dcmg_model` with the control period h
(1 ms default) by the same sample-and-hold propagator as the offline simulation
(:class:`dcmg_model.simulate.ZOHPlant`, ETD2RK with `--substeps` steps per
period), publishes a Measurement per DG every tick and a Telemetry sample, holds
the commands (zero-order hold) and applies the scenario's events at the first
tick at or after their time, and live EventMsg samples at the next tick.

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

import json
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

from . import protocol as P
from .runtime import Service, common_args, log, scenario_from_args, zenoh_kw, service_cli


class Plant(Service):
    role = "plant"

    def __init__(self, scenario, mode: str = "lockstep", period: float = 1e-3,
                 duration: float | None = None, substeps: int = 1, timeout: float = 2.0,
                 resend: float = 0.05, connect: str | None = None, wait_start: bool = True,
                 stats_out: str | None = None, telemetry_every: int = 1, exit_after: bool = True,
                 listen: str | None = None, mesh=(), mesh_size=None):
        super().__init__(scenario.grid.name, None, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode {mode!r}: expected lockstep or realtime")
        if not (period > 0):
            raise ValueError(f"period = {period!r} s must be positive")
        self.scenario = scenario
        self.grid = scenario.grid
        self.mode = mode
        self.h = float(period)
        self.T = float(scenario.duration if duration is None else duration)
        self.n_steps = int(round(self.T / self.h))
        self.substeps = substeps
        self.timeout = timeout
        self.resend = resend
        self.wait_start = wait_start
        self.stats_out = stats_out
        self.telemetry_every = max(1, int(telemetry_every))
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
        self.u = np.zeros(N)
        self.cmd_tick = np.full(N, -1, np.int64)  # latest tick with a command, per DG
        self.xi = np.zeros(N)  # integrator states reported with the commands
        self.applied = None  # (tick, u, xi) of the last step, for the next telemetry
        self.live: set[int] = set()  # controllers with a liveliness token
        self.pending_events: list = []
        self.configs: dict[int, dict] = {}  # epoch -> {"tick": a, "dgs": set, "acked": set}
        self.meas_stamp = np.zeros(N, np.int64)
        self._lat = np.zeros((self.n_steps + 1, N), np.int64)  # measurement-to-command [ns]
        self._stamp = np.zeros(self.n_steps + 1, np.int64)  # publication stamp of each tick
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
        for i in range(self.N):
            self.subscribe(k.cmd(i), P.Command, self.on_command)
        self.subscribe(k.events, P.EventMsg, self.on_event)
        self.subscribe(f"{k.base}/config/*", P.Config, self.on_config)
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, self.on_ack)
        import zenoh  # noqa: F401

        self.live_sub = self.session.liveliness().declare_subscriber(
            k.alive("controller", "*"), self.on_liveliness, history=True)
        self.declare_alive()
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
        if not 0 <= i < self.N:
            raise P.ProtocolError(f"command for DG {i} outside 0..{self.N - 1}")
        if not math.isfinite(msg.u):
            raise P.ProtocolError(f"command u = {msg.u!r} of DG {i} is not finite")
        with self.lock:
            k = self.tick
            if msg.tick < self.cmd_tick[i] or msg.tick > k:
                self.counters["stale_commands"] += 1
                return
            if msg.tick == self.cmd_tick[i]:
                self.counters["duplicate_commands"] += 1
                return
            # measurement-to-command latency of every first answer (late ones included)
            if 0 <= msg.tick < self._lat.shape[0] and msg.meas_stamp == self._stamp[msg.tick]:
                self._lat[msg.tick, i] = now - msg.meas_stamp
            if self.mode == "realtime" and msg.tick < k:
                self.counters["late_commands"] += 1  # arrived after its deadline: not applied
                self.cmd_tick[i] = msg.tick
                return
            self.u[i] = msg.u
            self.xi[i] = msg.xi
            self.cmd_tick[i] = msg.tick
            if self.mode == "lockstep" and self.ls_state == "cmds" and self._all_in(k):
                self._ls_complete()  # step and publish the next tick from this callback

    def _all_in(self, k) -> bool:
        for j in self.live:
            if self.cmd_tick[j] < k:
                return False
        return True

    def on_event(self, msg: P.EventMsg, sample):
        from dcmg_model.model import PlantState, apply_event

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
        self.state = PlantState.initial(self.scenario)
        # timeline: events at the first sample at or after their time (as offline)
        self.timeline: dict[int, list] = {}
        for t, evs in _event_groups(self.scenario):
            if t > self.T + 1e-12:
                continue  # beyond a shortened run
            k = min(self.n_steps, int(math.ceil(t / h - 1e-9)))
            self.timeline.setdefault(k, []).extend(evs)
        self.zoh = ZOHPlant(self.arr, self.state, h, self.xp[:N], self.substeps)
        self.applied_events: list[str] = []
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
        lat = self._lat[: self.tick + 1]
        lat = lat[lat > 0] / 1e3
        self.stats = {
            "mode": self.mode, "ticks": int(self.tick + 1), "n_steps": self.n_steps,
            "period_s": h, "wall_s": wall, "ticks_per_s": (self.tick + 1) / wall if wall > 0 else None,
            "deadline_misses": self.misses, "late_commands": int(self.counters["late_commands"]),
            "commands_expected": int((self.tick + 1) * N),
            "timeouts": self.timeouts, "step_overruns": self.step_overruns,
            "slip_s": self.slip_ns / 1e9,
            "latency_us": _pct(lat), "events": self.applied_events, "N": N,
            "counters": dict(self.counters),
        }
        log(self.name, f"{self.mode}: {self.tick + 1} ticks in {wall:.2f} s "
                       f"({self.stats['ticks_per_s']:.0f} ticks/s), misses {self.misses}, "
                       f"timeouts {self.timeouts}")
        if self.stats_out:
            Path(self.stats_out).write_text(json.dumps(self.stats, indent=2))
            np.save(str(Path(self.stats_out).with_suffix(".latency_ns.npy")), self._lat[: self.tick + 1])
        self.publish_status(self.status_msg(self.tick, text="done", values={
            "ticks_per_s": float(self.stats["ticks_per_s"] or 0.0), "wall_s": wall}))

    # ------------------------------------------------------------ one tick
    def _apply_events(self, k):
        """Events of tick k: the scenario's timeline, then live events (lock held)."""
        from dcmg_model.model import apply_event
        from dcmg_model.simulate import ZOHPlant

        N = self.N
        evs = list(self.timeline.get(k, []))
        if self.pending_events:
            live_ev = [m for m in self.pending_events if m.at_tick is None or m.at_tick <= k]
            self.pending_events = [m for m in self.pending_events if m not in live_ev]
            evs += [m.event for m in live_ev]
        if not evs:
            return []
        descr = [apply_event(self.grid, self.state, e) for e in evs]
        st, xp = self.state, self.xp
        xp[N:2 * N] = np.where(st.tripped, 0.0, xp[N:2 * N])  # breaker opens: current 0
        xp[2 * N:] = np.where(st.closed, xp[2 * N:], 0.0)
        self.zoh = ZOHPlant(self.arr, st, self.h, xp[:N], self.substeps)
        self.applied_events += [f"t={k * self.h:.4f}s: {d}" for d in descr]
        self.counters["events_applied"] += len(descr)
        return descr

    def _publish(self, k, descr, resend=False, only=None, final=False):
        """Measurements (and telemetry) of tick k (lock held)."""
        N, xp, st = self.N, self.xp, self.state
        V = xp[:N]
        I_t = xp[N:2 * N]
        I_load = st.loads.current(V)
        tmask = 0
        if st.tripped.any():
            for j in np.nonzero(st.tripped)[0]:
                tmask |= 1 << int(j)
        t_k = k * self.h
        enc, V_ = P.encode, P.SCHEMA_VERSION
        if not resend and not final:
            self.tick = k
            stamp = time.monotonic_ns()
            self.meas_stamp[:] = stamp
            if k < self._stamp.size:
                self._stamp[k] = stamp
            self.t_pub = time.monotonic()
        stamp = int(self.meas_stamp[0])
        for i in (range(N) if only is None else only) if not final else ():
            self.pub_meas[i].put(enc(P.Measurement(V_, k, t_k, i, float(V[i]), float(I_t[i]),
                                                   float(I_load[i]), tmask, stamp, resend)))
        if not resend and (k % self.telemetry_every == 0 or descr or final):
            ct, uu, xi = self.applied if self.applied is not None else (-1, [], [])
            self.pub_tel.put(enc(P.Telemetry(
                V_, k, t_k, V.tolist(), I_t.tolist(), I_load.tolist(), xp[2 * N:].tolist(),
                st.closed.tolist(), st.tripped.tolist(), st.loads.Y.tolist(),
                st.loads.I.tolist(), st.loads.P.tolist(), stamp, descr, ct, uu, xi, final)))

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
            self.cmd_event.wait(0.002)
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
        u = self.u.copy()
        self.applied = (k, u.tolist(), self.xi.tolist())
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
                u = self.u.copy()
                self.applied = (k - 1, u.tolist(), self.xi.tolist())
                self.xp = self.zoh.step(self.xp, u)
                descr = self._apply_events(k)
                self._publish(k, descr)
        time.sleep(self.h)
        with self.lock:
            self.applied = (self.tick, self.u.tolist(), self.xi.tolist())
            self._publish(self.tick, [], final=True)
        self.finished.set()

    def loop_once(self):
        k = self.tick - 1
        lat = float(self._lat[k].max() / 1e3) if 0 <= k < self._lat.shape[0] else 0.0
        self.publish_status(self.status_msg(self.tick, text=self.phase, values={
            "t": max(self.tick, 0) * self.h, "latency_us": lat}))

    def exit_code(self) -> int:
        return 1 if self.errors else 0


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
    p.add_argument("--telemetry-every", type=int, default=1, help="telemetry every n ticks")



def run(ns) -> int:
    """Run with parsed arguments (`dcmg plant` calls this)."""
    sc = scenario_from_args(ns)
    return Plant(sc, mode=ns.mode, period=ns.period, duration=ns.duration, substeps=ns.substeps,
                 timeout=ns.timeout, **zenoh_kw(ns), wait_start=not ns.no_wait_start,
                 stats_out=ns.stats_out, telemetry_every=ns.telemetry_every).run()


add_parser, main = service_cli('plant', 'plant emulator (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
