"""What the plant sends every tick and what it measures of the answers.

:class:`TickPublisher` puts, per tick, the Measurement of every DG and the Telemetry of
the tick (on the `telemetry` key every `telemetry_every` ticks, when a breaker changes and
at the end) - both the *readings* of the plant's instruments (dcmg_model/sensors.py) - and,
in TruthBatch samples on `truth`, the ground truth of every tick to the recorder;
:class:`TickTimes` holds the publication stamp of every tick and the measurement-to-command
latency of every DG.  Neither locks: the plant calls them with its lock held (the batches
and the sensors' noise prefetch run on the service's I/O worker)."""

from __future__ import annotations

from array import array

import numpy as np
from msgspec import Raw

from dcmg_model.model import CPL_V_MIN, _cpl

from . import protocol as P

# a TruthBatch is sent before its rows reach this size: the low-latency transport does
# not fragment, and a sample larger than a zenoh batch (64 KiB) is dropped (measured: one
# batch of 50 rows of a 16-DG grid lost, caught by the recorder's completeness check)
TRACE_BATCH_BYTES = 32 * 1024


class TickPublisher:
    """The per-tick samples of the plant (docs/protocol.md): Measurement, Telemetry (the
    instruments' readings) and TruthBatch (the ground truth), from plain floats (one
    tolist() per tick) and plain-list copies of the plant state that only events change
    (:meth:`set_state`).  `sensors`: a dcmg_model.sensors.SensorModel (None: ideal
    instruments); `meter`: per line, whether its current is measured (else NaN)."""

    def __init__(self, N: int, h: float, telemetry_every: int, trace_batch: int, defer,
                 sensors=None, meter=None, mode: str = "lockstep"):
        from dcmg_model.sensors import BLOCK, SensorModel

        self.N, self.h, self.mode = N, h, mode
        self.telemetry_every = telemetry_every
        self.trace_batch = trace_batch
        self.defer = defer  # runs a function on the I/O worker
        self.sensors = SensorModel.off() if sensors is None else sensors
        self.meter = None if meter is None or all(meter) else [bool(m) for m in meter]
        self.block = BLOCK
        self._rows: list = []  # TruthRows of the ticks not yet sent in a TruthBatch
        self._rows_bytes = 0
        self._batch_seq = 0
        self._read = (-1, None)  # (tick, readings V, I_t, I_load, I_l) of the latest tick
        self._contacts = None  # the breakers of the latest Telemetry (a change: a Telemetry at once)
        self._held: list[bool] = []  # Telemetry.held (replaced, never mutated: a change is a new list)
        self.fw = None  # the converter execution: the firmware whose v_i the measurements carry
        self.fw_u = None  # and fw_u(k, xp): its commands now (Measurement.u_now)

    def declare(self, session, keys) -> None:
        N = self.N
        q = P.qos  # the QoS of each stream in this mode (protocol.QOS)
        self.pub_meas = [session.declare_publisher(keys.meas(i), **q("meas", self.mode)) for i in range(N)]
        self.pub_tel = session.declare_publisher(keys.telemetry, **q("telemetry", self.mode))
        self.pub_batch = session.declare_publisher(keys.truth, **q("truth", self.mode))
        # warm-up: the first sample on a key costs zenoh its route (measured: a ~10 ms stall of
        # the loop at the first batch); an empty batch with seq -1 (no rows; the recorder's
        # completeness checks count seq >= 0 only) takes that cost before the run
        self.pub_batch.put(P.encode(P.TruthBatchRaw(P.SCHEMA_VERSION, -1, [])))

    def set_state(self, st, reclose=(), dead=()) -> None:
        """Plain-list copies of the plant state `st` (loads, lines, breakers) after an event,
        with the closes held by the synchronism interlock and the de-energised PCCs
        (Telemetry.reclose, .dead; [] when none); the first noise block of the sensors is
        drawn here (before the run)."""
        self.state = st
        self._reclose, self._dead = list(reclose), list(dead)
        self._Y, self._I, self._P = st.loads.Y.tolist(), st.loads.I.tolist(), st.loads.P.tolist()
        self._closed, self._tripped = st.closed.tolist(), st.tripped.tolist()
        self._leaving = st.leaving.tolist() if st.leaving.any() else []  # (Telemetry.leaving)
        self.tmask = sum(1 << j for j, t in enumerate(self._tripped) if t)
        self.L = len(self._closed)
        if self._contacts is None:
            self.sensors.prefetch(0, self._channels(), ahead=0)

    def set_held(self, i: int, on: bool) -> None:
        """DG i's converter holds a command (on) or takes its controller's commands again
        (Telemetry.held; a change sends a Telemetry at the next tick)."""
        cur = self._held or [False] * self.N
        if cur[i] != on:
            new = list(cur)
            new[i] = on
            self._held = new if any(new) else []

    def _channels(self) -> dict[str, int]:
        return {"V": self.N, "I_t": self.N, "I_load": self.N, "I_l": self.L}

    def readings(self, k: int, V, I_t, I_load, I_l):
        """The instruments' readings of tick k (the same for its re-sends and closing row)."""
        if self._read[0] == k:
            return self._read[1]
        r = self.sensors.measure_all(k, V, I_t, I_load, I_l)
        if self.meter is not None:
            r = (r[0], r[1], r[2], [x if m else float("nan") for x, m in zip(r[3], self.meter)])
        self._read = (k, r)
        if k % self.block == self.block // 2 and self.sensors.enabled:  # the next noise block, off the tick
            self.defer(self.sensors.prefetch, k, self._channels())
        return r

    def publish(self, k, xp, descr, stamp, applied, resend=False, only=None, final=False) -> None:
        """Measurements of tick k (of DGs `only`, default all; none when final) with the
        plant state xp, and, unless a re-send, its Telemetry and TruthRow with the commands
        `applied` = (tick, u, xi, delta) of the last step."""
        N = self.N
        xl = xp.tolist()
        V, I_t, I_l = xl[:N], xl[N:2 * N], xl[2 * N:]
        Y, I, Pw = self._Y, self._I, self._P
        if min(V) >= CPL_V_MIN:
            I_load = [Y[i] * V[i] + I[i] + Pw[i] / V[i] for i in range(N)]  # Loads.current
        else:  # a collapsed bus (a de-energised island): I and P parts resistive (dcmg_model.model._cpl)
            ld = self.state.loads
            I_load = (ld.Y * xp[:N] + _cpl(ld.P, xp[:N], ld.I)[0]).tolist()
        t_k = k * self.h
        enc, V_ = P.encode, P.SCHEMA_VERSION
        mV, mI, mL, mIl = self.readings(k, V, I_t, I_load, I_l)
        if not final:
            tmask, Meas, pubs = self.tmask, P.Measurement, self.pub_meas
            fv = fu = None
            if self.fw is not None:
                fv, fu = self.fw.v.tolist(), self.fw_u(k, xp)
            for i in (range(N) if only is None else only):
                pubs[i].put(enc(Meas(V_, k, t_k, i, mV[i], mI[i], mL[i], tmask, stamp, resend,
                                     None if fv is None else fv[i], None if fu is None else fu[i])))
        if resend:
            return
        ct, uu, xi, dl = applied if applied is not None else (-1, [], [], [])
        contacts = (self._closed, self._tripped, self._leaving, self._reclose, self._dead, self._held)
        if k % self.telemetry_every == 0 or contacts != self._contacts or final:
            # at a fixed rate and when a status contact changes: never at a load event
            self._contacts = contacts
            self.pub_tel.put(enc(P.Telemetry(V_, k, t_k, mV, mI, mL, mIl, self._closed, self._tripped,
                                             stamp, ct, uu, xi, final, self._leaving, self._reclose,
                                             self._dead, self._held)))
        row = enc(P.TruthRow(V_, k, t_k, V, I_t, I_load, I_l, self._closed, self._tripped,
                             Y, I, Pw, stamp, descr, ct, uu, xi, final, self._leaving, dl))
        rows = self._rows
        rows.append(Raw(row))  # held as bytes: no objects for the garbage collector to walk
        self._rows_bytes += len(row)
        if len(rows) >= self.trace_batch or self._rows_bytes >= TRACE_BATCH_BYTES or final:
            self.flush()

    def flush(self) -> None:
        """Send the TruthRows held as one TruthBatch, from the I/O worker: a large sample
        must not hold up the next tick."""
        if self._rows:
            self.defer(self._put_batch, P.TruthBatchRaw(P.SCHEMA_VERSION, self._batch_seq, self._rows))
            self._batch_seq += 1
            self._rows = []
            self._rows_bytes = 0

    def _put_batch(self, msg: P.TruthBatchRaw) -> None:
        self.pub_batch.put(P.encode(msg))


class TickTimes:
    """Publication stamp [ns] of every tick and measurement-to-command latency [ns] of
    tick k, DG i (flat int64 arrays: cheap item access on the control path)."""

    def __init__(self, n_ticks: int, N: int):
        self.N = N
        self.lat = array("q", bytes(8 * n_ticks * N))  # [k * N + i]
        self.stamp = array("q", bytes(8 * n_ticks))

    def stamped(self, k: int, ns: int) -> None:
        if k < len(self.stamp):
            self.stamp[k] = ns

    def answered(self, tick: int, i: int, now: int, meas_stamp: int) -> None:
        """DG i's first answer to tick `tick` at `now` [ns]: its latency, if it answers the
        measurement published for that tick."""
        if 0 <= tick < len(self.stamp) and meas_stamp == self.stamp[tick]:
            self.lat[tick * self.N + i] = now - meas_stamp

    def latest_us(self, k: int) -> float:
        """The largest latency of tick k [us] (0 outside the run)."""
        N = self.N
        return max(self.lat[k * N:(k + 1) * N]) / 1e3 if 0 <= k < len(self.stamp) else 0.0

    def latency_ns(self, n: int) -> np.ndarray:
        """(n x N) latencies of the first n ticks [ns] (0: no answer measured)."""
        return np.frombuffer(self.lat, np.int64).reshape(-1, self.N)[:n]

    def stamps_ns(self, n: int) -> np.ndarray:
        return np.frombuffer(self.stamp, np.int64)[:n]


def pct(a: np.ndarray) -> dict:
    if a.size == 0:
        return {"n": 0}
    return {"n": int(a.size), "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "max": float(a.max()), "mean": float(a.mean())}
