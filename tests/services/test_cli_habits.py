"""CLI habits (issue 16 item 3, in part): `dcmg --version`, bare `dcmg` prints its help, a
grid TOML where a scenario is asked for."""

from __future__ import annotations

from pathlib import Path

import pytest

from services import cli

GRIDS = Path(__file__).parents[2] / "services" / "drills" / "grids"


def test_version_and_bare_command(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.strip() == f"dcmg {cli.package_version()}" and cli.package_version().count(".") >= 1
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: dcmg") and "COMMAND" in out and "simulate" in out


def test_a_grid_file_is_a_scenario_of_its_nominal_loads():
    from dcmg_model import scenarios
    from dcmg_model.io import GRID_FILE_DURATION, load_grid

    sc = scenarios.get(str(GRIDS / "paper5.toml"))
    assert sc.grid == load_grid(GRIDS / "paper5.toml") and sc.events == [] and sc.duration == GRID_FILE_DURATION
    assert "no events" in sc.description


def test_a_file_of_another_kind_names_its_problem(tmp_path):
    from dcmg_model import scenarios
    from dcmg_model.schema import GridError

    p = tmp_path / "drill.toml"
    p.write_text('name = "x"\nduration = 2.0\n')
    with pytest.raises(GridError, match=str(p)):
        scenarios.get(str(p))


def test_figures_leave_the_users_matplotlib_backend_alone(tmp_path):
    """Issue 16 item 7: importing the figure modules and drawing a figure never switches the
    backend (they draw on matplotlib.figure.Figure and save it; no pyplot)."""
    import subprocess
    import sys

    code = ("import matplotlib; matplotlib.use('svg'); import dcmg_model.figures, codesign.cli_support, "
            "services.drill_report; from codesign.pipeline import design; import sys; "
            "codesign.cli_support.topology_figure(design('paper'), sys.argv[1]); "
            "print(matplotlib.get_backend())")
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path / "t.png")], capture_output=True, text=True,
                         env={**__import__("os").environ, "MPLBACKEND": ""}, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "svg" and (tmp_path / "t.png").stat().st_size > 1000


def test_the_live_system_and_a_simulation_from_python(tmp_path):
    """Issue 16 item 7: `services.launcher.up(scenario, **options)` runs the live system from a
    script and returns its result (exit code, trace as a DataFrame, metrics, the manager's
    typed record); `SimResult.to_pandas()` gives an offline run's trace; a bad option is a
    ValueError naming it."""
    import msgspec

    from dcmg_model import scenarios
    from dcmg_model.simulate import simulate
    from services import launcher

    from .conftest import kill_leftovers

    from services.zsession import free_port

    sc0 = scenarios.get("paper")
    sc = msgspec.structs.replace(sc0, duration=0.3, events=[e for e in sc0.events if e.t == 0])
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        r = launcher.up(sc, out=str(tmp_path / "up"), record="essential", sensor_noise="off", wall_timeout=120.0,
                        listen=ep)
    finally:
        kill_leftovers(ep)
    assert r.rc == 0
    df = r.trace()
    assert len(df) == 301 and "V_DG1" in df.columns
    assert r.metrics()["scenario"] == "paper" and r.manager().epoch >= 1
    from codesign.pipeline import design

    res = simulate(sc, design(sc).law(sc.grid), control_period=1e-3)
    pdf = res.to_pandas()
    assert pdf.index.name == "t" and len(pdf) == len(res.t) and "u_DG4" in pdf.columns
    with pytest.raises(ValueError, match="no_such"):
        launcher.up("paper", out=str(tmp_path / "x"), no_such=1)


def test_up_progress_only_on_a_terminal():
    """Issue 16 item 4: `dcmg up` shows a progress line on a terminal, nothing otherwise."""
    import io

    from services.launcher import Progress

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        p = Progress("dcmg up paper (lockstep)", 10.0, 1e-3, stream)
        p.show(2500, 1.0)
        p.show(2600, 1.1)  # within 0.5 s: not rewritten
        p.show(5000, 2.0)
        p.done()
    assert pipe.getvalue() == ""
    out = tty.getvalue()
    assert out.count("\r") == 2 and "t =   2.50 / 10 s ( 25 %)" in out and "2.50x real time" in out
    assert out.endswith("\n")


def test_service_log_lines_have_role_pid_and_level(monkeypatch, capsys):
    """Issue 16 item 2: one line format `[role pid] message` (`warning: ` above info), the level
    from $DCMG_LOG, on the current stderr."""
    import logging
    import os

    from services import runtime

    monkeypatch.setattr(logging.getLogger("dcmg"), "handlers", [])
    monkeypatch.setenv("DCMG_LOG", "warning")
    runtime.log("manager", "an info line")
    runtime.log("manager", "telemetry rejected", "warning")
    err = capsys.readouterr().err
    assert err == f"[manager {os.getpid()}] warning: telemetry rejected\n"
    logging.getLogger("dcmg").setLevel(logging.INFO)
    runtime.log("plant", "ticking")
    assert capsys.readouterr().err == f"[plant {os.getpid()}] ticking\n"
