"""The manager's two detectors: pure state machines, no Zenoh, no threads, no sleeping
(the wall clock is injected), so that each rule is tested on its own.

* :class:`LostLinkDetector` - a consensus link is lost when its listener has reported
  it stale continuously for LOST_AFTER_TICKS plant ticks, judged on the reports' own ticks:
  a report at least LOST_AFTER_TICKS after the first one of the run still names it (the
  controller sends one then, its "still stale" report, protocol.STALE_CONFIRM_TICKS; a
  controller's reports come in the order of their ticks), or two reports at the same tick
  LOST_AFTER_S apart (the plant's ticks are not advancing), both controllers alive and the
  link in force for LOST_GRACE_TICKS before it went stale.  Telemetry never confirms a loss:
  it can run ahead of a clearing report still queued (a jittered delay around the stale
  threshold flips the reported set every few ticks).
* :class:`ChangeDetector` - the measured telemetry against the estimate the design in
  force was made for (services/manager/estimate.py): a line switched or a DG gone/back
  (status contacts) triggers at once; a load change when a DG's measured load current,
  referred to V_ref and averaged over LOAD_WINDOW_TICKS, differs from the reference by
  more than its threshold, designed for once the window mean has been steady for
  `settle_ticks` ticks (a soft start at its end) or LOAD_SETTLE_MAX_TICKS after it began
  to move; a load's incremental conductance that the voltage excursions show outside the
  band the design covers triggers too.

The load rule (all currents at V_ref; n = the samples in the window, sigma_I the noise
of one reading, sigma_ref that of the reference level):

    threshold_i = max(threshold x I_nom,i, K_SIGMA sqrt(sigma_I^2 / n + sigma_ref^2))
    moving      when |window mean - reference| > threshold_i for some DG
    moved       when the window mean leaves +/- tolerance_i of where it last moved (that
                point follows the window mean for one window after a move, while the
                window fills), tolerance_i = max(threshold x I_nom,i / 2, K_MOVE sigma_I sqrt(2 / n))
    designed    when not moved for settle_ticks (and a whole window since it began), or
                LOAD_SETTLE_MAX_TICKS after it began; a trigger if the estimate's level
                is still beyond threshold_i from the reference.

I_nom,i is the DG's nominal load current at V_ref (the design's first declared load
state; at least LOAD_SCALE_MIN of the DGs' mean).  With telemetry every 5 ticks and the
defaults (threshold 0.05, window 20 ticks, settle 50 ticks) a 10 % step is designed for
55 to 66 ticks after it, at most window + settle + 2 samples (docs/drills.md "Load changes
measured", tests/services/test_manager_estimate.py).
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from ..protocol import STALE_CONFIRM_TICKS

LOST_AFTER_TICKS = STALE_CONFIRM_TICKS  # a link reported stale this many plant ticks in a row is lost
LOST_AFTER_S = 0.05  # two reports at one tick this far apart [s wall]: the plant is not advancing
LOST_GRACE_TICKS = 100  # ... and the link in force this many ticks before it went stale
RESTORE_AFTER_TICKS = 200  # a lost link whose shares are fresh again this many plant ticks is restored
LOAD_SETTLE_TICKS = 50  # a load change is designed for once the loads are steady this many ticks
LOAD_SETTLE_MAX_TICKS = 500  # ... or this many ticks after they began to move (they never settle)
LOAD_WINDOW_TICKS = 20  # the window of the measured load currents [ticks]
FIRST_ESTIMATE_TICKS = 100  # the first estimate (the first reference) is made from this many ticks
K_SIGMA = 5.0  # the threshold is at least K_SIGMA sigma of (window mean - reference)
K_MOVE = 4.0  # a move is K_MOVE sigma of the difference of two window means
K_SLOPE = 5.0  # a slope outside the covered band by K_SLOPE sigma triggers (a test repeated at every pair: as K_SIGMA)
LOAD_SCALE_MIN = 0.1  # I_nom,i is at least this fraction of the DGs' mean nominal load current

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
        self.fresh_since: dict[Link, int] = {}  # lost link -> first tick its listener reported it fresh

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
        # the run of LOST_AFTER_TICKS on this report's tick; two reports at the same tick count
        # only when LOST_AFTER_S apart: a periodic status sent in the same millisecond as the
        # stale-change report is not a stalled plant
        ok = {l for l in now_stale if tick - since[l] >= LOST_AFTER_TICKS
              or (nrep[l] >= 2 and tick == since[l] and t_now - self.stale_wall.get(l, t_now) >= LOST_AFTER_S)}
        return self._confirm(live, ok) if tick > 0 else set()  # tick 0: the plant has not started

    def fresh(self, dg: int, tick: int, fresh_peers, live: set[int]) -> set[Link]:
        """A controller's status: the watched peers (its lost links, Config.watch) whose shares
        are fresh again.  Returns the lost links to restore: reported fresh in every report
        since one at least RESTORE_AFTER_TICKS plant ticks before this one (a report without
        the peer starts over), both ends live."""
        now = {(dg, j) for j in fresh_peers if (dg, j) in self.lost}
        for l in [l for l in self.fresh_since if l[0] == dg and l not in now]:
            del self.fresh_since[l]
        out = set()
        for l in now:
            k0 = self.fresh_since.setdefault(l, tick)
            if tick - k0 >= RESTORE_AFTER_TICKS and l[0] in live and l[1] in live:
                out.add(l)
        for l in out:
            self.lost.discard(l)
            self.fresh_since.pop(l, None)
            self.lost_since.pop(l, None)
            self.stale_since.pop(l, None)
            self.stale_reports.pop(l, None)
            self.stale_wall.pop(l, None)
        return out

    def _confirm(self, live: set[int], ok: set[Link]) -> set[Link]:
        since = self.stale_since
        ok = {l for l in ok if l[0] in live and l[1] in live
              and since[l] - self.link_since.get(l, 1 << 62) >= LOST_GRACE_TICKS}
        new = ok - self.lost
        self.lost |= new
        for l in new:
            self.lost_since[l] = since[l]
        return new


class ChangeDetector:
    """The measured telemetry against the estimate the design in force was made for (see
    the module doc).  `state` is the manager's view of the plant: the estimated loads (the
    point of the last snapshot, an equivalent ZIP load) and the breakers now; `ref` that
    view when the design in force was made; `estimate` the snapshot it was made for
    (services/manager/estimate.py: LoadEstimate, with the band its certificate covers)."""

    def __init__(self, grid, design, threshold: float = 0.05, settle_ticks: int = LOAD_SETTLE_TICKS,
                 window_ticks: int = LOAD_WINDOW_TICKS):
        from dcmg_model.model import PlantState

        from .estimate import LoadEstimator, declared_loads, envelope, level_slope

        if not (threshold >= 0 and np.isfinite(threshold)):
            raise ValueError(f"threshold = {threshold!r}: expected a relative load change >= 0")
        if not 0 <= int(settle_ticks) <= 100000:
            raise ValueError(f"load_settle_ticks = {settle_ticks!r}: expected 0..100000 ticks")
        if not 1 <= int(window_ticks) <= 100000:
            raise ValueError(f"window_ticks = {window_ticks!r}: expected 1..100000 ticks")
        self.grid, N = grid, grid.N
        self.threshold = float(threshold)
        self.settle_ticks = int(settle_ticks)
        self.V0 = float(grid.V_ref)
        states = declared_loads(design, grid)
        self.est = LoadEstimator(N, self.V0, *envelope(states, self.V0), int(window_ticks))
        a_nom, _ = level_slope(states[0], self.V0)
        self.I_nom = np.maximum(a_nom, LOAD_SCALE_MIN * max(float(a_nom.mean()), 1e-9))  # [A] at V_ref
        self.state = PlantState(states[0].copy(), np.ones(grid.L, bool), np.zeros(N, bool))
        self.ref = self.state.copy()  # the view the design in force was made for
        self.estimate = None  # LoadEstimate of the design in force (None before the first window)
        self.ref_level = np.zeros(N)  # [A] at V_ref: the reference, refined while the loads are steady
        self.ref_n = np.ones(N)  # samples behind it
        self.ready = False  # the first estimate is made
        self._seen = False
        self._moving: list[int] | None = None  # [first tick, last tick it moved] of a load change
        self._anchor = None  # the window mean where it last moved
        self._slope_seen = -1  # the estimator's slope-data version last checked

    # ------------------------------------------------------------ rules
    def thresholds(self) -> np.ndarray:
        """threshold_i [A] at V_ref (module doc)."""
        _, sI = self.est.sigma()
        n = max(self.est.window()[2], 1)
        sref = sI / np.sqrt(self.ref_n)
        return np.maximum(self.threshold * self.I_nom, K_SIGMA * np.sqrt(sI**2 / n + sref**2))

    def tolerances(self) -> np.ndarray:
        _, sI = self.est.sigma()
        n = max(self.est.window()[2], 1)
        return np.maximum(0.5 * self.threshold * self.I_nom, K_MOVE * sI * np.sqrt(2.0 / n))

    def observe(self, tick: int, V, I_load, closed, tripped, leaving) -> str:
        """One telemetry sample (measured V [V], I_load [A] per DG, finite; the breakers);
        returns the reason of a re-design ('' for none).  A reason re-bases the reference
        on a new snapshot of the estimate (the next change is measured from it)."""
        st = self.state
        st.closed[:], st.tripped[:] = closed, tripped
        st.leaving[:] = leaving if len(leaving) else False
        self.est.observe(tick, V, I_load)
        if not self._seen:  # the first sample: the breakers as they are
            self._seen = True
            self.ref.closed[:], self.ref.tripped[:], self.ref.leaving[:] = st.closed, st.tripped, st.leaving
        why = self.topology()
        if why:  # a line or a breaker: at once
            self._end_move()
            self.rebase()
            return why
        if not self.ready:
            if self.est.span >= max(FIRST_ESTIMATE_TICKS, self.est.window_ticks):  # the reference, no change
                self.rebase()
                self.ready = True
            return ""
        return self._loads(tick) or self._slope()

    def _loads(self, tick: int) -> str:
        m = self.est.referred()
        if self._moving is None:
            out = np.abs(m - self.ref_level) > self.thresholds()
            if not out.any():  # steady: the reference is refined (a drift still shows against it)
                self.ref_n += 1
                self.ref_level += (self.est.last_x - self.ref_level) / self.ref_n
                return ""
            self._moving, self._anchor = [tick, tick], m.copy()
            self.est.frozen |= out
            self.est.restart(out)
            if self.settle_ticks <= 0:
                return self._settled()
        else:
            moved = np.abs(m - self._anchor) > self.tolerances()
            if moved.any():
                self._anchor = np.where(moved, m, self._anchor)
                self._moving[1] = tick
                self.est.frozen |= moved
                self.est.restart(moved)
            elif tick - self._moving[1] <= self.est.window_ticks:  # the window still fills after the move:
                self._anchor = m.copy()  # the level starts from what it holds
                self.est.restart(self.est.frozen)
        first, last = self._moving
        if ((tick - last >= self.settle_ticks and tick - first >= self.est.window_ticks)
                or tick - first >= LOAD_SETTLE_MAX_TICKS):
            return self._settled()
        return ""

    def _settled(self) -> str:
        lvl, ref = self.est.level.copy(), self.ref_level
        d = lvl - ref
        out = np.abs(d) > self.thresholds()
        self._end_move()
        if not out.any():  # it came back: nothing to design for
            return ""
        i = int(np.argmax(np.where(out, np.abs(d) / self.I_nom, -1.0)))
        why = (f"load at {self.grid.dgs[i].name} changed by {d[i] / self.I_nom[i]:+.0%} of nominal "
               f"(measured {lvl[i]:.3g} A at {self.V0:g} V, was {ref[i]:.3g} A)")
        self.est.jump(np.where(out, d, 0.0))
        self.rebase()
        return why

    def _slope(self) -> str:
        if self.est.version == self._slope_seen:
            return ""
        self._slope_seen = self.est.version
        g, s = self.est.slope_data()
        b = self.estimate.band
        lo, hi = np.array(b.g_lo), np.array(b.g_hi)
        out = (g - K_SLOPE * s > hi) | (g + K_SLOPE * s < lo)
        if not out.any():
            return ""
        i = int(np.nonzero(out)[0][0])
        why = (f"load at {self.grid.dgs[i].name}: incremental conductance {g[i]:.3g} +/- {s[i]:.2g} S, "
               f"outside the covered [{lo[i]:.3g}, {hi[i]:.3g}] S")
        self.rebase()
        return why

    def _end_move(self) -> None:
        self._moving = self._anchor = None
        self.est.frozen[:] = False

    @property
    def moving(self) -> bool:
        return self._moving is not None

    # ------------------------------------------------------------ reference
    def rebase(self) -> None:
        """A new snapshot of the estimate becomes the reference (a design is made for it);
        its current band is +/- threshold_i (a smaller change is never detected)."""
        self.ref_n = np.maximum(self.est.n, 1.0)  # (the threshold of the new reference)
        est = self.est.snapshot(self.thresholds())
        self.estimate = est
        self.ref_level = est.level.copy()
        self.state.loads = est.loads.copy()
        self.ref = self.state.copy()

    def refresh(self) -> None:
        """Before a re-design for another reason (a link, a controller): the latest estimate,
        unless a load change is in progress (it will trigger its own)."""
        if self.ready and not self.moving:
            self.rebase()

    def resume(self, ref, band) -> None:
        """A restarted manager: the saved view `ref` (PlantState) and the band of the design in
        force (EstimateBand or None); the loads now are compared with it."""
        from .estimate import estimate_from_band

        self.ref = ref.copy()
        self.state = ref.copy()
        self._seen = True
        if band is not None:
            self.estimate = estimate_from_band(band)
            self.ref_level, self.ref_n = self.estimate.level.copy(), np.full(self.grid.N, 1e9)  # as saved
            self.state.loads = self.estimate.loads.copy()
            self.ref.loads = self.estimate.loads.copy()
            self.ready = True

    def topology(self) -> str:
        """The first difference of the breakers between now and the reference, as a reason."""
        st, ref, g = self.state, self.ref, self.grid
        if not np.array_equal(st.closed, ref.closed):
            l = int(np.nonzero(st.closed != ref.closed)[0][0])
            return f"line {g.lines[l].name} {'closed' if st.closed[l] else 'opened'}"
        if not np.array_equal(st.gone, ref.gone):  # a leaving DG's breaker opening changes nothing more
            i = int(np.nonzero(st.gone != ref.gone)[0][0])
            how = "leaving" if st.leaving[i] else ("tripped" if st.tripped[i] else "joined")
            return f"DG {g.dgs[i].name} {how}"
        return ""
