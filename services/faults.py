"""Fault injection on the real message path (issue 5; docs/drills.md).

Faults act where a controller receives its peers' shares (`share/<j>` -> controller
i): every sample still arrives over Zenoh and is then dropped, held back (delay,
jitter) or passed by :class:`FaultFilter`.  Faults are switched at run time by a
:class:`FaultSet` published on ``dcmg/<grid>/faults/set`` (the whole set in force,
replacing the previous one; idempotent, so it can be re-sent); a tool that owns the
set (``dcmg drill``) also answers queries on ``dcmg/<grid>/faults/state`` so that a
(re)started controller gets it at once.

Each fault has a window of plant ticks [from_tick, until_tick) (until_tick = -1:
open ended), judged on the tick carried by the share sample itself, so that a
lockstep run with faults is deterministic (random loss draws from a hash of
(seed, i, j, tick), not from a clock).

Kinds (i = listening DG `dst`, j = sending DG `src`; -1 = every DG):
  drop     all shares j -> i are dropped
  loss     each share j -> i is dropped with probability p
  delay    each share j -> i is delivered delay_ticks (+ a deterministic draw in
           0..jitter_ticks) plant ticks late: held until the listener's tick reaches
           share.tick + delay; with p > 0 only that fraction of the shares (a
           deterministic draw per tick), with p = 0 every one
  isolate  DG `dst`'s controller is cut from its peers: every share it receives and
           every share of it received by the others is dropped

Lockstep: a dropped or held sample still counts as *seen* for tick k (`seen_tick`), so
the controller does not wait `--peer-timeout` for a share that the fault removed.

Stream ``cmd`` (``Fault.stream``; drop, loss, delay): the same filter where the plant
receives the commands (`cmd/<j>` -> plant; j = `src`, `dst` is -1): a removed command
counts as seen (the lockstep plant does not wait for it); a delayed one is delivered at
the plant's tick command.tick + delay.  What the plant does with a late command is its
policy (services/plant.py, docs/protocol.md "The control loop"): the networked
execution holds the previous command (a late one is not applied), a converter takes the
newest set-point whenever it arrives.
"""

from __future__ import annotations

import hashlib
import struct

import msgspec

from .protocol import SCHEMA_VERSION  # one wire schema version for every message
KINDS = ("drop", "loss", "delay", "isolate")
STREAMS = ("share", "cmd")  # the share path j -> i (controllers), the command path j -> plant


class Fault(msgspec.Struct, array_like=True, forbid_unknown_fields=True):
    kind: str  # one of KINDS
    dst: int = -1  # listening DG i (-1: every DG); the isolated DG for 'isolate'
    src: int = -1  # sending DG j (-1: every DG)
    p: float = 0.0  # loss probability [0, 1]; delay: the fraction of the messages delayed (0: all)
    delay_ticks: int = 0
    jitter_ticks: int = 0
    from_tick: int = 0
    until_tick: int = -1  # -1: open ended
    seed: int = 0
    stream: str = "share"  # one of STREAMS


class FaultSet(msgspec.Struct, tag="faults", tag_field="kind", array_like=True,
               forbid_unknown_fields=True):
    v: int
    faults: list[Fault] = []
    revision: int = 0
    source: str = ""


def set_key(keys) -> str:
    return keys.faults("set")


def state_key(keys) -> str:
    return keys.faults("state")


def check(f: Fault, N: int) -> None:
    """ValueError naming the field and value of an invalid fault."""
    if f.kind not in KINDS:
        raise ValueError(f"fault kind = {f.kind!r}: expected one of {', '.join(KINDS)}")
    if f.stream not in STREAMS:
        raise ValueError(f"fault {f.kind}: stream = {f.stream!r}: expected one of {', '.join(STREAMS)}")
    if f.stream == "cmd" and (f.kind == "isolate" or f.dst != -1):
        raise ValueError(f"fault {f.kind} on stream cmd: kind and dst = {f.dst}: the command path takes drop, "
                         "loss or delay of the commands of DG src (-1: every DG), dst = -1 (the plant)")
    for name in ("dst", "src"):
        x = getattr(f, name)
        if not -1 <= x < N:
            raise ValueError(f"fault {f.kind}: {name} = {x} outside -1..{N - 1}")
    if f.kind == "isolate" and f.dst < 0:
        raise ValueError("fault isolate: dst = -1; name the DG to isolate")
    if not 0.0 <= f.p <= 1.0:
        raise ValueError(f"fault {f.kind}: p = {f.p} outside [0, 1]")
    if f.delay_ticks < 0 or f.jitter_ticks < 0:
        raise ValueError(f"fault {f.kind}: delay_ticks = {f.delay_ticks}, jitter_ticks = "
                         f"{f.jitter_ticks} must be >= 0")
    if f.until_tick != -1 and f.until_tick < f.from_tick:
        raise ValueError(f"fault {f.kind}: until_tick = {f.until_tick} < from_tick = {f.from_tick}")


def encode(fs: FaultSet) -> bytes:
    return msgspec.msgpack.encode(fs)


def decode(data: bytes) -> FaultSet:
    """A FaultSet from the wire (ProtocolError naming the problem, as every message)."""
    from .protocol import decode as _decode

    return _decode(data, FaultSet)


def _u01(seed: int, i: int, j: int, tick: int, salt: int = 0) -> float:
    """A deterministic uniform draw in [0, 1) for (seed, i, j, tick)."""
    h = hashlib.blake2b(struct.pack("<qqqqq", seed, i, j, tick, salt), digest_size=8).digest()
    return int.from_bytes(h, "little") / 2.0 ** 64


class FaultFilter:
    """The receive-side filter of controller `dg` (stream 'share'), or of the plant's
    commands (dg = -1, stream 'cmd'); not thread-safe: the receiver's lock."""

    def __init__(self, dg: int, N: int, stream: str = "share"):
        self.dg = dg
        self.N = N
        self.stream = stream
        self.faults: list[Fault] = []
        self.revision = -1
        self.held: list[tuple[int, int, object]] = []  # (release tick, seq, share)
        self._seq = 0
        self.counters = {"dropped": 0, "lost": 0, "delayed": 0}

    def update(self, fs: FaultSet) -> bool:
        if fs.revision < self.revision:
            return False
        for f in fs.faults:
            check(f, self.N)
        self.faults = [f for f in fs.faults if f.stream == self.stream]
        self.revision = fs.revision
        return True

    def _applies(self, f: Fault, j: int, tick: int) -> bool:
        if tick < f.from_tick or (f.until_tick != -1 and tick >= f.until_tick):
            return False
        if f.kind == "isolate":
            return f.dst == self.dg or f.dst == j
        return f.dst in (-1, self.dg) and f.src in (-1, j)

    def on_share(self, j: int, tick: int, share):
        """What to do with the share of peer j of plant tick `tick`: the list of shares to
        deliver now (empty when dropped or held)."""
        if not self.faults:
            return [share]
        delay = 0
        for f in self.faults:
            if not self._applies(f, j, tick):
                continue
            if f.kind in ("drop", "isolate"):
                self.counters["dropped"] += 1
                return []
            if f.kind == "loss" and _u01(f.seed, self.dg, j, tick) < f.p:
                self.counters["lost"] += 1
                return []
            if f.kind == "delay":
                if f.p > 0.0 and _u01(f.seed, self.dg, j, tick, 2) >= f.p:
                    continue  # p > 0: only this fraction of the messages is delayed
                d = f.delay_ticks
                if f.jitter_ticks:
                    d += int(_u01(f.seed, self.dg, j, tick, 1) * (f.jitter_ticks + 1))
                delay = max(delay, d)
        if delay > 0:
            self._seq += 1
            self.held.append((tick + delay, self._seq, share))
            self.counters["delayed"] += 1
            return []
        return [share]

    def due(self, tick: int) -> list:
        """Held shares whose release tick is <= tick (in order)."""
        if not self.held:
            return []
        out = sorted((h for h in self.held if h[0] <= tick), key=lambda h: (h[0], h[1]))
        if out:
            self.held = [h for h in self.held if h[0] > tick]
        return [h[2] for h in out]
