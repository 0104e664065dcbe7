"""`dcmg drill` command-line input: listing, and a missing drill name."""

from services.cli import main


def test_list_and_missing_name(capsys):
    assert main(["drill", "--list"]) == 0
    names = capsys.readouterr().out.split()
    assert {"paper-loads", "link-drop", "lossy-links", "controller-crash", "manager-crash",
            "line-outage", "plug-and-play", "manager-away-load", "unknown-loads"} <= set(names)
    assert main(["drill"]) == 2
    err = capsys.readouterr().err
    assert "give a drill name or file" in err and "Traceback" not in err


def test_rt_priority_needs_realtime(capsys, tmp_path):
    # a SCHED_FIFO priority on a lockstep drill is refused before any process starts
    assert main(["drill", "link-drop", "--rt-priority", "10", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "--rt-priority 10" in err and "lockstep" in err and "Traceback" not in err
    assert not (tmp_path / "d" / "run").exists()


def test_sensor_noise_override(capsys):
    """--sensor-noise on|off overrides the drill file's sensor_noise; a bad value is refused
    naming the flag and the value, before anything runs."""
    from services import drill as D
    from services.options import DrillOptions

    import pytest

    with pytest.raises(SystemExit) as e:  # argparse's choices
        main(["drill", "link-drop", "--sensor-noise", "loud"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--sensor-noise" in err and "loud" in err and "Traceback" not in err
    d = D.load_drill("link-drop")
    assert d.sensor_noise is True
    assert D.with_overrides(d, DrillOptions(drill="link-drop", sensor_noise="off")).sensor_noise is False
    assert D.with_overrides(d, DrillOptions(drill="link-drop", sensor_noise="on")).sensor_noise is True
    assert D.with_overrides(d, DrillOptions(drill="link-drop")).sensor_noise is True  # not given: the file's


def test_all_runs_every_builtin_and_summarises(capsys, tmp_path, monkeypatch):
    """`dcmg drill --all`: every built-in drill through run_drill (here a stand-in that fails
    one of them), each in <out>/<name>, a summary line per drill, exit 1 when one fails;
    --all with a drill name is refused."""
    from services import drill as D

    seen = []

    def fake(d, out, **kw):
        seen.append((d.name, out))
        ok = d.name != "link-drop"
        return {"passed": ok, "criteria": [{"name": "band during", "pass": ok}]}

    monkeypatch.setattr(D, "run_drill", fake)
    assert main(["drill", "--all", "--out", str(tmp_path)]) == 1
    assert [n for n, _ in seen] == D.builtin_names() and all(o == tmp_path / n for n, o in seen)
    out = capsys.readouterr().out
    assert f"{len(seen) - 1} of {len(seen)} passed" in out
    assert any(ln.split()[:2] == ["link-drop", "FAIL"] and "band during" in ln for ln in out.splitlines())
    assert main(["drill", "link-drop", "--all"]) == 2
    assert "takes no drill" in capsys.readouterr().err
