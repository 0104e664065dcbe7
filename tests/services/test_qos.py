"""The QoS policy per stream (issue 16 item 1; services/protocol.py QOS, docs/protocol.md
"QoS"): the table per mode, and the publishers the services actually declare carry it."""

from __future__ import annotations

import pytest

from services import protocol as P

CONTROL_PATH = ("meas", "cmd", "share", "telemetry")
RELIABLE = ("config", "local", "ack", "permit", "events", "ctl", "faults", "status", "truth", "log", "manager")


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_table_per_mode(mode):
    import zenoh

    for s in CONTROL_PATH:
        q = P.qos(s, mode)
        assert q["express"] and q["congestion_control"] == (
            zenoh.CongestionControl.DROP if mode == "realtime" else zenoh.CongestionControl.BLOCK), s
        assert q["priority"] in (zenoh.Priority.REAL_TIME, zenoh.Priority.DATA_HIGH), s
    for s in RELIABLE:
        assert P.qos(s, mode)["congestion_control"] == zenoh.CongestionControl.BLOCK, s
    for s in ("config", "local", "ack", "permit", "events", "ctl", "faults"):
        assert P.qos(s, mode)["priority"] == zenoh.Priority.INTERACTIVE_HIGH, s
    for s in ("truth", "log"):
        assert P.qos(s, mode)["priority"] == zenoh.Priority.BACKGROUND, s
    assert set(CONTROL_PATH) | set(RELIABLE) == set(P.QOS)
    for s, (*_, kind) in P.QOS.items():
        assert hasattr(P, kind) or kind == "FaultSet", kind
        assert str(P.qos(s, mode)["encoding"]) == f"application/msgpack;dcmg.{kind}/{P.SCHEMA_VERSION}"
    with pytest.raises(ValueError, match="stream 'video'"):
        P.qos("video", mode)
    with pytest.raises(ValueError, match="mode 'fast'"):
        P.qos("meas", "fast")


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_the_publishers_declared_carry_it(mode):
    """The plant's (meas, telemetry, truth) and a controller's (cmd, share, ack, log)
    publishers, declared on a real Zenoh session, have their stream's priority, congestion
    control and encoding in this mode."""
    from dcmg_model import scenarios
    from services.controller import Controller
    from services.plant_io import TickPublisher
    from services.zsession import make_config, open_session

    grid = scenarios.paper_grid()
    keys = P.Keys(grid.name)
    with open_session(make_config(mode="peer", listen=["tcp/127.0.0.1:0"], gossip=False)) as s:
        tp = TickPublisher(grid.N, 1e-3, 5, 50, lambda f, *a: f(*a), mode=mode)
        tp.declare(s, keys)
        c = Controller(scenarios.paper(), 1, mode=mode)
        c.session = s
        c.declare_publishers()  # what Controller.setup declares first
        pubs = {"meas": tp.pub_meas[0], "telemetry": tp.pub_tel, "truth": tp.pub_batch, "cmd": c.pub_cmd,
                "share": c.pub_share, "ack": c.pub_ack, "log": c.pub_log}
        for stream, pub in pubs.items():
            want = P.qos(stream, mode)
            assert pub.priority == want["priority"], stream
            assert pub.congestion_control == want["congestion_control"], stream
            assert str(pub.encoding) == str(want["encoding"]), stream
