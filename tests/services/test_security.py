"""Security of a deployment (issue 6): the router's ACL, mutual TLS, ConfigGuard.

Real Zenoh sessions on 127.0.0.1 only: the router is a separate OS process
(``python -m services.router``) with the configuration of services/security.py (the same
generator as docker/zenoh/router.json5), certificates are made by docker/make-certs.sh in a
temporary directory.  Every child process is stopped in a finally block.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgspec
import pytest

zenoh = pytest.importorskip("zenoh")

from services import protocol as P  # noqa: E402
from services import security as S  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
MAKE_CERTS = ROOT / "docker" / "make-certs.sh"
GRID, N = "paper", 4
K = P.Keys(GRID)
IDENTITIES = "manager plant recorder launcher controller-0 controller-1 intruder"

needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
pytestmark = [needs_openssl, pytest.mark.timeout(120)]


def make_certs(out: Path, identities: str = IDENTITIES) -> Path:
    env = {**os.environ, "DCMG_CERT_IDENTITIES": identities, "DCMG_CONFIG_KEY_DGS": "0 1"}
    subprocess.run(["bash", str(MAKE_CERTS), str(out)], check=True, env=env, timeout=60,
                   capture_output=True)
    return out


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"))


class Router:
    """`python -m services.router --config FILE` as a child process."""

    def __init__(self, cfg: dict, workdir: Path):
        self.path = workdir / "router.json5"
        self.path.write_text(json.dumps(cfg))
        self.lines: queue.Queue[str] = queue.Queue()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.router", "--config", str(self.path)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            env={**os.environ, "RUST_LOG": "error"})
        threading.Thread(target=self._read, daemon=True).start()
        self.endpoint = self._wait_ready(20.0)

    def _read(self):
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def _wait_ready(self, timeout: float) -> str:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"router exited {self.proc.returncode}: {self.proc.stderr.read()}")
                continue
            if line.startswith("dcmg router: ready"):
                locs = [w for w in line.split() if w.startswith("tls/")]
                assert locs, line
                return locs[0]
        raise RuntimeError("router not ready within the timeout")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                return -9
        return self.proc.returncode


def client(certs: Path, identity: str, endpoint: str):
    cfg = S.client_config(certs_dir=str(certs), connect=[endpoint], cert=identity)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(cfg)))


def config_msg(epoch: int = 1, dg: int = 0, manager: str = "manager", gain: float = -0.5):
    law = P.LocalLaw(dg, (gain, -0.1, -5.0), 48.0, 48.5, 4.0, 0.2, 1e-3, (P.Peer(1 if dg != 1 else 0, 0.3),))
    return P.Config(P.SCHEMA_VERSION, epoch, dg, law, 100, 5, manager=manager)


class Sink:
    def __init__(self):
        self.got: list[tuple[str, bytes]] = []
        self.lock = threading.Lock()

    def __call__(self, sample):
        with self.lock:
            self.got.append((str(sample.key_expr), sample.payload.to_bytes()))

    def keys(self) -> list[str]:
        with self.lock:
            return [k for k, _ in self.got]

    def wait_for(self, keys: set[str], timeout: float = 5.0) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if keys <= set(self.keys()):
                return True
            time.sleep(0.02)
        return False


@pytest.fixture(scope="module")
def acl_router(certs, tmp_path_factory):
    cfg = S.router_config(GRID, N, certs_dir=str(certs), listen=["tls/127.0.0.1:0"])
    r = Router(cfg, tmp_path_factory.mktemp("router"))
    try:
        yield r
    finally:
        rc = r.stop()
        assert rc == 0, f"router exit code {rc} on SIGTERM"


# ---------------------------------------------------------------- access control
# (publisher, key, allowed by the ACL); the last allowed key of each publisher is its
# marker: a session's samples arrive in order, so when the marker has arrived every earlier
# sample of that publisher that the router forwarded has arrived too.
MATRIX = [
    ("controller-1", K.config(0), False),  # the rogue config of the issue
    ("controller-1", K.cmd(0), False),  # another DG's command
    ("controller-1", K.meas(1), False),
    ("controller-1", K.cmd(1), True),
    ("plant", K.config(0), False),
    ("plant", K.cmd(0), False),
    ("plant", K.telemetry, True),
    ("plant", K.truth, True),  # the ground truth: the plant only (read by the recorder only,
    ("manager", K.truth, False),  # tests/services/test_observation.py)
    ("controller-0", K.truth, False),
    ("plant", K.meas(0), True),
    ("manager", K.cmd(0), False),
    ("manager", K.meas(0), False),
    ("manager", K.config(0), True),
    ("controller-0", K.config(1), False),
    ("controller-0", K.share(1), False),
    ("controller-0", K.share(0), True),
    ("controller-0", K.cmd(0), True),
    ("intruder", K.config(0), False),  # a CA-signed cert whose CN is in no policy
    ("intruder", K.status("intruder"), False),
    ("controller-1", K.faults("set"), False),  # only the drill's launcher injects faults
    ("launcher", K.config(0), False),
    ("launcher", K.faults("set"), True),
]


def test_acl_only_allowed_publishers_reach_subscribers(certs, acl_router):
    ep = acl_router.endpoint
    sessions = {}
    try:
        for ident in ("recorder", "controller-0", "controller-1", "plant", "manager", "intruder", "launcher"):
            sessions[ident] = client(certs, ident, ep)
        everything, configs0 = Sink(), Sink()
        sessions["recorder"].declare_subscriber(K.all, everything)  # the recorder sees all
        sessions["controller-0"].declare_subscriber(K.config(0), configs0)  # the real consumer
        time.sleep(0.5)  # subscriber declarations reach the router and the publishers
        sent = []
        for who, key, allowed in MATRIX:
            payload = P.encode(config_msg(manager=who)) if "/config/" in key else who.encode()
            sessions[who].put(key, payload)
            sent.append((who, key, allowed))
        markers = {key for _, key, ok in MATRIX if ok}
        assert everything.wait_for(markers, 8.0), f"allowed samples missing: {markers - set(everything.keys())}"
        time.sleep(0.3)  # the intruder has no allowed key to mark its stream
        got = everything.keys()
        for who, key, allowed in sent:
            arrived = any(k == key and _sender(p, key) == who for k, p in everything.got)
            assert arrived == allowed, (f"{who} put {key}: {'arrived' if arrived else 'denied'}, "
                                        f"expected {'allowed' if allowed else 'denied'}; received {got}")
        assert len(everything.got) == len(markers), got  # nothing else, no duplicates
        # the controller's config subscriber got exactly the manager's config
        senders = [_sender(p, k) for k, p in configs0.got]
        assert senders == ["manager"], senders
        msg = P.decode(configs0.got[0][1], P.Config)
        assert S.ConfigGuard("manager", dg=0).accept(msg).ok
    finally:
        for s in sessions.values():
            s.close()


def _sender(payload: bytes, key: str) -> str:
    if "/config/" in key:
        return P.decode(payload, P.Config).manager
    return payload.decode()


def test_acl_fault_state_is_answered_by_the_launcher_only(certs, acl_router):
    """faults/state (the fault set in force, docs/deploy.md): a (re)started controller's
    query reaches the drill's launcher, never a controller that declares the same queryable."""
    ep = acl_router.endpoint
    sessions = {i: client(certs, i, ep) for i in ("launcher", "controller-1", "controller-0")}
    try:
        for who in ("launcher", "controller-1"):
            sessions[who].declare_queryable(K.faults("state"),
                                            lambda q, who=who: q.reply(K.faults("state"), who.encode()))
        time.sleep(0.5)
        got = sorted(r.ok.payload.to_bytes() for r in sessions["controller-0"].get(K.faults("state"), timeout=2.0)
                     if r.ok is not None)
        assert got == [b"launcher"], got
    finally:
        for s in sessions.values():
            s.close()


def test_acl_subscriptions_are_limited(certs, acl_router):
    """controller-0 may not subscribe to controller-1's measurement; its config arrives."""
    s0 = client(certs, "controller-0", acl_router.endpoint)
    plant = client(certs, "plant", acl_router.endpoint)
    try:
        mine, other = Sink(), Sink()
        s0.declare_subscriber(K.meas(0), mine)
        s0.declare_subscriber(K.meas(1), other)  # denied at the router (declare_subscriber)
        time.sleep(0.5)
        plant.put(K.meas(1), b"plant")
        plant.put(K.meas(0), b"plant")
        assert mine.wait_for({K.meas(0)}, 5.0)
        time.sleep(0.2)
        assert other.keys() == [], other.keys()
    finally:
        s0.close()
        plant.close()


def test_without_acl_the_rogue_config_arrives_and_the_guard_rejects_it(certs, tmp_path):
    """The control experiment: the same sessions through a router without the ACL deliver
    the rogue config (so the test above can fail), and ConfigGuard is then what stops it."""
    cfg = S.router_config(GRID, N, certs_dir=str(certs), listen=["tls/127.0.0.1:0"], acl=False)
    r = Router(cfg, tmp_path)
    sessions = []
    try:
        ctl0 = client(certs, "controller-0", r.endpoint)
        rogue = client(certs, "controller-1", r.endpoint)
        sessions += [ctl0, rogue]
        sink = Sink()
        ctl0.declare_subscriber(K.config(0), sink)
        time.sleep(0.5)
        # well-formed, claims to be the manager, signed with the rogue's own key K_1
        k1 = S.parse_key((certs / "config-controller-1.key").read_text())
        forged = S.sign(config_msg(epoch=7, manager="manager"), k1)
        rogue.put(K.config(0), P.encode(forged))
        rogue.put(K.config(0), P.encode(config_msg(epoch=8, manager="controller-1")))
        t_end = time.monotonic() + 5
        while len(sink.got) < 2 and time.monotonic() < t_end:
            time.sleep(0.02)
        assert len(sink.got) == 2, "without the ACL the rogue configs should arrive"
        k0 = S.parse_key((certs / "config-controller-0.key").read_text())
        guard = S.ConfigGuard("manager", key=k0, dg=0)
        verdicts = [guard.accept(P.decode(p, P.Config)) for _, p in sink.got]
        assert [v.ok for v in verdicts] == [False, False], verdicts
        assert "signature" in verdicts[0].reason and "controller-1" in verdicts[1].reason, verdicts
        assert guard.epoch is None and guard.rejected["signature"] == 1 and guard.rejected["identity"] == 1
    finally:
        for s in sessions:
            s.close()
        assert r.stop() == 0


# ---------------------------------------------------------------- TLS
def test_tls_session_on_loopback(certs, tmp_path):
    """Two clients exchange a sample over mutual TLS links; the links are tls/..."""
    cfg = S.router_config(GRID, N, certs_dir=str(certs), listen=["tls/127.0.0.1:0"], acl=False)
    r = Router(cfg, tmp_path)
    a = b = None
    try:
        a = client(certs, "plant", r.endpoint)
        b = client(certs, "controller-0", r.endpoint)
        assert a.info.routers_zid() and b.info.routers_zid()
        links = [(ln.src, ln.dst) for ln in a.info.links()]
        assert links and all(src.startswith("tls/") and dst == r.endpoint for src, dst in links), links
        sink = Sink()
        b.declare_subscriber("dcmg/tls/test", sink)
        time.sleep(0.3)
        a.put("dcmg/tls/test", b"over tls")
        assert sink.wait_for({"dcmg/tls/test"}, 5.0)
        assert sink.got[0][1] == b"over tls"
    finally:
        for s in (a, b):
            if s is not None:
                s.close()
        assert r.stop() == 0


def test_tls_rejects_a_certificate_of_another_ca(certs, tmp_path):
    """Mutual TLS: a client whose certificate was issued by another CA gets no session."""
    cfg = S.router_config(GRID, N, certs_dir=str(certs), listen=["tls/127.0.0.1:0"], acl=False)
    r = Router(cfg, tmp_path)
    try:
        other = make_certs(tmp_path / "other", "manager")
        # trusts the router's CA (so the client side verifies), presents a foreign cert
        mixed = tmp_path / "mixed"
        mixed.mkdir()
        shutil.copy(certs / "ca.pem", mixed / "ca.pem")
        shutil.copy(other / "manager.pem", mixed / "manager.pem")
        shutil.copy(other / "manager.key", mixed / "manager.key")
        with pytest.raises(zenoh.ZError):
            s = client(mixed, "manager", r.endpoint)
            s.close()
        ok = client(certs, "manager", r.endpoint)  # the router still serves valid clients
        assert ok.info.routers_zid()
        ok.close()
    finally:
        assert r.stop() == 0


# ---------------------------------------------------------------- ConfigGuard
@pytest.fixture()
def keys(certs):
    master = S.parse_key((certs / "config-master.key").read_text())
    return master, S.derive_key(master, "controller-0"), S.derive_key(master, "controller-1")


def test_derived_keys_match_make_certs(certs, keys):
    master, k0, k1 = keys
    assert (certs / "config-controller-0.key").read_text().strip() == k0.hex()
    assert (certs / "config-controller-1.key").read_text().strip() == k1.hex()
    assert k0 != k1 and len(k0) == 32


def test_guard_accepts_the_manager_and_rejects_everyone_else(keys):
    master, k0, k1 = keys
    g = S.ConfigGuard("manager", key=k0, dg=0)
    first = S.sign(config_msg(epoch=3), k0)
    assert g.accept(first) == (True, "accepted config epoch 3 (term 0) from 'manager'")
    cases = [
        (S.sign(config_msg(epoch=4, manager="controller-1"), k0), "identity"),  # well-formed, non-manager
        (config_msg(epoch=4, manager=""), "identity"),
        (S.sign(config_msg(epoch=4), k1), "signature"),  # a controller forging with its own key
        (S.sign(config_msg(epoch=4), master), "signature"),
        (config_msg(epoch=4), "signature"),  # unsigned
        (P.Config(**{**{f: getattr(S.sign(config_msg(epoch=4), k0), f) for f in P.Config.__struct_fields__},
                     "law": msgspec.structs.replace(config_msg().law, K0=(9.0, 0.0, 0.0))}), "signature"),  # tampered
        (S.sign(config_msg(epoch=4, dg=1), k0), "dg"),
        (S.sign(config_msg(epoch=2), k0), "stale"),
        (first, "duplicate"),
        (S.sign(config_msg(epoch=3, gain=-0.7), k0), "conflict"),
    ]
    for msg, kind in cases:
        before = dict(g.rejected)
        ok, reason = g.accept(msg)
        assert not ok, (kind, reason)
        assert g.rejected[kind] == before[kind] + 1, (kind, reason, g.rejected)
        assert g.epoch == 3  # a rejection never changes the guard's state
    ok, reason = g.accept(S.sign(config_msg(epoch=5), k0))
    assert ok and g.epoch == 5 and g.accepted == 2


def test_guard_without_key_checks_identity_and_epoch():
    g = S.ConfigGuard("manager")
    assert g.accept(config_msg(epoch=1)).ok
    assert not g.accept(config_msg(epoch=2, manager="controller-1")).ok
    assert not g.accept(config_msg(epoch=1, gain=-0.9)).ok  # conflict at the same epoch
    assert g.accept({"epoch": 2, "manager": "manager", "dg": 0}).ok  # duplicate-free dict form
    assert g.check(1, "manager") == (False, "stale config epoch 1 <= last accepted 2")
    assert not g.check("3", "manager").ok  # malformed epoch
    with pytest.raises(ValueError, match="expected_manager"):
        S.ConfigGuard("")


def test_signed_config_roundtrips_the_wire(keys):
    _, k0, _ = keys
    msg = S.sign(config_msg(epoch=9), k0)
    back = P.decode(P.encode(msg), P.Config)
    assert back == msg and len(back.sig) == 32
    assert S.ConfigGuard("manager", key=k0, dg=0).accept(back).ok


def test_load_key_from_env_and_file(tmp_path):
    f = tmp_path / "k"
    f.write_text("00" * 32 + "\n")
    assert S.load_key({"DCMG_CONFIG_KEY_FILE": str(f)}) == bytes(32)
    assert S.load_key({"DCMG_CONFIG_KEY": "ab" * 16}) == bytes([0xAB]) * 16
    assert S.load_key({}) is None
    with pytest.raises(ValueError, match="DCMG_CONFIG_KEY"):
        S.load_key({"DCMG_CONFIG_KEY": "xyz"})
    with pytest.raises(ValueError, match="16"):
        S.load_key({"DCMG_CONFIG_KEY": "ab" * 8})
    with pytest.raises(ValueError, match="no such file"):
        S.load_key({"DCMG_CONFIG_KEY_FILE": str(tmp_path / "missing")})


def test_protocol_config_carries_identity_and_tag():
    """Issue 6: every config carries its epoch and the manager's identity (and a tag)."""
    fields = P.Config.__struct_fields__
    assert {"epoch", "manager", "sig"} <= set(fields), fields


# ---------------------------------------------------------------- health probe (Dockerfile)
def _probe(cfg_file: Path, endpoint: str, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "services.router", "--probe", "--config",
                           str(cfg_file), "--connect", endpoint, "--timeout", "2", *extra],
                          cwd=ROOT, capture_output=True, text=True, timeout=30)


def test_health_probe(certs, acl_router, tmp_path):
    """The image's HEALTHCHECK: a client session with the container's own credentials."""
    ep = acl_router.endpoint
    ccfg = tmp_path / "client.json5"
    ccfg.write_text(json.dumps(S.client_config(certs_dir=str(certs), connect=[ep], cert="controller-0")))
    r = _probe(ccfg, ep)
    assert r.returncode == 0 and "ok: router" in r.stdout, (r.stdout, r.stderr)
    token_key = K.alive("controller", 0)
    r = _probe(ccfg, ep, "--liveliness", token_key)
    assert r.returncode == 1 and "no liveliness token" in r.stderr, (r.stdout, r.stderr)
    s = client(certs, "controller-0", ep)
    try:
        tok = s.liveliness().declare_token(token_key)
        time.sleep(0.3)
        r = _probe(ccfg, ep, "--liveliness", token_key)
        assert r.returncode == 0 and token_key in r.stdout, (r.stdout, r.stderr)
        tok.undeclare()
    finally:
        s.close()
    # the router container probes itself with its own configuration file (client mode)
    rcfg = tmp_path / "router.json5"
    rcfg.write_text(json.dumps(S.router_config(GRID, N, certs_dir=str(certs), listen=["tls/127.0.0.1:0"])))
    r = _probe(rcfg, ep)
    assert r.returncode == 0, (r.stdout, r.stderr)
    # nobody listening: unhealthy, exit 1
    from services.zsession import free_port
    r = _probe(ccfg, f"tls/127.0.0.1:{free_port()}")
    assert r.returncode == 1 and "FAIL" in r.stderr, (r.stdout, r.stderr)


# ---------------------------------------------------------------- router mesh (two hosts)
def test_router_mesh_forwards_the_manager_and_drops_the_rogue(tmp_path):
    """Two routers (router-a, router-b; mutually trusted by certificate CN): the manager on
    router-a reaches controller-0 on router-b; controller-1's config put on router-b is
    dropped by the first router it meets."""
    env_ids = "manager controller-0 controller-1"
    c = tmp_path / "certs"
    subprocess.run(["bash", str(MAKE_CERTS), str(c)], check=True, timeout=60, capture_output=True,
                   env={**os.environ, "DCMG_ROUTERS": "router-a router-b", "DCMG_CERT_IDENTITIES": env_ids})
    mesh = ["router-a", "router-b"]
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    ra = Router(S.router_config(GRID, N, certs_dir=str(c), listen=["tls/127.0.0.1:0"], name="router-a",
                                routers=mesh), tmp_path / "a")
    rb = None
    sessions = []
    try:
        rb = Router(S.router_config(GRID, N, certs_dir=str(c), listen=["tls/127.0.0.1:0"],
                                    connect=[ra.endpoint], name="router-b", routers=mesh), tmp_path / "b")
        mgr = client(c, "manager", ra.endpoint)
        c0 = client(c, "controller-0", rb.endpoint)
        c1 = client(c, "controller-1", rb.endpoint)
        sessions += [mgr, c0, c1]
        sink = Sink()
        c0.declare_subscriber(K.config(0), sink)
        time.sleep(1.0)  # the declaration crosses both routers
        c1.put(K.config(0), P.encode(config_msg(manager="controller-1")))
        mgr.put(K.config(0), P.encode(config_msg(manager="manager")))
        assert sink.wait_for({K.config(0)}, 5.0)
        time.sleep(0.3)
        assert [P.decode(p, P.Config).manager for _, p in sink.got] == ["manager"]
    finally:
        for s in sessions:
            s.close()
        codes = [r.stop() for r in (rb, ra) if r is not None]
        assert codes == [0] * len(codes), codes


# ---------------------------------------------------------------- the services' session hook
def test_services_session_from_DCMG_ZENOH_CONFIG(certs, acl_router, tmp_path, monkeypatch):
    """services/zsession.peer_config (what every dcmg service opens) takes the whole
    configuration from $DCMG_ZENOH_CONFIG, as docker/compose.yaml sets it: client mode,
    mutual TLS, the service's identity in the ACL."""
    from services import zsession

    f = tmp_path / "client.json5"
    f.write_text(json.dumps(S.client_config(certs_dir=str(certs), connect=["tls/127.0.0.1:1"],
                                            cert="controller-1")))
    monkeypatch.setenv("DCMG_ZENOH_CONFIG", str(f))
    cfg = zsession.peer_config(acl_router.endpoint)  # --connect replaces the file's endpoint
    assert json.loads(cfg.get_json("mode")) == "client"
    rogue = zenoh.open(cfg)
    rec = client(certs, "recorder", acl_router.endpoint)
    try:
        sink = Sink()
        rec.declare_subscriber(K.all, sink)
        time.sleep(0.4)
        rogue.put(K.config(0), P.encode(config_msg(manager="controller-1")))
        rogue.put(K.cmd(1), b"controller-1")
        assert sink.wait_for({K.cmd(1)}, 5.0)
        assert sink.keys() == [K.cmd(1)], sink.keys()
    finally:
        rogue.close()
        rec.close()
