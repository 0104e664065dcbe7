"""dcmg_model/sensors.py: the plant's instruments (issue 11 item 1).

The defaults follow the stated rule, the noise is a deterministic, counter-based function
of (seed, channel, index, tick) with the stated statistics, readings are quantised and
saturate, `off()` is the identity, bad models and bad calls name the field and value, and
the offline simulation applies the same readings to what its controllers see."""

from __future__ import annotations

import msgspec
import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.schema import GridError
from dcmg_model.sensors import BLOCK, CHANNELS, Channel, SensorModel


@pytest.fixture(scope="module")
def grid():
    return scenarios.paper().grid


def test_defaults_follow_the_rule(grid):
    s = SensorModel.default(grid, seed=5)
    assert s.seed == 5 and s.enabled
    assert s.V.full_scale == pytest.approx([1.25 * grid.V_max] * 4) and not s.V.bipolar
    rated = np.array([1000 * d.P_n / grid.V_min for d in grid.dgs])  # [A] at V_min
    fs = np.maximum(2 * rated, grid.I_s_upper * np.array([d.P_n for d in grid.dgs]))
    assert s.I_t.full_scale == pytest.approx(fs.tolist()) and s.I_t.bipolar
    assert s.I_load.full_scale == s.I_t.full_scale
    ends = [(grid.dg_index(ln.from_), grid.dg_index(ln.to)) for ln in grid.lines]
    assert s.I_l.full_scale == pytest.approx([max(fs[a], fs[b]) for a, b in ends])
    assert (s.V.sigma, s.I_t.sigma, s.I_load.sigma, s.I_l.sigma) == (0.001, 0.005, 0.005, 0.005)
    assert {s.V.bits, s.I_t.bits, s.I_load.bits, s.I_l.bits} == {16}
    d = s.describe()
    assert d["V"]["lsb"][0] == pytest.approx(1.25 * grid.V_max / 2 ** 16)  # 0.96 mV on paper
    assert d["I_t"]["lsb"][0] == pytest.approx(2 * fs[0] / 2 ** 16)
    assert d["V"]["sigma"][0] == pytest.approx(0.063, rel=1e-3)  # [V] 0.1 % of 63 V
    # the design's current bound is inside every current channel's range
    assert np.all(fs >= grid.I_s_upper * np.array([d.P_n for d in grid.dgs]))
    back = msgspec.json.decode(msgspec.json.encode(s), type=SensorModel)
    assert back == s


def test_noise_statistics(grid):
    s = SensorModel.default(grid, seed=1)
    z = s.noise("I_t", np.arange(20000), 4)  # 20 blocks
    assert z.shape == (20000, 4)
    assert abs(z.mean()) < 0.02 and abs(z.std() - 1) < 0.01
    from scipy import stats

    assert stats.kstest(z[:, 2], "norm").pvalue > 1e-3  # standard normal
    c = np.corrcoef(np.column_stack([z, s.noise("V", np.arange(20000), 4)]).T)
    assert np.max(np.abs(c - np.eye(8))) < 0.04  # indices and channels independent
    lag = np.corrcoef(z[1:, 0], z[:-1, 0])[0, 1]
    assert abs(lag) < 0.03  # ticks independent (also across block edges)
    # the readings: sigma = 0.5 % of full scale around the true value (quantisation ~1e-3 A)
    x = np.full((20000, 4), 10.0)
    y = s.measure("I_t", np.arange(20000), x)
    sig = 0.005 * np.array(s.I_t.full_scale)
    assert np.allclose((y - x).std(axis=0), sig, rtol=0.03)
    assert np.allclose((y - x).mean(axis=0), 0.0, atol=4 * sig / np.sqrt(20000))


def test_noise_is_a_function_of_seed_channel_index_tick(grid):
    a, b = SensorModel.default(grid, seed=9), SensorModel.default(grid, seed=9)
    ticks = np.array([0, 1, BLOCK - 1, BLOCK, 5 * BLOCK + 3, 7])
    za = a.noise("V", ticks, 4)
    zb = np.array([b.noise("V", int(k), 4) for k in ticks[::-1]])[::-1]  # another order, one by one
    assert np.array_equal(za, zb)
    # independent of the number of DGs: index i of a 6-DG grid draws what index i of 4 draws
    g6 = scenarios.get("random", N=6, seed=2).grid
    z6 = SensorModel.default(g6, seed=9).noise("V", ticks, 6)
    assert np.array_equal(z6[:, :4], za)
    assert not np.array_equal(SensorModel.default(grid, seed=10).noise("V", ticks, 4), za)
    assert not np.array_equal(a.noise("I_t", ticks, 4), za)  # channels differ
    # measure_all (the plant's per-tick call) is measure (the offline one), bit for bit
    rng = np.random.default_rng(0)
    for k in (0, 3, BLOCK - 1, BLOCK + 1, 40000):
        vals = [48 + rng.normal(size=4), 12 + rng.normal(size=4), 11 + rng.normal(size=4), rng.normal(size=4)]
        got = a.measure_all(k, *[v.tolist() for v in vals])
        want = [b.measure(c, k, v).tolist() for c, v in zip(CHANNELS, vals)]
        assert list(got) == want, k


def test_quantisation_saturation_nan_and_off(grid):
    s = SensorModel(V=Channel([60.0] * 4, bipolar=False, sigma=0.0, bits=8),
                    I_t=Channel([10.0] * 4, sigma=0.0, bits=0), seed=0).check(grid)
    y = s.measure("V", 0, [0.1, 30.0, 75.0, float("nan")])
    lsb = 60.0 / 256
    assert y[0] == 0.0 and y[1] == pytest.approx(round(30 / lsb) * lsb) and y[2] == pytest.approx(60 - lsb)
    assert np.isnan(y[3])
    assert np.all(np.abs(np.round(y[:3] / lsb) - y[:3] / lsb) < 1e-9)  # on the converter's grid
    yi = s.measure("I_t", 0, [-12.0, 3.3, 10.5, 0.0])  # no quantisation: saturation only
    assert yi.tolist() == [-10.0, 3.3, 10.0, 0.0]
    assert s.saturated == {"V": 1, "I_t": 2, "I_load": 0, "I_l": 0}
    assert s.measure("I_load", 4, [1.0, 2.0, 3.0, 99.0]).tolist() == [1.0, 2.0, 3.0, 99.0]  # ideal channel
    off = SensorModel.off()
    x = np.array([48.0, -1e6, 1e-9, 3.0])
    assert not off.enabled and np.array_equal(off.measure("V", 7, x), x)
    assert off.measure_all(3, [1.0], [2.0], [3.0], [4.0]) == ([1.0], [2.0], [3.0], [4.0])
    assert SensorModel.for_grid(grid, False) == off and SensorModel.for_grid(grid, True, 2).seed == 2


@pytest.mark.parametrize("model, match", [
    (lambda g: SensorModel(V=Channel([63.0] * 4, sigma=-0.1)), r"sensors.V: sigma = -0.1"),
    (lambda g: SensorModel(V=Channel([63.0] * 4, sigma=float("nan"))), r"sensors.V: sigma = nan"),
    (lambda g: SensorModel(I_t=Channel([30.0] * 4, bits=40)), r"sensors.I_t: bits = 40"),
    (lambda g: SensorModel(I_l=Channel([30.0, 0.0, 30.0, 30.0])), r"sensors.I_l: full_scale\[1\] = 0.0 A"),
    (lambda g: SensorModel(I_load=Channel([30.0] * 3)), r"sensors.I_load: full_scale has 3 entries, expected 4"),
    (lambda g: SensorModel(seed=-1), r"sensors: seed = -1"),
])
def test_bad_models_name_the_field(grid, model, match):
    with pytest.raises(GridError, match=match):
        model(grid).check(grid)


def test_bad_calls_name_the_problem(grid):
    s = SensorModel.default(grid)
    with pytest.raises(GridError, match="channel = 'T'"):
        s.measure("T", 0, [1.0] * 4)
    with pytest.raises(GridError, match="tick -3 must be >= 0"):
        s.measure("V", -3, [48.0] * 4)
    with pytest.raises(GridError, match="sensors.V: 3 values, the channel has 4"):
        s.measure("V", 0, [48.0] * 3)
    with pytest.raises(GridError, match=r"2 ticks take a \(2, 4\) array"):
        s.measure("V", [0, 1], [48.0] * 4)
    with pytest.raises(GridError, match="sensors: tick -1"):
        s.measure_all(-1, [48.0] * 4, [1.0] * 4, [1.0] * 4, [0.0] * 4)
    with pytest.raises(GridError, match="sensors.I_l: 3 values, the channel has 4"):
        s.measure_all(0, [48.0] * 4, [1.0] * 4, [1.0] * 4, [0.0] * 3)


def test_offline_simulation_applies_the_readings():
    """simulate(sensors=): off is exactly sensors=None; on, the controllers see readings
    (the run differs, within the noise's reach); the continuous mode refuses sensors."""
    from dcmg_model.model import HierarchicalLaw, local_pi_gains
    from dcmg_model.simulate import simulate

    sc = scenarios.paper()
    sc.duration = 0.2
    sc.events = [e for e in sc.events if e.t == 0]
    g = sc.grid
    law = lambda: HierarchicalLaw(g, local_pi_gains(g, omega=600.0), None)  # noqa: E731 (TEST FIXTURE)
    base = simulate(sc, law(), control_period=1e-3)
    off = simulate(sc, law(), control_period=1e-3, sensors=SensorModel.off())
    assert np.array_equal(base.x, off.x) and np.array_equal(base.u, off.u)
    on = simulate(sc, law(), control_period=1e-3, sensors=SensorModel.default(g, 0))
    on2 = simulate(sc, law(), control_period=1e-3, sensors=SensorModel.default(g, 0))
    assert np.array_equal(on.x, on2.x)  # deterministic
    dV = np.abs(on.V - base.V).max()
    assert 1e-4 < dV < 0.05 * g.V_ref, dV  # the noise moves the run, within a few % of V_ref
    with pytest.raises(GridError, match="sensors need the sampled controller"):
        simulate(sc, law(), sensors=SensorModel.default(g, 0))


def test_cli_simulate_sensor_options(tmp_path, capsys):
    """`dcmg simulate --sensor-noise on|off --sensor-seed S`: on by default with
    --control-period (the readings move the run), off in continuous mode; a bad value is a
    one-line error naming the flag (exit 2)."""
    pq = pytest.importorskip("pyarrow.parquet")
    import json

    from dcmg_model.io import dumps_toml
    from services import cli

    sc = scenarios.paper()
    sc.duration = 0.3
    sc.events = [e for e in sc.events if e.t == 0]
    f = tmp_path / "short.toml"
    f.write_text(dumps_toml(sc))

    def run(*extra):
        rc = cli.main(["simulate", "--scenario", str(f), "--controller", "droop", "--quiet", *extra])
        return rc, capsys.readouterr().err

    V = {}
    for name, extra in (("default", ()), ("on", ("--sensor-noise", "on")), ("off", ("--sensor-noise", "off")),
                        ("seed", ("--sensor-seed", "5"))):
        out = tmp_path / name
        rc, err = run("--control-period", "0.001", "--out", str(out), *extra)
        assert rc == 0, err
        t = pq.read_table(out / "trace.parquet")
        meta = json.loads(t.schema.metadata[b"dcmg.meta"])
        assert meta["sensor_noise"] == ("off" if name == "off" else "on"), meta
        V[name] = t.column("V_DG1").to_numpy()
    assert np.array_equal(V["default"], V["on"]) and not np.array_equal(V["on"], V["off"])
    assert not np.array_equal(V["on"], V["seed"])
    rc, err = run("--out", str(tmp_path / "c"))  # continuous: the states themselves
    assert rc == 0, err
    rc, err = run("--sensor-noise", "on", "--out", str(tmp_path / "x"))
    assert rc == 2 and "--sensor-noise on needs --control-period" in err
    rc, err = run("--control-period", "0.001", "--sensor-seed", "-1", "--out", str(tmp_path / "x"))
    assert rc == 2 and "--sensor-seed = -1" in err
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--sensor-noise", "maybe"])
    assert "invalid choice: 'maybe'" in capsys.readouterr().err


def test_one_tick_and_many_ticks_read_alike(grid):
    """measure() at one tick (value by value, as the plant) equals measure() over a sequence
    of ticks (numpy, for offline analysis), saturation and quantisation included."""
    a, b = SensorModel.default(grid, seed=4), SensorModel.default(grid, seed=4)
    rng = np.random.default_rng(3)
    ticks = np.arange(2 * BLOCK - 40, 2 * BLOCK + 40)
    X = 12 + 30 * rng.normal(size=(ticks.size, 4))  # beyond the range at times
    many = a.measure("I_t", ticks, X)
    one = np.array([b.measure("I_t", int(k), x) for k, x in zip(ticks, X)])
    assert np.array_equal(many, one)
    assert a.saturated["I_t"] == b.saturated["I_t"] > 0


def test_an_infinite_value_saturates_instead_of_crashing(grid):
    """A diverged plant (a state at +-inf) reads at the ends of the scale and counts as
    saturated; the per-tick path and the vector path agree (no OverflowError in the plant)."""
    s = SensorModel.default(grid, seed=2)
    inf = float("inf")
    V, I_t, I_load, I_l = s.measure_all(7, [inf, -inf, 48.0, float("nan")], [0.0] * 4, [0.0] * 4, [0.0] * 4)
    vec = s.measure("V", 7, np.array([inf, -inf, 48.0, np.nan]))
    assert V[0] == vec[0] and V[1] == vec[1] and V[0] > 48.0 > V[1] and np.isnan(V[3]) and np.isnan(vec[3])
    assert s.saturated["V"] >= 4
