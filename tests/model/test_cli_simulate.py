"""`dcmg simulate`: outputs, clear one-line errors with exit code 2, the subcommand registry."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dcmg_model import scenarios
from dcmg_model.io import dumps_toml
from services import cli


def _run(capsys, *argv):
    rc = cli.main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def test_simulate_paper_droop_writes_outputs(tmp_path, capsys):
    pd = pytest.importorskip("pandas")
    out = tmp_path / "run"
    rc, so, err = _run(capsys, "simulate", "--scenario", "paper", "--controller", "droop", "--out", str(out))
    assert rc == 0, err
    for f in ("trace.parquet", "metrics.json", "voltages.png", "currents.png", "average_voltage.png"):
        assert (out / f).stat().st_size > 1000, f
        if f.endswith(".png"):
            assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "droop" and len(m["stages"]) == 5
    assert m["stages"][4]["event"] == "load P x1 at all DGs"
    df = pd.read_parquet(out / "trace.parquet")
    assert df["t"].iloc[-1] == pytest.approx(10.0) and "V_DG1" in df.columns
    assert "100%" in err  # progress on stderr
    assert "real time" in so


def test_hierarchical_needs_design(tmp_path, capsys):
    rc, _, err = _run(capsys, "simulate", "--controller", "hierarchical", "--out", str(tmp_path))
    assert rc == 2
    assert "--design" in err and "dcmg design" in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.parametrize("case", ["unknown", "bad_toml", "wrong_unit", "missing_file", "n_for_paper"])
def test_bad_input_one_line_exit_2(tmp_path, capsys, case):
    if case == "unknown":
        args, want = ["--scenario", "nosuch"], "nosuch"
    elif case == "bad_toml":
        p = tmp_path / "bad.toml"
        p.write_text("name = 'x'\nduration = [\n")
        args, want = ["--scenario", str(p)], "invalid TOML"
    elif case == "wrong_unit":
        text = dumps_toml(scenarios.paper())
        text = text.replace("L_t = 0.00803", 'L_t = "8.03 ohm"', 1)
        assert '"8.03 ohm"' in text
        p = tmp_path / "unit.toml"
        p.write_text(text)
        args, want = ["--scenario", str(p)], "L_t"
    elif case == "missing_file":
        args, want = ["--scenario", str(tmp_path / "none.toml")], "no such file"
    else:
        args, want = ["--scenario", "paper", "--n", "8"], "--n"
    rc, _, err = _run(capsys, "simulate", *args, "--out", str(tmp_path / "o"), "--quiet")
    assert rc == 2
    assert want in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_malformed_design_file_is_a_clear_error(tmp_path, capsys):
    d = tmp_path / "design.json"
    d.write_text("{}")
    rc, _, err = _run(capsys, "simulate", "--design", str(d), "--out", str(tmp_path / "o"), "--quiet")
    assert rc == 2 and str(d) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_random_scenario_and_zoh(tmp_path, capsys):
    rc, _, err = _run(capsys, "simulate", "--scenario", "random", "--n", "5", "--seed", "2",
                      "--control-period", "0.001", "--out", str(tmp_path), "--quiet")
    assert rc == 0, err
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["mode"] == "zoh" and m["control_period"] == 0.001 and m["scenario"] == "random-N5-s2"


def test_registry_adds_a_subcommand(capsys):
    @cli.subcommand("zz-test", "a test subcommand", cli.arg("--x", type=int, default=1))
    def _zz(ns):
        print(f"x={ns.x}")
        return 0

    try:
        rc, out, _ = _run(capsys, "zz-test", "--x", "7")
        assert rc == 0 and out.strip() == "x=7"
    finally:
        del cli.SUBCOMMANDS["zz-test"]


def test_console_script_help():
    exe = Path(sys.executable).with_name("dcmg")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "services.cli"]
    r = subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[2])})
    assert r.returncode == 0 and "simulate" in r.stdout


def _fixture_design(grid, path):
    """A design.json of TEST FIXTURE gains (codesign.artifact.fixture_design: not certified)."""
    import numpy as np

    from codesign.artifact import fixture_design, save_design
    from dcmg_model.equilibrium import operating_point
    from dcmg_model.network import laplacian

    k = -1.0 * (laplacian(grid) != 0)
    np.fill_diagonal(k, 0.0)
    save_design(fixture_design(grid, [[-2.5, -6.0, -600.0]] * grid.N, k, operating_point(grid)), path)
    return path


def test_law_from_design_fields(tmp_path):
    from codesign.artifact import load_design

    g = scenarios.paper_grid()
    law = load_design(_fixture_design(g, tmp_path / "d.json")).law(g)
    assert law.name == "hierarchical" and law.K0.shape == (4, 3) and law.k[0, 1] == -1.0


def test_simulate_with_design_compares_both(tmp_path, capsys):
    """With --design both laws run; the droop baseline gets the design's inner-loop gains."""
    g = scenarios.paper_grid()
    d = _fixture_design(g, tmp_path / "design.json")
    out = tmp_path / "o"
    rc, so, err = _run(capsys, "simulate", "--design", str(d), "--controller", "droop", "--out", str(out), "--quiet")
    assert rc == 0, err
    m = json.loads((out / "metrics.json").read_text())
    assert m["controller"] == "droop" and "hierarchical" in m["comparison"]
    hier = m["comparison"]["hierarchical"]["summary"]
    assert hier["max_end_error_rel"] < 0.01 < m["summary"]["max_end_error_rel"]
    assert (out / "average_voltage.png").stat().st_size > 1000


def test_simulate_in_the_converter_execution(tmp_path, capsys):
    """`dcmg simulate --execution converter`: the hierarchical law's local part at the primary
    rate (the trace's meta says so); without --period it is a one-line error."""
    g = scenarios.paper_grid()
    d = _fixture_design(g, tmp_path / "design.json")
    sc = tmp_path / "short.toml"
    s = scenarios.paper()
    s.duration = 0.3
    s.events = [e for e in s.events if e.t <= 0.3]
    sc.write_text(dumps_toml(s))
    out = tmp_path / "o"
    rc, _, err = _run(capsys, "simulate", "--scenario", str(sc), "--design", str(d), "--period", "0.001",
                      "--execution", "converter", "--primary-steps", "5", "--out", str(out), "--quiet")
    assert rc == 0, err
    import pyarrow.parquet as pq

    meta = json.loads(pq.read_schema(out / "trace.parquet").metadata[b"dcmg.meta"])
    assert meta["execution"] == "converter" and meta["primary_period"] == pytest.approx(2e-4)
    rc, _, err = _run(capsys, "simulate", "--design", str(d), "--execution", "converter", "--out",
                      str(tmp_path / "p"), "--quiet")
    assert rc == 2 and "--execution converter needs --period" in err and len(err.strip().splitlines()) == 1
