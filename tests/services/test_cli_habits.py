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
