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


def test_v_and_q_on_every_command_set_the_level_for_it_and_its_processes(monkeypatch, capsys):
    """Issue 16 item 2: -v (debug) and -q (warnings and errors, no progress line) on every
    subcommand; they set $DCMG_LOG, which the processes a command starts inherit."""
    import logging

    from services import runtime
    from services.launcher import Progress

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, sp in sub.choices.items():
        flags = {s for a in sp._actions for s in a.option_strings}
        assert {"-v", "--verbose", "-q", "--quiet"} <= flags, name
    with pytest.raises(SystemExit):
        parser.parse_args(["up", "-v", "-q"])  # one or the other
    assert capsys.readouterr().err.count("not allowed with argument") == 1

    monkeypatch.setattr(logging.getLogger("dcmg"), "handlers", [])
    monkeypatch.setenv("DCMG_LOG", "info")  # restored at the end of the test
    level = logging.getLogger("dcmg").level
    try:
        _v_and_q(parser, runtime, Progress, capsys, monkeypatch)
    finally:
        logging.getLogger("dcmg").setLevel(level)


def _v_and_q(parser, runtime, Progress, capsys, monkeypatch):
    import io
    import os
    import subprocess
    import sys

    restore = runtime.apply_log_flags(parser.parse_args(["monitor", "-q"]))
    restore()
    assert os.environ["DCMG_LOG"] == "info"
    runtime.apply_log_flags(parser.parse_args(["monitor", "-q"]))
    assert os.environ["DCMG_LOG"] == "warning"
    runtime.log("monitor", "an info line")
    assert capsys.readouterr().err == ""

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    p = Progress("dcmg up", 10.0, 1e-3, tty)
    p.show(2500, 1.0)
    assert tty.getvalue() == "" and not p.on  # -q: no progress line even on a terminal

    runtime.apply_log_flags(parser.parse_args(["plant", "-v"]))
    assert os.environ["DCMG_LOG"] == "debug"
    runtime.log("plant", "a debug line", "debug")
    assert capsys.readouterr().err == f"[plant {os.getpid()}] a debug line\n"
    # a child process started now logs at debug too (the launcher copies os.environ)
    code = "from services import runtime; runtime.log('controller/0', 'child debug', 'debug')"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert r.stderr.endswith("child debug\n"), r.stderr
    monkeypatch.setenv("DCMG_LOG", "info")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env=dict(os.environ))
    assert r.stderr == "", r.stderr
    # a service module run on its own takes the flags too
    r = subprocess.run([sys.executable, "-m", "services.plant", "-q", "--help"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 0 and "-q, --quiet" in r.stdout


def test_every_help_names_its_defaults_and_hides_internal_flags():
    """Issue 16 item 3: every option with a default shows it in --help; the launcher's
    internal mesh flags are not shown."""
    import argparse

    parser = cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, sp in sub.choices.items():
        text = sp.format_help()
        assert "--mesh" not in text, name
        for a in sp._actions:
            if not a.option_strings or a.help is argparse.SUPPRESS:
                continue
            if isinstance(a, (argparse._HelpAction, argparse._StoreTrueAction, argparse._StoreFalseAction,
                              argparse._VersionAction)):
                continue
            assert a.help, f"dcmg {name} {a.option_strings[0]}: no help"
            if a.default is not None:
                assert "default" in a.help.lower(), f"dcmg {name} {a.option_strings[0]}: default {a.default!r} not shown"
        assert sp.description and not sp.description.rstrip().endswith((",", ":", " the", " a")), name
