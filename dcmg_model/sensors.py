"""The instruments of the plant: what a real DC microgrid measures, with its noise.

The control side (controllers, manager, monitor) sees the grid only through these
channels (docs/protocol.md, "The observation boundary"); the plant emulator and the
offline simulation apply the same :class:`SensorModel` to what they hand to it.

Channels (per DG i, per line l):

=========  =======  ===============================================  ========  =========
channel    unit     full scale FS (the rule, from the grid)           range     noise
=========  =======  ===============================================  ========  =========
V          [V]      1.25 V_max                                       [0, FS]   0.1 % FS
I_t        [A]      max(2 * 1000 P_n,i / V_min, I_s_max P_n,i)       [-FS, FS] 0.5 % FS
I_load     [A]      as I_t of the same DG                            [-FS, FS] 0.5 % FS
I_l        [A]      the larger FS of I_t of the line's two end DGs   [-FS, FS] 0.5 % FS
=========  =======  ===============================================  ========  =========

(P_n in kW, so 1000 P_n / V_min [A] is the DG's rated current at the lowest voltage of
its window: the current channels have twice that, and never less than the grid's
current-sharing bound I_s_max P_n, so a current the design allows is never clipped.)
Every channel is a 16-bit converter over its range (LSB = range / 2^16, e.g. 0.96 mV and
1.0 mA on the `paper` grid) behind Gaussian noise of sigma = `sigma` x FS; a reading
outside the range saturates at its end (counted in ``saturated``).  The model of one
reading of value x, tick k, channel c, index i:

    y = lo + LSB * clip(round((x + sigma FS z(seed, c, i, k) - lo) / LSB), 0, 2^bits - 1)

z is a standard normal that is a function of (seed, channel, index, tick) only:
numpy's Philox keyed by SeedSequence(seed, spawn_key=(channel, index)), its counter set
to the block k // BLOCK, drawing BLOCK normals (one per tick of the block).  The plant
and the offline simulation therefore draw exactly the same samples, in any call order,
for any number of DGs.  :meth:`SensorModel.off` is the identity (no noise, no
quantisation, no saturation).
"""

from __future__ import annotations

import math
import threading

import msgspec
import numpy as np

from .schema import Grid, GridError

CHANNELS = ("V", "I_t", "I_load", "I_l")
UNITS = {"V": "V", "I_t": "A", "I_load": "A", "I_l": "A"}
BLOCK = 1024  # ticks per noise block (one Philox counter value per block)
V_FS = 1.25  # V full scale = V_FS x V_max
I_HEADROOM = 2.0  # current full scale = I_HEADROOM x rated current at V_min
SIGMA_V = 0.001  # noise sigma, fraction of full scale (voltages)
SIGMA_I = 0.005  # (currents)
BITS = 16


class Channel(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """One measurement channel: per index (DG or line) its full scale FS [V] or [A]; a
    bipolar channel reads [-FS, FS], a unipolar one [0, FS]; noise sigma as a fraction of
    FS; `bits` of quantisation over the range (0: none, the range still saturates)."""

    full_scale: list[float]
    bipolar: bool = True
    sigma: float = 0.0
    bits: int = BITS


class SensorModel(msgspec.Struct, forbid_unknown_fields=True, dict=True):
    """The sensors of a grid (see the module doc).  A channel that is None is ideal (the
    identity).  Build it with :meth:`default` (the rule above) or :meth:`off`."""

    V: Channel | None = None
    I_t: Channel | None = None
    I_load: Channel | None = None
    I_l: Channel | None = None
    seed: int = 0

    # ------------------------------------------------------------ construction
    @classmethod
    def off(cls) -> "SensorModel":
        """Ideal instruments: measure() returns the values unchanged."""
        return cls()

    @classmethod
    def default(cls, grid: Grid, seed: int = 0) -> "SensorModel":
        """A real 16-bit measurement chain sized from the grid (the rule of the module doc)."""
        fs_i = [max(I_HEADROOM * 1000.0 * d.P_n / grid.V_min, grid.I_s_upper * d.P_n) for d in grid.dgs]
        ends = [(grid.dg_index(ln.from_), grid.dg_index(ln.to)) for ln in grid.lines]
        return cls(V=Channel([V_FS * grid.V_max] * grid.N, bipolar=False, sigma=SIGMA_V),
                   I_t=Channel(list(fs_i), sigma=SIGMA_I),
                   I_load=Channel(list(fs_i), sigma=SIGMA_I),
                   I_l=Channel([max(fs_i[a], fs_i[b]) for a, b in ends], sigma=SIGMA_I),
                   seed=seed).check(grid)

    @classmethod
    def for_grid(cls, grid: Grid, noise: bool, seed: int = 0) -> "SensorModel":
        """:meth:`default` (noise on) or :meth:`off` - what the --sensor-noise option selects."""
        return cls.default(grid, seed) if noise else cls.off()

    @property
    def enabled(self) -> bool:
        return any(getattr(self, c) is not None for c in CHANNELS)

    def check(self, grid: Grid | None = None) -> "SensorModel":
        """GridError naming the channel, field and value of a model that cannot be used
        (and, with `grid`, a channel whose length is not the grid's N or L)."""
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2 ** 63:
            raise GridError(f"sensors: seed = {self.seed!r} must be an integer in 0 .. 2^63 - 1")
        for c in CHANNELS:
            ch = getattr(self, c)
            if ch is None:
                continue
            where = f"sensors.{c}"
            for i, fs in enumerate(ch.full_scale):
                if not (isinstance(fs, (int, float)) and math.isfinite(fs) and fs > 0):
                    raise GridError(f"{where}: full_scale[{i}] = {fs!r} {UNITS[c]} must be positive and finite")
            if not (isinstance(ch.sigma, (int, float)) and math.isfinite(ch.sigma) and 0 <= ch.sigma <= 1):
                raise GridError(f"{where}: sigma = {ch.sigma!r} must be a fraction of full scale in [0, 1]")
            if isinstance(ch.bits, bool) or not isinstance(ch.bits, int) or not 0 <= ch.bits <= 32:
                raise GridError(f"{where}: bits = {ch.bits!r} must be an integer 0..32 (0: no quantisation)")
            if grid is not None:
                n = grid.L if c == "I_l" else grid.N
                if len(ch.full_scale) != n:
                    raise GridError(f"{where}: full_scale has {len(ch.full_scale)} entries, expected "
                                    f"{n} (one per {'line' if c == 'I_l' else 'DG'})")
        return self

    def describe(self) -> dict:
        """{channel: {unit, full_scale, bipolar, sigma, lsb} (sigma, lsb absolute; None: ideal)} for reports."""
        out: dict = {"seed": self.seed}
        for c in CHANNELS:
            ch = getattr(self, c)
            if ch is None:
                out[c] = None
                continue
            fs = np.array(ch.full_scale, float)
            lo = -fs if ch.bipolar else np.zeros_like(fs)
            out[c] = {"unit": UNITS[c], "full_scale": fs.tolist(), "bipolar": ch.bipolar,
                      "sigma": (ch.sigma * fs).tolist(),
                      "lsb": ((fs - lo) / 2.0 ** ch.bits).tolist() if ch.bits else None}
        return out

    # ------------------------------------------------------------ the noise
    def _state(self):
        st = self.__dict__.get("_st")
        if st is None:
            st = self.__dict__["_st"] = {"lock": threading.Lock(), "blocks": {}, "gens": {},
                                         "saturated": {c: 0 for c in CHANNELS}}
        return st

    def _gen(self, c: int, i: int):
        st = self._state()
        g = st["gens"].get((c, i))
        if g is None:
            key = np.random.SeedSequence(self.seed, spawn_key=(c, i)).generate_state(2, np.uint64)
            bg = np.random.Philox(key=key)
            g = st["gens"][(c, i)] = (bg, np.random.Generator(bg), key)
        return g

    def _block(self, c: int, i: int, b: int):
        """(array, list) of the BLOCK standard normals of channel c, index i, ticks
        b BLOCK .. (b + 1) BLOCK - 1.  Readers only `get` the cache (atomic); drawing,
        inserting and evicting happen under the lock (the plant prefetches on another thread)."""
        st = self._state()
        blocks = st["blocks"]
        got = blocks.get((c, i, b))
        if got is not None:
            return got
        with st["lock"]:
            got = blocks.get((c, i, b))
            if got is None:
                bg, g, key = self._gen(c, i)
                bg.state = {"bit_generator": "Philox",
                            "state": {"counter": np.array([0, 0, b, 0], np.uint64), "key": key},
                            "buffer": np.zeros(4, np.uint64), "buffer_pos": 4, "has_uint32": 0,
                            "uinteger": 0}
                z = g.standard_normal(BLOCK)
                z.flags.writeable = False
                got = (z, z.tolist())
                for old in [k for k in blocks if k[0] == c and k[1] == i and not b - 1 <= k[2] <= b + 1]:
                    del blocks[old]  # keep this block and its neighbours only
                blocks[(c, i, b)] = got
        return got

    def noise(self, channel: str, ticks, n: int) -> np.ndarray:
        """Standard normals z(seed, channel, index, tick) for indices 0..n-1: shape (n,) for
        one tick, (len(ticks), n) for a sequence of ticks (every tick >= 0)."""
        c = _channel_no(channel)
        scalar = np.ndim(ticks) == 0
        tk = np.atleast_1d(np.asarray(ticks, np.int64))
        if tk.size and tk.min() < 0:
            raise GridError(f"sensors: tick {int(tk.min())} must be >= 0")
        out = np.empty((tk.size, n))
        if scalar:
            b, r = divmod(int(tk[0]), BLOCK)
            for i in range(n):
                out[0, i] = self._block(c, i, b)[1][r]
            return out[0]
        for b in np.unique(tk // BLOCK).tolist():
            sel = (tk // BLOCK) == b
            r = tk[sel] - b * BLOCK
            for i in range(n):
                out[sel, i] = self._block(c, i, b)[0][r]
        return out

    def prefetch(self, tick: int, n: dict[str, int], ahead: int = 1) -> None:
        """Draw the noise block `ahead` blocks after the one of `tick` for the channels
        {name: number of indices} (the plant calls this off its control path, so that no
        tick pays for drawing a block)."""
        b = int(tick) // BLOCK + ahead
        for name, cnt in n.items():
            if getattr(self, name) is not None:
                for i in range(cnt):
                    self._block(_channel_no(name), i, b)

    # ------------------------------------------------------------ the readings
    def measure(self, channel: str, tick, values) -> np.ndarray:
        """The readings of `values` ([V] or [A], shape (n,) at one tick, or (T, n) at the
        ticks `tick`) on `channel`: noise, quantisation, saturation (module doc)."""
        ch = getattr(self, _name(channel))
        x = np.array(values, float)
        if ch is None:
            return x
        n = x.shape[-1] if x.ndim else 1
        if len(ch.full_scale) != n:
            raise GridError(f"sensors.{channel}: {n} values, the channel has {len(ch.full_scale)} "
                            "(one per DG, or per line for I_l)")
        if np.ndim(tick) == 0 and x.ndim != 1:
            raise GridError(f"sensors.{channel}: one tick takes a vector of {n} values, got shape {x.shape}")
        if np.ndim(tick) == 1 and (x.ndim != 2 or x.shape[0] != len(tick)):
            raise GridError(f"sensors.{channel}: {len(tick)} ticks take a ({len(tick)}, {n}) array, "
                            f"got shape {x.shape}")
        if np.ndim(tick) == 0:  # one tick: value by value (the plant's arithmetic, and fast)
            if int(tick) < 0:
                raise GridError(f"sensors: tick {int(tick)} must be >= 0")
            return np.array(self._read(channel, int(tick), x.tolist()), float)
        _, lo, sig, lsb, inv, top = (np.array(v, float) if isinstance(v, list) else v
                                     for v in self._consts(channel))
        if ch.sigma > 0:
            x = x + sig * self.noise(channel, tick, n)
        if ch.bits:  # the same arithmetic as measure_all (x 1/LSB, round half to even)
            code = np.round((x - lo) * inv)
            sat = (code < 0) | (code > top)
            y = lo + lsb * np.clip(code, 0, top)
        else:
            hi = lo + lsb  # (without quantisation lsb holds the span)
            sat = (x < lo) | (x > hi)
            y = np.clip(x, lo, hi)
        y = np.where(np.isnan(x), np.nan, y)
        k = int(np.count_nonzero(sat))
        if k:
            self._state()["saturated"][_name(channel)] += k
        return y

    def measure_all(self, tick: int, V, I_t, I_load, I_l):
        """(V, I_t, I_load, I_l) readings of one tick as lists: the plant's per-tick call
        (plain floats; measured: 21 us for the 16 readings of a 4-DG, 4-line grid on the
        shared 2-core test machine)."""
        if not self.enabled:
            return list(V), list(I_t), list(I_load), list(I_l)
        k = int(tick)
        if k < 0:
            raise GridError(f"sensors: tick {k} must be >= 0")
        return tuple(self._read(name, k, vals)
                     for name, vals in (("V", V), ("I_t", I_t), ("I_load", I_load), ("I_l", I_l)))

    def _read(self, name: str, k: int, vals) -> list:
        """The readings of one channel at tick k >= 0 in plain floats: the arithmetic of
        :meth:`measure` (x 1/LSB, round half to even), value by value."""
        cst = self._consts(name)
        if cst is None:
            return [float(x) for x in vals]
        c, lo, sig, lsb, inv, top = cst
        if len(vals) != len(lo):
            raise GridError(f"sensors.{name}: {len(vals)} values, the channel has {len(lo)}")
        b, r = divmod(k, BLOCK)
        zs = self._zrows(c, len(lo), b) if sig and sig[0] else None  # (sigma > 0: every index)
        res = []
        for i, x in enumerate(vals):
            x = float(x)
            if zs is not None:
                x = x + sig[i] * zs[i][r]
            if x != x:  # NaN: no reading
                res.append(x)
                continue
            iv = inv[i]
            if iv:
                y = (x - lo[i]) * iv
                # an infinite value (a diverged plant) saturates like any value out of range
                q = -1 if y < -1.0 else top + 1 if y > top + 1.0 else round(y)
                if q < 0:
                    q = 0
                    self._sat(name)
                elif q > top:
                    q = top
                    self._sat(name)
                res.append(lo[i] + lsb[i] * q)
            else:
                hi = lo[i] + lsb[i]  # (without quantisation lsb holds the span)
                if x < lo[i] or x > hi:
                    x = lo[i] if x < lo[i] else hi
                    self._sat(name)
                res.append(x)
        return res

    def _zrows(self, c: int, n: int, b: int) -> list:
        """Per index the noise list of block b of channel c (held for the block's ticks)."""
        cache = self.__dict__.setdefault("_zrows_cache", {})
        got = cache.get(c)
        if got is None or got[0] != b:
            got = cache[c] = (b, [self._block(c, i, b)[1] for i in range(n)])
        return got[1]

    def _consts(self, name: str):
        """(channel no, lo, sigma [abs], lsb (span without bits), 1/lsb (0: no bits), top code)."""
        cache = self.__dict__.setdefault("_consts_cache", {})
        if name not in cache:
            ch = getattr(self, name)
            if ch is None:
                cache[name] = None
            else:
                fs = [float(v) for v in ch.full_scale]
                lo = [-v if ch.bipolar else 0.0 for v in fs]
                span = [f - l for f, l in zip(fs, lo)]
                lsb = [s / 2.0 ** ch.bits for s in span] if ch.bits else span
                inv = [1.0 / x for x in lsb] if ch.bits else [0.0] * len(fs)
                cache[name] = (_channel_no(name), lo, [ch.sigma * f for f in fs], lsb, inv,
                               2 ** ch.bits - 1)
        return cache[name]

    def _sat(self, name: str) -> None:
        self._state()["saturated"][name] += 1

    @property
    def saturated(self) -> dict[str, int]:
        """Readings clipped at the end of their range, per channel, since this model was built."""
        return dict(self._state()["saturated"])


def _name(channel: str) -> str:
    if channel not in CHANNELS:
        raise GridError(f"sensors: channel = {channel!r}: expected one of {', '.join(CHANNELS)}")
    return channel


def _channel_no(channel: str) -> int:
    return CHANNELS.index(_name(channel))
