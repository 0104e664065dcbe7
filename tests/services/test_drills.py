"""Fault drills (issue 5): the fault filter on the share path, drill files, and every
built-in drill run as real processes in lockstep, each criterion asserted from its
report (docs/drills.md).

Drills with a criterion known to fail are strict xfails naming the measured figure:
when the cause is fixed they XPASS and the suite says so."""

from __future__ import annotations

import json

import msgspec
import pytest

from services import drill as D
from services import faults as F

from .conftest import kill_leftovers

SHARE = object()


# ---------------------------------------------------------------- the filter (no processes)
def _fs(*faults, rev=1):
    return F.FaultSet(F.SCHEMA_VERSION, list(faults), rev, "test")


def test_filter_drop_window_and_isolate():
    f = F.FaultFilter(dg=1, N=4)
    f.update(_fs(F.Fault("drop", dst=1, src=0, from_tick=10, until_tick=20)))
    assert f.on_share(0, 9, SHARE) == [SHARE]
    assert f.on_share(0, 10, SHARE) == [] and f.on_share(0, 19, SHARE) == []
    assert f.on_share(0, 20, SHARE) == [SHARE]
    assert f.on_share(2, 15, SHARE) == [SHARE]  # another link is untouched
    # isolate DG 2: controller 1 drops what comes from 2; controller 2 drops everything
    f.update(_fs(F.Fault("isolate", dst=2), rev=2))
    assert f.on_share(2, 5, SHARE) == [] and f.on_share(0, 5, SHARE) == [SHARE]
    g = F.FaultFilter(dg=2, N=4)
    g.update(_fs(F.Fault("isolate", dst=2)))
    assert all(g.on_share(j, 5, SHARE) == [] for j in (0, 1, 3))
    # an older revision does not replace the set in force
    assert not f.update(_fs(rev=1)) and f.faults


def test_filter_loss_rate_is_p_and_deterministic():
    a, b = F.FaultFilter(0, 4), F.FaultFilter(0, 4)
    for x in (a, b):
        x.update(_fs(F.Fault("loss", p=0.1, seed=3)))
    ra = [bool(a.on_share(1, k, SHARE)) for k in range(20000)]
    rb = [bool(b.on_share(1, k, SHARE)) for k in range(20000)]
    assert ra == rb
    lost = 1 - sum(ra) / len(ra)
    assert 0.09 < lost < 0.11, lost


def test_filter_delay_and_jitter():
    f = F.FaultFilter(0, 4)
    f.update(_fs(F.Fault("delay", src=1, delay_ticks=2, jitter_ticks=0)))
    assert f.on_share(1, 5, "s5") == []
    assert f.due(6) == [] and f.due(7) == ["s5"] and f.due(8) == []
    f.update(_fs(F.Fault("delay", src=1, delay_ticks=1, jitter_ticks=3, seed=1), rev=2))
    for k in range(100):
        f.on_share(1, k, k)
    got = []
    for k in range(200):
        for s in f.due(k):
            assert 1 <= k - s <= 4  # delay 1 + jitter 0..3
            got.append(s)
    assert sorted(got) == list(range(100))


def test_fault_errors_name_field_and_value():
    with pytest.raises(ValueError, match="p = 1.5"):
        F.check(F.Fault("loss", p=1.5), 4)
    with pytest.raises(ValueError, match="dst = 7"):
        F.check(F.Fault("drop", dst=7), 4)
    with pytest.raises(ValueError, match="kind = 'cut'"):
        F.check(F.Fault("cut"), 4)


def test_drill_file_errors(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\nprocess = "plant"\n')
    with pytest.raises(ValueError, match="process = 'plant'"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "link"\nt = 3.0\nkind = "drop"\n')
    with pytest.raises(ValueError, match="t = 3.0"):
        D.load_drill(str(p))
    with pytest.raises(ValueError, match="not a file nor a built-in"):
        D.load_drill("no-such-drill")
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\n'
                 'process = "controller/1"\nrestart_at = 3.0\n')
    with pytest.raises(ValueError, match="restart_at = 3.0"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[faults]]\ntype = "process"\nt = 0.5\n'
                 'process = "controller/1"\nrestart = false\nrestart_at = 1.0\n')
    with pytest.raises(ValueError, match="needs restart = true"):
        D.load_drill(str(p))
    p.write_text('name = "x"\nduration = 2.0\n[[events]]\nkind = "load"\nt = 0.5\npart = "I"\n'
                 'scale = 1.0\nramp = -0.1\n')
    with pytest.raises(ValueError, match="ramp = -0.1"):
        D.scenario_for(D.load_drill(str(p)), tmp_path)


def test_example_drills_load():
    from pathlib import Path

    files = sorted((Path(__file__).parents[2] / "docs" / "examples").glob("*.toml"))
    assert files
    for f in files:
        d = D.load_drill(str(f))
        assert d.name == f.stem


def test_builtins_load():
    names = D.builtin_names()
    for n in ("plug-and-play", "paper-loads", "link-drop", "lossy-links", "controller-crash", "manager-crash", "line-outage"):
        assert n in names
        d = D.load_drill(n)
        assert d.name == n and d.mode == "lockstep"
        msgspec.to_builtins(d)
        # issue 5's acceptance is judged by every built-in drill, with nothing left out:
        # +/-5 % throughout, +/-1 % one second after each fault is handled, sharing within 2 %
        # after each re-design, re-design active within 1 s
        c = d.criteria
        assert c.band_during is not None and c.band_during <= 0.05 and not c.ignore_during, (n, c)
        assert c.band_after is not None and c.band_after <= 0.01 and c.after_s <= 1.0, (n, c)
        assert c.sharing_after is not None and c.sharing_after <= 0.02, (n, c)
        assert c.redesign_s is not None and c.redesign_s <= 1.0, (n, c)
        if any(isinstance(f, D.LinkFault) and f.kind == "drop" for f in d.faults):
            assert c.detection_ticks is not None and c.detection_ticks <= 3 and c.certified, (n, c)


# ---------------------------------------------------------------- the judge (synthetic records, no processes)
def _reconfig(epoch, reason, tick, **kw):
    from services import records as R

    return R.Reconfig(epoch=epoch, reason=reason, activation_tick=tick, **kw)


def test_judge_groups_triggers_from_typed_reconfigs():
    """A reaction then its certified epoch answer one trigger; a certified design that
    answers two triggers counts for both, with each one's own active time."""
    from services import records as R
    from services.drill_judge import triggers

    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], phase="reaction",
                      all_active_s=0.05, method="reaction"),
            _reconfig(3, "lost links [(1, 0)]", 900, trigger=1, answers=[1, 2], phase="certified",
                      certified=True, all_active_s=0.5, all_active_s_by_trigger={"1": 0.6, "2": 0.3},
                      certify_s=0.25, method="certified", covers="links",
                      actual=R.ActualCheck(max_real_eig=-0.4)),
            _reconfig(4, "load changed", None, trigger=5)]  # not activated: no answers list
    tr = triggers(recs)
    assert [t["reason"] for t in tr] == ["lost links [(1, 0)]", "lost links [(1, 0)]", "load changed"]
    t1, t2, t5 = tr
    assert t1["epochs"] == [2, 3] and t1["react_s"] == 0.05 and t1["certified"]
    assert t1["certified_s"] == 0.6 and t1["certify_s"] == 0.25 and t1["max_real_eig_actual"] == -0.4
    assert t1["method"] == "certified" and t1["covers"] == "links"
    assert t2["epochs"] == [3] and t2["certified_s"] == 0.3
    assert t5["epochs"] == [4] and not t5["certified"] and t5["certified_s"] is None
    assert t5["max_real_eig_actual"] is None


def _synthetic_run(tmp_path, reconfigs, *, name="synthetic", manager_json=None):
    """A recorded 1 s run of the paper grid in lockstep (every tick, V at V_r, equal
    sharing) with a drop of link 0->1 at 0.3 s that controller 1 reports stale at tick
    302; the manager's record is a records.ManagerReport of `reconfigs` (or the raw text
    `manager_json`).  Returns (drill, scenario, run dir)."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dcmg_model.local_law import LocalLaw, Peer
    from services import protocol as P
    from services import records as R

    f = tmp_path / f"{name}.toml"
    f.write_text(f'name = "{name}"\nscenario = "paper"\nduration = 1.0\nkeep_scenario_events = false\n'
                 '[[faults]]\ntype = "link"\nt = 0.3\nkind = "drop"\ndst = 1\nsrc = 0\n'
                 '[criteria]\nafter_s = 0.3\ndetection_ticks = 3\nredesign_s = 1.0\n'
                 'min_redesigns = 2\ncertified = true\n')
    d = D.load_drill(str(f))
    sc, _ = D.scenario_for(d, tmp_path)
    g = sc.grid
    N, L, V_ = g.N, g.L, P.SCHEMA_VERSION
    run = tmp_path / "run"
    (run / "raw").mkdir(parents=True)
    n = int(round(d.duration / d.period)) + 1
    rows = []
    for k in range(n):
        I_t = [1.0 * x.P_n for x in g.dgs]  # s_i = 1 A/kW everywhere
        rows.append(("telemetry", P.encode(P.Telemetry(V_, k, k * d.period, [g.V_ref] * N, I_t, I_t, [0.0] * L,
                                                       [True] * L, [False] * N, [0.0] * N, [0.0] * N, [0.0] * N,
                                                       stamp=k * 1_000_000))))
    for i, x in enumerate(g.dgs):
        law = LocalLaw(i, (-2.0, -5.0, -500.0), g.V_ref, 48.7, 13.5, x.P_n, d.period,
                       tuple(Peer(j, 1.0) for j in sorted({(i - 1) % N, (i + 1) % N})))
        rows.append(("config", P.encode(P.Config(V_, 1, i, law, 0, 3))))
    for k in (290, 302, 310):
        rows.append(("status", P.encode(P.Status(V_, "controller", 1, k, 1, {}, stale_peers=[0] if k >= 302 else []))))
    pq.write_table(pa.table({"category": [c for c, _ in rows], "payload": [b for _, b in rows]}),
                   str(run / "raw" / "streams.parquet"))
    pd.DataFrame({f"u_{x.name}": [48.0] * n for x in g.dgs}).to_parquet(run / "trace.parquet")
    if manager_json is not None:
        (run / "manager.json").write_text(manager_json)
    else:
        R.write_atomic(run / "manager.json", R.ManagerReport(
            epoch=reconfigs[-1].epoch, reconfigs=reconfigs, history=[], counters={"redesigns": len(reconfigs) - 1},
            lost_links=[[1, 0]]))
    return d, sc, run


def test_judge_reads_a_manager_report(tmp_path):
    """The judge decodes manager.json as a records.ManagerReport: the certified re-design
    without the dropped link, active 98 ticks after its detection, passes every criterion."""
    from services import records as R

    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], certified=True, lost_links=[[1, 0]],
                      all_active_s=0.12, all_active_s_by_trigger={"1": 0.12}, certify_s=0.0,
                      actual=R.ActualCheck(max_real_eig=-0.28))]
    d, sc, run = _synthetic_run(tmp_path, recs)
    rep = D.analyse(d, sc, run)
    failed = [c for c in rep["criteria"] if not c["pass"]]
    assert not failed and rep["passed"], failed
    assert rep["ticks"] == {"expected": 1001, "telemetry": 1001, "trace_rows": 1001, "contiguous": True,
                            "missing_commands": 0}
    (x,) = rep["detection"]
    assert x["link"] == [1, 0] and x["fault_tick"] == 300 and x["detected_tick"] == 302 and x["ticks"] == 2
    assert x["active_tick"] == x["certified_active_tick"] == 400 and x["certified"] is True
    assert x["detect_to_certified_active_ticks"] == 98
    assert abs(x["detect_to_certified_active_s"] - 0.098) < 1e-12
    (t,) = rep["triggers"]
    assert t["epochs"] == [2] and t["react_s"] == 0.12 and t["max_real_eig_actual"] == -0.28
    assert rep["redesign_s"] == [0.12]
    (f,) = rep["faults"]
    assert f["handled_t"] == 0.4 and f["redesigns"] == 1 and f["band_after"] == 0.0 and f["sharing_spread"] < 1e-12
    assert rep["manager"] == {"epoch": 2, "lost_links": [[1, 0]], "counters": {"redesigns": 1}}
    # the report keeps the reconfigs as plain JSON (every field of the Struct)
    assert rep["reconfigs"][1]["lost_links"] == [[1, 0]] and rep["reconfigs"][1]["actual"]["max_real_eig"] == -0.28
    D.write_report(rep, d, tmp_path)
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["passed"] and (tmp_path / "report.md").exists() and (tmp_path / "drill_voltages.png").exists()


def test_judge_uncertified_redesign_fails(tmp_path):
    recs = [_reconfig(1, "initial", 0, certified=True),
            _reconfig(2, "lost links [(1, 0)]", 400, trigger=1, answers=[1], lost_links=[[1, 0]], all_active_s=0.12)]
    d, sc, run = _synthetic_run(tmp_path, recs)
    rep = D.analyse(d, sc, run)
    bad = {c["name"]: c for c in rep["criteria"] if not c["pass"]}
    assert set(bad) == {"every re-design ends certified",
                        "detection -> certified re-design without the link active [s wall]"}, bad
    assert "not certified after ['lost links [(1, 0)]']" in bad["every re-design ends certified"]["note"]
    assert rep["detection"][0]["certified"] is False and "certified_active_tick" not in rep["detection"][0]


def test_judge_refuses_a_manager_record_it_cannot_read(tmp_path):
    """A manager.json that is not a ManagerReport (a renamed field) fails the drill with the
    file and the field named, instead of judging without the manager's record."""
    d, sc, run = _synthetic_run(tmp_path, [], manager_json='{"epoch": 1, "reconfigs": [], "history": [], '
                                                          '"counters": {}, "lost_link": []}')
    rep = D.analyse(d, sc, run)
    c = next(c for c in rep["criteria"] if c["name"] == "manager record readable")
    assert not c["pass"] and "manager.json" in c["note"] and "lost_link" in c["note"], c
    assert not rep["passed"] and rep["reconfigs"] == [] and rep["triggers"] == []


def test_drill_up_options(tmp_path):
    """A drill's `dcmg up` options (options.UpOptions): its scenario file, mode, period,
    duration, margin and design; the essential streams; a free loopback port."""
    from services.drill_run import up_options
    from services.options import to_argv, validate

    d = D.load_drill("link-drop")
    d.margin, d.period = 30, 2e-3
    o = validate(up_options(d, tmp_path / "scenario.toml", tmp_path, timeout=1.5, wall_timeout=60))
    assert o.scenario.name == str(tmp_path / "scenario.toml") and o.out == str(tmp_path / "run")
    assert (o.mode, o.period, o.duration, o.margin, o.timeout, o.wall_timeout) == ("lockstep", 2e-3, d.duration, 30,
                                                                                  1.5, 60)
    assert o.record == "essential" and o.listen.startswith("tcp/127.0.0.1:") and o.redesign_initial
    assert "--redesign-initial" in to_argv(o)
    with pytest.raises(ValueError, match="--rt-priority 5 is for --mode realtime only"):
        up_options(d, tmp_path / "scenario.toml", tmp_path, rt_priority=5)


# ---------------------------------------------------------------- the drills (real processes)
# criterion name prefix -> why it fails today (docs/drills.md)
KNOWN: dict[str, str] = {}


def _params():
    out = []
    for n in D.builtin_names():
        marks = [pytest.mark.xfail(strict=True, reason=KNOWN[n])] if n in KNOWN else []
        out.append(pytest.param(n, marks=marks, id=n))
    return out


@pytest.mark.parametrize("name", _params())
def test_builtin_drill(tmp_path, name):
    from services.zsession import free_port

    d = D.load_drill(name)
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, tmp_path / name, listen=ep, wall_timeout=120)
    finally:
        kill_leftovers(ep)
    saved = json.loads((tmp_path / name / "report.json").read_text())
    assert saved["passed"] == rep["passed"]
    assert (tmp_path / name / "report.md").exists() and (tmp_path / name / "drill_voltages.png").exists()
    # nothing lost: every plant tick in the recorder's trace, across every fault
    n_ticks = int(round(d.duration / d.period)) + 1
    assert rep["ticks"]["telemetry"] == rep["ticks"]["trace_rows"] == n_ticks, rep["ticks"]
    assert rep["ticks"]["contiguous"]
    if any(isinstance(f, D.LinkFault) and f.kind == "drop" for f in d.faults):
        assert rep["detection"] and all(x["ticks"] is not None and x["ticks"] <= 3 for x in rep["detection"])
    if d.criteria.certified:
        # issue 5: a certified re-design (without the lost link) active within 1 s of detection
        assert rep["triggers"] and all(t["certified"] for t in rep["triggers"]), rep["triggers"]
        for x in rep["detection"]:
            assert x.get("detect_to_certified_active_s") is not None, x
            assert x["detect_to_certified_active_s"] <= d.criteria.redesign_s, x
    if any(isinstance(f, D.ProcessFault) and f.process == "manager" for f in d.faults):
        # the restarted manager took over the epoch from its saved state and re-designed
        assert rep["manager"]["counters"].get("resumed") == 1, rep["manager"]
        assert rep["manager"]["epoch"] >= 2
    if any(isinstance(f, D.ProcessFault) and f.process.startswith("controller/") for f in d.faults):
        reasons = " ".join(r["reason"] for r in rep["reconfigs"])
        assert "left" in reasons and "joined" in reasons, reasons
    failed = [c for c in rep["criteria"] if not c["pass"]]
    assert not failed, json.dumps(failed, indent=1)


def test_fault_without_its_window_fails_the_drill(tmp_path):
    """Two load steps 0.3 s apart: the first has no window (+/-1 % from 1 s after it is
    handled to the next fault), so the band-after and sharing criteria fail and say why
    (the second is judged); every plant tick is still recorded."""
    from services.zsession import free_port

    p = tmp_path / "close.toml"
    p.write_text('name = "close-steps"\nscenario = "paper"\nduration = 3.0\n'
                 '[[events]]\nkind = "load"\nt = 0.4\ndg = "DG2"\npart = "I"\nscale = 0.5\n'
                 '[[events]]\nkind = "load"\nt = 0.7\ndg = "DG3"\npart = "I"\nscale = 0.5\n'
                 '[criteria]\nband_after = 0.01\nafter_s = 1.0\nsharing_after = 0.02\n')
    d = D.load_drill(str(p))
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, tmp_path / "out", listen=ep, wall_timeout=120)
    finally:
        kill_leftovers(ep)
    band = next(c for c in rep["criteria"] if c["name"].startswith("band 1 s after"))
    share = next(c for c in rep["criteria"] if c["name"].startswith("sharing spread"))
    assert not band["pass"] and "no window after the faults at [0.4]" in band["note"], band
    assert not share["pass"] and "[0.4]" in share["note"], share
    assert not rep["passed"]
    assert rep["ticks"]["telemetry"] == rep["ticks"]["trace_rows"] == 3001
    judged = [f for f in rep["faults"] if f["t"] == 0.7]
    assert judged and judged[0]["band_after"] is not None and judged[0]["band_after"] < 0.01  # the second: judged
