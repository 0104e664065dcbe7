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
