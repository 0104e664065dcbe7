"""`dcmg monitor`: a live terminal view of a running system.

Part of the control side: it reads only what instruments give (the `telemetry` readings,
statuses, commands; never the `truth` stream - the router's ACL denies it, services/security.py).
Shows per DG the PCC voltage, converter current (readings), share I_t/P_n, the config epoch
in force, the peers it listens to, its stale peers (lost links) and malformed
samples, and for the plant the tick, plant time, timing mode counters and the
measurement-to-command latency of the last tick.  Refreshes every `--every`
seconds; `--once` prints one frame after `--wait` seconds and exits (for scripts).
Attaches as a zenoh client of the launcher's router unless --mesh is given.
"""

from __future__ import annotations

import sys
import threading
import time

from . import protocol as P
from .options import MonitorOptions
from .runtime import Service, scenario_from_args, service_cli, zenoh_kw


class Monitor(Service):
    role = "monitor"

    def __init__(self, grid, opts: MonitorOptions | None = None, out=sys.stdout):
        opts = MonitorOptions() if opts is None else opts
        super().__init__(grid.name, None, status_period=opts.every, **zenoh_kw(opts))
        self.opts = opts
        self.grid = grid
        self.once = opts.once
        self.wait = opts.wait
        self.out = out
        self.lock = threading.Lock()
        self.tel: P.Telemetry | None = None
        self.status: dict[str, P.Status] = {}
        self.cmd: dict[int, P.Command] = {}
        self.t0 = time.monotonic()

    def open(self):
        if self.mesh:
            return super().open()
        import zenoh

        from .zsession import client_config

        self.session = zenoh.open(client_config(self.connect))
        self._io_thread = threading.Thread(target=self._io_loop, name="io", daemon=True)
        self._io_thread.start()
        return self.session

    def setup(self):
        k = self.keys
        self.subscribe(k.telemetry, P.Telemetry, self._on_tel)
        self.subscribe(f"{k.base}/status/**", P.Status, self._on_status)
        self.subscribe(f"{k.base}/cmd/*", P.Command, self._on_cmd)
        if self.mesh:
            self.declare_alive()

    def _on_tel(self, m, s):
        if not m.final:
            with self.lock:
                self.tel = m

    def _on_status(self, m, s):
        with self.lock:
            self.status[m.role if m.dg < 0 else f"{m.role}/{m.dg}"] = m

    def _on_cmd(self, m, s):
        if 0 <= m.dg < self.grid.N:
            with self.lock:
                self.cmd[m.dg] = m

    def frame(self) -> str:
        g = self.grid
        with self.lock:
            tel, st, cmd = self.tel, dict(self.status), dict(self.cmd)
        lines = [f"dcmg monitor - grid {g.name} ({g.N} DGs, {g.L} lines)"]
        pl = st.get("plant")
        if tel is None:
            lines.append("  (no telemetry yet)")
        else:
            lines.append(f"  tick {tel.tick}  t = {tel.t:.3f} s   plant: {pl.text if pl else '?'}  "
                         + (" ".join(f"{k}={v}" for k, v in sorted(pl.counters.items())
                                     if k in ("deadline_misses", "late_commands", "command_timeouts",
                                              "resends")) if pl else "")
                         + (f"  latency {pl.values.get('latency_us', 0):.0f} us" if pl else ""))
            lines.append(f"  {'DG':6} {'V [V]':>9} {'I_t [A]':>9} {'s [A/kW]':>9} {'epoch':>5}  "
                         f"{'peers':12} {'stale':8} {'bad':>4}")
            for i, dg in enumerate(g.dgs):
                c = st.get(f"controller/{i}")
                lines.append(
                    f"  {dg.name:6} {tel.V[i]:9.4f} {tel.I_t[i]:9.3f} {tel.I_t[i] / dg.P_n:9.3f} "
                    f"{(c.epoch if c else 0):5d}  {(c.text if c else '-'):12} "
                    f"{','.join(map(str, c.stale_peers)) if c and c.stale_peers else '-':8} "
                    f"{(c.counters.get('malformed', 0) if c else 0):4d}")
            closed = "".join("=" if x else "/" for x in tel.closed)
            lines.append(f"  lines {closed}  (= closed, / open); tripped: "
                         f"{[g.dgs[i].name for i, x in enumerate(tel.tripped) if x] or 'none'}")
        m = st.get("manager")
        if m is not None:
            lines.append(f"  manager: {m.text}; re-designs {m.counters.get('redesigns', 0)}, "
                         f"failed {m.counters.get('redesign_failed', 0)}, last reconfig "
                         f"{m.values.get('reconfig_s', -1) * 1e3:.0f} ms")
        return "\n".join(lines)

    def loop_once(self):
        if self.mesh:
            self.publish_status()
        if self.once:
            if time.monotonic() - self.t0 >= self.wait:
                print(self.frame(), file=self.out, flush=True)
                self.stop.set()
            return
        tty = self.out.isatty()
        print(("\x1b[2J\x1b[H" if tty else "") + self.frame() + ("" if tty else "\n"),
              file=self.out, flush=True)


def run(opts: MonitorOptions) -> int:
    """Run with its options (`dcmg monitor` calls this)."""
    sc = scenario_from_args(opts)
    return Monitor(sc.grid, opts).run()


add_parser, main = service_cli('monitor', 'live terminal view of a running system', __doc__,
                               MonitorOptions, run)


if __name__ == "__main__":
    sys.exit(main())
