"""`dcmg plant`: the plant emulator.

Integrates the nonlinear model of :mod:`dcmg_model` with the control period h
(1 ms default) by the same sample-and-hold propagator as the offline simulation
(:class:`dcmg_model.simulate.ZOHPlant`, ETD2RK with `--substeps` steps per
period), publishes a Measurement per DG every tick and a Telemetry sample every
`--telemetry-every` ticks and when a breaker changes - the readings of its instruments
(dcmg_model/sensors.py, `--sensor-noise on|off`, `--sensor-seed`) - and the ground truth
of every tick to the recorder in TruthBatch samples on `truth` (docs/protocol.md, "The
observation boundary"), holds the commands (zero-order hold) and applies the scenario's
events at the first tick at or after their time, and live EventMsg samples at the next
tick.  Its initial state is the closed-loop equilibrium of its true initial loads under
the design the manager serves on `design` (:func:`initial_state`).

Timing modes
  lockstep  tick k+1 is computed once the commands of tick k of every live
            controller are in (deterministic, as fast as the machine allows).
            A missing command is waited for `--timeout` seconds (the
            measurement is re-sent every 50 ms meanwhile), then the
            last command is held and the timeout counted.  Before publishing
            the activation tick of a new config epoch, the plant waits until
            every live controller of that epoch has acknowledged it.
  realtime  tick k is computed at wall time t0 + k h.  The command of tick k
            must arrive before the deadline of tick k+1; otherwise the
            previous command is held (a deadline miss) and the command, if it
            comes, is counted late.

What the plant does when a command stops coming: it holds the last command it
received from that controller (zero-order hold) and counts the tick.

The parts of the plant: services/plant_events.py (the event queue, the config epochs and
their acks), services/plant_io.py (the per-tick samples, the TruthBatch batching,
the sensors' readings, the tick stamps and latencies), services/plant_loops.py (the lockstep and realtime
loops), services/plant_zoh.py (the propagator).  The thread model: Plant's docstring.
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
from pathlib import Path

import msgspec
import numpy as np

from dcmg_model.sensors import SensorModel

from . import faults as F
from . import protocol as P
from .options import PlantOptions
from .plant_events import ConfigAcks, PlantEvents
from .plant_io import TickPublisher, TickTimes, pct
from .plant_loops import Lockstep, Realtime
from .plant_zoh import FastZOH
from dcmg_model.firmware import Firmware, command_now, propagate, sensor_noise
from .runtime import Service, log, scenario_from_args, service_cli, set_rt_priority, zenoh_kw


HOLD_TAU = P.HOLD_TAU  # [s] a silent controller's converter holds the mean of its commands over this


class Plant(Service):
    """The plant emulator service (see the module doc), with its options (PlantOptions).

    Thread model.  Four kinds of threads touch the plant; its state (tick, the held
    commands u/xi and their ticks, the plant state xp and propagator, the live set, the
    event queue, the config epochs, the lockstep state, the rows of the next
    TruthBatch) is guarded by one re-entrant lock, ``lock``:

    * the main thread (Service.run): opens the session, `setup` declares the publishers
      and subscribers and starts the plant thread, then `loop_once` publishes the status
      every 0.5 s until `stop`; at the end the session is closed.
    * the plant thread ("plant", `_main`): fetches the design from the manager's `design`
      queryable and computes x0 from it (initial_state),
      waits for the start and every controller's liveliness, then runs the timing loop:
      in realtime (plant_loops.Realtime) it steps every tick on the wall clock; in
      lockstep (plant_loops.Lockstep) it only watches the command and ack timeouts and
      re-sends; then writes the statistics and, with exit_after, sets `stop`.
    * zenoh's callback threads: on_command, on_ack, on_config, on_event, on_liveliness,
      on_control.  In lockstep the callback that brings the last command of tick k (or
      the last ack of an epoch activating at k+1) steps the plant and publishes tick k+1
      itself, under the lock: no thread hand-off on the control path.
    * the I/O worker ("io", Service.defer): puts the TruthBatch samples, so that a
      large sample never holds up a tick, and draws the sensors' next noise block.

    Threading Events: `started` (the launcher's start), `cmd_event` (wakes the lockstep
    fallback loop), `finished` (the last tick was published), `done` (the plant thread
    ended), `stop` (the service stops)."""

    role = "plant"

    def __init__(self, scenario, opts: PlantOptions | None = None, *, resend: float = 0.05,
                 exit_after: bool = True):
        opts = PlantOptions() if opts is None else opts
        super().__init__(scenario.grid.name, None, **zenoh_kw(opts))
        if opts.mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode {opts.mode!r}: expected lockstep or realtime")
        if not (opts.period > 0):
            raise ValueError(f"period = {opts.period!r} s must be positive")
        self.opts = opts
        self.scenario = scenario
        self.grid = scenario.grid
        self.mode = opts.mode
        self.realtime = opts.mode == "realtime"
        self.switch_interval = 0.0005  # Service.run: the GIL within 0.5 ms (default 5 ms)
        self.h = float(opts.period)
        self.hold_a = min(1.0, self.h / HOLD_TAU)  # the EWMA weight of a command (u_avg)
        self.T = float(scenario.duration if opts.duration is None else opts.duration)
        self.n_steps = int(round(self.T / self.h))
        self.timeout = opts.timeout
        self.resend = resend
        self.exit_after = exit_after
        self.rt_priority = opts.rt_priority  # SCHED_FIFO priority in force (0: normal), reported
        N = self.N = self.grid.N
        self.lock = threading.RLock()
        self.cmd_event = threading.Event()
        self.finished = threading.Event()
        self.started = threading.Event()
        self.done = threading.Event()
        self.phase = "waiting"
        self.tick = -1
        self.t_pub = 0.0  # when the current tick was published (monotonic [s])
        # per-DG state of the control path as plain lists (no numpy on scalars per tick)
        self.u = [0.0] * N
        # what a converter's watchdog keeps when its controller goes silent: the trailing mean
        # of its commands over HOLD_TAU (a single command carries the sensor noise that the
        # control law put into it: held as is behind R_t it can sink tens of amperes)
        self.u_avg: list[float | None] = [None] * N
        self.cmd_tick = [-1] * N  # latest tick with a command, per DG
        self.xi = [0.0] * N  # integrator states reported with the commands
        # the secondary states reported with the commands (when the Command carries them)
        self.has_delta = "delta" in P.Command.__struct_fields__
        self.delta = [0.0] * N
        self.applied = None  # (tick, u, xi, delta) of the last step, for the next telemetry
        self.live: set[int] = set()  # controllers with a liveliness token
        self.meas_stamp = 0  # [ns] publication stamp of the current tick
        self.misses = self.slip_ns = self.timeouts = self.step_overruns = 0
        self.events = PlantEvents(self.grid, self.h, self.counters)
        self.acks = ConfigAcks()
        self.times = TickTimes(self.n_steps + 1, N)
        self.sensors = SensorModel.for_grid(self.grid, opts.sensor_noise == "on", opts.sensor_seed)
        self.out = TickPublisher(N, self.h, max(1, int(opts.telemetry_every)), max(1, int(opts.trace_batch)),
                                 self.defer, self.sensors, [ln.meter for ln in self.grid.lines], mode=self.mode)
        self.lockstep = Lockstep(self)
        # the converter execution (dcmg_model/firmware.py): the converters' firmware runs the
        # local law at h / M on the set-points of the commands; None: the networked execution
        self.execution = opts.execution
        self.M = int(opts.primary_steps) if opts.execution == "converter" else 1
        self.fw: Firmware | None = None
        self.fw_noise = None
        self.fw_cache: dict = {}  # the lifted map of the primary periods (firmware.propagate)
        self.sp_tick = [-1] * N  # the tick of the set-point each converter holds
        # command-path faults (services/faults.py, stream cmd; dcmg drill, dcmg fault)
        self.cmd_faults = F.FaultFilter(-1, N, "cmd")

    @property
    def pending_events(self) -> list:
        """The live events received and not yet applied."""
        return self.events.pending

    # ------------------------------------------------------------ subscriptions
    def setup(self):
        k = self.keys
        self.out.declare(self.session, k)
        # one subscriber for the N command keys cmd/<i> (one callback thread instead of N);
        # on_command checks that the key of each sample is the key of the DG it names
        self._cmd_keys = [k.cmd(i) for i in range(self.N)]
        self.subscribe(f"{k.base}/cmd/*", P.Command, self.on_command)
        self.subscribe(k.events, P.EventMsg, self.on_event)
        self.subscribe(f"{k.base}/config/*", P.Config, self.on_config)
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, self.on_ack)
        self.subscribe(k.permit, P.Permit, self.on_permit)
        self.subscribe_faults(self.on_faults)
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
                self.hold(i)
        self.cmd_event.set()

    def hold(self, i: int) -> None:
        """(lock held) DG i's controller is silent: its converter holds the trailing mean of
        its commands (HOLD_TAU), not the last noisy sample; in the converter execution it keeps
        its last set-point and its local loop."""
        if self.fw is not None:
            self.counters[f"held.{i}"] += 1
            return
        if self.u_avg[i] is not None:
            self.u[i] = self.u_avg[i]
            self.counters[f"held.{i}"] += 1
            self.out.set_held(i, True)

    def missed(self, i: int) -> None:
        """(lock held) DG i's command of this tick is not there (late, lost): the policy
        (docs/protocol.md "The control loop") - in the networked execution the converter
        holds the trailing mean of the commands (HOLD_TAU) for this tick, as for a silent
        controller: the last command alone carries the sensor noise the law put into it,
        and holding it during a constant-power ramp drove the voltages 25 % off (10 % of the
        commands late; the trailing mean: 1.6 %, tests/services/drills/late-commands.toml);
        a converter keeps its set-point and its local loop."""
        if self.fw is None and self.u_avg[i] is not None:
            self.u[i] = self.u_avg[i]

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
        if sample is not None and str(sample.key_expr) != self._cmd_keys[i]:
            raise P.ProtocolError(f"command for DG {i} on {sample.key_expr}")
        if not math.isfinite(msg.u):
            raise P.ProtocolError(f"command u = {msg.u!r} of DG {i} is not finite")
        if self.execution == "converter":
            if msg.sp is None:
                raise P.ProtocolError(f"command of DG {i} (tick {msg.tick}) has no set-point (sp): the plant "
                                      "runs the converter execution (start the controllers with "
                                      "--execution converter)")
            try:
                msg.sp.check(i)
            except P.LawError as e:
                raise P.ProtocolError(str(e)) from None
        elif msg.sp is not None:
            raise P.ProtocolError(f"command of DG {i} (tick {msg.tick}) carries a set-point (sp): the plant runs "
                                  "the networked execution (start it with --execution converter)")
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
            self.times.answered(tick, i, now, msg.meas_stamp)
            cmd_tick[i] = tick
            if self.cmd_faults.faults and not self.cmd_faults.on_share(i, tick, msg):
                # removed or held back by a command-path fault (services/faults.py, stream cmd):
                # seen (the lockstep plant does not wait for it), not applied now
                self.counters[f"fault.cmd.{i}"] += 1
                self.missed(i)
            else:
                self._apply_command(i, msg, k)
            if not self.realtime:
                self.lockstep.on_command(k)  # step and publish the next tick from this callback

    def _apply_command(self, i: int, msg: P.Command, k: int, released: bool = False) -> None:
        """(lock held) DG i's command of tick msg.tick at the plant's tick k.  The policy for a
        late command (docs/protocol.md "The control loop"): a converter takes the newest
        set-point whenever it arrives (an older one than the set-point it holds is dropped); in
        the networked execution a command is applied only at its own tick (a late one is
        counted and dropped: the previous command is held, ZOH)."""
        tick = msg.tick
        if self.fw is not None:
            if tick <= self.sp_tick[i]:
                self.counters["older_setpoints"] += 1
                return
            self.sp_tick[i] = tick
            self.fw.take(i, msg.sp)
        if tick < k and (self.realtime or released):
            self.counters["late_commands"] += 1  # arrived after its deadline: not applied
            if self.fw is None:
                return
        if self.fw is None:
            if self.out._held and self.out._held[i]:
                if i not in self.live:
                    # a restarted controller answers measurements before its liveliness token: the
                    # plant does not wait for it yet, so those commands would land a tick or more
                    # late and be held (a noisy first command held for 6 ticks gave a 6.9 %
                    # excursion); the converter keeps the held value until the controller is live
                    # and the plant waits for it (lockstep) - its first command applied is on time
                    self.counters["commands_before_live"] += 1
                    return
                self.out.set_held(i, False)  # its controller is back
            self.u[i] = msg.u
            ua = self.u_avg[i]
            self.u_avg[i] = msg.u if ua is None else ua + self.hold_a * (msg.u - ua)
        self.xi[i] = msg.xi
        if self.has_delta:
            self.delta[i] = msg.delta

    def release_commands(self, k: int) -> None:
        """(lock held) The commands a delay fault held back whose tick has come (at the start
        of tick k, before its measurements go out)."""
        if self.cmd_faults.held:
            for msg in self.cmd_faults.due(k):
                self._apply_command(msg.dg, msg, k, released=True)

    def on_faults(self, msg, sample):
        with self.lock:
            if self.cmd_faults.update(msg):
                self.counters["fault_sets"] += 1
                if self.cmd_faults.faults:
                    log(self.name, f"fault set rev {msg.revision}: {len(self.cmd_faults.faults)} command-path fault(s)")

    def on_event(self, msg: P.EventMsg, sample):
        self.events.check_live(msg)  # raises (counted by the subscriber) for a bad event
        with self.lock:
            self.events.pending.append(msg)
        self.counters["events_received"] += 1

    def on_permit(self, msg: P.Permit, sample):
        """The synchronism check's answer to a held close (applied at the next tick)."""
        self.events.check_permit(msg)  # raises (counted by the subscriber) for a bad permit
        with self.lock:
            self.events.permits.append(msg)
        self.counters["permits_received"] += 1

    def on_config(self, msg: P.Config, sample):
        with self.lock:
            self.acks.config(msg)

    def on_ack(self, msg: P.ConfigAck, sample):
        with self.lock:
            self.acks.ack(msg)
            self.lockstep.on_ack()

    # ------------------------------------------------------------ the run
    def snapshot(self, k: int, u: list) -> tuple:
        """(tick, u, xi, delta) of the commands applied over [t_k, t_k+1) (lock held)."""
        return (k, u, self.xi[:], self.delta[:] if self.has_delta else [])

    def snapshot_now(self, k: int) -> tuple:
        """The snapshot of tick k without stepping (the closing row): the held commands, or
        in the converter execution the firmware's command on the state now and its v."""
        if self.fw is None:
            return self.snapshot(k, self.u[:])
        u = command_now(self.xp, self.fw, self.N, k * self.M, self.fw_noise)
        return (k, u.tolist(), self.fw.v.tolist(), self.delta[:])

    def advance(self, k: int) -> None:
        """(lock held) The plant over [t_k, t_k+1): the held commands (networked), or M
        primary periods of the converters' firmware on its set-points (converter, with the
        converters' own sensor noise); sets `applied` for the next tick's rows (the first
        primary command and the integrator states at t_k)."""
        if self.fw is None:
            u = self.u[:]
            self.applied = self.snapshot(k, u)
            self.xp = self.zoh.step(self.xp, u)
            return
        xi = self.fw.v.tolist()
        self.xp, u0 = propagate(self.zoh.z, self.xp, self.fw, self.M, self.N, k * self.M, self.fw_noise,
                                self.fw_cache)
        self.applied = (k, u0.tolist(), xi, self.delta[:])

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
        from dcmg_model.model import PlantState
        from dcmg_model.network import arrays as grid_arrays
        from dcmg_model.simulate import ZOHPlant

        N = self.N
        self.arr = grid_arrays(self.grid)
        if self.opts.design:  # the launcher's file: no start-up dependency on the manager's queryable
            from codesign.artifact import load_design
            design = load_design(self.opts.design)
        else:
            design = fetch_design(self)
        if design is None:  # stopped while waiting
            return
        x, idx = initial_state(self.scenario, design)
        self.idx = idx
        self.xp = idx.plant(x)
        if self.realtime:  # until the first commands arrive, hold the initial state's input
            self.u = [float(v) for v in x[:N] + self.arr.R_t * x[N:2 * N]]  # u = V + R_t I_t (dI_t/dt = 0)
        self.state = PlantState.initial(self.scenario)
        self.events.load_scenario(self.scenario, self.T, self.n_steps)
        if self.execution == "converter":
            self.fw = Firmware(N, self.h / self.M, v0=x[idx.v])
            self.fw_noise = sensor_noise(self.sensors, N)
            initial_setpoints(self.fw, self.scenario, design, x, idx, self.state, self.h)
            self.out.fw = self.fw
            self.out.fw_u = lambda k, xp: command_now(xp, self.fw, N, k * self.M, self.fw_noise).tolist()
        self.zoh = FastZOH(ZOHPlant(self.arr, self.state, self.h / self.M, self.xp[:N], self.opts.substeps), self.xp)
        self.out.set_state(self.state)
        # wait for the start (launcher) and for every controller to be alive
        self.phase = "waiting"
        t_wait = time.monotonic()
        while not self.stop.is_set():
            if (self.started.is_set() or not self.opts.wait_start) and len(self.live) >= N:
                break
            if time.monotonic() - t_wait > 120:
                raise RuntimeError(f"not started within 120 s (live controllers {sorted(self.live)})")
            time.sleep(0.005)
        if self.stop.is_set():
            return
        self.phase = "running"
        self.wall0 = time.perf_counter()
        (Realtime(self) if self.realtime else self.lockstep).run()
        self._report(time.perf_counter() - self.wall0)

    def _report(self, wall: float) -> None:
        """The run's statistics: counters, status, and the stats_out files."""
        N, n = self.N, self.tick + 1
        c = self.counters
        c["ticks"], c["deadline_misses"], c["timeouts"], c["step_overruns"] = (
            n, self.misses, self.timeouts, self.step_overruns)
        lat_ns = self.times.latency_ns(n)
        self.stats = {
            "mode": self.mode, "ticks": int(n), "n_steps": self.n_steps,
            "period_s": self.h, "wall_s": wall, "ticks_per_s": n / wall if wall > 0 else None,
            "deadline_misses": self.misses, "late_commands": int(self.counters["late_commands"]),
            "commands_expected": int(n * N), "timeouts": self.timeouts, "step_overruns": self.step_overruns,
            "slip_s": self.slip_ns / 1e9, "latency_us": pct(lat_ns[lat_ns > 0] / 1e3),
            "events": self.events.applied, "N": N, "rt_priority": self.rt_priority,
            "recloses": self.events.recloses,  # the synchronism check's answers (docs/drills.md)
            "reclose_pending": [self.grid.lines[l].name for l in sorted(self.events.reclose)],
            "counters": dict(self.counters),
            "sensors": {"noise": self.opts.sensor_noise, "seed": self.opts.sensor_seed,
                        "saturated": self.sensors.saturated, "model": self.sensors.describe()},
        }
        log(self.name, f"{self.mode}: {n} ticks in {wall:.2f} s ({self.stats['ticks_per_s']:.0f} ticks/s), "
                       f"misses {self.misses}, timeouts {self.timeouts}")
        if self.opts.stats_out:
            path = Path(self.opts.stats_out)
            path.write_text(json.dumps(self.stats, indent=2))
            np.save(str(path.with_suffix(".latency_ns.npy")), lat_ns)
            np.save(str(path.with_suffix(".stamp_ns.npy")), self.times.stamps_ns(n))  # publication of each tick
        self.publish_status(self.status_msg(self.tick, text="done", values={
            "ticks_per_s": float(self.stats["ticks_per_s"] or 0.0), "wall_s": wall}))

    # ------------------------------------------------------------ one tick (lock held)
    def _apply_events(self, k):
        """Events of tick k: the scenario's timeline, then live events; the propagator is
        rebuilt for the new state (breakers open: their currents 0)."""
        from dcmg_model.simulate import ZOHPlant

        descr = self.events.apply(k, self.state, self.xp)
        if descr is None:
            return []
        N, st, xp = self.N, self.state, self.xp
        xp[N:2 * N] = np.where(st.tripped, 0.0, xp[N:2 * N])  # breaker opens: current 0
        xp[2 * N:] = np.where(st.closed, xp[2 * N:], 0.0)
        self.zoh = FastZOH(ZOHPlant(self.arr, st, self.h / self.M, xp[:N], self.opts.substeps), xp)
        self.out.set_state(st, *self.events.contacts())
        return descr

    def _publish(self, k, descr, resend=False, only=None, final=False):
        """Tick k out (TickPublisher.publish); a new tick (not a re-send, not the closing
        row) is stamped first: the tick, its stamp, the time it was published."""
        if not resend and not final:
            self.tick = k
            stamp = time.monotonic_ns()
            self.meas_stamp = stamp
            self.times.stamped(k, stamp)
            self.t_pub = time.monotonic()
        self.out.publish(k, self.xp, descr, self.meas_stamp, self.applied, resend, only, final)

    def loop_once(self):
        lat = self.times.latest_us(self.tick - 1)
        # realtime: how far behind its schedule the run is, so far (the launcher says so while
        # it runs: launcher.Behind); read without the lock (statistics)
        k = max(self.tick, 0)
        self.publish_status(self.status_msg(self.tick, text=self.phase, values={
            "t": k * self.h, "latency_us": lat, "deadline_misses": float(self.misses),
            "commands_expected": float(k * self.N), "slip_s": self.slip_ns / 1e9,
            "step_overruns": float(self.step_overruns)}))

    def exit_code(self) -> int:
        return 1 if self.errors else 0


def fetch_design(p: "Plant"):
    """The design in force from the manager's `design` queryable (codesign.artifact), tried
    for 60 s; a malformed reply is counted (malformed.design) and asked again."""
    from codesign.artifact import loads_design
    from dcmg_model.schema import GridError

    deadline = time.monotonic() + 60.0
    while not p.stop.is_set() and time.monotonic() < deadline:
        try:
            for reply in p.session.get(p.keys.design, timeout=1.0):
                if reply.ok is not None:
                    return loads_design(reply.ok.payload.to_bytes(), f"reply on {p.keys.design}")
        except GridError as e:
            log(p.name, f"bad design: {e}", "error")
            p.counters["malformed.design"] += 1
        time.sleep(0.1)
    if p.stop.is_set():
        return None
    raise RuntimeError(f"no design from the manager (queryable {p.keys.design!r}) within 60 s")


def initial_state(scenario, design):
    """(x0, StateIndex): the closed-loop equilibrium of the scenario's true initial loads
    (its t = 0 events) under `design` (a codesign.artifact.Design), the secondary states
    delta held at 0 (dcmg_model.model.secondary_frozen) - the state the offline simulation
    starts from (dcmg_model.simulate.simulate), so that both begin alike."""
    from dcmg_model import model as M

    grid = scenario.grid
    st = M.PlantState.initial(scenario)
    law = design.law(grid)
    if hasattr(law, "set_active"):
        law.set_active(st.active)
    frozen = M.secondary_frozen(grid, law) if hasattr(M, "secondary_frozen") else None
    x = M.steady_state(grid, st, law, frozen=frozen)
    S = int(getattr(law, "S", 0))
    idx = M.StateIndex(grid.N, grid.L, S) if S else M.StateIndex(grid.N, grid.L)
    if x.size != idx.n:
        raise RuntimeError(f"initial state has {x.size} entries, expected {idx.n}")
    return x, idx


def initial_setpoints(fw, scenario, design, x, idx, state, h: float) -> None:
    """The set-points the converters' firmware starts with (the converter execution): each
    DG's law of `design` at the initial state x, delta 0 (dcmg_model.firmware.configure) -
    the firmware configured before the run, so that a converter that never hears its
    controller still runs its local loop."""
    from dcmg_model.firmware import configure

    law = design.law(scenario.grid)
    if hasattr(law, "set_active"):
        law.set_active(state.active)
    configure(fw, law, x[idx.I_t], h)


def run(opts: PlantOptions) -> int:
    """Run with its options (`dcmg plant` calls this)."""
    sc = scenario_from_args(opts)
    if opts.rt_priority and opts.mode != "realtime":
        raise SystemExit("dcmg plant: --rt-priority is for --mode realtime only")
    prio = set_rt_priority(opts.rt_priority, "plant")
    return Plant(sc, msgspec.structs.replace(opts, rt_priority=prio)).run()


add_parser, main = service_cli("plant", "plant emulator (a Zenoh service)", __doc__, PlantOptions, run)


if __name__ == "__main__":
    sys.exit(main())
