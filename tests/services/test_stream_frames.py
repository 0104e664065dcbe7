"""Decoded tables of a recording (issue 16 item 6): services.stream_frames and `dcmg streams`
give one DataFrame / Parquet file per stream with decoded columns, from streams.parquet and
from the parts a killed recorder left."""

from __future__ import annotations

import json

import pandas as pd
import pytest

from dcmg_model.local_law import LocalLaw, Peer
from dcmg_model.schema import LineEvent
from services import cli
from services import protocol as P
from services.recorder import PARTS, write_part, write_streams
from services.stream_frames import flatten, frames, names

V = P.SCHEMA_VERSION


def _tel(k: int) -> P.Telemetry:
    return P.Telemetry(V, k, k * 1e-3, [48.0 + k, 47.5], [10.0, 11.0], [9.0, 10.0], [0.5], [True], [False, False],
                       1000 + k)


def _config() -> P.Config:
    law = LocalLaw(dg=1, K0=(-6.0, -6.1, -400.0), V_r=48.0, u_s=48.7, I_t_ref=13.0, P_n=0.75, h=1e-3,
                   peers=(Peer(0, -0.33),))
    return P.Config(V, 3, 1, law, 1200, 3, None, "robust:3", "link lost 0-1", "manager", b"")


def _recording():
    rows = [(1, "dcmg/g/telemetry", P.encode(_tel(0))), (2, "dcmg/g/telemetry", P.encode(_tel(5))),
            (3, "dcmg/g/config/1", P.encode(_config())),
            (4, "dcmg/g/telemetry", b"\x93not msgpack"),  # malformed: dropped, counted by the recorder
            (5, "dcmg/g/log/0", P.encode(P.ControllerLog(V, 0, 0, [P.Share(V, 7, 0, 1.5, 3)],
                                                         [P.Command(V, 7, 0, 49.0, 0.1, 3, 99)]))),
            (6, "dcmg/g/unknown/x", b"whatever")]
    return rows


def _check(fr: dict) -> None:
    assert set(fr) == {"telemetry", "config", "cmd", "share"}, set(fr)
    tel = fr["telemetry"]
    assert list(tel["tick"]) == [0, 5] and list(tel["V[0]"]) == [48.0, 53.0] and list(tel["I_l[0]"]) == [0.5] * 2
    assert list(tel["recv_ns"]) == [1, 2] and set(tel["key"]) == {"dcmg/g/telemetry"}
    assert tel["closed[0]"].tolist() == [True, True] and tel["tripped[1]"].tolist() == [False, False]
    cfg = fr["config"].iloc[0]
    assert cfg["epoch"] == 3 and cfg["law.V_r"] == 48.0 and cfg["law.K0[2]"] == -400.0
    assert json.loads(cfg["law.peers"]) == [{"j": 0, "k": -0.33}] and cfg["reason"] == "link lost 0-1"
    cmd, share = fr["cmd"].iloc[0], fr["share"].iloc[0]
    assert (cmd["tick"], cmd["u"], cmd["meas_stamp"]) == (7, 49.0, 99) and share["s"] == 1.5


def test_frames_decode_every_stream_of_a_streams_file(tmp_path):
    write_streams(_recording(), tmp_path)
    fr = frames(tmp_path / "streams.parquet")
    _check(fr)
    assert names(tmp_path / "streams.parquet") == ["cmd", "config", "share", "telemetry"]
    assert set(frames(tmp_path / "streams.parquet", ["config"])) == {"config"}


def test_frames_read_the_parts_of_a_killed_recorder(tmp_path):
    (tmp_path / PARTS).mkdir()
    rec = _recording()
    write_part(rec[:3], tmp_path / PARTS / "part-000000.parquet")
    write_part(rec[3:], tmp_path / PARTS / "part-000001.parquet")
    _check(frames(tmp_path / "streams.parquet"))


def test_dcmg_streams_writes_decoded_parquet_files(tmp_path, capsys):
    write_streams(_recording(), tmp_path)
    assert cli.main(["streams", str(tmp_path / "streams.parquet"), "--out", str(tmp_path / "dec")]) == 0
    out = capsys.readouterr().out
    assert "telemetry        2 rows" in out and "wrote 4 files" in out
    tel = pd.read_parquet(tmp_path / "dec" / "telemetry.parquet")  # plain pandas: decoded columns
    assert tel["V[1]"].tolist() == [47.5, 47.5] and "payload" not in tel.columns
    assert cli.main(["streams", str(tmp_path / "streams.parquet"), "--only", "truth"]) == 2
    err = capsys.readouterr().err
    assert "--only: no stream truth" in err and "it has: cmd, config, share, telemetry" in err
    assert cli.main(["streams", str(tmp_path / "none.parquet")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_flatten_names_union_members_and_keeps_mappings_as_json():
    ev = P.EventMsg(V, LineEvent(t=1.0, line=2, closed=False), 100, "drill")
    row = flatten(ev)
    assert row["event.kind"] == "line" and row["event.line"] == 2 and row["at_tick"] == 100
    st = flatten(P.Status(V, "plant", -1, 10, 0, {"ticks": 10}, [], {"p99": 1e-4}, ""))
    assert json.loads(st["counters"]) == {"ticks": 10} and json.loads(st["values"]) == {"p99": 1e-4}


@pytest.mark.parametrize("bad", [b"", b"\xc1", P.encode(P.Share(V, 1, 0, 1.0, 0))])
def test_a_malformed_or_misfiled_sample_is_skipped(tmp_path, bad):
    write_streams([(1, "dcmg/g/telemetry", bad), (2, "dcmg/g/telemetry", P.encode(_tel(0)))], tmp_path)
    assert frames(tmp_path / "streams.parquet")["telemetry"]["tick"].tolist() == [0]
