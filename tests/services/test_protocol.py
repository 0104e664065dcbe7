"""Protocol round trips, schema version and kind checks, malformed payloads, key builders."""

import re

import msgspec
import pytest

from dcmg_model.schema import DGTripEvent, LineEvent, LoadEvent
from services import protocol as P

V = P.SCHEMA_VERSION

SAMPLES = [
    P.Measurement(V, 7, 0.007, 2, 47.9, 13.1, 12.0, 0b10, 123456789),
    P.Command(V, 7, 2, 48.7, -0.0012, 3, 123456789, [1]),
    P.Share(V, 7, 2, 17.8, 3),
    P.Config(V, 3, 2, P.LocalLaw(2, (-2.0, -5.0, -500.0), 48.0, 48.8, 14.7, 0.8256, 1e-3,
                                 (P.Peer(1, 1.0), P.Peer(3, 0.5)), P.Lead(1200, 0.2, 0.4, -2.5, 0.26)),
             1200, 3, 0.01, "robust:3", "load"),
    P.ConfigAck(V, 2, 3, 1200, True, 1201),
    P.Telemetry(V, 7, 0.007, [48.0] * 4, [13.0] * 4, [12.0] * 4, [1.0, float("inf"), 0.5, -0.2],
                [True] * 4, [False] * 4, 99, 6, [48.1] * 4, [0.0] * 4),
    P.TruthBatch(V, 3, [P.TruthRow(V, 7, 0.007, [48.0] * 4, [13.0] * 4, [12.0] * 4, [1.0] * 4, [True] * 4,
                                   [False] * 4, [0.2] * 4, [3.0] * 4, [100.0] * 4, 99,
                                   ["load I x1 at all DGs"], 6, [48.1] * 4, [0.0] * 4)]),
    P.EventMsg(V, LoadEvent(t=0.0, dg="DG2", part="P", scale=1.5), 100, "test"),
    P.EventMsg(V, LineEvent(t=0.0, line="L2", closed=False)),
    P.EventMsg(V, DGTripEvent(t=0.0, dg=1)),
    P.Status(V, "controller", 2, 7, 3, {"malformed": 1}, [1], {"v": 0.1}, "x"),
    P.Control(V, "start"),
    P.Permit(V, 8, True, 1234, 0.012, "in sync"),
    P.Telemetry(V, 7, 0.007, [48.0] * 2, [13.0] * 2, [12.0] * 2, [1.0], [False], [True, False], 99,
                reclose=[True], dead=[True, False]),
]


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = P.encode(msg)
    assert P.decode(data, type(msg)) == msg


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_wrong_kind_rejected(msg):
    data = P.encode(msg)
    other = P.Share if not isinstance(msg, P.Share) else P.Command
    with pytest.raises(P.ProtocolError, match=other.__name__):
        P.decode(data, other)


def test_telemetry_carries_no_load_model_field():
    """The observation boundary: the control side's Telemetry has the instruments' fields
    only (no ZIP parameter, no event description); the truth row has them."""
    tel = set(P.Telemetry.__struct_fields__)
    assert not tel & {"Y", "I", "P", "events"}, tel
    assert tel == {"v", "tick", "t", "V", "I_t", "I_load", "I_l", "closed", "tripped", "stamp",
                   "cmd_tick", "u", "xi", "final", "leaving", "reclose", "dead", "held"}  # + status contacts
    assert {"Y", "I", "P", "events", "V", "I_t", "I_load", "I_l"} <= set(P.TruthRow.__struct_fields__)
    assert P.Keys("g").truth == "dcmg/g/truth"
    # a Telemetry payload of the schema before (with Y, I, P, events) is rejected, not misread
    old = msgspec.msgpack.encode(["telemetry", V, 7, 0.0, [48.0], [1.0], [1.0], [], [], [False],
                                  [0.1], [0.0], [0.0], 5, [], -1, [], [], False, []])
    with pytest.raises(P.ProtocolError):
        P.decode(old, P.Telemetry)


def test_schema_version_checked():
    m = P.Share(V + 1, 1, 0, 17.0, 1)
    with pytest.raises(P.ProtocolError, match=f"schema version v = {V + 1}, expected {V}"):
        P.decode(P.encode(m), P.Share)
    # a sample of a process of the former schema (version 1, before the lead fields)
    old = P.Share(1, 1, 0, 17.0, 1)
    with pytest.raises(P.ProtocolError, match="schema version v = 1"):
        P.decode(P.encode(old), P.Share)


@pytest.mark.parametrize("data", [b"", b"\xc1", b"garbage", P.encode(SAMPLES[0])[:-3],
                                  msgspec.msgpack.encode({"v": 1, "tick": 1}),
                                  msgspec.msgpack.encode(["meas", 1, "x"])])
def test_malformed_rejected(data):
    with pytest.raises(P.ProtocolError):
        P.decode(data, P.Measurement)


def test_bad_field_type_names_field():
    raw = msgspec.msgpack.encode(["share", 1, 5, 0, "not a float", 1])
    with pytest.raises(P.ProtocolError, match=r"\$\[4\]"):
        P.decode(raw, P.Share)


def test_keys():
    k = P.Keys("random-N16-s0")
    assert k.meas(3) == "dcmg/random-N16-s0/meas/3"
    assert k.share(0) == "dcmg/random-N16-s0/share/0"
    assert k.alive("controller", 2) == "dcmg/random-N16-s0/alive/controller/2"
    assert k.alive("manager") == "dcmg/random-N16-s0/alive/manager"
    assert k.all == "dcmg/random-N16-s0/**"
    assert P.Keys("my grid*").base == "dcmg/my_grid_"
    assert P.Keys.last_index("dcmg/g/cmd/12") == 12
    with pytest.raises(P.ProtocolError):
        P.Keys.last_index("dcmg/g/telemetry")


def test_live_event_bad_ramp_or_leave_rejected_with_the_field():
    """A live EventMsg (events key) with a bad ramp or dg_leave parameter is refused by the
    plant's handler naming the field and value (the service counts it and goes on); a
    ramp on a live event is fine whatever its t (t is ignored on the wire)."""
    from dcmg_model import scenarios
    from dcmg_model.schema import DGLeaveEvent, GridError, LoadEvent
    from services.plant import Plant

    p = Plant(scenarios.paper())
    for ev, msg in [(LoadEvent(t=0.0, part="I", scale=1.0, ramp=-0.1), "ramp = -0.1"),
                    (LoadEvent(t=0.0, part="I", scale=1.0, ramp=float("inf")), "ramp = inf"),
                    (DGLeaveEvent(t=0.0, dg="DG2", I_open=-1.0), "I_open = -1.0"),
                    (DGLeaveEvent(t=0.0, dg="DG2", timeout=0.0), "timeout = 0.0"),
                    (DGLeaveEvent(t=0.0, dg="DG9"), "unknown DG 'DG9'")]:
        with pytest.raises(GridError, match=msg):
            p.on_event(P.EventMsg(V, ev), None)
    assert p.pending_events == []
    p.on_event(P.EventMsg(V, LoadEvent(t=0.0, part="I", scale=1.0, ramp=0.1)), None)
    assert len(p.pending_events) == 1


def test_config_fields_checked():
    """Config.check and the controller's on_config: a ProtocolError naming the bad field
    (of the envelope or of its law, lead included) and its value; nothing is taken."""
    from dcmg_model import scenarios
    from services.controller import Controller

    c = Controller(scenarios.paper(), 0)
    c.defer = lambda *a: None
    law = P.LocalLaw(0, (-2.0, -5.0, -500.0), 48.0, 48.7, 13.5, 0.7552, 1e-3, (P.Peer(1, -0.2),))
    base = P.Config(V, 1, 0, law, 100, 3)
    lead = P.Lead(100, 0.2, 0.4, -2.5, 0.26)
    R = msgspec.structs.replace
    nan, inf = float("nan"), float("inf")
    cases = [(R(law, lead=R(lead, V=nan)), "lead.V = nan"), (R(law, lead=R(lead, u=inf)), "lead.u = inf"),
             (R(law, lead=R(lead, tau=nan)), "lead.tau = nan"), (R(law, lead=R(lead, tau=0.0)), "lead.tau = 0.0"),
             (R(law, lead=R(lead, tick=99)), "lead.tick = 99"), (R(law, V_r=inf), "V_r = inf"),
             (R(law, P_n=-1.0), "P_n = -1.0"), (R(law, h=0.0), "h = 0.0"),
             (R(law, K0=(nan, -5.0, -500.0)), "K0 = "), (R(law, peers=(P.Peer(7, 1.0),)), "peer j = 7"),
             (R(law, peers=(P.Peer(0, 1.0),)), "peer j = 0"), (R(law, dg=1), "carries the law of DG 1"),
             (R(law, P_n=0.9), "P_n = 0.9 differs from the grid's 0.7552")]
    for bad, msg in cases:
        with pytest.raises(P.ProtocolError, match=re.escape(msg)):
            c.on_config(R(base, law=bad), None)
    for bad, msg in ((R(base, stale_ticks=-1), "stale_ticks = -1"), (R(base, v0=nan), "v0 = nan")):
        with pytest.raises(P.ProtocolError, match=msg):
            bad.check(4)
    with pytest.raises(P.ProtocolError, match="config for DG 1 on the key of DG 0"):
        c.on_config(R(base, dg=1, law=R(law, dg=1)), None)
    assert c.pending == [] and c.counters["configs"] == 0
    assert base.check(4) is base
    c.on_config(base, None)
    assert [x.epoch for x in c.pending] == [1]
