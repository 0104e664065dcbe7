"""The dashboard's parts without a running grid (services/dashboard): HOST:PORT parsing, the
grid document, frames built from decoded messages (links, DG states, the log), malformed and
impossible samples counted and dropped by the real zenoh callback, the keys it subscribes
(never truth or events), and the HTTP side in-process: the page and its assets, the JSON,
the event stream, a client that disconnects and a client that does not read."""

from __future__ import annotations

import json
import math
import socket
import threading
import time
import urllib.error
import urllib.request

import pytest

from dcmg_model import scenarios
from services import protocol as P
from services.dashboard import server as S
from services.dashboard.state import GridView, grid_doc
from services.faults import Fault, FaultSet
from services.options import DashboardOptions

V = P.SCHEMA_VERSION
GRID = scenarios.paper().grid  # 4 DGs; lines L1 DG1-DG2, L2 DG2-DG3, L3 DG3-DG4, L4 DG2-DG4


# ---------------------------------------------------------------- HOST:PORT
@pytest.mark.parametrize("text, want", [
    ("127.0.0.1:8050", ("127.0.0.1", 8050)), ("localhost:0", ("localhost", 0)),
    (" 127.0.0.1:65535 ", ("127.0.0.1", 65535)), ("[::1]:8050", ("::1", 8050)),
])
def test_parse_listen_accepts(text, want):
    assert S.parse_listen(text) == want


@pytest.mark.parametrize("text, why", [
    ("foo", "expected HOST:PORT"), ("127.0.0.1:", "is not a number"), (":8050", "expected HOST:PORT"),
    ("127.0.0.1:70000", "outside 0..65535"), ("127.0.0.1:80a", "is not a number"),
    ("::1:8050", "expected HOST:PORT"), ("[zz]:1", "not an IPv6 address"), ("a b:1", "bad host"),
    ("[::1]8050", "expected HOST:PORT"),
])
def test_parse_listen_names_the_value(text, why):
    with pytest.raises(ValueError) as e:
        S.parse_listen(text, "--dashboard")
    assert str(e.value).startswith(f"--dashboard {text!r}") and why in str(e.value), str(e.value)


def test_the_cli_refuses_a_bad_listen_before_anything_starts(capsys):
    assert S.run(DashboardOptions(listen="127.0.0.1:99999")) == 2
    assert "--listen '127.0.0.1:99999'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        S.main(["--listen", "no-port"])
    assert e.value.code == 2 and "argument --listen: invalid value 'no-port'" in capsys.readouterr().err


def test_a_port_in_use_is_a_clear_error(capsys):
    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        so.listen()
        port = so.getsockname()[1]
        assert S.run(DashboardOptions(listen=f"127.0.0.1:{port}")) == 2
    err = capsys.readouterr().err
    assert f"cannot listen on 127.0.0.1:{port}" in err


def test_up_refuses_a_dashboard_address_it_cannot_serve_before_starting_anything(tmp_path):
    from dcmg_model.schema import GridError
    from services.launcher import run_up
    from services.options import UpOptions

    with socket.socket() as so:
        so.bind(("127.0.0.1", 0))
        so.listen()
        port = so.getsockname()[1]
        out = tmp_path / "up"
        with pytest.raises(GridError, match=f"--dashboard 127.0.0.1:{port}: cannot listen there"):
            run_up(UpOptions(dashboard=f"127.0.0.1:{port}", out=str(out), listen="tcp/127.0.0.1:1"))
    assert not out.exists()  # nothing started, nothing written
    with pytest.raises(ValueError, match="--dashboard '127.0.0.1:70000'"):
        run_up(UpOptions(dashboard="127.0.0.1:70000", out=str(out)))


# ---------------------------------------------------------------- the grid document
def test_grid_doc_is_the_structure_and_no_load():
    g = grid_doc(GRID)
    assert [d["name"] for d in g["dgs"]] == ["DG1", "DG2", "DG3", "DG4"]
    assert [(ln["from"], ln["to"]) for ln in g["lines"]] == [(0, 1), (1, 2), (2, 3), (1, 3)]
    assert g["V_ref"] == 48.0 and g["band"] == 0.05 and g["V_lo"] == pytest.approx(45.6)
    text = json.dumps(g, allow_nan=False)
    assert '"load"' not in text and '"Y"' not in text and '"P":' not in text


# ---------------------------------------------------------------- frames from messages
def tel(tick, V_=(48.0, 48.1, 47.9, 48.05), I_t=(10.0, 10.0, 11.0, 11.5), closed=(True,) * 4,
        tripped=(False,) * 4, leaving=(), reclose=(), dead=(), final=False, I_l=(1.0, math.nan, 2.0, 3.0)):
    m = P.Telemetry(V, tick, tick * 1e-3, list(V_), list(I_t), [5.0] * 4, list(I_l), list(closed), list(tripped),
                    0, leaving=list(leaving), reclose=list(reclose), dead=list(dead), final=final)
    return P.decode(P.encode(m), P.Telemetry)  # what a subscriber gets


def law(dg, peers):
    return P.LocalLaw(dg=dg, K0=(-2.0, -5.0, -500.0), V_r=48.0 + 0.01 * dg, u_s=48.7, I_t_ref=13.5,
                      P_n=GRID.dgs[dg].P_n, h=1e-3, peers=tuple(P.Peer(j, -0.2) for j in peers))


def config(dg, epoch, peers, act=0, reason="initial"):
    return P.decode(P.encode(P.Config(V, epoch, dg, law(dg, peers), act, 3, None, "d1", reason)), P.Config)


def status(role, dg=-1, stale=(), text="", epoch=1):
    return P.decode(P.encode(P.Status(V, role, dg, 10, epoch, {"malformed": 0}, list(stale), {}, text)), P.Status)


PEERS = {0: [1], 1: [0, 2, 3], 2: [1, 3], 3: [1, 2]}  # the physical graph's neighbours


def fed_view() -> GridView:
    v = GridView(GRID, clock=lambda: 1000.0)
    for tok in ("plant", "manager", "controller/0", "controller/1", "controller/2", "controller/3"):
        v.on_alive(tok, True)
    for i, js in PEERS.items():
        v.on_config(config(i, 1, js), key_dg=i)
        v.on_ack(P.ConfigAck(V, i, 1, 0, True, 0))
    for k in range(5):
        v.on_telemetry(tel(5 * k))
    return v


def test_a_frame_from_decoded_messages():
    v = fed_view()
    f = v.frame()
    json.dumps(f, allow_nan=False)  # the stream's encoding: no NaN anywhere (I_l of L2 is NaN)
    assert f["samples"] == 5 and f["tick"] == 20 and f["t"] == 0.02 and f["epoch"] == 1 and f["pending"] is None
    assert f["pts"]["seq"] == 5 and f["pts"]["t"] == [0.0, 0.005, 0.01, 0.015, 0.02]
    assert f["pts"]["V"][0] == [48.0, 48.1, 47.9, 48.05]
    assert f["pts"]["s"][0] == [round(i / d.P_n, 4) for i, d in zip((10.0, 10.0, 11.0, 11.5), GRID.dgs)]
    assert [d["state"] for d in f["dgs"]] == ["running"] * 4
    assert f["dgs"][1]["peers"] == [0, 2, 3] and f["dgs"][1]["V_r"] == 48.01
    assert f["lines"][1] == {"closed": True, "held": False, "I_l": None}
    assert {(lk["a"], lk["b"]): lk["state"] for lk in f["links"]} == {
        (0, 1): "active", (1, 2): "active", (1, 3): "active", (2, 3): "active"}
    assert f["redesigns"] == [{"epoch": 1, "reason": "initial", "activation_tick": 0, "dgs": 4, "acked": 4,
                               "active": 4, "wall": 1000.0}]
    # a client's cursor: only the newer points and log lines
    g = v.frame(since_pt=3, since_log=f["log_seq"])
    assert g["pts"]["seq"] == 5 and g["pts"]["t"] == [0.015, 0.02] and g["log"] == []


def test_states_links_and_the_log_follow_the_messages():
    v = fed_view()
    seq0 = v.log_seq
    v.on_status(status("controller", 1, stale=[2]))  # DG2 hears DG3 no more
    v.on_alive("controller/3", False)  # DG4's controller gone
    v.on_telemetry(tel(25, closed=(True, False, True, True), tripped=(False, False, True, False),
                       leaving=(True, False, False, False), reclose=(False, False, False, True),
                       dead=(False, False, False, True)))
    v.on_status(status("manager", text="epoch 1, lost links [(0, 1)]"))
    f = v.frame(since_log=seq0)
    assert [d["state"] for d in f["dgs"]] == ["leaving", "running", "tripped", "absent"]
    assert {(lk["a"], lk["b"]): lk["state"] for lk in f["links"]} == {
        (0, 1): "lost",  # the manager's account
        (1, 2): "stale",  # a listener reports it
        (1, 3): "lost", (2, 3): "lost"}  # DG4 has no liveliness
    assert f["lines"][1]["closed"] is False and f["lines"][3]["held"] is True
    texts = [e["text"] for e in f["log"]]
    assert texts == ["DG2 stale peers: DG3", "controller/3 gone", "L2 (DG2-DG3) opened",
                     "L4 (DG2-DG4) close held by the synchronism interlock", "DG1 announced leaving",
                     "DG3 breaker tripped", "DG4 PCC de-energised", "manager: epoch 1, lost links [(0, 1)]"]
    assert f["dgs"][3]["dead"] is True
    # a re-design: epoch 2 pending until its activation tick, then in force; a line dropped
    for i, js in {0: [], 1: [2, 3], 2: [1, 3], 3: [1, 2]}.items():
        v.on_config(config(i, 2, js, act=100, reason="lost links [(0, 1)]"), key_dg=i)
    f = v.frame()
    assert f["epoch"] == 1 and f["pending"] == 2 and f["dgs"][0]["pending"] == 2
    assert f["log"][-1]["text"] == "epoch 2: lost links [(0, 1)]; activation at tick 100"
    v.on_telemetry(tel(100))
    f = v.frame()
    assert f["epoch"] == 2 and f["pending"] is None and f["dgs"][0]["peers"] == []
    assert [r["epoch"] for r in f["redesigns"]] == [1, 2]
    assert {"L2 (DG2-DG3) closed", "DG3 breaker reclosed", "DG4 PCC energised again"} <= {e["text"] for e in f["log"]}
    assert [d["state"] for d in f["dgs"]] == ["running", "running", "running", "absent"]


def test_a_new_run_replaces_the_old_runs_epochs():
    """A dashboard left running across two `dcmg up` runs: the second run's manager counts
    epochs from 1 again; its configs replace the first run's (not taken for re-sends)."""
    v = fed_view()
    for i, js in PEERS.items():
        v.on_config(config(i, 2, js, act=300, reason="load at DG2 changed"), key_dg=i)
    v.on_telemetry(tel(400))
    assert [r["epoch"] for r in v.frame()["redesigns"]] == [1, 2] and v.frame()["epoch"] == 2
    for i, js in PEERS.items():  # run 2: epoch 1 again, another design
        v.on_config(P.decode(P.encode(P.Config(V, 1, i, law(i, js), 0, 3, None, "d2", "initial")), P.Config),
                    key_dg=i)
    v.on_telemetry(tel(0))  # its plant starts at tick 0
    f = v.frame()
    assert [(r["epoch"], r["activation_tick"], r["acked"]) for r in f["redesigns"]] == [(1, 0, 0)]
    assert f["epoch"] == 1 and [d["epoch"] for d in f["dgs"]] == [1] * 4
    assert "telemetry tick went back from 400 to 0: a new run" in [e["text"] for e in f["log"]]
    v.on_config(P.decode(P.encode(P.Config(V, 1, 0, law(0, [1]), 0, 3, None, "d2", "initial")), P.Config), key_dg=0)
    assert len(v.frame()["redesigns"]) == 1  # a re-send of the same config changes nothing
    # the queryable's late answer of an older epoch (the join of a running system) fills gaps only
    for i, js in PEERS.items():
        v.on_config(config(i, 2, js, act=300, reason="load at DG2 changed"), key_dg=i)
    old = P.decode(P.encode(P.Config(V, 1, 0, law(0, [1]), 0, 3, None, "d1", "initial")), P.Config)
    v.on_config(old, key_dg=0, fresh=False)
    assert [r["epoch"] for r in v.frame()["redesigns"]] == [1, 2] and v.configs[0][1].design_id == "d2"


def test_faults_permits_and_the_end_of_a_run():
    v = fed_view()
    v.on_faults(FaultSet(V, [Fault("drop", dst=2, src=1, from_tick=500, until_tick=1500),
                             Fault("isolate", dst=3)], revision=3, source="drill link-drop"))
    v.on_faults(FaultSet(V, [Fault("drop", dst=2, src=1, from_tick=500, until_tick=1500),
                             Fault("isolate", dst=3)], revision=3, source="drill link-drop"))  # a re-send
    v.on_permit(P.Permit(V, 2, True, 40, 0.0123))
    v.on_faults(FaultSet(V, [], revision=4))
    v.on_telemetry(tel(30, final=True))
    f = v.frame()
    log = [e["text"] for e in f["log"]]
    assert "faults rev 3 (drill link-drop): drop DG2 -> DG3 from tick 500 until 1500; isolate DG4 from tick 0" in log
    assert sum("faults rev 3" in x for x in log) == 1
    assert "permit L3: granted, |dV| = 0.012 V" in log and "faults rev 4: cleared" in log
    assert f["faults"] == [] and f["final"] is True and f["samples"] == 5


@pytest.mark.parametrize("bad, what", [
    (lambda v: v.on_telemetry(P.Telemetry(V, 1, 0.0, [48.0] * 3, [1.0] * 3, [0.0] * 3, [0.0] * 4, [True] * 4,
                                          [False] * 3, 0)), "3 voltages"),
    (lambda v: v.on_config(config(1, 1, [0]), key_dg=2), "on the key of DG 2"),
    (lambda v: v.on_config(P.Config(V, 1, 7, law(1, []), 0, 3), key_dg=None), "DG 7 of 4"),
    (lambda v: v.on_status(status("controller", 9)), "controller 9 of 4"),
    (lambda v: v.on_permit(P.Permit(V, 9, True, 0, 0.0)), "line 9 of 4"),
])
def test_impossible_content_is_a_value_error(bad, what):
    v = fed_view()
    with pytest.raises(ValueError, match=what):
        bad(v)
    assert v.pt_seq == 5  # nothing half-applied


# ---------------------------------------------------------------- the zenoh side, without zenoh
class FakeSample:
    def __init__(self, payload, key="dcmg/paper/telemetry"):
        self._p, self.key_expr = payload, key

    @property
    def payload(self):
        p = self._p

        class Payload:
            def to_bytes(self):
                if isinstance(p, Exception):
                    raise p
                return p

        return Payload()


class FakeSession:
    def __init__(self):
        self.subs: dict[str, object] = {}
        self.live: dict[str, object] = {}
        outer = self

        class Liveliness:
            def declare_subscriber(self, key, cb, history=False):
                outer.live[key] = (cb, history)

        self._liv = Liveliness()

    def declare_subscriber(self, key, cb):
        self.subs[key] = cb

    def liveliness(self):
        return self._liv


@pytest.fixture
def dash():
    d = S.Dashboard(GRID, DashboardOptions(listen="127.0.0.1:0"))
    d.session = FakeSession()
    d.subscribe(d.keys.ctl, P.Control, d.on_control)  # as Service.run does
    d.setup()  # the subscriptions and the HTTP thread (no zenoh: the config query stays queued)
    try:
        yield d
    finally:
        d.stop.set()
        d.finish()


def test_it_subscribes_the_control_sides_keys_only(dash):
    subs = set(dash.session.subs)
    assert subs == {"dcmg/paper/ctl", "dcmg/paper/telemetry", "dcmg/paper/status/**", "dcmg/paper/config/*",
                    "dcmg/paper/ack/*", "dcmg/paper/faults/set", "dcmg/paper/permit"}
    assert dash.session.live == {"dcmg/paper/alive/**": (dash.on_alive_sample, True)}


def test_a_malformed_sample_is_counted_and_dropped(dash):
    cb = dash.session.subs["dcmg/paper/telemetry"]
    good = P.encode(tel(5))
    for payload in (b"\x00garbage", good[:-7], P.encode(status("plant")), RuntimeError("no bytes"),
                    P.encode(P.Telemetry(V + 1, 1, 0.0, [48.0] * 4, [1.0] * 4, [0.0] * 4, [0.0] * 4, [True] * 4,
                                         [False] * 4, 0))):
        cb(FakeSample(payload))  # never raises
    assert dash.counters["malformed"] == 5 and dash.counters["malformed.telemetry"] == 5
    assert dash.view.pt_seq == 0
    cb(FakeSample(P.encode(P.Telemetry(V, 1, 0.0, [48.0] * 2, [1.0] * 2, [0.0] * 2, [0.0] * 4, [True] * 4,
                                       [False] * 2, 0))))  # well-formed, impossible: 2 DGs
    assert dash.counters["rejected.telemetry"] == 1 and dash.counters["handler_errors"] == 1
    cb(FakeSample(good))  # and the service goes on
    assert dash.view.pt_seq == 1 and dash.counters["telemetry"] == 1
    # a config on another DG's key, a status that is a config: counted per key
    dash.session.subs["dcmg/paper/config/*"](FakeSample(P.encode(config(1, 1, [0])), "dcmg/paper/config/2"))
    dash.session.subs["dcmg/paper/status/**"](FakeSample(P.encode(config(1, 1, [0])), "dcmg/paper/status/plant"))
    assert dash.counters["rejected.config"] == 1 and dash.counters["malformed.status"] == 1
    f = dash.snapshot()
    assert f["counters"]["malformed"] == 6 and f["dgs"][1]["epoch"] is None


def test_a_stop_of_the_run_keeps_the_page(dash):
    dash.session.subs["dcmg/paper/ctl"](FakeSample(P.encode(P.Control(V, "stop")), "dcmg/paper/ctl"))
    assert not dash.stop.is_set() and dash.view.log[-1][4] == "the launcher sent stop"


# ---------------------------------------------------------------- HTTP, in-process
def url(d, path):
    return f"http://127.0.0.1:{d.httpd.server_address[1]}{path}"


def get(d, path):
    with urllib.request.urlopen(url(d, path), timeout=5) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


def test_the_page_its_assets_and_the_json(dash):
    code, ctype, body = get(dash, "/")
    assert code == 200 and ctype.startswith("text/html") and b'src="/static/dashboard.js"' in body
    assert b"http://" not in body and b"https://" not in body  # nothing from elsewhere (no CDN)
    for name, kind in (("dashboard.js", "text/javascript"), ("dashboard.css", "text/css")):
        code, ctype, body = get(dash, f"/static/{name}")
        assert code == 200 and ctype.startswith(kind) and len(body) > 1000
        assert b"https://" not in body and b"import " not in body.split(b"\n", 1)[0]
    assert json.loads(get(dash, "/api/grid")[2]) == json.loads(json.dumps(grid_doc(GRID)))
    assert json.loads(get(dash, "/api/state")[2])["type"] == "frame"
    with urllib.request.urlopen(urllib.request.Request(url(dash, "/api/stream"), method="HEAD"), timeout=5) as r:
        assert r.status == 200 and r.headers.get("Content-Type") == "text/event-stream" and r.read() == b""
    assert not dash.hub.live()  # a HEAD is not a client
    for bad in ("/nope", "/static/../server.py", "/static/state.py", "/api/"):
        with pytest.raises(urllib.error.HTTPError) as e:
            get(dash, bad)
        assert e.value.code == 404


def read_event(f) -> dict:
    """The next `data:` event of an SSE stream (comments and retry lines skipped)."""
    data = b""
    while True:
        line = f.readline()
        if not line:
            raise EOFError("stream closed")
        if line.startswith(b"data: "):
            data += line[6:].rstrip(b"\n")
        elif line == b"\n" and data:
            return json.loads(data)


def test_the_stream_sends_new_points_and_survives_a_disconnect(dash):
    cb = dash.session.subs["dcmg/paper/telemetry"]
    for k in range(3):
        cb(FakeSample(P.encode(tel(5 * k))))
    r = urllib.request.urlopen(url(dash, "/api/stream"), timeout=5)
    assert r.headers.get("Content-Type") == "text/event-stream"
    t_end = time.monotonic() + 5
    while not dash.hub.live() and time.monotonic() < t_end:
        time.sleep(0.01)
    assert dash.broadcast() == 1
    f1 = read_event(r)
    assert f1["pts"]["t"] == [0.0, 0.005, 0.01] and f1["samples"] == 3  # a new client: the history
    cb(FakeSample(P.encode(tel(15))))
    dash.broadcast()
    f2 = read_event(r)
    assert f2["pts"]["t"] == [0.015] and f2["pts"]["seq"] == 4  # then only what is new
    r.close()  # the client goes away
    t_end = time.monotonic() + 10
    while dash.hub.live() and time.monotonic() < t_end:
        dash.broadcast()
        time.sleep(0.05)
    assert not dash.hub.live() and dash.counters["clients_gone"] >= 1
    assert json.loads(get(dash, "/api/health")[2])["ok"] is True  # the server goes on


def test_a_client_that_does_not_read_is_dropped_and_never_blocks(dash):
    cb = dash.session.subs["dcmg/paper/telemetry"]
    so = socket.socket()
    so.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small window: the server's writes block soon
    so.connect(("127.0.0.1", dash.httpd.server_address[1]))
    so.sendall(b"GET /api/stream HTTP/1.1\r\nHost: x\r\n\r\n")  # and never read
    t_end = time.monotonic() + 5
    while not dash.hub.live() and time.monotonic() < t_end:
        time.sleep(0.01)
    (slow,) = dash.hub.live()
    worst, k = 0.0, 0
    t_end = time.monotonic() + 30
    while not slow.dropped and time.monotonic() < t_end:
        for _ in range(200):  # ~14 kB of points per frame
            cb(FakeSample(P.encode(tel(k))))
            k += 1
        t0 = time.perf_counter()
        dash.broadcast()
        worst = max(worst, time.perf_counter() - t0)
    assert slow.dropped and dash.hub.dropped == 1
    assert worst < 0.5, f"a broadcast took {worst:.3f} s"  # offer() never waits on a client
    # a reading client still gets frames; the zenoh side was never held up
    r = urllib.request.urlopen(url(dash, "/api/stream"), timeout=5)
    t_end = time.monotonic() + 5
    while len(dash.hub.live()) < 1 and time.monotonic() < t_end:
        time.sleep(0.01)
    dash.broadcast()
    assert read_event(r)["samples"] == k
    r.close()
    so.close()


def test_frames_never_hold_the_zenoh_callbacks():
    """Callbacks (a zenoh thread) and broadcasts (the main thread) at the same time: every
    sample is taken, the unread client's queue fills and it is dropped; nothing raises."""
    d = S.Dashboard(GRID, DashboardOptions(listen="127.0.0.1:0"))
    cb = d.decoder("telemetry", P.Telemetry, lambda m, s: d.view.on_telemetry(m))
    c = d.hub.add()
    done = threading.Event()

    def feed():
        for k in range(2000):
            cb(FakeSample(P.encode(tel(k))))
        done.set()

    th = threading.Thread(target=feed)
    th.start()
    while not done.is_set():
        d.broadcast()  # the queue of `c` fills (nobody reads it) and `c` is dropped
    th.join(10)
    assert d.view.pt_seq == 2000 and c.dropped


def test_every_asset_is_package_data_and_served():
    """A non-editable install has the page: every file of static/ is matched by the
    package-data of pyproject.toml and is one the server serves (S.STATIC)."""
    import fnmatch
    import tomllib
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    py = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert "services.dashboard" in py["packages"]
    globs = py["package-data"]["services.dashboard"]
    files = sorted(p.name for p in (root / "services" / "dashboard" / "static").iterdir())
    assert files == sorted(S.STATIC)
    for name in files:
        assert any(fnmatch.fnmatch(f"static/{name}", g) for g in globs), (name, globs)
        assert S.static_bytes(name)
