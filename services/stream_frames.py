"""Decoded tables of a recorded run: one pandas DataFrame per stream of a streams.parquet.

The recorder keeps each sample's MessagePack payload as it arrived (services/recorder.py); a
reader wants columns.  :func:`frames` decodes every stream with its msgspec Struct
(services/protocol.py) and flattens each message into one row:

* scalar fields are columns of their own name (``tick``, ``epoch``, ``t``);
* lists of numbers or booleans (per-DG or per-line arrays) are one column per element,
  ``V[0]``, ``V[1]``, ... (a row with fewer elements has missing values);
* nested Structs are flattened with dotted names (``law.V_r``, ``law.K0[1]``,
  ``event.kind`` for the tag of a union such as ``EventMsg.event``);
* lists of Structs or mappings (``law.peers``, ``Status.counters``) are one column holding
  their JSON text;
* every row starts with ``recv_ns`` (the recorder's receive time) and ``key``.

Batches are expanded as in :func:`services.recorder.load_streams`: ``truth`` has one row per
plant tick (the ground truth: only the recorder and the drill judge read it), ``log`` is
split into ``cmd`` and ``share`` rows when those keys were not recorded one by one.

    from services.stream_frames import frames
    f = frames("out/up/raw/streams.parquet")
    f["telemetry"][["tick", "V[0]", "V[1]"]]

``dcmg streams FILE [--out DIR]`` prints the streams with their row counts and writes each as
``DIR/<stream>.parquet`` (decoded columns, readable with ``pandas.read_parquet``).
"""

from __future__ import annotations

from pathlib import Path

import msgspec

from . import protocol as P

# the streams whose messages are expanded into rows of another kind
_EXPAND = {"truth": "rows"}


def plain(obj):
    """Structs (also the positional, array-like ones of the wire) as mappings with their field
    names, recursively: what the JSON text columns hold."""
    if isinstance(obj, msgspec.Struct):
        d = {n: plain(getattr(obj, n)) for n in obj.__struct_fields__}
        tag = type(obj).__struct_config__.tag
        return {"kind": tag, **d} if isinstance(tag, str) else d
    if isinstance(obj, (list, tuple)):
        return [plain(x) for x in obj]
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    return obj


def flatten(obj, prefix: str = "", out: dict | None = None) -> dict:
    """One message (a msgspec Struct) as {column: scalar} (the rules of the module doc)."""
    out = {} if out is None else out
    if isinstance(obj, msgspec.Struct):
        tag = type(obj).__struct_config__.tag
        if prefix and isinstance(tag, str):
            out[f"{prefix}kind"] = tag
        for name in obj.__struct_fields__:
            v = getattr(obj, name)
            flatten(v, f"{prefix}{name}." if isinstance(v, msgspec.Struct) else f"{prefix}{name}", out)
        return out
    key = prefix.rstrip(".")
    if isinstance(obj, (list, tuple)):
        if all(isinstance(x, (int, float, bool)) and not isinstance(x, msgspec.Struct) for x in obj):
            for i, x in enumerate(obj):
                out[f"{key}[{i}]"] = x
            return out
        out[key] = msgspec.json.encode(plain(obj)).decode()
        return out
    if isinstance(obj, dict):
        out[key] = msgspec.json.encode(plain(obj)).decode()
        return out
    out[key] = obj
    return out


def names(path) -> list[str]:
    """The streams a file holds (the decodable ones: services.recorder.KINDS)."""
    from .recorder import KINDS, category, iter_samples

    have = {category(k) for _, k, _ in iter_samples(Path(path))} & set(KINDS)
    if "log" in have:  # the controllers' logs are read as their commands and shares
        have = (have - {"log"}) | {"cmd", "share"}
    return sorted(have)


def _rows(path: Path, want=None):
    """(stream, recv_ns, key, message) of a streams file; only the streams in `want` (or
    every stream) are decoded (a log is decoded when cmd or share is wanted)."""
    from .recorder import KINDS, category, iter_samples

    for recv, key, data in iter_samples(path):
        c = category(key)
        typ = KINDS.get(c)
        if typ is None or want is not None and c not in want and not (c == "log" and want & {"cmd", "share"}):
            continue
        try:
            m = P.decode(data, typ)
        except P.ProtocolError:
            continue  # counted in recorder.json ("malformed")
        if c in _EXPAND:
            for r in getattr(m, _EXPAND[c]):
                yield c, recv, key, r
        elif c == "log":
            for cmd in m.commands:
                yield "log.cmd", recv, key, cmd
            for s in m.shares:
                yield "log.share", recv, key, s
        else:
            yield c, recv, key, m


def frames(path, kinds=None) -> dict:
    """{stream: DataFrame of decoded, flattened rows} of a streams.parquet (module doc).
    `kinds`: only these streams (e.g. ``["telemetry", "config"]``)."""
    import pandas as pd

    want = None if kinds is None else set(kinds)
    rows: dict[str, list[dict]] = {}
    for c, recv, key, m in _rows(Path(path), want):
        rows.setdefault(c, []).append(flatten(m, "", {"recv_ns": recv, "key": key}))
    # the controllers' logs stand in for cmd / share when those keys were not recorded
    for sub, name in (("log.cmd", "cmd"), ("log.share", "share")):
        got = rows.pop(sub, None)
        if got is not None and name not in rows:
            rows[name] = got
    return {c: pd.DataFrame(r) for c, r in sorted(rows.items()) if want is None or c in want}
