"""`dcmg drill` command-line input: listing, and a missing drill name."""

from services.cli import main


def test_list_and_missing_name(capsys):
    assert main(["drill", "--list"]) == 0
    names = capsys.readouterr().out.split()
    assert {"paper-loads", "link-drop", "lossy-links", "controller-crash", "manager-crash",
            "line-outage", "plug-and-play"} <= set(names)
    assert main(["drill"]) == 2
    err = capsys.readouterr().err
    assert "give a drill name or file" in err and "Traceback" not in err


def test_rt_priority_needs_realtime(capsys, tmp_path):
    # a SCHED_FIFO priority on a lockstep drill is refused before any process starts
    assert main(["drill", "link-drop", "--rt-priority", "10", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "--rt-priority 10" in err and "lockstep" in err and "Traceback" not in err
    assert not (tmp_path / "d" / "run").exists()
