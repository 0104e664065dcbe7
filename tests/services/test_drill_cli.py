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
