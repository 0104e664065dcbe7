"""Offline simulation: regulation with fixture gains, droop, ZOH, events, trace, metrics, tuning."""

import copy

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from dcmg_model import scenarios
from dcmg_model.equilibrium import operating_point
from dcmg_model.metrics import metrics, sharing_spread
from dcmg_model.model import (DROOP_RHO, DroopLaw, HierarchicalLaw, PlantState, StateIndex,
                              apply_event, eigenvalues, plant_rhs, steady_state)
from dcmg_model.network import arrays, laplacian
from dcmg_model.schema import DGTripEvent, GridError, LineEvent, LoadEvent, Scenario
from dcmg_model.simulate import DiscreteController, ZOHPlant, simulate, tune_droop, write_trace

# TEST FIXTURE gains (not a product design): checked stable by eigenvalues below.
FIXTURE_K0 = (-2.5, -6.0, -600.0)


def fixture_k(grid, kappa=-1.0):
    k = kappa * (laplacian(grid) != 0).astype(float)
    np.fill_diagonal(k, 0.0)
    return k


def redesign(g, st):
    return operating_point(g, st.loads, st.closed, ~st.tripped)


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


@pytest.fixture(scope="module")
def hier_run(paper):
    law = HierarchicalLaw(paper.grid, FIXTURE_K0, fixture_k(paper.grid))
    return simulate(paper, law, redesign=redesign)


@pytest.fixture(scope="module")
def droop_run(paper):
    return simulate(paper, DroopLaw(paper.grid))


def _stage_states(sc):
    """PlantState of every stage of a scenario."""
    st = PlantState.initial(sc)
    out = [st.copy()]
    for t in sorted({e.t for e in sc.events if e.t > 0}):
        for e in sc.events:
            if e.t == t:
                apply_event(sc.grid, st, e)
        out.append(st.copy())
    return out


def test_fixture_gains_stable_at_every_stage(paper):
    g = paper.grid
    for st in _stage_states(paper):
        law = HierarchicalLaw.from_operating_point(g, FIXTURE_K0, fixture_k(g), redesign(g, st))
        assert eigenvalues(g, st, law).real.max() < -0.1


def test_fixture_gains_regulate_every_stage(hier_run):
    """TEST FIXTURE gains regulate all voltages to within 1 % of V_r at the end of each stage."""
    r = hier_run
    assert len(r.stages) == 5
    for st in r.stages:
        i = np.searchsorted(r.t, st["t1"] - 1e-12) - 1
        V_r = np.array(st["V_r"])
        assert np.all(np.abs(r.V[i] - V_r) <= 0.01 * V_r), st
    m = metrics(r)
    assert m["summary"]["all_settled"]
    assert m["summary"]["max_end_error_rel"] < 1e-3
    assert len(m["stages"]) == 5 and m["stages"][3]["event"] == "load Z x1 at all DGs"
    # the redesigned reference makes the sharing nearly proportional at stage ends
    assert m["summary"]["max_sharing_spread_end"] < 0.05


def test_hierarchical_without_redesign_and_without_communication(paper):
    law = HierarchicalLaw(paper.grid, FIXTURE_K0, None)  # k = 0
    r = simulate(paper, law)
    for st in r.stages:
        i = np.searchsorted(r.t, st["t1"] - 1e-12) - 1
        assert np.allclose(r.V[i], law.V_r, rtol=0.01)
    assert all(np.allclose(s["V_r"], law.V_r) for s in r.stages)


def test_droop_run(droop_run, paper):
    r = droop_run
    g = paper.grid
    assert np.all(np.isfinite(r.x))
    m = metrics(r)
    for s in m["stages"]:
        assert s["settling_time_to_final"] is not None and s["settling_time_to_final"] < 0.5
    # droop: the voltage sits below V_ref under load (no secondary layer), inside the window
    law = DroopLaw(g)
    for st in r.stages:
        i = np.searchsorted(r.t, st["t1"] - 1e-12) - 1
        assert np.all(r.V[i] < g.V_ref) and np.all(r.V[i] > g.V_min)
        Vstar = law.V_star(r.I_t[i])
        assert np.allclose(r.V[i], Vstar, atol=1e-3)


def test_performance_paper_continuous(droop_run):
    # the acceptance figure (>= 20x) comes from benchmarks/simulate.py; here a loose regression guard
    assert droop_run.meta["speed_ratio"] > 5


def _short(paper, T=2.0):
    sc = copy.deepcopy(paper)
    sc.duration = T
    sc.events = [e for e in sc.events if e.t <= 1.0]
    return sc


def test_zoh_converges_to_continuous(paper):
    sc = _short(paper)
    ref = simulate(sc, DroopLaw(sc.grid), rtol=1e-8)
    errs = []
    for h in (1e-3, 2.5e-4):
        z = simulate(sc, DroopLaw(sc.grid), control_period=h)
        assert z.meta["mode"] == "zoh"
        Vz = np.column_stack([np.interp(ref.t, z.t, z.V[:, i]) for i in range(sc.grid.N)])
        errs.append(np.max(np.abs(Vz - ref.V)))
    assert errs[1] < 0.06  # V, against a 4.8 V transient
    assert errs[1] < 0.5 * errs[0]  # first order in h


def test_zoh_plant_step_accuracy(paper):
    """One held-input period of the ETD2RK propagator against Radau (rtol 1e-12)."""
    g = paper.grid
    a = arrays(g)
    st = PlantState.nominal(g)
    law = DroopLaw(g)
    x = steady_state(g, st, law)
    idx = StateIndex(g.N, g.L)
    xp = idx.plant(x)
    xp[:g.N] -= np.array([6.0, 3.0, -4.0, 8.0])  # large voltage error: CPL far from its linearisation
    u = law.u(x[idx.V], x[idx.I_t], x[idx.v]) + 5.0
    h = 1e-3
    ref = solve_ivp(lambda t, y: plant_rhs(y, u, a, st), (0, h), xp, method="Radau",
                    rtol=1e-13, atol=1e-13).y[:, -1]
    e1 = np.max(np.abs(ZOHPlant(a, st, h, x[idx.V]).step(xp, u) - ref))
    e2 = np.max(np.abs(ZOHPlant(a, st, h, x[idx.V], substeps=2).step(xp, u) - ref))
    assert e1 < 2e-3  # V or A, for an 8 V excursion of the CPL from its linearisation point
    assert e2 < 0.3 * e1  # second order
    assert np.max(np.abs(xp - ref)) > 0.1  # the step did move the state
    # without a CPL the propagator is exact (linear plant, held input)
    st0 = PlantState.nominal(g)
    st0.loads.P[:] = 0.0
    ref0 = solve_ivp(lambda t, y: plant_rhs(y, u, a, st0), (0, h), xp, method="Radau",
                     rtol=1e-13, atol=1e-13).y[:, -1]
    assert np.max(np.abs(ZOHPlant(a, st0, h, x[idx.V]).step(xp, u) - ref0)) < 1e-8


def test_discrete_controller_per_dg_matches_vectorised(paper):
    g = paper.grid
    law = HierarchicalLaw(g, FIXTURE_K0, fixture_k(g))
    rng = np.random.default_rng(0)
    vec = DiscreteController(law, 1e-3, v0=np.zeros(4))
    one = [DiscreteController(law, 1e-3, index=i) for i in range(4)]
    P_n = arrays(g).P_n
    for _ in range(5):
        V = 48 + rng.standard_normal(4)
        I = 14 + rng.standard_normal(4)
        u = vec.step(V, I)
        shares = I / P_n
        u1 = [one[i].step(V[i], I[i], shares) for i in range(4)]
        assert np.allclose(u, u1, rtol=1e-13)
    assert np.allclose(vec.v, [c.v for c in one])
    with pytest.raises(GridError, match="period"):
        DiscreteController(law, 0.0)


def test_zoh_uses_discrete_controller_math(paper):
    """The ZOH trace's u and v follow DiscreteController exactly (forward Euler integrator)."""
    sc = _short(paper, 1.2)
    law = DroopLaw(sc.grid)
    h = 1e-3
    r = simulate(sc, law, control_period=h)
    idx = r.idx
    k = 700
    dv = law.dv(r.V[k], r.I_t[k], r.v[k])
    assert np.allclose(r.v[k + 1], r.v[k] + h * dv, rtol=1e-12, atol=1e-14)
    assert np.allclose(r.u[k], np.clip(law.u(r.V[k], r.I_t[k], r.v[k]), 0, 120.0))


def test_line_open_close_and_trip_in_a_run(paper):
    g = paper.grid
    sc = Scenario(name="events", grid=g, duration=2.0, events=[
        LineEvent(t=0.5, line="L4", closed=False), LineEvent(t=1.0, line="L4", closed=True),
        DGTripEvent(t=1.5, dg="DG4"), LoadEvent(t=1.5, dg="DG1", part="P", scale=1.5)])
    law = HierarchicalLaw(g, FIXTURE_K0, fixture_k(g))
    r = simulate(sc, law, redesign=redesign)
    t, idx = r.t, r.idx
    open_ = (t >= 0.5) & (t < 1.0)
    assert np.all(r.I_l[open_, 3] == 0.0)
    assert np.any(np.abs(r.I_l[t >= 1.01, 3]) > 0.1)
    assert np.all(r.I_t[t >= 1.5, 3] == 0.0)
    assert [e["kind"] for e in r.events if e["kind"] in ("line", "dg_trip", "load")] == ["line", "line", "dg_trip", "load"]
    assert not r.stages[-1]["active"][3]
    m = metrics(r)
    last = m["stages"][-1]
    assert last["end_error_rel"] < 0.01  # the three remaining DGs hold the voltages
    assert last["sharing_spread_end"] < 0.2  # among the DGs in service (with DG4 counted it is ~1)


def test_trace_parquet_readable(hier_run, tmp_path):
    pd = pytest.importorskip("pandas")
    p = tmp_path / "trace.parquet"
    write_trace(hier_run, p)
    df = pd.read_parquet(p)
    cols = ["t"] + [f"{q}_DG{i}" for q in ("V", "I_t", "v") for i in range(1, 5)] + \
        [f"I_L{l}" for l in range(1, 5)] + [f"u_DG{i}" for i in range(1, 5)]
    assert all(c in df.columns for c in cols)
    assert len(df) == hier_run.t.size == 10001
    assert np.allclose(df["V_DG3"].to_numpy(), hier_run.V[:, 2])
    assert df["stage"].max() == 4


def test_metrics_definitions(hier_run):
    r = hier_run
    m = metrics(r)
    s = m["stages"][1]
    sel = (r.t >= 1.0) & (r.t < 3.0)
    V_r = np.array(r.stages[1]["V_r"])
    assert s["max_dev_V"] == pytest.approx(np.abs(r.V[sel] - V_r).max())
    P_n = np.array([d.P_n for d in r.grid.dgs])
    sp = sharing_spread(r.I_t[sel], P_n)
    assert s["sharing_spread_end"] == pytest.approx(sp[-1])
    assert 0 < s["settling_time"] < 0.5
    # after the settling time all voltages stay in the 1 % band
    after = sel & (r.t >= 1.0 + s["settling_time"])
    assert np.all(np.abs(r.V[after] - V_r) <= 0.01 * V_r)


def test_progress_callback(paper):
    seen = []
    simulate(_short(paper, 1.5), DroopLaw(paper.grid), progress=lambda t, T: seen.append((t, T)))
    ts = [t for t, _ in seen]
    assert len(seen) >= 5 and ts == sorted(ts) and ts[-1] == 1.5 and seen[0][1] == 1.5


def test_droop_tuning_reproduces_constant():
    res = tune_droop()
    assert abs(res["rho"] - DROOP_RHO) < 0.03
    assert all(ok for _, _, ok in res["evaluations"])


def test_random_grid_runs():
    sc = scenarios.random(N=8, seed=3)
    r = simulate(sc, DroopLaw(sc.grid))
    assert np.all(np.isfinite(r.x)) and r.V.shape == (10001, 8)
    assert metrics(r)["summary"]["window_ok"] in (True, False)


# ---------------------------------------------------------------- ramped load events
def test_ramp_steps_staircase(paper):
    from dcmg_model.model import ramp_steps

    g = paper.grid
    st = PlantState.initial(paper)  # the paper's t = 0 state: no constant-current load
    I_end = np.array([d.load.I for d in g.dgs])
    ev = LoadEvent(t=1.0, part="I", scale=1.0, ramp=0.02)
    steps = ramp_steps(g, st, ev, 1e-3)
    assert len(steps) == 20
    assert np.allclose([s.t for s in steps], 1.0 + 1e-3 * np.arange(20))
    assert "ramp 20 ms" in steps[0].label and all(s.label == "" for s in steps[1:])
    assert steps[-1].final and not any(s.final for s in steps[:-1])
    work = st.copy()
    for k, s in enumerate(steps):
        apply_event(g, work, s)
        assert np.allclose(work.loads.I, I_end * (k + 1) / 20), k  # on the linear ramp
    assert np.array_equal(work.loads.I, I_end)  # exactly the step event's end state
    assert np.array_equal(work.loads.Y, st.loads.Y)  # the other parts untouched
    assert len(ramp_steps(g, st, LoadEvent(t=1.0, part="I", scale=1.0, ramp=2e-4), 1e-3)) == 1
    with pytest.raises(GridError, match="step = 0"):
        ramp_steps(g, st, ev, 0.0)


def test_expand_ramps_follows_the_state_in_force(paper):
    """A ramp starts from the loads in force at its start (after an earlier ramp);
    the end state equals that of the same timeline of steps."""
    from dcmg_model.model import RampStep, expand_ramps

    g = paper.grid
    steps = [LoadEvent(t=0.5, dg="DG2", part="Z", scale=0.5, ramp=0.01),
             LoadEvent(t=0.505, dg="*", part="Z", scale=0.0, ramp=0.004),
             LineEvent(t=0.507, line="L4", closed=False)]
    sc = Scenario(name="r", grid=g, duration=1.0, events=list(paper.events[:2]) + steps)
    evs = expand_ramps(sc, 1e-3)
    assert [type(e).__name__ for e in evs].count("RampStep") == 10 + 4
    assert any(isinstance(e, LineEvent) for e in evs)
    ts = [e.t for e in evs]
    assert ts == sorted(ts)
    st = PlantState.initial(sc)
    for e in evs:
        apply_event(g, st, e)
    ref = PlantState.initial(sc)
    for e in steps:
        apply_event(g, ref, e)
    assert np.array_equal(st.loads.Y, ref.loads.Y) and np.array_equal(st.closed, ref.closed)
    # the second ramp starts at DG2 from where the first was at 0.505 s (the event comes
    # before the first ramp's step of that time, which it supersedes)
    second = [e for e in evs if isinstance(e, RampStep) and e.t >= 0.505 - 1e-12
              and len(e.values["Y"][0]) == g.N]
    Y2 = g.dgs[1].load.Y
    assert second[0].values["Y"][1][1] == pytest.approx(Y2 * (1 - 0.5 * 0.5) * 0.75)  # 5 of 10 steps done at 0.505 s


def test_ramp_validation(paper):
    from dcmg_model.schema import validate_scenario

    g = paper.grid
    for bad, msg in [(-0.01, "ramp = -0.01"), (float("nan"), "ramp = nan"), (float("inf"), "ramp = inf")]:
        sc = Scenario(name="r", grid=g, duration=1.0, events=[LoadEvent(t=0.5, part="I", scale=1.0, ramp=bad)])
        with pytest.raises(GridError, match=msg):
            validate_scenario(sc)
    sc = Scenario(name="r", grid=g, duration=1.0, events=[LoadEvent(t=0.0, part="I", scale=1.0, ramp=0.1)])
    with pytest.raises(GridError, match="at t = 0"):
        validate_scenario(sc)


def test_ramped_load_in_a_zoh_run(paper):
    """The same load steps ramped over 20 ms: the same end state and stages, a smaller
    voltage excursion (the impedance step is the paper's hardest disturbance)."""
    g = paper.grid
    base = [LoadEvent(t=0.0, part="I", scale=0.0), LoadEvent(t=0.0, part="P", scale=0.0)]
    runs = {}
    for ramp in (0.0, 0.02):
        sc = Scenario(name=f"r{ramp}", grid=g, duration=0.8, events=base + [
            LoadEvent(t=0.2, part="Z", scale=0.0, ramp=ramp), LoadEvent(t=0.5, part="Z", scale=1.0, ramp=ramp)])
        law = HierarchicalLaw(g, FIXTURE_K0, fixture_k(g))
        runs[ramp] = simulate(sc, law, control_period=1e-3, redesign=redesign)
    step, soft = runs[0.0], runs[0.02]
    assert len(soft.stages) == len(step.stages) == 3
    assert [s["t0"] for s in soft.stages] == [s["t0"] for s in step.stages]
    assert [e["kind"] for e in soft.events] == [e["kind"] for e in step.events]
    assert soft.stages[1]["V_r"] == step.stages[1]["V_r"]  # re-designed for the end of the ramp
    dev = {r: float(np.max(np.abs(x.V / 48.0 - 1))) for r, x in runs.items()}
    assert dev[0.02] < 0.5 * dev[0.0], dev
    # the same equilibrium at the end (up to what the slow sharing mode has left after 0.3 s)
    assert np.allclose(soft.x[-1], step.x[-1], atol=2e-3)


def test_dg_leave_refused_offline_with_a_clear_error(paper):
    from dcmg_model.schema import DGLeaveEvent, validate_scenario

    g = paper.grid
    sc = Scenario(name="leave", grid=g, duration=1.0, events=[DGLeaveEvent(t=0.5, dg="DG4")])
    validate_scenario(sc)
    with pytest.raises(GridError, match="dg_leave at t = 0.5 .DG4. needs the plant"):
        simulate(sc, HierarchicalLaw(g, FIXTURE_K0, fixture_k(g)))
    for f, v in (("I_open", 0.0), ("timeout", float("nan"))):
        bad = Scenario(name="leave", grid=g, duration=1.0, events=[DGLeaveEvent(t=0.5, dg="DG4", **{f: v})])
        with pytest.raises(GridError, match=f"{f} = "):
            validate_scenario(bad)
    st = PlantState.initial(paper)
    assert "leaving" in apply_event(g, st, DGLeaveEvent(t=0.5, dg="DG4"))
    assert st.leaving[3] and st.gone[3] and not st.tripped[3]
    apply_event(g, st, DGTripEvent(t=0.6, dg="DG4"))  # the breaker opens: no longer leaving
    assert st.tripped[3] and not st.leaving[3] and st.gone[3]
