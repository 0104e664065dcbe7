"""`dcmg recorder`: writes every stream under dcmg/<grid>/** to a trace.

The callback only appends (receive time, key, payload bytes) - decoding happens
when the recorder stops, so recording costs the control loop nothing but the
sample delivery.  Output (in --out):

* ``streams.parquet``: one row per sample: recv_ns, key, category, dg, tick, payload
  (MessagePack bytes, undecoded; `tick` is filled for messages that carry one, the
  first tick for a batch);
* ``recorder.json``: counts per category, malformed samples, ticks seen, and the
  completeness checks of the batched streams (docs/protocol.md).

Streaming: every FLUSH_S (0.5 s) the samples received since the last flush are written as
one complete Parquet file ``streams.parts/part-NNNNNN.parquet`` (recv_ns, key, payload;
written to a temporary name and renamed, so a part is whole or absent), so the recorder
holds at most that much in memory while it runs and a SIGKILL loses at most the last
half second; at a clean stop the parts are combined into ``streams.parquet`` (and removed).
:func:`load_streams` reads the parts when ``streams.parquet`` is missing (a recorder
killed), and :func:`combine_parts` makes ``streams.parquet`` from them afterwards (the
launcher does, for the trace up to the crash).

The per-tick streams reach the recorder batched: the plant's TruthBatch (`truth`, the
ground truth of every tick: noiseless states, ZIP loads, breakers, commands applied,
events) and each controller's ControllerLog (`log/<i>`, the shares and commands it
published), so that it handles a few samples per 50 ticks instead of several per tick.
``--streams essential`` records those and the event-driven streams (configs, acks,
events, status, control, faults); ``all`` records every key as well (the `telemetry`
readings and the `meas/<i>` measurements included).  The recorder is one of the two
readers of the truth (the drill judge, offline, is the other; the ACL of
services/security.py gives it to no one on the control side).

:func:`load_streams` decodes a streams file into per-kind row lists (batches expanded:
``truth`` holds one TruthRow per tick, ``share`` and ``cmd`` one message per tick as if
sent one by one; ``telemetry`` holds the readings samples when they were recorded).
"""

from __future__ import annotations

import collections
from collections.abc import Iterator
import json
import sys
import threading
import time
from pathlib import Path

from . import protocol as P
from .options import RecorderOptions
from .runtime import Service, log, scenario_from_args, service_cli, zenoh_kw

KINDS = {"meas": P.Measurement, "cmd": P.Command, "share": P.Share, "config": P.Config,
         "ack": P.ConfigAck, "telemetry": P.Telemetry, "events": P.EventMsg, "status": P.Status,
         "ctl": P.Control, "truth": P.TruthBatch, "log": P.ControllerLog}


# the batched per-tick streams (truth: the plant's ground truth of every tick; log/<i>: each
# controller's shares and commands) and the event-driven ones; not the per-tick keys meas,
# share, cmd, telemetry one sample at a time
ESSENTIAL = "truth,log,config,ack,events,status,ctl,faults"


FLUSH_S = 0.5  # [s] the samples are written out at least this often (streams.parts)
PARTS = "streams.parts"


def category(key: str) -> str:
    parts = str(key).split("/")
    return parts[2] if len(parts) > 2 else ""


class Recorder(Service):
    role = "recorder"

    def __init__(self, grid_name: str, opts: RecorderOptions):
        super().__init__(grid_name, None, **zenoh_kw(opts))
        self.opts = opts
        self.out = Path(opts.out)
        self.streams = opts.streams
        # (recv_ns, key, payload) since the last flush; a deque: the zenoh callbacks append
        # and the flush pops from the other end without a lock (both atomic)
        self.rows: collections.deque = collections.deque()
        self.lock = threading.Lock()
        self.parts = self.out / PARTS
        self.n_parts = self.n_samples = 0
        self._flushed = time.monotonic()

    def setup(self):
        rows = self.rows
        mono = time.monotonic_ns
        self.recording = True
        self.parts.mkdir(parents=True, exist_ok=True)
        for old in self.parts.glob("part-*.parquet"):  # a previous run's (a killed recorder)
            old.unlink()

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
        if time.monotonic() - self._flushed >= FLUSH_S:
            self.flush()
        self.publish_status(self.status_msg(values={"samples": float(self.n_samples + len(self.rows)),
                                                    "parts": float(self.n_parts)}))

    def flush(self) -> None:
        """The samples received since the last flush as the next part file."""
        with self.lock:
            self._flushed = time.monotonic()
            n = len(self.rows)
            if not n:
                return
            batch = [self.rows.popleft() for _ in range(n)]
            write_part(batch, self.parts / f"part-{self.n_parts:06d}.parquet")
            self.n_parts += 1
            self.n_samples += n

    def finish(self):
        self.recording = False  # (no undeclare here: the session's close does it)
        self.flush()
        summary = combine_parts(self.out)
        log(self.name, f"wrote {summary['samples']} samples to {self.out / 'streams.parquet'} "
                       f"(from {self.n_parts} parts)")


def write_part(rows, path: Path) -> None:
    """One part: (recv_ns, key, payload) rows as a whole Parquet file (temporary name, then
    renamed: a part is complete or absent)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({"recv_ns": pa.array([r[0] for r in rows], pa.int64()),
                      "key": pa.array([r[1] for r in rows], pa.string()),
                      "payload": pa.array([r[2] for r in rows], pa.binary())})
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(table, str(tmp), compression="none")
    tmp.replace(path)


def part_files(out: Path) -> list[Path]:
    """The part files in `out`/streams.parts, in order."""
    return sorted((Path(out) / PARTS).glob("part-*.parquet"))


def read_part(path: Path) -> list[tuple[int, str, bytes]]:
    import pyarrow.parquet as pq

    t = pq.read_table(str(path))
    return list(zip(t.column("recv_ns").to_pylist(), t.column("key").to_pylist(), t.column("payload").to_pylist()))


def read_parts(out: Path) -> list[tuple[int, str, bytes]]:
    """Every sample of the part files in `out`/streams.parts, in order."""
    rows = []
    for p in part_files(out):
        rows += read_part(p)
    return rows


def combine_parts(out: Path) -> dict:
    """streams.parquet and recorder.json from the part files (then removed), one part at a
    time (memory: one part, whatever the length of the run); the summary."""
    out = Path(out)
    w = StreamsWriter(out)
    try:
        for p in part_files(out):
            w.add(read_part(p))
    finally:
        summary = w.close()
    for p in part_files(out):
        p.unlink()
    try:
        (out / PARTS).rmdir()
    except OSError:
        pass
    return summary


def write_streams(rows, out: Path) -> dict:
    """streams.parquet and recorder.json of `rows` (recv_ns, key, payload); the summary."""
    w = StreamsWriter(Path(out))
    w.add(rows)
    return w.close()


class StreamsWriter:
    """streams.parquet written in row groups as samples are added (`add`), with the
    recorder.json summary kept up to date incrementally (`close` writes it): counts per
    category, malformed samples, distinct ticks, and the completeness of the batched streams."""

    def __init__(self, out: Path):
        out.mkdir(parents=True, exist_ok=True)
        self.out = out
        self.writer = None
        self.samples = 0
        self.counts: dict[str, int] = {}
        self.malformed: dict[str, int] = {}
        self.tick_set: set[int] = set()
        self.batch_ticks: list[int] = []  # ticks of the TruthBatch rows, in arrival order
        self.batch_seqs: list[int] = []
        self.final_rows = 0
        self.logs: dict[int, dict] = {}  # dg -> seqs, commands, shares of its ControllerLogs

    def add(self, rows) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not rows:
            return
        cats, dgs, ticks = [], [], []
        for _, key, data in rows:
            c = category(key)
            cats.append(c)
            tick, dg = self._note(c, data)
            dgs.append(int(dg))
            ticks.append(int(tick))
        table = pa.table({"recv_ns": pa.array([r[0] for r in rows], pa.int64()),
                          "key": pa.array([r[1] for r in rows], pa.string()),
                          "category": pa.array(cats, pa.string()),
                          "dg": pa.array(dgs, pa.int32()), "tick": pa.array(ticks, pa.int64()),
                          "payload": pa.array([r[2] for r in rows], pa.binary())})
        if self.writer is None:
            self.writer = pq.ParquetWriter(str(self.out / "streams.parquet"), table.schema, compression="zstd")
        self.writer.write_table(table)
        self.samples += len(rows)

    def _note(self, c: str, data: bytes) -> tuple[int, int]:
        """Count one sample; its (tick, dg) for the table's columns (-1 where it has none)."""
        self.counts[c] = self.counts.get(c, 0) + 1
        typ = KINDS.get(c)
        tick, dg = -1, -1
        if typ is None:
            return tick, dg
        try:
            m = P.decode(data, typ)
        except P.ProtocolError:
            self.malformed[c] = self.malformed.get(c, 0) + 1
            return tick, dg
        tick = getattr(m, "tick", -1)
        tick = -1 if tick is None else tick
        dg = getattr(m, "dg", -1)
        if c == "telemetry" and not m.final:
            self.tick_set.add(m.tick)
        elif c == "truth":
            if m.seq >= 0:  # seq -1: the plant's warm-up sample (no rows)
                self.batch_seqs.append(m.seq)
            tick = m.rows[0].tick if m.rows else -1
            for r in m.rows:
                if r.final:
                    self.final_rows += 1
                else:
                    self.batch_ticks.append(r.tick)
        elif c == "log":
            lg = self.logs.setdefault(m.dg, {"seqs": [], "commands": 0, "shares": 0, "final": 0,
                                             "cmd_ticks": set()})
            if m.seq >= 0:  # seq -1: the controller's warm-up sample (empty)
                lg["seqs"].append(m.seq)
            lg["commands"] += len(m.commands)
            lg["shares"] += len(m.shares)
            lg["final"] += int(m.final)
            lg["cmd_ticks"].update(x.tick for x in m.commands)
            tick = m.commands[0].tick if m.commands else -1
        return tick, dg

    def close(self) -> dict:
        """Close streams.parquet (an empty one when nothing was added) and write recorder.json."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self.writer is None:
            pq.write_table(pa.table({"recv_ns": pa.array([], pa.int64()), "key": pa.array([], pa.string()),
                                     "category": pa.array([], pa.string()), "dg": pa.array([], pa.int32()),
                                     "tick": pa.array([], pa.int64()), "payload": pa.array([], pa.binary())}),
                           str(self.out / "streams.parquet"), compression="zstd")
        else:
            self.writer.close()
            self.writer = None
        tick_set = self.tick_set | set(self.batch_ticks)
        summary = {"samples": self.samples, "counts": self.counts, "malformed": self.malformed,
                   "ticks": len(tick_set),  # distinct plant ticks recorded (truth rows, telemetry samples)
                   "max_tick": max(tick_set) if tick_set else -1}
        if self.batch_seqs:
            # completeness of the batched streams: every batch (no gap in seq), every tick once
            bt = sorted(self.batch_ticks)
            summary["truth"] = {
                "batches": len(self.batch_seqs), "rows": len(self.batch_ticks), "final_rows": self.final_rows,
                "missing_batches": _gaps(self.batch_seqs),
                "duplicate_ticks": len(bt) - len(set(bt)),
                "contiguous": bool(bt) and bt[0] == 0 and bt[-1] - bt[0] + 1 == len(set(bt))}
        if self.logs:
            summary["logs"] = {str(d): {"logs": len(lg["seqs"]), "missing_logs": _gaps(lg["seqs"]),
                                        "final": lg["final"], "commands": lg["commands"],
                                        "shares": lg["shares"], "command_ticks": len(lg["cmd_ticks"])}
                               for d, lg in sorted(self.logs.items())}
        (self.out / "recorder.json").write_text(json.dumps(summary, indent=2))
        return summary


def _gaps(seqs) -> int:
    """How many sequence numbers are missing between 0 and the largest seen (per process:
    a restarted process starts again at 0, so repeats are allowed)."""
    s = set(seqs)
    return (max(s) + 1 - len(s)) if s else 0


def iter_samples(path) -> Iterator[tuple[int, str, bytes]]:
    """(recv_ns, key, payload) of every sample of a streams file, in arrival order, read a row
    group at a time (memory of one group, whatever the length of the run); where no
    streams.parquet exists (a recorder killed before it combined its parts), of the parts."""
    import pyarrow.parquet as pq

    path = Path(path)
    if path.exists():
        f = pq.ParquetFile(str(path))
        for b in f.iter_batches(columns=["recv_ns", "key", "payload"], batch_size=4096):
            yield from zip(b.column(0).to_pylist(), b.column(1).to_pylist(), b.column(2).to_pylist())
        return
    files = part_files(path.parent)
    if not files and not (path.parent / PARTS).exists():
        raise FileNotFoundError(f"{path}: no such file (and no {PARTS} beside it)")
    for fp in files:
        yield from read_part(fp)


def iter_stream(path, cats) -> Iterator[tuple[str, object]]:
    """(category, decoded message) of the samples of `cats` (iter_samples: a streams file or
    the parts of a killed recorder), in arrival order.  Malformed samples are skipped
    (recorder.json counts them)."""
    import pyarrow.parquet as pq

    cats, path = set(cats), Path(path)
    if path.exists():  # the combined file: its category column (nothing else is read)
        rows = ((c, d) for b in pq.ParquetFile(str(path)).iter_batches(columns=["category", "payload"],
                                                                       batch_size=4096)
                for c, d in zip(b.column(0).to_pylist(), b.column(1).to_pylist()))
    else:
        rows = ((category(k), d) for _, k, d in iter_samples(path))
    for c, data in rows:
        if c in cats:
            try:
                yield c, P.decode(data, KINDS[c])
            except P.ProtocolError:
                pass


def load_streams(path, kinds=None) -> dict[str, list]:
    """{category: [decoded messages in arrival order]} of a streams.parquet (malformed skipped);
    `kinds`: decode only these categories (default: every kind of KINDS).

    Batches are expanded: ``truth`` holds the TruthRows of the TruthBatch samples (one per
    plant tick and the closing row: the ground truth, what the trace and the drill judge
    read), ``cmd`` and ``share`` the commands and shares of the ControllerLog samples
    (``log``) when those keys were not recorded one by one.  ``telemetry`` holds the
    Telemetry samples (the instruments' readings, every few ticks) only when that key was
    recorded (``--streams all``)."""
    out: dict[str, list] = {}
    for c, m in iter_stream(path, KINDS if kinds is None else kinds):
        out.setdefault(c, []).append(m)
    return _expand(out)


def _expand(out: dict[str, list]) -> dict[str, list]:
    """The batches expanded (load_streams)."""
    if out.get("truth"):
        out["truth"] = [r for b in out["truth"] for r in b.rows]
    if out.get("log"):
        if not out.get("cmd"):
            out["cmd"] = [c for lg in out["log"] for c in lg.commands]
        if not out.get("share"):
            out["share"] = [s for lg in out["log"] for s in lg.shares]
    return out


def run(opts: RecorderOptions) -> int:
    """Run with its options (`dcmg recorder` calls this)."""
    sc = scenario_from_args(opts)
    return Recorder(sc.grid.name, opts).run()


add_parser, main = service_cli('recorder', 'record every stream of a running system', __doc__,
                               RecorderOptions, run)


if __name__ == "__main__":
    sys.exit(main())
