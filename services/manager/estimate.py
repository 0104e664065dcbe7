"""The manager's load estimate, from what the instruments give (issue 11 item 2).

The manager measures, per DG i, the PCC voltage V_i and the load current I_load,i, both
noisy (dcmg_model/sensors.py: Gaussian noise of 0.1 % / 0.5 % of full scale, 16-bit
quantisation).  It never sees the load's ZIP parameters.  Near V0 = the grid's V_ref a
ZIP load (Eq:LoadModel, I_Li(V) = Y V + I + P / V) is, to first order,

    I_Li(V) = a_i + g_i (V - V0),   a_i = I_Li(V0) [A],   g_i = dI_Li/dV at V0 [S]      (E1)

with g = Y - P / V0^2.  ``a`` is observable from the current; ``g`` only when the voltage
moves; the Z/I/P split behind (a, g) is not observable from small voltage deviations.

The estimator (:class:`LoadEstimator`), per DG, vectorised over the DGs:

* noise: sigma of the readings from the median of |successive differences| of the last
  NOISE_SAMPLES samples (sigma = 1.4826 median / sqrt 2: a load step is one outlier),
  recomputed every NOISE_EVERY samples;
* level a: the mean of the readings referred to V0 by (E1), x = I_load - g (V - V0), since
  the load last moved (``restart``), with a memory of LEVEL_MEMORY samples; sigma_a =
  sigma_I / sqrt(n);
* incremental conductance g: from pairs of window means (V, I) at least one window apart
  whose voltages differ by more than SLOPE_K sigma of their difference, while this DG's
  load is not moving (``frozen``), z = dI/dV with variance 2 (s_I^2 + g^2 s_V^2) / (n dV^2)
  combined by inverse variance (a scalar recursive least squares); a pair whose z lies
  outside the physical range [-a/V0, a/V0] of a non-negative ZIP load by more than 3
  sigma is a load change, not a slope, and is dropped.  Its prior is the envelope: the
  normalised slopes gamma = V0 g / a of the design's declared load states (Design.
  load_states), at least GAMMA_MIN_SPAN wide: g in [gamma_lo, gamma_hi] a / V0.  The band
  of g is the data's +/- BAND_K sigma intersected with the envelope, or the data's alone
  (within the physical range) once they are the narrower or contradict the envelope.  A detected load change of delta_a adds a part of unknown
  composition (``jump``): g moves by gamma_mid delta_a / V0, its variance grows by
  (gamma_half delta_a / V0)^2.

The estimate of a DG (:class:`LoadEstimate`, a snapshot taken when a design is made):

* the point (for dcmg_model.equilibrium.operating_point): the equivalent ZIP load with
  current a at V0 and slope g - a constant-current load plus an impedance (g >= 0) or a
  constant-power load (g < 0) that gives the slope;
* the band (for the certificate): current at V0 in [a - d_a, a + d_a] (d_a = the
  detection threshold, or BAND_K sigma_a if larger: a smaller change is never detected,
  so the design must cover it), g in its band, and every Z/I/P composition with those.
  The tight sector (codesign.errormodel.tight_sector, errata 3) of a load with (a, g) is
  Y_A - g + P (1/(V_r V_min) - 1/V0^2) above and Y_A - g - P (1/V0^2 - 1/(V_r V_max))
  below: linear in g and in the CPL part P, which for given (a, g) ranges over
  [max(0, -g V0^2), (a - g V0) V0 / 2].  So four states span it exactly: (a_hi, g_lo, P_max),
  (a_hi, g_hi, P_max), (a_lo, g_lo, P_min), (a_lo, g_hi, P_min) (:func:`band_states`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from codesign.artifact import EstimateBand
from dcmg_model.equilibrium import Loads

NOISE_SAMPLES = 256  # samples of the noise estimate (successive differences)
NOISE_EVERY = 8  # the noise estimate is recomputed every this many samples
LEVEL_MEMORY = 2000  # samples: the level's memory while the load is steady (10 s at 5 ticks a sample)
SLOPE_K = 4.0  # a voltage excursion used for the slope: > SLOPE_K sigma of the window means' difference
ANCHOR_MAX_TICKS = 200  # a pair's first window is at most this old [ticks]
BAND_K = 3.0  # the bands are +/- BAND_K sigma
SLOPE_FLOOR = 0.02  # one pair's slope sigma is at least this fraction of the physical range a / V0
GAMMA_MIN_SPAN = 0.5  # the envelope of normalised slopes V0 g / a is at least this wide
MAD = 1.4826  # sigma of a normal = MAD x median absolute deviation


def declared_loads(design, grid) -> list[Loads]:
    """The load states the design declares (Design.load_states, the engineer's envelope),
    or the grid's nominal loads for an older design file without them."""
    ls = getattr(design, "load_states", None) or []
    if not ls:
        return [Loads.nominal(grid)]
    N = grid.N
    out = []
    for n, s in enumerate(ls):
        if not (len(s.Y) == len(s.I) == len(s.P) == N):
            raise ValueError(f"design.load_states[{n}] has {len(s.Y)}/{len(s.I)}/{len(s.P)} entries, expected "
                             f"{N} (one per DG)")
        out.append(Loads(np.array(s.Y, float), np.array(s.I, float), np.array(s.P, float)))
    return out


def level_slope(loads: Loads, V0: float) -> tuple[np.ndarray, np.ndarray]:
    """(a, g) of (E1): the current at V0 [A] and the incremental conductance there [S]."""
    return loads.current(np.full(len(loads.Y), V0)), loads.Y - loads.P / V0**2


def envelope(states: list[Loads], V0: float) -> tuple[np.ndarray, np.ndarray]:
    """Per DG [gamma_lo, gamma_hi]: the normalised slopes V0 g / a of the declared states,
    widened to at least GAMMA_MIN_SPAN about their middle, within [-1, 1] (all-CPL to all-Z)."""
    gam = []
    for s in states:
        a, g = level_slope(s, V0)
        gam.append(np.where(a > 1e-9, V0 * g / np.maximum(a, 1e-9), np.nan))
    G = np.array(gam)
    lo = np.where(np.all(np.isnan(G), 0), 0.0, np.nanmin(np.where(np.isnan(G), np.inf, G), 0))
    hi = np.where(np.all(np.isnan(G), 0), 0.0, np.nanmax(np.where(np.isnan(G), -np.inf, G), 0))
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, GAMMA_MIN_SPAN / 2)
    return np.clip(mid - half, -1.0, 1.0), np.clip(mid + half, -1.0, 1.0)


def equivalent_loads(a, g, V0: float) -> Loads:
    """The point estimate as a ZIP load: current a at V0 and slope g (clipped to the
    physical [-a/V0, a/V0]): constant current plus an impedance (g >= 0) or a CPL (g < 0)."""
    a = np.maximum(np.asarray(a, float), 0.0)
    g = np.clip(np.asarray(g, float), -a / V0, a / V0)
    Y = np.maximum(g, 0.0)
    P = np.maximum(-g, 0.0) * V0**2
    return Loads(Y, np.maximum(a - Y * V0 - P / V0, 0.0), P)


def band_states(a_lo, a_hi, g_lo, g_hi, V0: float) -> list[Loads]:
    """The four ZIP load states that span the tight sector of every load with current at V0
    in [a_lo, a_hi] and slope in [g_lo, g_hi] (module doc)."""
    out = []
    for a, g, most_cpl in ((a_hi, g_lo, True), (a_hi, g_hi, True), (a_lo, g_lo, False), (a_lo, g_hi, False)):
        a = np.maximum(np.asarray(a, float), 0.0)
        g = np.clip(np.asarray(g, float), -a / V0, a / V0)
        P = (a - g * V0) * V0 / 2 if most_cpl else np.maximum(-g * V0**2, 0.0)
        Y = np.maximum(g + P / V0**2, 0.0)
        out.append(Loads(Y, np.maximum(a - Y * V0 - P / V0, 0.0), np.maximum(P, 0.0)))
    return out


@dataclass
class LoadEstimate:
    """A snapshot of the estimate (module doc): the point, the band's states and record."""

    loads: Loads  # the point estimate, an equivalent ZIP load
    level: np.ndarray  # [A] a per DG
    level_sigma: np.ndarray  # [A]
    slope: np.ndarray  # [S] g per DG (the band's middle)
    band: EstimateBand
    states: list[Loads] = field(default_factory=list)  # the band's load states

    def holds(self, other: "LoadEstimate", skip=None) -> bool:
        """Whether this band's box (current at V0, slope) contains `other`'s: then so does
        its tight sector (the sector's bounds are monotone in the box, module doc).  `skip`:
        a boolean per DG left out (the shed loads of a de-energised island)."""
        b, o = self.band, other.band
        keep = np.ones(len(b.I_lo), bool) if skip is None else ~np.asarray(skip, bool)
        return bool(np.all((np.array(o.I_lo) >= np.array(b.I_lo) - 1e-12)[keep])
                    and np.all((np.array(o.I_hi) <= np.array(b.I_hi) + 1e-12)[keep])
                    and np.all((np.array(o.g_lo) >= np.array(b.g_lo) - 1e-12)[keep])
                    and np.all((np.array(o.g_hi) <= np.array(b.g_hi) + 1e-12)[keep]))

    def widened(self, factor: float) -> "LoadEstimate":
        """The same estimate with its current band `factor` times as wide (what a re-design
        certifies, so that a later estimate near this one is covered by it)."""
        b = self.band
        lo, hi = np.array(b.I_lo), np.array(b.I_hi)
        mid, half = (lo + hi) / 2, factor * (hi - lo) / 2
        lo, hi = np.maximum(mid - half, 0.0), mid + half
        nb = EstimateBand(V0=b.V0, I_lo=lo.tolist(), I_hi=hi.tolist(), g_lo=list(b.g_lo), g_hi=list(b.g_hi))
        return LoadEstimate(loads=self.loads, level=self.level, level_sigma=self.level_sigma, slope=self.slope,
                            band=nb, states=band_states(lo, hi, np.array(b.g_lo), np.array(b.g_hi), b.V0))


def declared_bands(states: list[Loads], V0: float, half, gamma_lo, gamma_hi, widen: float) -> list[LoadEstimate]:
    """The bands a manager certifies ahead (the "loads" contingencies): around each declared
    load state's current at V0, +/- widen x half [A], the envelope's slopes, any composition
    - the band an estimate of that state has before the voltage has moved, widened as a
    re-design's is.  Only the design's declared states are used (never the plant's)."""
    out = []
    for s in states:
        a, _ = level_slope(s, V0)
        lo, hi = np.maximum(a - widen * np.asarray(half, float), 0.0), a + widen * np.asarray(half, float)
        glo = np.minimum(gamma_lo * lo, gamma_lo * hi) / V0
        ghi = np.maximum(gamma_hi * lo, gamma_hi * hi) / V0
        band = EstimateBand(V0=V0, I_lo=lo.tolist(), I_hi=hi.tolist(), g_lo=glo.tolist(), g_hi=ghi.tolist())
        g = (glo + ghi) / 2
        out.append(LoadEstimate(loads=equivalent_loads(a, g, V0), level=a, level_sigma=np.zeros_like(a), slope=g,
                                band=band, states=band_states(lo, hi, glo, ghi, V0)))
    return out


def union_band(ests: list[LoadEstimate]) -> LoadEstimate:
    """The smallest band holding every band of `ests` (per DG the hull of their boxes)."""
    V0 = ests[0].band.V0
    lo = np.min([e.band.I_lo for e in ests], axis=0)
    hi = np.max([e.band.I_hi for e in ests], axis=0)
    glo = np.min([e.band.g_lo for e in ests], axis=0)
    ghi = np.max([e.band.g_hi for e in ests], axis=0)
    band = EstimateBand(V0=V0, I_lo=lo.tolist(), I_hi=hi.tolist(), g_lo=glo.tolist(), g_hi=ghi.tolist())
    a, g = (lo + hi) / 2, (glo + ghi) / 2
    return LoadEstimate(loads=equivalent_loads(a, g, V0), level=a, level_sigma=np.zeros_like(a), slope=g, band=band,
                        states=band_states(lo, hi, glo, ghi, V0))


def estimate_from_band(band: EstimateBand) -> LoadEstimate:
    """The snapshot a saved band stands for (a restarted manager): the middle of the band."""
    lo, hi = np.array(band.I_lo, float), np.array(band.I_hi, float)
    glo, ghi = np.array(band.g_lo, float), np.array(band.g_hi, float)
    a, g = (lo + hi) / 2, (glo + ghi) / 2
    return LoadEstimate(loads=equivalent_loads(a, g, band.V0), level=a, level_sigma=np.zeros_like(a), slope=g,
                        band=band, states=band_states(lo, hi, glo, ghi, band.V0))


class LoadEstimator:
    """The per-DG estimate of (E1) from the measured (V, I_load) pairs (module doc)."""

    def __init__(self, N: int, V0: float, gamma_lo, gamma_hi, window_ticks: int):
        if not window_ticks >= 1:
            raise ValueError(f"window_ticks = {window_ticks!r}: expected >= 1 tick")
        self.N, self.V0, self.window_ticks = N, float(V0), int(window_ticks)
        self.gamma_lo, self.gamma_hi = np.asarray(gamma_lo, float), np.asarray(gamma_hi, float)
        self.win: deque = deque()  # (tick, V, I) of the window
        self._sV, self._sI = np.zeros(N), np.zeros(N)  # sums over the window
        self._sigma = (np.zeros(N), np.zeros(N))
        self._first_tick = None
        self._dI = np.zeros((NOISE_SAMPLES, N))
        self._dV = np.zeros((NOISE_SAMPLES, N))
        self._nd = 0  # differences held
        self._last = None  # the last (tick, V, I)
        self.level = np.zeros(N)
        self.n = np.zeros(N)  # samples behind the level
        self.info = np.zeros(N)  # slope data, information form: sum w, sum w z (no prior)
        self.info_z = np.zeros(N)
        self._data = (np.zeros(N), np.full(N, np.inf))  # (g, sigma_g) of the data (slope_data)
        self.version = 0  # counts the changes of the slope data
        self.frozen = np.zeros(N, bool)  # load moving: no slope updates
        self._anchor = None  # (tick, V, I) window means of a pair's first window
        self.last_x = np.zeros(N)  # the last sample referred to V0 by (E1) [A]
        self.pairs = 0  # slope observations used
        self.samples = 0

    # ------------------------------------------------------------ noise, window
    def sigma(self) -> tuple[np.ndarray, np.ndarray]:
        """(sigma_V [V], sigma_I [A]) of one reading, per DG (0 before two samples)."""
        return self._sigma

    def _noise(self) -> None:
        k = min(self._nd, NOISE_SAMPLES)
        c = MAD / np.sqrt(2.0)
        self._sigma = (c * np.median(np.abs(self._dV[:k]), axis=0), c * np.median(np.abs(self._dI[:k]), axis=0))

    def window(self) -> tuple[np.ndarray, np.ndarray, int]:
        """(mean V, mean I_load, number of samples) of the window."""
        n = len(self.win)
        if n == 0:
            return np.full(self.N, self.V0), np.zeros(self.N), 0
        return self._sV / n, self._sI / n, n

    @property
    def span(self) -> int:
        """Ticks from the first sample to the last (0 before two)."""
        return self._last[0] - self._first_tick if self.samples >= 2 else 0

    @property
    def ready(self) -> bool:
        """A full window has been seen."""
        return self.span >= self.window_ticks

    def referred(self) -> np.ndarray:
        """The window's load current referred to V0 by (E1) [A] (the detector's statistic)."""
        V, I, _ = self.window()
        return I - self.slope_point() * (V - self.V0)

    # ------------------------------------------------------------ the slope
    def envelope_g(self, a_lo=None, a_hi=None) -> tuple[np.ndarray, np.ndarray]:
        """The envelope's slopes [S] for a load current at V0 in [a_lo, a_hi] (default: the level)."""
        lo = np.maximum(self.level if a_lo is None else a_lo, 0.0) / self.V0
        hi = np.maximum(self.level if a_hi is None else a_hi, 0.0) / self.V0
        return np.minimum(self.gamma_lo * lo, self.gamma_lo * hi), np.maximum(self.gamma_hi * lo, self.gamma_hi * hi)

    def slope_data(self) -> tuple[np.ndarray, np.ndarray]:
        """(g, sigma_g) of the data alone [S] (sigma inf where there are none)."""
        return self._data

    def _data_changed(self) -> None:
        has = self.info > 0
        safe = np.where(has, self.info, 1.0)
        self._data = (np.where(has, self.info_z / safe, 0.0), np.where(has, 1.0 / np.sqrt(safe), np.inf))
        self.version += 1

    def slope_band(self, a_lo=None, a_hi=None) -> tuple[np.ndarray, np.ndarray]:
        """[g_lo, g_hi] per DG: the data's +/- BAND_K sigma within the envelope for a current
        at V0 in [a_lo, a_hi] (the data alone where they contradict it; the envelope where
        there are none)."""
        elo, ehi = self.envelope_g(a_lo, a_hi)
        g, s = self.slope_data()
        dlo, dhi = g - BAND_K * s, g + BAND_K * s
        lo, hi = np.maximum(dlo, elo), np.minimum(dhi, ehi)
        data = (lo > hi) | (dhi - dlo <= ehi - elo)  # they contradict it, or are the narrower
        lim = np.maximum(self.level if a_hi is None else a_hi, 0.0) / self.V0  # a ZIP load: |g| <= a / V0
        return (np.where(data, np.maximum(dlo, -lim), lo), np.where(data, np.minimum(dhi, lim), hi))

    def slope_point(self) -> np.ndarray:
        lo, hi = self.slope_band()
        return (lo + hi) / 2

    # ------------------------------------------------------------ samples
    def observe(self, tick: int, V, I) -> None:
        """One telemetry sample: V [V], I_load [A] per DG (finite; the caller checks)."""
        V, I = np.asarray(V, float), np.asarray(I, float)
        if self._last is not None:
            j = self._nd % NOISE_SAMPLES
            self._dV[j], self._dI[j] = V - self._last[1], I - self._last[2]
            self._nd += 1
            if self._nd <= NOISE_EVERY or self._nd % NOISE_EVERY == 0:
                self._noise()
        else:
            self._first_tick = tick
        self._last = (tick, V, I)
        self.samples += 1
        self.win.append((tick, V, I))
        self._sV += V
        self._sI += I
        while self.win and tick - self.win[0][0] >= self.window_ticks:
            _, Vo, Io = self.win.popleft()
            self._sV -= Vo
            self._sI -= Io
        if len(self.win) == 1:  # no drift of the sums
            self._sV, self._sI = V.copy(), I.copy()
        x = I - self.slope_point() * (V - self.V0)
        self.last_x = x
        if self.samples == 1:
            self.level[:] = x
            self.n[:] = 1
        else:
            self.n = np.minimum(self.n + 1, LEVEL_MEMORY)
            self.level += (x - self.level) / self.n
        if self.ready:
            self._slope_pair(tick)

    def _slope_pair(self, tick: int) -> None:
        Vw, Iw, n = self.window()
        if self._anchor is None or tick - self._anchor[0] > ANCHOR_MAX_TICKS:
            self._anchor = (tick, Vw, Iw, n)
            return
        t0, Va, Ia, na = self._anchor
        if tick - t0 < self.window_ticks:  # the windows must not overlap
            return
        sV, sI = self.sigma()
        dV = Vw - Va
        sd = sV * np.sqrt(1.0 / n + 1.0 / na)
        use = (np.abs(dV) > SLOPE_K * np.maximum(sd, 1e-9)) & ~self.frozen
        if not use.any():
            return
        g0 = self.slope_point()
        var = (sI**2 + g0**2 * sV**2) * (1.0 / n + 1.0 / na) / np.where(use, dV, 1.0) ** 2
        lim = np.maximum(self.level, 0.0) / self.V0
        var = np.maximum(var, (SLOPE_FLOOR * lim) ** 2 + 1e-12)  # (ideal instruments: no false certainty)
        z = (Iw - Ia) / np.where(use, dV, 1.0)
        ok = use & (np.abs(z) <= lim + 3.0 * np.sqrt(var))  # beyond: a load change, not a slope
        self.info += np.where(ok, 1.0 / var, 0.0)
        self.info_z += np.where(ok, z / var, 0.0)
        self.pairs += int(ok.sum())
        if ok.any():
            self._data_changed()
        self._anchor = (tick, Vw, Iw, n)

    # ------------------------------------------------------------ the detector's hooks
    def restart(self, mask) -> None:
        """The load of the DGs in `mask` moved: their level restarts from the window."""
        mask = np.asarray(mask, bool)
        if not mask.any():
            return
        x = self.referred()
        _, _, n = self.window()
        self.level = np.where(mask, x, self.level)
        self.n = np.where(mask, max(n, 1), self.n)
        self._anchor = None

    def jump(self, delta) -> None:
        """A load change of delta [A] at V0 per DG (0: none): a part of unknown composition
        within the envelope (module doc)."""
        d = np.asarray(delta, float)
        if not np.any(d):
            return
        g, s = self.slope_data()
        has = self.info > 0
        mid, half = (self.gamma_lo + self.gamma_hi) / 2, (self.gamma_hi - self.gamma_lo) / 2
        g = g + mid * d / self.V0
        var = np.where(has, s**2, np.inf) + (half * d / self.V0) ** 2
        keep = has & (d != 0)
        self.info = np.where(keep, 1.0 / var, np.where(d != 0, 0.0, self.info))
        self.info_z = np.where(keep, g / var, np.where(d != 0, 0.0, self.info_z))
        self._data_changed()

    def level_sigma(self) -> np.ndarray:
        _, sI = self.sigma()
        return sI / np.sqrt(np.maximum(self.n, 1.0))

    def snapshot(self, half_width) -> LoadEstimate:
        """The estimate now, with the current band +/- max(half_width, BAND_K sigma_a) [A]."""
        a = np.maximum(self.level.copy(), 0.0)
        da = np.maximum(np.asarray(half_width, float), BAND_K * self.level_sigma())
        a_lo, a_hi = np.maximum(a - da, 0.0), a + da
        glo, ghi = self.slope_band(a_lo, a_hi)
        band = EstimateBand(V0=self.V0, I_lo=a_lo.tolist(), I_hi=a_hi.tolist(), g_lo=glo.tolist(), g_hi=ghi.tolist())
        g = (glo + ghi) / 2
        return LoadEstimate(loads=equivalent_loads(a, g, self.V0), level=a, level_sigma=self.level_sigma(),
                            slope=g, band=band, states=band_states(a_lo, a_hi, glo, ghi, self.V0))
