"""The manager's two detectors: pure state machines, no Zenoh, no threads, no sleeping
(the wall clock is injected), so that each rule is tested on its own.

* :class:`LostLinkDetector` - a consensus link is lost when its listener has reported
  it stale continuously for LOST_AFTER_TICKS plant ticks (and LOST_AFTER_S of wall time
  since that report arrived), or in two reports at the same tick LOST_AFTER_S apart
  (the plant's ticks are not advancing), both controllers alive and the link in force
  for LOST_GRACE_TICKS before it went stale.
* :class:`ChangeDetector` - the plant state the design in force was made for (the
  reference) against the plant state now: a line switched or a DG gone/back triggers at
  once, a load change beyond `threshold` (relative to nominal) once the loads have been
  steady `settle_ticks` ticks (a soft start is designed for at its end) or moving for
  LOAD_SETTLE_MAX_TICKS.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

LOST_AFTER_TICKS = 10  # a link reported stale this many plant ticks in a row is lost
LOST_AFTER_S = 0.05  # ... and reported at least this long ago [s wall] (a clearing report has arrived)
LOST_GRACE_TICKS = 100  # ... and the link in force this many ticks before it went stale
LOAD_SETTLE_TICKS = 10  # a load change is designed for once the loads are steady this many ticks
LOAD_SETTLE_MAX_TICKS = 500  # ... or this many ticks after they began to move (they never settle)

Link = tuple[int, int]  # (i, j): DG i listens to DG j


class LostLinkDetector:
    """Stale-share reports of the controllers -> confirmed lost links (see module doc)."""

    def __init__(self, N: int, clock: Callable[[], float] = time.monotonic):
        self.N = N
        self.clock = clock
        self.lost: set[Link] = set()  # confirmed lost
        self.lost_since: dict[Link, int] = {}  # lost link -> first tick reported stale
        self.stale_since: dict[Link, int] = {}  # link -> first tick reported stale
        self.stale_reports: dict[Link, int] = {}  # link -> reports naming it in a row
        self.stale_wall: dict[Link, float] = {}  # link -> arrival of its first stale report
        self.link_since: dict[Link, int] = {}  # link -> first tick it is in force

    def note_links(self, peers: dict[int, set[int]], activation: int, old: dict[int, set[int]] | None = None):
        """The links of a new epoch ({DG: peers it listens to}, active from `activation`): a
        link carried over from `old` keeps its tick, a new one starts at `activation`."""
        since = {}
        for i, js in peers.items():
            for j in js:
                l = (i, j)
                since[l] = self.link_since.get(l, activation) if old and j in old.get(i, ()) else activation
        self.link_since = since

    def report(self, dg: int, tick: int, stale_peers, live: set[int]) -> set[Link]:
        """A controller's status: the peers whose share is stale now.  Returns the links
        newly confirmed lost (a peer whose controller is gone is stale because it is
        absent, not because the link is lost: not counted)."""
        now_stale = {(dg, j) for j in stale_peers if 0 <= j < self.N and j in live}
        since, nrep = self.stale_since, self.stale_reports
        for l in [l for l in since if l[0] == dg and l not in now_stale]:
            del since[l]
            nrep.pop(l, None)
            self.stale_wall.pop(l, None)
        t_now = self.clock()
        for l in now_stale:
            if l not in since:
                since[l] = tick
                self.stale_wall[l] = t_now
            nrep[l] = nrep.get(l, 0) + 1
        # two reports at the same tick count only when LOST_AFTER_S apart: a periodic status
        # sent in the same millisecond as the stale-change report is not a stalled plant
        same = {l for l in now_stale if nrep[l] >= 2 and tick == since[l]
                and t_now - self.stale_wall.get(l, t_now) >= LOST_AFTER_S}
        return self._confirm(tick, live, same)

    def tick(self, tick: int, live: set[int]) -> set[Link]:
        """A plant tick (telemetry): links stale long enough become lost."""
        return self._confirm(tick, live) if self.stale_since else set()

    def _confirm(self, tick: int, live: set[int], same_tick=()) -> set[Link]:
        now = self.clock()
        since = self.stale_since
        ok = {l for l, k0 in since.items()
              if (tick - k0 >= LOST_AFTER_TICKS and now - self.stale_wall.get(l, now) >= LOST_AFTER_S)
              or l in same_tick}
        ok = {l for l in ok if l[0] in live and l[1] in live
              and since[l] - self.link_since.get(l, 1 << 62) >= LOST_GRACE_TICKS}
        new = ok - self.lost
        if not new or tick <= 0:
            return set()
        self.lost |= new
        for l in new:
            self.lost_since[l] = since[l]
        return new


class ChangeDetector:
    """The plant state now against the reference the design in force was made for."""

    def __init__(self, grid, reference, threshold: float = 0.05, settle_ticks: int = LOAD_SETTLE_TICKS):
        from dcmg_model.network import arrays as grid_arrays

        if not (threshold >= 0 and np.isfinite(threshold)):
            raise ValueError(f"threshold = {threshold!r}: expected a relative load change >= 0")
        if not 0 <= int(settle_ticks) <= 100000:
            raise ValueError(f"load_settle_ticks = {settle_ticks!r}: expected 0..100000 ticks")
        self.grid = grid
        self.threshold = float(threshold)
        self.settle_ticks = int(settle_ticks)
        self.nominal = grid_arrays(grid)
        self.ref = reference.copy()  # the plant state the design in force was made for
        self.state = reference.copy()  # the plant state now
        self._last = None  # the last observation (to skip repeats)
        self._moving: tuple[int, int] | None = None  # (first, last) tick of a load change not designed for

    def observe(self, tick: int, Y, I, P, closed, tripped, leaving) -> str:
        """One telemetry sample; returns the reason of a re-design ('' for none).  A reason
        re-bases the reference on the present state (the next change is measured from it)."""
        N = self.grid.N
        leaving = list(leaving) if len(leaving) else [False] * N
        key = (list(Y), list(I), list(P), list(closed), list(tripped), leaving)
        if key == self._last:
            if self._moving is None:
                return ""
            why = self._settled(tick)
        else:
            topo = key[3:] != self._last[3:] if self._last is not None else True
            self._last = key
            st = self.state
            st.loads.Y[:], st.loads.I[:], st.loads.P[:] = Y, I, P
            st.closed[:], st.tripped[:], st.leaving[:] = closed, tripped, leaving
            if topo or self.settle_ticks <= 0:  # a line or a breaker: at once
                self._moving = None
                why = self.changed()
            else:  # the loads moved: (re)start the settle clock
                first = tick if self._moving is None else self._moving[0]
                self._moving = (first, tick)
                why = self._settled(tick)
        if why:
            self.rebase()
        return why

    def rebase(self) -> None:
        self.ref = self.state.copy()

    def _settled(self, tick: int) -> str:
        first, last = self._moving
        if tick - last < self.settle_ticks and tick - first < LOAD_SETTLE_MAX_TICKS:
            return ""
        self._moving = None
        return self.changed()

    def changed(self) -> str:
        """The first difference between the state now and the reference, as a reason."""
        st, ref, g = self.state, self.ref, self.grid
        if not np.array_equal(st.closed, ref.closed):
            l = int(np.nonzero(st.closed != ref.closed)[0][0])
            return f"line {g.lines[l].name} {'closed' if st.closed[l] else 'opened'}"
        if not np.array_equal(st.gone, ref.gone):  # a leaving DG's breaker opening changes nothing more
            i = int(np.nonzero(st.gone != ref.gone)[0][0])
            how = "leaving" if st.leaving[i] else ("tripped" if st.tripped[i] else "joined")
            return f"DG {g.dgs[i].name} {how}"
        a = self.nominal
        for f, nom in (("Y", a.Y), ("I", a.I), ("P", a.P)):
            d = np.abs(getattr(st.loads, f) - getattr(ref.loads, f))
            scale = np.maximum(np.abs(nom), 1e-12)
            if np.any(d > self.threshold * scale):
                i = int(np.argmax(d / scale))
                return f"load {f} at {g.dgs[i].name} changed by {d[i] / scale[i]:.0%} of nominal"
        return ""
