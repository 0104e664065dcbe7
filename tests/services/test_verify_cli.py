"""`dcmg verify --execution converter`: the converter execution's figures printed and in the
report; networked stays the default; the converter options' one-line errors (exit 2)."""

from __future__ import annotations

import json

import pytest

from services import cli

from .conftest import write_fixture_design


def _run(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_verify_converter_execution_reports_margins(tmp_path, capsys):
    d = write_fixture_design(tmp_path / "design.json")
    rep = tmp_path / "r.json"
    rc, out, err = _run(capsys, "verify", str(d), "--no-sim", "--execution", "converter", "--secondary-period",
                        "0.001", "--primary-steps", "10", "--latency-ms", "0.25", "--margin-scan-ms", "30",
                        "--report", str(rep))
    assert rc in (0, 1), err  # a fixture design is not certified (certificate_stored_valid fails)
    assert "PASS  converter_stable_every_state" in out and "PASS  converter_local_stable_every_state" in out
    assert "set-point delay 13 primary periods = 1.3 ms" in out and "margins: secondary period up to" in out
    cv = json.loads(rep.read_text())["converter"]
    assert cv["timing"]["delay_primary_periods"] == 13 and cv["timing"]["latency_s"] == 0.00025
    assert cv["linear"]["rho"] < 1.0
    for k in ("secondary_period", "delay"):
        assert cv["margins"][k]["scan_max_s"] == pytest.approx(0.03)
    mg = cv["margins"]["delay"]
    assert mg["limited_by_scan"] or mg["delay_max_s"] >= 1.3e-3
    # networked stays the default and has no converter part
    rc, out, err = _run(capsys, "verify", str(d), "--no-sim", "--report", str(rep))
    assert "converter" not in out and "converter" not in json.loads(rep.read_text())


def test_verify_converter_option_errors(tmp_path, capsys):
    d = write_fixture_design(tmp_path / "design.json")
    for argv, msg in (
        (["--secondary-period", "0.001"], "--secondary-period needs --execution converter"),
        (["--execution", "converter", "--latency-ms", "-1"], "--latency-ms = -1.0 must be finite and >= 0"),
        (["--execution", "converter", "--secondary-period", "0"], "--secondary-period = 0.0 s must be positive"),
        (["--execution", "converter", "--primary-steps", "0"], "--primary-steps = 0 must be >= 1"),
        (["--execution", "converter", "--margin-scan-ms", "0"], "--margin-scan-ms = 0.0 must be positive"),
    ):
        rc, out, err = _run(capsys, "verify", str(d), "--no-sim", *argv)
        assert rc == 2 and msg in err and "Traceback" not in err, (argv, err)


def test_dcmg_design_for_the_converter_and_its_option_errors(tmp_path, capsys):
    """`dcmg design --execution converter --decay-rate 1` writes a design that records its
    options (the manager re-designs with them); a bad option is one line naming it, exit 2."""
    import json

    from services import cli

    out = tmp_path / "d.json"
    rc = cli.main(["design", "--scenario", "paper", "--execution", "converter", "--decay-rate", "1",
                   "--out", str(out), "--no-verify"])
    assert rc == 0
    d = json.loads(out.read_text())
    assert d["options"]["execution"] == "converter" and d["options"]["decay_rate"] == 1.0
    assert d["secondary"]["certified"] and d["secondary"]["figures"]["sampling_margin"]["execution"] == "converter"
    for args, msg in ((["--decay-rate", "-1"], "--decay-rate = -1.0 1/s"), (["--period", "0"], "--period = 0.0 s"),
                      (["--primary-steps", "0"], "--primary-steps = 0")):
        capsys.readouterr()
        assert cli.main(["design", "--scenario", "paper", "--out", str(tmp_path / "x.json"), *args]) == 2
        assert msg in capsys.readouterr().err
