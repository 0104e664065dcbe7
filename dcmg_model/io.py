"""TOML (files people edit) and JSON (artifacts) for the schema.

In TOML a quantity is either a bare number in the field's SI unit (see
:mod:`dcmg_model.schema`) or a string with a unit, e.g. ``L_t = "10 mH"``,
``P_n = "0.8 kW"``.  A unit of the wrong dimension (``L_t = "10 ohm"``) is an
error that names the field and the value.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path
from typing import Any

import msgspec
import tomli_w

from .schema import Grid, GridError, Scenario, validate_grid, validate_scenario

# dimension of every quantity field, by field name
_FIELD_UNIT = {
    "R_t": "ohm", "R": "ohm", "L_t": "H", "L": "H", "C_t": "F",
    "V_ref": "V", "V_min": "V", "V_max": "V", "V_dc": "V",
    "Y": "S", "I": "A", "P": "W", "P_n": "kW", "t": "s", "duration": "s",
}
_PREFIX = {"": 1.0, "k": 1e3, "M": 1e6, "m": 1e-3, "u": 1e-6, "µ": 1e-6, "n": 1e-9}
_BASE_ALIASES = {"ohm": "ohm", "Ω": "ohm", "H": "H", "F": "F", "V": "V", "S": "S",
                 "A": "A", "W": "W", "s": "s"}
_QTY = re.compile(r"^\s*([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)\s*([^\d\s].*?)?\s*$")


def parse_quantity(field: str, value: Any, where: str = "") -> Any:
    """Number or "<number> <unit>" -> float in the field's unit (see module doc)."""
    if field not in _FIELD_UNIT or not isinstance(value, str):
        return value
    want = _FIELD_UNIT[field]
    m = _QTY.match(value)
    loc = f"{where}{field}" if where else field
    if not m:
        raise GridError(f"{loc} = {value!r}: not a number with a unit (expected e.g. '1.5 {want}')")
    num = float(m.group(1))
    unit = (m.group(2) or "").strip()
    if not unit:
        return num
    if field == "P_n":
        scale = {"kW": 1.0, "W": 1e-3, "MW": 1e3}.get(unit)
        if scale is None:
            raise GridError(f"{loc} = {value!r}: wrong unit {unit!r}, expected a power (W, kW, MW); P_n is stored in kW")
        return num * scale
    for base, canon in _BASE_ALIASES.items():
        if unit.endswith(base):
            pre = unit[: -len(base)]
            if pre in _PREFIX:
                if canon != want:
                    raise GridError(f"{loc} = {value!r}: wrong unit {unit!r}, expected {want}")
                return num * _PREFIX[pre]
    raise GridError(f"{loc} = {value!r}: unknown unit {unit!r}, expected {want}")


def _convert_units(obj: Any, where: str = "") -> Any:
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if isinstance(v, (dict, list)):
                out[k] = _convert_units(v, f"{where}{k}.")
            else:
                out[k] = parse_quantity(k, v, where)
        return out
    if isinstance(obj, list):
        return [_convert_units(v, f"{where[:-1]}[{i}].") for i, v in enumerate(obj)]
    return obj


def _decode(raw: dict, typ: type, source: str):
    try:
        return msgspec.convert(_convert_units(raw), typ)
    except msgspec.ValidationError as e:
        raise GridError(f"{source}: {e}") from None


def grid_from_dict(raw: dict, source: str = "grid") -> Grid:
    return validate_grid(_decode(raw, Grid, source))


def scenario_from_dict(raw: dict, source: str = "scenario") -> Scenario:
    return validate_scenario(_decode(raw, Scenario, source))


def _read_toml(path: str | Path) -> dict:
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise GridError(f"{p}: no such file") from None
    except tomllib.TOMLDecodeError as e:
        raise GridError(f"{p}: invalid TOML: {e}") from None


def load_grid(path: str | Path) -> Grid:
    return grid_from_dict(_read_toml(path), str(path))


GRID_FILE_DURATION = 10.0  # [s] the scenario of a grid file: its nominal loads, no events


def load_scenario(path: str | Path) -> Scenario:
    """A scenario TOML, or a grid TOML (top-level V_ref and dgs, no [grid] table): the grid's
    nominal loads with no events over GRID_FILE_DURATION."""
    raw = _read_toml(path)
    if isinstance(raw, dict) and "grid" not in raw and "dgs" in raw and "V_ref" in raw:
        g = grid_from_dict(raw, str(path))
        return Scenario(name=g.name, grid=g, duration=GRID_FILE_DURATION, events=[],
                        description=f"grid file {path}: its nominal loads, no events")
    return scenario_from_dict(raw, str(path))


def to_builtins(obj) -> Any:
    return msgspec.to_builtins(obj)


def dumps_toml(obj) -> str:
    """Grid or Scenario -> TOML text (SI numbers; None fields are left out)."""

    def strip_none(o):
        if isinstance(o, dict):
            return {k: strip_none(v) for k, v in o.items() if v is not None}
        if isinstance(o, list):
            return [strip_none(v) for v in o]
        return o

    return tomli_w.dumps(strip_none(msgspec.to_builtins(obj)))


def write_toml(obj, path: str | Path) -> None:
    Path(path).write_text(dumps_toml(obj))


def dumps_json(obj) -> bytes:
    return msgspec.json.format(msgspec.json.encode(obj), indent=2)
