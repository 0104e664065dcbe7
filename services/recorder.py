"""`dcmg recorder`: writes every stream under dcmg/<grid>/** to a trace.

The callback only appends (receive time, key, payload bytes) - decoding happens
when the recorder stops, so recording costs the control loop nothing but the
sample delivery.  Output (in --out):

* ``streams.parquet``: one row per sample: recv_ns, key, category, dg, tick, payload
  (MessagePack bytes, undecoded; `tick` is filled for messages that carry one);
* ``recorder.json``: counts per category, malformed samples, ticks seen.

:func:`load_streams` decodes a streams file into per-kind row lists.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

from . import protocol as P
from .runtime import Service, common_args, log, scenario_from_args, zenoh_kw, service_cli

KINDS = {"meas": P.Measurement, "cmd": P.Command, "share": P.Share, "config": P.Config,
         "ack": P.ConfigAck, "telemetry": P.Telemetry, "events": P.EventMsg, "status": P.Status,
         "ctl": P.Control}


# every stream but the per-DG measurements, shares and commands, which telemetry
# already holds (V, I_t, I_load of every DG each tick, s_i = I_ti / P_ni, and the
# commands u_i with the integrator states v_i the plant applied)
ESSENTIAL = "telemetry,config,ack,events,status,ctl,faults"


def category(key: str) -> str:
    parts = str(key).split("/")
    return parts[2] if len(parts) > 2 else ""


class Recorder(Service):
    role = "recorder"

    def __init__(self, grid_name: str, out: str, connect: str | None = None,
                 streams: str = "all", listen: str | None = None, mesh=(), mesh_size=None):
        super().__init__(grid_name, None, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        self.out = Path(out)
        self.streams = streams
        self.rows: list[tuple[int, str, bytes]] = []
        self.lock = threading.Lock()

    def setup(self):
        rows = self.rows
        mono = time.monotonic_ns
        self.recording = True

        def cb(sample):
            if self.recording:
                rows.append((mono(), str(sample.key_expr), sample.payload.to_bytes()))

        if self.streams == "all":
            self.subs = [self.session.declare_subscriber(self.keys.all, cb)]
        else:
            cats = [c.strip() for c in self.streams.split(",") if c.strip()]
            self.subs = [self.session.declare_subscriber(f"{self.keys.base}/{c}/**", cb) for c in cats]
        self.declare_alive()

    def on_control(self, msg, sample):
        pass  # the recorder stops on SIGTERM/SIGINT only, after everything else

    def loop_once(self):
        self.publish_status(self.status_msg(values={"samples": float(len(self.rows))}))

    def finish(self):
        self.recording = False  # (no undeclare here: the session's close does it)
        write_streams(list(self.rows), self.out)
        log(self.name, f"wrote {len(self.rows)} samples to {self.out / 'streams.parquet'}")


def write_streams(rows, out: Path) -> dict:
    import pyarrow as pa
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    cats, dgs, ticks = [], [], []
    counts: dict[str, int] = {}
    malformed: dict[str, int] = {}
    tick_set: set[int] = set()
    for _, key, data in rows:
        c = category(key)
        cats.append(c)
        counts[c] = counts.get(c, 0) + 1
        typ = KINDS.get(c)
        tick, dg = -1, -1
        if typ is not None:
            try:
                m = P.decode(data, typ)
                tick = getattr(m, "tick", -1) if not isinstance(getattr(m, "tick", -1), type(None)) else -1
                dg = getattr(m, "dg", -1)
                if c == "telemetry" and not m.final:
                    tick_set.add(m.tick)
            except P.ProtocolError:
                malformed[c] = malformed.get(c, 0) + 1
        dgs.append(int(dg))
        ticks.append(int(tick))
    table = pa.table({"recv_ns": pa.array([r[0] for r in rows], pa.int64()),
                      "key": pa.array([r[1] for r in rows], pa.string()),
                      "category": pa.array(cats, pa.string()),
                      "dg": pa.array(dgs, pa.int32()), "tick": pa.array(ticks, pa.int64()),
                      "payload": pa.array([r[2] for r in rows], pa.binary())})
    pq.write_table(table, str(out / "streams.parquet"), compression="zstd")
    summary = {"samples": len(rows), "counts": counts, "malformed": malformed,
               "telemetry_ticks": len(tick_set),
               "max_tick": max(tick_set) if tick_set else -1}
    (out / "recorder.json").write_text(json.dumps(summary, indent=2))
    return summary


def load_streams(path) -> dict[str, list]:
    """{category: [decoded messages in arrival order]} of a streams.parquet (malformed skipped)."""
    import pyarrow.parquet as pq

    t = pq.read_table(str(path), columns=["category", "payload"])
    out: dict[str, list] = {}
    for c, data in zip(t.column("category").to_pylist(), t.column("payload").to_pylist()):
        typ = KINDS.get(c)
        if typ is None:
            continue
        try:
            out.setdefault(c, []).append(P.decode(data, typ))
        except P.ProtocolError:
            pass
    return out


def _args(p):
    common_args(p)
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--streams", default="all",
                   help="'all' (every key under dcmg/<grid>/) or a comma list of categories, "
                        f"e.g. {ESSENTIAL} (meas, share and cmd are implied by telemetry)")




def run(ns) -> int:
    """Run with parsed arguments (`dcmg recorder` calls this)."""
    sc = scenario_from_args(ns)
    return Recorder(sc.grid.name, ns.out, **zenoh_kw(ns), streams=ns.streams).run()


add_parser, main = service_cli('recorder', 'record every stream of a running system', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
