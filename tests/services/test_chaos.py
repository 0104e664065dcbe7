"""Randomised fault schedules (issue 17 item 4): services/chaos.py and `dcmg drill --chaos`."""

from __future__ import annotations

import pytest

from dcmg_model.schema import DGLeaveEvent, DGTripEvent, LineEvent, LoadEvent
from services import drill as D
from services.chaos import AWAY_S, KINDS, SLOT, schedule, to_toml
from services.drill_files import LinkFault, ProcessFault, check_against, load_drill


def _kinds_of(d):
    """The fault kinds a drill holds, as chaos names them (for coverage over seeds)."""
    out = set()
    kills = {}
    for f in d.faults:
        if isinstance(f, LinkFault):
            out.add(f"link-{f.kind}")
        elif f.process == "manager":
            out.add("manager-kill")
        else:
            kills.setdefault(f.t, []).append(f)
    for fs in kills.values():
        out.add("double-kill" if len(fs) == 2 else "controller-kill")
    for e in d.events:
        out.add({LoadEvent: "load-step", LineEvent: "line-outage", DGLeaveEvent: "dg-leave"}.get(type(e), "dg-trip")
                if not (isinstance(e, DGTripEvent) and e.reclose) else "")
    return out - {""}


@pytest.mark.parametrize("grid_name", [None, "islands8"])
def test_schedules_are_seeded_spaced_and_valid(grid_name, tmp_path):
    grid, gf = D.chaos_grid(grid_name)
    seen = set()
    for seed in range(40):
        d = schedule(grid, seed, 4, grid_file=gf)
        assert d == schedule(grid, seed, 4, grid_file=gf)  # the same seed, the same drill
        check_against(d, grid, d.name)  # every process, DG, line it names exists
        seen |= _kinds_of(d)
        # every fault and its recovery (restart, reclose, rejoin, end) inside the run, the
        # next slot not before the previous one's recovery + 1 s
        ts = sorted({f.t for f in d.faults} | {e.t for e in d.events})
        assert ts[0] == 0.5 and ts[-1] <= d.duration - 1.0
        for f in d.faults:
            if isinstance(f, ProcessFault) and f.restart_at is not None:
                assert f.restart_at == f.t + AWAY_S
                later = [t for t in ts if t > f.t and t != f.restart_at]
                assert not later or min(later) >= f.restart_at + 6.0, (seed, f, later)
            if isinstance(f, LinkFault) and f.kind in ("loss", "delay", "isolate"):
                later = [t for t in ts if t > f.t]
                assert f.until is not None and (not later or min(later) >= f.until + 1.0), (seed, f)
        assert sum(isinstance(f, LinkFault) and f.kind == "drop" for f in d.faults) <= 1
        # the written file is an ordinary drill file that gives the same drill back
        p = tmp_path / f"chaos-{seed}.toml"
        p.write_text(to_toml(d))
        back = load_drill(str(p))
        assert back.faults == d.faults and back.events == d.events and back.duration == d.duration
        assert back.criteria == d.criteria
        # a trip's breaker step is left out of the band during (200 ms), nothing else is
        trips = [e.t for e in d.events if isinstance(e, DGTripEvent) and not e.reclose]
        assert d.criteria.ignore_during == [[t, round(t + 0.2, 6)] for t in trips]
    assert seen == set(KINDS), set(KINDS) - seen  # 40 seeds draw every fault type


def test_bad_chaos_arguments_are_named():
    grid, _ = D.chaos_grid(None)
    with pytest.raises(ValueError, match="--faults = 0"):
        schedule(grid, 1, 0)
    with pytest.raises(ValueError, match="unknown fault kind"):
        schedule(grid, 1, 2, kinds=("meteor",))
    with pytest.raises(ValueError, match="--grid 'nope'.*islands8"):
        D.chaos_grid("nope")
    assert set(SLOT) == set(KINDS)


def test_dcmg_drill_chaos_writes_the_file_before_it_runs(tmp_path, capsys, monkeypatch):
    """--chaos writes <out>/chaos-<seed>.toml and runs exactly that file (the run itself is
    replaced here: the drills run in tests/services/test_drills.py and benchmarks/chaos.py)."""
    ran = {}

    def fake_run_drill(d, out, **kw):
        ran["d"], ran["out"] = d, out
        return {"criteria": [], "passed": True}

    monkeypatch.setattr(D, "run_drill", fake_run_drill)
    from services.options import DrillOptions

    rc = D.run(DrillOptions(chaos=7, faults=3, out=str(tmp_path)))
    assert rc == 0
    f = tmp_path / "chaos-7.toml"
    assert f.is_file() and ran["d"] == load_drill(str(f)) and ran["out"] == tmp_path
    assert "replay: dcmg drill" in capsys.readouterr().out
    assert D.run(DrillOptions(chaos=7, drill="link-drop")) == 2
    assert D.run(DrillOptions(drill="link-drop", grid="islands8")) == 2
    err = capsys.readouterr().err
    assert "--chaos draws its own drill" in err and "--grid applies to --chaos only" in err
