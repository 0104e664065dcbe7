"""Schema, TOML round trip, units and every validation error (fed and checked)."""

import copy

import msgspec
import pytest

from dcmg_model import io, scenarios
from dcmg_model.schema import (GridError, LineEvent, LoadEvent, Scenario, validate_grid,
                               validate_scenario)


def paper_raw() -> dict:
    return msgspec.to_builtins(scenarios.paper())


def test_toml_round_trip_scenario(tmp_path):
    sc = scenarios.paper()
    p = tmp_path / "paper.toml"
    io.write_toml(sc, p)
    back = io.load_scenario(p)
    assert back == sc
    # and the grid alone
    io.write_toml(sc.grid, tmp_path / "grid.toml")
    assert io.load_grid(tmp_path / "grid.toml") == sc.grid


def test_json_round_trip_random():
    sc = scenarios.random(8, seed=3)
    assert msgspec.json.decode(io.dumps_json(sc), type=Scenario) == sc


def test_random_grid_is_reproducible_and_connected():
    a, b = scenarios.random_grid(10, seed=7), scenarios.random_grid(10, seed=7)
    assert a == b
    assert scenarios.random_grid(10, seed=8) != a
    validate_grid(a)  # connected, or it raises


def test_paper_grid_matches_benchmark_table():
    g = scenarios.paper_grid()
    assert [d.name for d in g.dgs] == ["DG1", "DG2", "DG3", "DG4"]
    assert g.dgs[1].L_t == 0.01147 and g.dgs[2].load.P == 94.38
    assert abs(g.dgs[0].load.Y - 1 / 5.712) < 1e-15
    assert g.endpoints() == [(0, 1), (1, 2), (2, 3), (1, 3)]
    assert g.V_min == pytest.approx(45.6) and g.V_max == pytest.approx(50.4)
    # DG1 is a leaf
    assert sum(1 for e in g.endpoints() if 0 in e) == 1


@pytest.mark.parametrize("text,expected", [
    ("10 mH", 0.010), ("2.2 mF", 0.0022), ("0.05 ohm", 0.05), ("50 mΩ", 0.05), ("3", 3.0),
])
def test_units_accepted(text, expected):
    field = {"mH": "L_t", "mF": "C_t", "ohm": "R_t", "mΩ": "R_t"}.get(text.split()[-1], "I")
    assert io.parse_quantity(field, text) == pytest.approx(expected)


def test_units_power_rating_in_kW():
    assert io.parse_quantity("P_n", "800 W") == pytest.approx(0.8)
    assert io.parse_quantity("P_n", "0.8 kW") == pytest.approx(0.8)


@pytest.mark.parametrize("field,text,needle", [
    ("L_t", "10 ohm", "wrong unit 'ohm', expected H"),
    ("C_t", "2 mH", "wrong unit 'mH', expected F"),
    ("P_n", "0.8 A", "wrong unit 'A'"),
    ("R", "0.02 furlong", "unknown unit"),
    ("V_ref", "forty-eight", "not a number"),
])
def test_wrong_unit_is_named(field, text, needle):
    with pytest.raises(GridError) as e:
        io.parse_quantity(field, text, "dgs[0].")
    assert needle in str(e.value) and field in str(e.value) and repr(text) in str(e.value)


def test_wrong_unit_in_file_names_entry(tmp_path):
    raw = paper_raw()
    raw["grid"]["dgs"][2]["L_t"] = "9 ohm"
    p = tmp_path / "bad.toml"
    p.write_text(io.dumps_toml(raw))
    with pytest.raises(GridError, match=r"grid\.dgs\[2\]\.L_t = '9 ohm'"):
        io.load_scenario(p)


def test_invalid_toml_and_missing_file(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("name = [unclosed")
    with pytest.raises(GridError, match="invalid TOML"):
        io.load_scenario(p)
    with pytest.raises(GridError, match="no such file"):
        io.load_scenario(tmp_path / "nope.toml")


def test_unknown_field_and_wrong_type_are_named():
    raw = paper_raw()
    raw["grid"]["dgs"][0]["C_tt"] = 1.0
    with pytest.raises(GridError, match="C_tt"):
        io.scenario_from_dict(raw)
    raw = paper_raw()
    raw["grid"]["lines"][0]["R"] = "abc"
    with pytest.raises(GridError, match="R"):
        io.scenario_from_dict(raw)


def _grid_error(mutate) -> str:
    raw = paper_raw()
    mutate(raw["grid"])
    with pytest.raises(GridError) as e:
        io.scenario_from_dict(raw)
    return str(e.value)


@pytest.mark.parametrize("field", ["R_t", "L_t", "C_t", "P_n"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_nonpositive_dg_parameter(field, value):
    msg = _grid_error(lambda g: g["dgs"][1].__setitem__(field, value))
    assert f"dgs[1] ('DG2'): {field} = {value!r} must be positive" in msg


@pytest.mark.parametrize("field", ["R", "L"])
def test_nonpositive_line_parameter(field):
    msg = _grid_error(lambda g: g["lines"][3].__setitem__(field, 0.0))
    assert f"lines[3] ('L4'): {field} = 0.0 must be positive" in msg


def test_line_to_unknown_dg():
    msg = _grid_error(lambda g: g["lines"][0].__setitem__("to", "DG9"))
    assert "lines[0] ('L1'): to = 'DG9'" in msg and "unknown DG 'DG9'" in msg
    msg = _grid_error(lambda g: g["lines"][0].__setitem__("from", 7))
    assert "from = 7" in msg and "out of range" in msg


def test_self_loop():
    msg = _grid_error(lambda g: g["lines"][1].__setitem__("to", "DG2"))
    assert "lines[1] ('L2'): self-loop" in msg and "'DG2'" in msg


def test_duplicate_line():
    def dup(g):
        g["lines"].append({"name": "L5", "from": "DG3", "to": "DG2", "R": 0.02, "L": 0.01})
    msg = _grid_error(dup)
    assert "lines[4] ('L5'): duplicate line between 'DG3' and 'DG2' (also 'L2')" in msg


def test_disconnected_grid():
    def cut(g):
        del g["lines"][0]  # DG1 is a leaf: removing L1 islands it
    msg = _grid_error(cut)
    assert "disconnected" in msg and "{DG1}" in msg


@pytest.mark.parametrize("part", ["Y", "I", "P"])
def test_negative_load(part):
    msg = _grid_error(lambda g: g["dgs"][3]["load"].__setitem__(part, -0.5))
    assert f"dgs[3] ('DG4'): load.{part} = -0.5 must be non-negative" in msg


@pytest.mark.parametrize("vmin,vmax", [(50.0, 50.0), (51.0, 45.0)])
def test_vmin_not_below_vmax(vmin, vmax):
    def win(g):
        g["V_min"], g["V_max"] = vmin, vmax
    msg = _grid_error(win)
    assert f"V_min = {vmin} must be below V_max = {vmax}" in msg


def test_vref_outside_window_and_vdc_too_low():
    assert "V_ref = 60.0 outside" in _grid_error(lambda g: g.__setitem__("V_ref", 60.0))
    assert "V_dc = 40.0 V must exceed V_max" in _grid_error(lambda g: g["dgs"][0].__setitem__("V_dc", 40.0))


def test_duplicate_dg_name_and_empty_grid():
    assert "duplicate DG name 'DG1'" in _grid_error(lambda g: g["dgs"][1].__setitem__("name", "DG1"))
    assert "dgs is empty" in _grid_error(lambda g: (g.__setitem__("dgs", []), g.__setitem__("lines", [])))


def test_event_validation():
    sc = scenarios.paper()
    bad = copy.deepcopy(sc)
    bad.events.append(LoadEvent(t=20.0, part="P", scale=1.0))
    with pytest.raises(GridError, match=r"events\[6\].*t = 20.0 outside"):
        validate_scenario(bad)
    bad = copy.deepcopy(sc)
    bad.events.append(LoadEvent(t=2.0, dg="DG7", part="P", scale=1.0))
    with pytest.raises(GridError, match="unknown DG 'DG7'"):
        validate_scenario(bad)
    bad = copy.deepcopy(sc)
    bad.events.append(LoadEvent(t=2.0, part="P"))
    with pytest.raises(GridError, match="exactly one of scale or value"):
        validate_scenario(bad)
    bad = copy.deepcopy(sc)
    bad.events.append(LoadEvent(t=2.0, part="ZIP", value=3.0))
    with pytest.raises(GridError, match="value needs a single part"):
        validate_scenario(bad)
    bad = copy.deepcopy(sc)
    bad.events.append(LoadEvent(t=2.0, part="I", scale=-1.0))
    with pytest.raises(GridError, match="scale = -1.0 must be non-negative"):
        validate_scenario(bad)
    bad = copy.deepcopy(sc)
    bad.events.append(LineEvent(t=2.0, line="L9", closed=False))
    with pytest.raises(GridError, match="unknown line 'L9'"):
        validate_scenario(bad)


def test_unknown_scenario_name():
    with pytest.raises(GridError, match="not a built-in"):
        scenarios.get("papper")
