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
