"""The observation boundary (issue 11 item 1): the control side sees only what instruments
give, the ground truth goes to `truth` for the recorder and the judge only.

* the plant's per-tick samples (services/plant_io.TickPublisher, no Zenoh): Measurement and
  Telemetry carry the sensors' readings (the same readings; none at a load event), the
  truth rows the noiseless states and the ZIP loads;
* an outside Zenoh client subscribed to `dcmg/*/telemetry` during `dcmg up --scenario paper
  --mode lockstep` decodes (generic MessagePack) no Y, I or P field, and the readings it
  gets are the sensor model applied to the recorded truth;
* through a router with the generated ACL, the manager, a controller and the monitor cannot
  receive `truth` (nor the load events), the recorder can; the deny rule holds even against
  a grant that would allow it (and without the rule that grant delivers: the control).
"""

from __future__ import annotations

import json
import threading
import time

import msgspec
import numpy as np
import pytest

from services import protocol as P

V_ = P.SCHEMA_VERSION


# ---------------------------------------------------------------- the plant's samples
class _Pub:
    def __init__(self, key, got):
        self.key, self.got = key, got

    def put(self, payload):
        self.got.append((self.key, bytes(payload)))


class _Session:
    def __init__(self):
        self.got: list[tuple[str, bytes]] = []

    def declare_publisher(self, key, **kw):
        return _Pub(key, self.got)


def _publisher(grid, noise: bool, meter=None, seed=0, every=5):
    from dcmg_model.model import PlantState
    from dcmg_model.sensors import SensorModel
    from services.plant_io import TickPublisher

    sens = SensorModel.for_grid(grid, noise, seed)
    tp = TickPublisher(grid.N, 1e-3, every, 50, lambda f, *a: f(*a), sens, meter)
    sess = _Session()
    tp.declare(sess, P.Keys(grid.name))
    st = PlantState.nominal(grid)
    tp.set_state(st)
    return tp, sess, st, sens


def _decoded(sess, keys):
    out = {"meas": [], "telemetry": [], "truth": []}
    for key, data in sess.got:
        if key == keys.telemetry:
            out["telemetry"].append(P.decode(data, P.Telemetry))
        elif key == keys.truth:
            b = P.decode(data, P.TruthBatch)
            out["truth"] += b.rows
        elif "/meas/" in key:
            out["meas"].append(P.decode(data, P.Measurement))
    return out


def _xp(grid, k):
    N, L = grid.N, grid.L
    rng = np.random.default_rng(k)
    return np.concatenate([47.5 + rng.random(N), 5 + 10 * rng.random(N), rng.normal(size=L)])


def test_plant_publishes_readings_and_the_truth_apart():
    from dcmg_model import scenarios

    g = scenarios.paper().grid
    N = g.N
    meter = [True, False, True, True]  # line L2 has no meter
    tp, sess, st, sens = _publisher(g, True, meter, seed=7)
    keys = P.Keys(g.name)
    for k in range(12):
        if k == 3:  # a load event (no status contact changes): no telemetry sample for it
            st.loads.P[1] = 120.0
            tp.set_state(st)
        if k == 7:  # a line breaker opens: a status contact, published at once
            st.closed[0] = False
            tp.set_state(st)
        tp.publish(k, _xp(g, k), ["load P at DG2"] if k == 3 else [], 1000 + k,
                   (k - 1, [48.0] * N, [0.1] * N, []) if k else None)
    tp.publish(11, _xp(g, 11), [], 1011, (11, [48.0] * N, [0.1] * N, []), final=True)
    d = _decoded(sess, keys)
    tel = {m.tick: m for m in d["telemetry"] if not m.final}
    assert sorted(tel) == [0, 5, 7, 10], sorted(tel)  # every 5th, the breaker; not the load event
    assert d["telemetry"][-1].final and d["truth"][-1].final
    truth = {r.tick: r for r in d["truth"] if not r.final}
    assert sorted(truth) == list(range(12))
    for k, m in tel.items():
        r = truth[k]
        xp = _xp(g, k)
        assert r.V == xp[:N].tolist() and r.I_t == xp[N:2 * N].tolist() and r.I_l == xp[2 * N:].tolist()
        for ch in ("V", "I_t", "I_load"):
            want = sens.measure(ch, k, getattr(r, ch))
            assert np.array_equal(getattr(m, ch), want), (ch, k)
            assert not np.array_equal(getattr(m, ch), getattr(r, ch))  # noise on: readings differ
        Il = sens.measure("I_l", k, r.I_l)
        assert np.isnan(m.I_l[1]) and not np.isnan(r.I_l[1])  # unmetered: NaN on telemetry only
        assert np.array_equal(np.delete(m.I_l, 1), np.delete(Il, 1))
        # the measurements of tick k carry the same readings as its telemetry
        for x in (x for x in d["meas"] if x.tick == k):
            assert (x.V, x.I_t, x.I_load) == (m.V[x.dg], m.I_t[x.dg], m.I_load[x.dg])
    assert truth[3].events == ["load P at DG2"] and truth[3].P[1] == 120.0
    assert truth[7].closed[0] is False and tel[7].closed[0] is False


def test_noise_off_is_the_identity_and_the_noise_is_deterministic():
    from dcmg_model import scenarios

    g = scenarios.paper().grid
    N = g.N
    tp, sess, *_ = _publisher(g, False)
    for k in range(6):
        tp.publish(k, _xp(g, k), [], k, None)
    tp.flush()
    d = _decoded(sess, P.Keys(g.name))
    truth = {r.tick: r for r in d["truth"]}
    for m in d["telemetry"]:
        r = truth[m.tick]
        assert (m.V, m.I_t, m.I_load, m.I_l) == (r.V, r.I_t, r.I_load, r.I_l)
    # noise on, two plants of the same seed publish the same readings; another seed differs
    runs = []
    for seed in (3, 3, 4):
        tp, sess, *_ = _publisher(g, True, seed=seed, every=1)
        for k in range(0, 3000, 97):  # across noise blocks
            tp.publish(k, _xp(g, k), [], k, None)
        runs.append([(m.V, m.I_t) for m in _decoded(sess, P.Keys(g.name))["telemetry"]])
    assert runs[0] == runs[1] and runs[0] != runs[2] and len(runs[0]) == 31
    assert all(len(v) == N for v, _ in runs[0])


# ---------------------------------------------------------------- dcmg up: the telemetry on the wire
@pytest.mark.timeout(180)
def test_outside_client_sees_no_load_model_field(tmp_path, design_file):
    """An outside client (a plain Zenoh session on 127.0.0.1) subscribed to dcmg/*/telemetry
    during `dcmg up --scenario paper --mode lockstep`: every payload, decoded as generic
    MessagePack, has exactly the Telemetry fields (none named Y, I, P, events in the schema;
    none of its arrays is the truth's Y, I or P of that tick), and its readings are the
    sensor model applied to the recorded truth."""
    from dcmg_model import scenarios
    from dcmg_model.sensors import SensorModel
    from services.recorder import load_streams
    from services.zsession import client_config, open_session

    from .conftest import launcher, launcher_log

    fields = P.Telemetry.__struct_fields__
    assert not set(fields) & {"Y", "I", "P", "events"}
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    with launcher(tmp_path, "--scenario", "paper", "--mode", "lockstep", "--design", str(design_file),
                  "--duration", "1.2", "--record", "essential") as (p, ep, out):
        with open_session(client_config(ep)) as s:
            def cb(sample):
                with lock:
                    got.append((str(sample.key_expr), sample.payload.to_bytes()))
            sub = s.declare_subscriber("dcmg/*/telemetry", cb)
            rc = p.wait(150)
            sub.undeclare()
    assert rc == 0, launcher_log(tmp_path)
    with lock:
        samples = list(got)
    assert len(samples) >= 100, len(samples)  # every 5th tick of 1201 (the client joins early)
    assert {k for k, _ in samples} == {"dcmg/paper/telemetry"}
    rows = {r.tick: r for r in load_streams(out / "raw" / "streams.parquet")["truth"] if not r.final}
    assert len(rows) == 1201
    sens = SensorModel.default(scenarios.paper().grid, 0)
    N, checked, differs = 4, 0, 0
    for _, data in samples:
        raw = msgspec.msgpack.decode(data)  # generic: a positional array, its tag first
        assert isinstance(raw, list) and raw[0] == "telemetry" and raw[1] == V_
        assert len(raw) == 1 + len(fields), (len(raw), fields)
        m = dict(zip(fields, raw[1:]))
        for f in ("V", "I_t", "I_load"):
            assert isinstance(m[f], list) and len(m[f]) == N and all(isinstance(x, float) for x in m[f])
        if m["final"]:
            continue
        r = rows[m["tick"]]
        arrays = [x for x in raw if isinstance(x, list)]
        for truth_part in (r.Y, r.I, r.P):
            if any(truth_part):
                assert truth_part not in arrays, (m["tick"], truth_part)
        for f in ("V", "I_t", "I_load"):
            want = sens.measure(f, m["tick"], getattr(r, f))
            assert np.array_equal(m[f], want), (f, m["tick"])
            differs += m[f] != getattr(r, f)
        checked += 1
    assert checked >= 100 and differs == checked * 3  # noise on by default: never the truth itself
    assert any(any(r.I) for r in rows.values())  # the constant-current loads were on (t >= 1 s)
    stats = json.loads((out / "plant_stats.json").read_text())
    assert stats["sensors"]["noise"] == "on" and stats["sensors"]["saturated"] == {
        "V": 0, "I_t": 0, "I_load": 0, "I_l": 0}


# ---------------------------------------------------------------- the ACL
def test_acl_keeps_the_truth_from_the_control_side():
    """The generated ACL (no router needed): no control-side identity has a grant whose key
    expression intersects the truth keys, the plant may put `truth`, the recorder may
    subscribe to it, and the deny policy names every control-side identity."""
    import zenoh

    from services import security as S

    grid, n = "paper", 4
    g = S.grants(grid, n)
    truth = [zenoh.KeyExpr(k) for k in S.truth_keys(grid)]
    assert [str(k) for k in truth] == ["dcmg/paper/truth", "dcmg/paper/events"]
    for ident in S.control_side(n):
        for msg in ("declare_subscriber", "query"):
            for ke in g[ident].get(msg, []):
                hit = [str(t) for t in truth if zenoh.KeyExpr(ke).intersects(t)]
                assert not hit, (ident, msg, ke, hit)
    assert "dcmg/paper/truth" in g["plant"]["put"]
    assert any(zenoh.KeyExpr(ke).intersects(truth[0]) for ke in g["recorder"]["declare_subscriber"])
    acl = S.acl_config(grid, n)
    pol = next(p for p in acl["policies"] if p["id"] == "truth-deny")
    subj = next(s for s in acl["subjects"] if s["id"] == "control-side")
    assert sorted(subj["cert_common_names"]) == sorted(["manager", "monitor"] + [f"controller-{i}" for i in range(n)])
    rules = {r["id"]: r for r in acl["rules"]}
    assert all(rules[r]["permission"] == "deny" and rules[r]["key_exprs"] == S.truth_keys(grid)
               for r in pol["rules"])
    assert "init" not in json.dumps(acl)  # the manager's initial-state queryable is gone


_IDS = "manager plant recorder monitor launcher controller-0 controller-1"


def _acl_run(certs, cfg, workdir, subs, puts):
    """Open a router with `cfg`, the sessions of `subs` [(identity, key)] and `puts`
    [(identity, key)]; returns {(identity, key): keys received}."""
    from .test_security import Router, Sink, client

    r = Router(cfg, workdir)
    sessions = {}
    try:
        for ident in {i for i, _ in subs} | {i for i, _ in puts}:
            sessions[ident] = client(certs, ident, r.endpoint)
        sinks = {}
        for ident, key in subs:
            sinks[(ident, key)] = Sink()
            sessions[ident].declare_subscriber(key, sinks[(ident, key)])
        time.sleep(0.6)  # the declarations reach the router
        for ident, key in puts:
            sessions[ident].put(key, ident.encode())
        marker = sinks.get(("recorder", "dcmg/paper/**"))
        if marker is not None:
            assert marker.wait_for({k for _, k in puts}, 6.0), marker.keys()
        time.sleep(0.4)
        return {k: sorted(set(s.keys())) for k, s in sinks.items()}
    finally:
        for s in sessions.values():
            s.close()
        assert r.stop() == 0


@pytest.mark.timeout(120)
def test_router_acl_denies_the_truth_to_manager_controllers_monitor(tmp_path):
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    from services import security as S

    from .test_security import make_certs

    K = P.Keys("paper")
    certs = make_certs(tmp_path / "certs", _IDS)
    cfg = S.router_config("paper", 4, certs_dir=str(certs), listen=["tls/127.0.0.1:0"])
    subs = [("recorder", K.all), ("recorder", K.truth), ("manager", K.truth), ("manager", K.all),
            ("manager", K.telemetry), ("controller-0", K.truth), ("controller-0", "dcmg/**"),
            ("controller-0", K.meas(0)), ("monitor", K.truth), ("monitor", K.all), ("monitor", K.telemetry)]
    puts = [("plant", K.truth), ("plant", K.telemetry), ("plant", K.meas(0)), ("launcher", K.events)]
    got = _acl_run(certs, cfg, tmp_path, subs, puts)
    assert got[("recorder", K.all)] == sorted([K.truth, K.telemetry, K.meas(0), K.events])
    assert got[("recorder", K.truth)] == [K.truth]
    for ident in ("manager", "controller-0", "monitor"):
        for (who, key), keys in got.items():
            if who == ident:
                assert K.truth not in keys and K.events not in keys, (who, key, keys)
    # the same sessions receive what they may: the control is not a dead router
    assert got[("manager", K.telemetry)] == [K.telemetry] and got[("controller-0", K.meas(0))] == [K.meas(0)]
    assert got[("monitor", K.telemetry)] == [K.telemetry]
    # (a wildcard subscription of the control side gets at most what it may read: Zenoh's ACL
    # gives a subscription that is not inside a grant nothing, or the granted part)
    assert set(got[("monitor", K.all)]) <= {K.telemetry, K.meas(0)}


@pytest.mark.timeout(120)
def test_truth_deny_rule_beats_a_wrong_grant(tmp_path):
    """A grant that would give the manager the truth (a misconfiguration) is overruled by
    the deny rule; without the rule the same grant delivers it (so the test can fail)."""
    import shutil

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    from services import security as S

    from .test_security import make_certs

    K = P.Keys("paper")
    certs = make_certs(tmp_path / "certs", "manager plant recorder")
    res = {}
    for deny in (True, False):
        cfg = S.router_config("paper", 4, certs_dir=str(certs), listen=["tls/127.0.0.1:0"])
        acl = cfg["access_control"]
        next(r for r in acl["rules"] if r["id"] == "manager/declare_subscriber")["key_exprs"].append(K.truth)
        if not deny:
            acl["policies"] = [p for p in acl["policies"] if p["id"] != "truth-deny"]
        (tmp_path / str(deny)).mkdir()
        res[deny] = _acl_run(certs, cfg, tmp_path / str(deny), [("manager", K.truth), ("recorder", K.all)],
                             [("plant", K.truth)])
    assert res[True][("manager", K.truth)] == [] and res[True][("recorder", K.all)] == [K.truth]
    assert res[False][("manager", K.truth)] == [K.truth]


# ---------------------------------------------------------------- the options
def test_sensor_options_plant_up_and_their_errors():
    """--sensor-noise on|off (default on) and --sensor-seed on the plant and `dcmg up`; a bad
    value names the flag and the value."""
    import argparse

    from services.options import (OptionsError, PlantOptions, UpOptions, add_arguments, from_namespace,
                                  parse, to_argv)

    assert PlantOptions().sensor_noise == "on" and UpOptions().sensor_noise == "on"
    assert PlantOptions().sensor_seed == 0
    p = parse(PlantOptions, ["--sensor-noise", "off", "--sensor-seed", "12"])
    assert (p.sensor_noise, p.sensor_seed) == ("off", 12)
    assert to_argv(p)[-4:] == ["--sensor-noise", "off", "--sensor-seed", "12"]
    u = parse(UpOptions, ["--sensor-noise", "off"])
    assert u.sensor_noise == "off"
    with pytest.raises(SystemExit):
        parse(PlantOptions, ["--sensor-noise", "maybe"])
    ns = add_arguments(argparse.ArgumentParser(), PlantOptions).parse_args(["--sensor-seed", "-1"])
    with pytest.raises(OptionsError, match=r"argument --sensor-seed: invalid value -1"):
        from_namespace(PlantOptions, ns)
    # (the launcher passes them to the plant: tests/services/test_system.py test_a[off]
    # checks the plant's stats of a `dcmg up --sensor-noise off`)


# ---------------------------------------------------------------- the plant's initial state
def test_plant_takes_its_design_from_the_queryable_and_counts_a_bad_one(tmp_path):
    """fetch_design: a malformed reply on `design` is counted (malformed.design) and named in
    the log, then the next reply is taken; initial_state is the offline simulation's start."""
    from collections import Counter
    from types import SimpleNamespace as NS

    from codesign.artifact import dumps
    from dcmg_model import scenarios
    from dcmg_model.simulate import simulate
    from services.plant import fetch_design, initial_state

    from .conftest import write_fixture_design

    sc = scenarios.paper()
    path = write_fixture_design(tmp_path / "d.json", sc)
    from codesign.artifact import load_design

    design = load_design(path)
    answers = [[b"{not json"], [b'{"grid": 3}'], [dumps(design)]]
    asked = []

    def get(key, timeout):
        asked.append(key)
        return [NS(ok=NS(payload=NS(to_bytes=lambda b=b: b))) for b in answers.pop(0)]

    p = NS(stop=threading.Event(), session=NS(get=get), keys=P.Keys("paper"), counters=Counter(), name="plant")
    got = fetch_design(p)
    assert got == design and p.counters["malformed.design"] == 2 and asked == [p.keys.design] * 3
    x0, idx = initial_state(sc, got)
    sc.duration = 0.01
    sc.events = [e for e in sc.events if e.t == 0]
    r = simulate(sc, got.law(sc.grid), control_period=1e-3)
    np.testing.assert_allclose(r.x[0, : 2 * 4], x0[: 2 * 4], rtol=0, atol=1e-12)
    p.stop.set()
    assert fetch_design(p) is None  # stopped: no design, no error


def test_line_meter_from_the_grid_file():
    """`meter = false` on a line in a scenario file: the plant publishes NaN for its current
    (TickPublisher's meter mask comes from the grid); a non-bool names the field."""
    import tomllib

    from dcmg_model import scenarios
    from dcmg_model.io import dumps_toml, scenario_from_dict
    from dcmg_model.schema import GridError
    from services.plant import Plant

    text = dumps_toml(scenarios.paper())
    assert text.count("meter = true") == 4
    sc = scenario_from_dict(tomllib.loads(text.replace("meter = true", "meter = false", 1)), "x.toml")
    assert [ln.meter for ln in sc.grid.lines] == [False, True, True, True]
    assert Plant(sc).out.meter == [False, True, True, True]
    assert Plant(scenarios.paper()).out.meter is None  # every line metered: no mask
    with pytest.raises(GridError, match=r"x.toml: Expected `bool`, got `str` - at `\$.grid.lines\[0\].meter`"):
        scenario_from_dict(tomllib.loads(text.replace("meter = true", 'meter = "yes"', 1)), "x.toml")


def test_control_side_code_never_names_the_truth():
    """Structural: the control side's modules (controllers, manager, monitor, dashboard)
    subscribe to, decode or mention no truth message or key (the ACL is the run-time fence)."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[2] / "services"
    files = [root / "controller.py", root / "controller_law.py", root / "monitor.py",
             *sorted((root / "manager").glob("*.py")), *sorted((root / "dashboard").glob("*.py"))]
    assert (root / "dashboard" / "server.py") in files
    banned = {"TruthRow", "TruthBatch", "TruthBatchRaw", "truth", "truth_keys"}
    for f in files:
        if not f.exists():
            continue
        tree = ast.parse(f.read_text())
        names = {n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute)}
        names |= {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}
        strings = [n.value for n in ast.walk(tree) if isinstance(n, ast.Constant) and isinstance(n.value, str)]
        assert not names & banned, (f.name, names & banned)
        assert not [s for s in strings if "/truth" in s or s == "truth"], f.name
