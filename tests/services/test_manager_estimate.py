"""The manager's load estimate and load-change detection from measured, noisy telemetry
(services/manager/estimate.py, detect.py ChangeDetector; issue 11 item 2): no Zenoh, no
processes.  The readings come from the plant's own instruments (dcmg_model.sensors,
SensorModel.default: 0.1 % / 0.5 % of full scale, 16 bits) applied to a true load."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import Loads, operating_point
from dcmg_model.sensors import SensorModel
from services.manager.detect import LOAD_SETTLE_TICKS, LOAD_WINDOW_TICKS, ChangeDetector
from services.manager.estimate import band_states, declared_loads, envelope, equivalent_loads, level_slope

EVERY = 5  # the plant's telemetry period [ticks] (PlantOptions.telemetry_every)
# a step beyond the threshold is designed for within one window, the settle time and two
# telemetry periods of sampling (docs/drills.md "Load changes measured")
STATED_DELAY = LOAD_WINDOW_TICKS + LOAD_SETTLE_TICKS + 2 * EVERY


@pytest.fixture(scope="module")
def paper():
    from services.manager import initial_design

    sc = scenarios.get("paper")
    return sc, initial_design(sc, None)


class Plant:
    """A true load state behind the plant's instruments: readings of (V, I_load) every
    EVERY ticks (V the true voltages, held or moved by the test)."""

    def __init__(self, grid, loads: Loads, seed: int = 0, noise: bool = True):
        self.grid, self.loads = grid, loads.copy()
        self.sens = SensorModel.for_grid(grid, noise, seed)
        self.V = np.asarray(operating_point(grid, loads).V_r, float)
        self.tick = 0

    def feed(self, det: ChangeDetector, n: int, stop_at_trigger: bool = True):
        """n samples into `det`; returns [(tick, reason)] of the triggers."""
        out = []
        g = self.grid
        for _ in range(n):
            k = self.tick
            V = self.sens.measure("V", k, self.V)
            I = self.sens.measure("I_load", k, self.loads.current(self.V))
            why = det.observe(k, V, I, [True] * g.L, [False] * g.N, [])
            self.tick += EVERY
            if why:
                out.append((k, why))
                if stop_at_trigger:
                    break
        return out


def test_no_false_trigger_over_5000_samples_of_noise(paper):
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=11)
    det = ChangeDetector(sc.grid, d0)
    assert plant.feed(det, 5000, stop_at_trigger=False) == []
    assert det.ready and not det.moving
    sV, sI = det.est.sigma()
    fs = np.array(plant.sens.I_load.full_scale)
    assert np.allclose(sI, 0.005 * fs, rtol=0.15)  # the noise it estimated is the instruments'
    assert np.allclose(sV, 0.001 * 63.0, rtol=0.15)
    n = det.est.window()[2]
    assert np.all(det.thresholds() >= 5 * sI / np.sqrt(n))  # at least K_SIGMA sigma of the window mean


@pytest.mark.parametrize("dg,sign", [(0, 1), (1, -1), (2, 1), (3, -1)])
def test_a_10_percent_step_is_designed_for_within_the_stated_delay(paper, dg, sign):
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=dg)
    det = ChangeDetector(sc.grid, d0)
    assert plant.feed(det, 300) == []
    a0, _ = level_slope(plant.loads, sc.grid.V_ref)
    step = sign * 0.10 * a0[dg]
    plant.loads.I[dg] += step
    k0 = plant.tick
    trig = plant.feed(det, 100)
    assert len(trig) == 1, trig
    k, why = trig[0]
    assert f"load at {sc.grid.dgs[dg].name} changed by" in why, why
    pct = float(why.split("changed by ")[1].split("%")[0])
    assert abs(pct - sign * 10) <= 2, why
    assert k - k0 <= STATED_DELAY, (k - k0, STATED_DELAY)
    # the estimate it was designed for holds the new current at V_ref, within its band
    a1, g1 = level_slope(plant.loads, sc.grid.V_ref)
    b = det.estimate.band
    assert b.I_lo[dg] <= a1[dg] <= b.I_hi[dg] and b.g_lo[dg] <= g1[dg] <= b.g_hi[dg]
    assert abs(det.estimate.level[dg] - a1[dg]) < 0.02 * a1[dg]


def test_ideal_instruments(paper):
    """Sensor noise off (SensorModel.off): the threshold alone decides; no trigger at rest,
    a 10 % step designed for within the stated delay, its level exact."""
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), noise=False)
    det = ChangeDetector(sc.grid, d0)
    assert plant.feed(det, 1000, stop_at_trigger=False) == []
    assert np.all(det.est.sigma()[1] == 0) and np.allclose(det.thresholds(), 0.05 * det.I_nom)
    a0, _ = level_slope(plant.loads, sc.grid.V_ref)
    plant.loads.I[1] += 0.1 * a0[1]
    k0 = plant.tick
    trig = plant.feed(det, 100)
    assert len(trig) == 1 and trig[0][0] - k0 <= STATED_DELAY, trig
    a1, _ = level_slope(plant.loads, sc.grid.V_ref)
    assert det.estimate.level == pytest.approx(a1, rel=1e-3)


def test_a_change_below_the_threshold_is_not_designed_for(paper):
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=5)
    det = ChangeDetector(sc.grid, d0)
    plant.feed(det, 300)
    a0, _ = level_slope(plant.loads, sc.grid.V_ref)
    plant.loads.I[2] += 0.02 * a0[2]  # 2 % < the 5 % threshold
    assert plant.feed(det, 1000, stop_at_trigger=False) == []


def test_the_estimate_covers_the_truth_and_gives_the_operating_point(paper):
    """For every load state the paper design declares: the band holds the true (a, g) and
    the operating point of the estimate's point is within 2 mV (V_r) and 0.5 % (I_t) of
    the true one (the stated distance, docs/drills.md)."""
    from codesign.errormodel import declared_load_states

    sc, d0 = paper
    g = sc.grid
    for s in declared_load_states(sc):
        plant = Plant(g, s.loads, seed=int(s.t + 2))
        det = ChangeDetector(g, d0)
        plant.feed(det, 400, stop_at_trigger=False)
        det.rebase()
        e = det.estimate
        a, sl = level_slope(s.loads, g.V_ref)
        b = e.band
        assert np.all(np.array(b.I_lo) <= a) and np.all(a <= np.array(b.I_hi)), (s.t, a, b)
        assert np.all(np.array(b.g_lo) <= sl + 1e-12) and np.all(sl <= np.array(b.g_hi) + 1e-12), (s.t, sl, b)
        op = operating_point(g, e.loads)
        assert np.abs(op.V_r - s.op.V_r).max() < 2e-3, s.t
        assert np.max(np.abs(op.I_t - s.op.I_t) / s.op.I_t) < 5e-3, s.t


def test_the_slope_is_learnt_when_the_voltage_moves(paper):
    """A load with a strong CPL part (slope outside the paper's envelope of compositions):
    voltage excursions of +/-1 V (as after a step elsewhere) teach the estimator its
    incremental conductance; its band then holds the true slope, narrower than the
    envelope, and the slope outside the band the design was made for triggers."""
    sc, d0 = paper
    g = sc.grid
    loads = Loads.nominal(g)
    loads.Y[:] = 0.0
    loads.P[:] = 0.6 * 48.0 * loads.current(np.full(g.N, 48.0))[0]  # 60 % of the power as CPL
    plant = Plant(g, loads, seed=7)
    det = ChangeDetector(g, d0)
    plant.feed(det, 100)
    V0 = plant.V.copy()
    trig = []
    for n in range(80):  # 80 excursions, 100 ms each, 0.3 s apart (K_SLOPE = 5 sigma: 40 were not enough)
        plant.V = V0 + (1.0 if n % 2 else -1.0)
        trig += plant.feed(det, 20, stop_at_trigger=False)
        plant.V = V0.copy()
        trig += plant.feed(det, 60, stop_at_trigger=False)
    _, g_true = level_slope(loads, g.V_ref)
    gd, sd = det.est.slope_data()
    assert np.all(np.abs(gd - g_true) < 4 * sd) and np.all(sd < 0.05), (gd, g_true, sd)
    assert any("incremental conductance" in w for _, w in trig), trig  # outside the envelope's band
    lo, hi = det.est.slope_band()
    elo, ehi = det.est.envelope_g()
    assert np.all((lo <= g_true) & (g_true <= hi)) and np.all(hi - lo < ehi - elo)


def test_band_states_span_every_composition():
    """The four band states bound the tight sector of any non-negative Z/I/P load with the
    band's current and slope at V0 (random compositions)."""
    V0, Vmin, Vmax = 48.0, 45.6, 50.4
    a_lo, a_hi, g_lo, g_hi = np.array([9.0]), np.array([11.0]), np.array([-0.05]), np.array([0.15])
    st = band_states(a_lo, a_hi, g_lo, g_hi, V0)
    for s in st:
        a, gg = level_slope(s, V0)
        assert a_lo - 1e-9 <= a <= a_hi + 1e-9 and g_lo - 1e-9 <= gg <= g_hi + 1e-9
        assert s.Y >= 0 and s.I >= -1e-12 and s.P >= 0
    Y_A = min(float(s.Y[0]) for s in st)
    lo = min(float(-(s.Y[0] - Y_A) + s.P[0] / (V0 * Vmax)) for s in st)
    hi = max(float(-(s.Y[0] - Y_A) + s.P[0] / (V0 * Vmin)) for s in st)
    rng = np.random.default_rng(0)
    n = 0
    while n < 500:
        Y, P = rng.uniform(0, 0.25), rng.uniform(0, 300)
        I = rng.uniform(9.0, 11.0) - Y * V0 - P / V0
        s = Loads(np.array([Y]), np.array([I]), np.array([P]))
        a, gg = level_slope(s, V0)
        if I < 0 or not (g_lo <= gg <= g_hi):
            continue
        n += 1
        assert Y >= Y_A - 1e-12
        assert -(Y - Y_A) + P / (V0 * Vmax) >= lo - 1e-9 and -(Y - Y_A) + P / (V0 * Vmin) <= hi + 1e-9


def test_equivalent_load_and_envelope(paper):
    sc, d0 = paper
    e = equivalent_loads(np.array([10.0, 10.0, 0.0]), np.array([0.1, -0.1, 0.1]), 48.0)
    a, g = level_slope(e, 48.0)
    assert np.allclose(a, [10, 10, 0]) and np.allclose(g, [0.1, -0.1, 0.0])  # a = 0: no slope
    assert e.P[0] == 0 and e.Y[1] == 0  # Z + I for g >= 0, I + P for g < 0
    lo, hi = envelope(declared_loads(d0, sc.grid), sc.grid.V_ref)
    assert np.allclose(lo, 0.0) and np.allclose(hi, 1.0)  # the paper declares Z, I, Z+I, Z+I+P: gamma in [0, 1]
    old = msgspec.structs.replace(d0, load_states=[])  # an older design file
    assert len(declared_loads(old, sc.grid)) == 1
    lo1, hi1 = envelope(declared_loads(old, sc.grid), sc.grid.V_ref)
    assert np.allclose(hi1 - lo1, 0.5)  # one composition: GAMMA_MIN_SPAN around it


def test_bad_detector_options_name_the_value(paper):
    sc, d0 = paper
    with pytest.raises(ValueError, match="threshold = -0.1"):
        ChangeDetector(sc.grid, d0, threshold=-0.1)
    with pytest.raises(ValueError, match="load_settle_ticks = -1"):
        ChangeDetector(sc.grid, d0, settle_ticks=-1)
    with pytest.raises(ValueError, match="window_ticks = 0"):
        ChangeDetector(sc.grid, d0, window_ticks=0)
    bad = msgspec.structs.replace(d0, load_states=[msgspec.structs.replace(d0.load_states[0], Y=[0.1])])
    with pytest.raises(ValueError, match=r"design.load_states\[0\] has 1/4/4 entries"):
        ChangeDetector(sc.grid, bad)


def test_design_load_states_travel_in_the_artifact(paper, tmp_path):
    """Design.load_states holds the declared load states the design was made for (filled by
    codesign.pipeline); a file round-trips it; a file from before the field still loads."""
    from codesign.artifact import dumps, load_design, loads_design, save_design
    from codesign.errormodel import declared_load_states

    sc, d0 = paper
    dec = declared_load_states(sc)
    assert len(d0.load_states) == len(dec)
    for e, s in zip(d0.load_states, dec):
        assert np.allclose(e.Y, s.loads.Y) and np.allclose(e.I, s.loads.I) and np.allclose(e.P, s.loads.P)
    save_design(d0, tmp_path / "d.json")
    assert load_design(tmp_path / "d.json").load_states == d0.load_states
    doc = msgspec.json.decode(dumps(d0))
    del doc["load_states"]
    old = loads_design(msgspec.json.encode(doc))
    assert old.load_states == [] and old.global_.k == d0.global_.k


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_no_slope_trigger_from_voltage_excursions_of_a_load_inside_the_band(paper, seed):
    """The slope check runs at every new pair of windows, a sequential test over many looks:
    with a load whose incremental conductance lies inside the band the design covers, random
    voltage excursions of 0.1-0.5 V (as transients elsewhere make them) over 20000 samples
    (100 s at 5 ticks a sample) trigger nothing (chaos seed islands8-2: a 3-sigma rule fired
    on such noise, an uncertified re-design the certified one never followed)."""
    sc, d0 = paper
    rng = np.random.default_rng(seed)
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=seed)
    det = ChangeDetector(sc.grid, d0)
    V0 = plant.V.copy()
    trig = plant.feed(det, 200, stop_at_trigger=False)
    while plant.tick < 20000 * EVERY:
        plant.V = V0 + rng.uniform(-0.5, 0.5) * np.sign(rng.uniform(-1, 1, sc.grid.N))
        trig += plant.feed(det, int(rng.integers(4, 40)), stop_at_trigger=False)
    assert det.est.pairs > 100, det.est.pairs  # the slope was learnt from many pairs
    assert trig == [], trig[:3]
