"""Zenoh sessions with an explicit configuration.

Topology (no multicast scouting, nothing to install):

* the launcher opens a **router** session that listens on ``tcp/127.0.0.1:7447``
  (``--listen``), or joins an existing router with ``--connect``;
* every other process opens a **peer** session that connects to that endpoint
  explicitly.  Data goes peer to peer (one hop), so the peers need direct links:
  the launcher gives each child its own endpoint for the run (``--listen``: a unix socket
  in a directory of the launcher's, or a loopback port; `dcmg up --links`) and the
  endpoints of the children started before it (``--mesh``), which it connects to
  explicitly (retried in the background until they are up, and again whenever a link is
  lost: each pair is linked by the later child only, so a restarted child - same endpoint,
  same --mesh - is linked again by the children after it, and no pair is opened from both
  ends); a process declares its liveliness token only once it is linked to ``--mesh-size``
  other children.  (Zenoh >= 1.9 routers relay neither samples nor liveliness tokens
  between peers, and gossip autoconnect alone is best effort: measured here, a link was
  missing in about one start in five.)  A peer started by hand (no ``--mesh``) listens on
  an ephemeral loopback port and relies on gossip.
* ``dcmg up --links router``: every child a **client** of the launcher's router instead
  (``client_config``; two hops per sample, nothing to re-link after a restart).

Multicast scouting is always off.  Sessions are context managers: a zenoh session
left open at interpreter exit can hang the process, so always close it.
"""

from __future__ import annotations

import json
import os
import socket
from contextlib import contextmanager

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ENV_CONNECT = "DCMG_ZENOH_CONNECT"
ENV_LOWLATENCY = "DCMG_ZENOH_LOWLATENCY"
ENV_CONFIG = "DCMG_ZENOH_CONFIG"  # a whole zenoh config file (deployments: client mode, TLS)
# one zenoh worker thread for everything: the acceptor, transmit, receive and network
# runtimes hand over to the application runtime (one thread).  The services are small
# processes on a few cores: with a runtime (and an I/O driver) per role, every received
# packet was read by one thread's epoll and handed to another's task (a wake-up per sample);
# measured: ~15 % less CPU per lockstep tick than one worker per runtime, ~25 % less than
# zenoh's defaults.  Set ZENOH_RUNTIME to override.
SMALL_RUNTIME = ("(app: (worker_threads: 1), acc: (handover: app), tx: (handover: app), "
                 "rx: (handover: app), net: (handover: app))")


def _ephemeral_range() -> tuple[int, int]:
    try:
        lo, hi = open("/proc/sys/net/ipv4/ip_local_port_range").read().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


def free_port() -> int:
    """A free TCP port on 127.0.0.1 outside the kernel's ephemeral range, so that no
    outgoing connection takes it between this call and the bind of the process that
    gets it (for tests and the launcher's mesh endpoints)."""
    import random

    lo, hi = _ephemeral_range()
    ranges = [(r0, r1) for r0, r1 in ((20000, lo - 1), (hi + 1, 65000)) if r1 - r0 > 100]
    for _ in range(200):
        r0, r1 = random.choice(ranges) if ranges else (20000, 30000)
        port = random.randint(r0, r1)
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check_endpoint(ep: str) -> str:
    if not isinstance(ep, str) or "/" not in ep:
        raise ValueError(f"zenoh endpoint {ep!r}: expected e.g. tcp/127.0.0.1:7447")
    return ep


def config_dict(mode: str = "peer", listen: list[str] | None = None,
                connect: list[str] | None = None, gossip: bool = True) -> dict:
    """The zenoh configuration of a dcmg session (JSON data)."""
    if mode not in ("peer", "router", "client"):
        raise ValueError(f"zenoh mode {mode!r}: expected peer, router or client")
    listen = [_check_endpoint(e) for e in (listen or [])]
    connect = [_check_endpoint(e) for e in (connect or [])]
    cfg = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {
            "multicast": {"enabled": False},
            "gossip": {"enabled": bool(gossip)},
        },
    }
    if mode == "client" and connect:
        # wait (up to 20 s) for the router to be up: a tool may start before the launcher
        cfg["connect"].update({"timeout_ms": 20000,
                               "retry": {"period_init_ms": 50, "period_max_ms": 500,
                                         "period_increase_factor": 2}})
    if mode == "peer" and connect:
        # keep retrying the explicit endpoints quickly (peers of the mesh start in turn)
        # timeout -1: open() returns at once and the connector keeps retrying in the
        # background (timeout 0 would try once and never again - measured)
        # period_max 100 ms: a restarted peer is linked again within ~0.1 s of listening by
        # the children after it (a failed connect to a loopback endpoint costs next to nothing)
        cfg["connect"].update({"timeout_ms": -1, "exit_on_failure": False,
                               "retry": {"period_init_ms": 50, "period_max_ms": 100,
                                         "period_increase_factor": 2}})
    if os.environ.get(ENV_LOWLATENCY, "1") == "1":
        # one-message-at-a-time transport without QoS lanes: lower CPU and latency per
        # sample (measured: ~25 % more lockstep ticks/s).  Every dcmg session uses it;
        # set DCMG_ZENOH_LOWLATENCY=0 to join a router that runs the default transport.
        cfg["transport"] = {"unicast": {"lowlatency": True, "qos": {"enabled": False}}}
    return cfg


def make_config(**kw):
    import zenoh

    return zenoh.Config.from_json5(json.dumps(config_dict(**kw)))


def peer_config(connect: str | list[str] | None = None, listen: str | None = None,
                mesh: list[str] | tuple = ()):
    """A peer connecting to `connect` (default $DCMG_ZENOH_CONNECT or tcp/127.0.0.1:7447),
    listening on an ephemeral 127.0.0.1 port."""
    if os.environ.get(ENV_CONFIG):  # a deployment (issue 6): see file_config
        return file_config(os.environ[ENV_CONFIG], connect)
    if connect is None:
        connect = os.environ.get(ENV_CONNECT, DEFAULT_ENDPOINT)
    eps = [connect] if isinstance(connect, str) else list(connect)
    # a mesh member (`dcmg up` child) has explicit links only: gossip autoconnect would
    # race the explicit connections
    return make_config(mode="peer", listen=[listen or "tcp/127.0.0.1:0"], connect=eps + list(mesh),
                       gossip=listen is None)


ENV_CONFIG = "DCMG_ZENOH_CONFIG"


def file_config(path: str, connect: str | list[str] | None = None):
    """$DCMG_ZENOH_CONFIG: the session's whole Zenoh configuration from a JSON5 file (e.g.
    docker/zenoh/client.json5: client mode, mutual TLS; docs/deploy.md), with `connect`
    (or $DCMG_ZENOH_CONNECT) replacing its connect endpoints when given."""
    import zenoh

    if not os.path.isfile(path):
        raise ValueError(f"${ENV_CONFIG} = {path}: no such file")
    cfg = zenoh.Config.from_file(path)
    if connect is None:
        connect = os.environ.get(ENV_CONNECT) or None
    if connect:
        eps = [connect] if isinstance(connect, str) else list(connect)
        cfg.insert_json5("connect/endpoints", json.dumps([_check_endpoint(e) for e in eps]))
    return cfg


def client_config(connect: str | None = None):
    """A client of the launcher's router (tools, tests, drills attaching to a running
    system): the router forwards every sample to and from it, no mesh needed."""
    path = os.environ.get(ENV_CONFIG)
    if path:
        return peer_config(connect)
    if connect is None:
        connect = os.environ.get(ENV_CONNECT, DEFAULT_ENDPOINT)
    return make_config(mode="client", connect=[connect])


def router_config(listen: str = DEFAULT_ENDPOINT, connect: str | None = None):
    """The launcher's session: a router listening on `listen` (or connecting to an
    existing router with `connect`, then listening nowhere; with $DCMG_ZENOH_CONFIG, a
    deployment's router: that file's session, e.g. a client over mutual TLS, see
    docs/deploy.md)."""
    if connect and os.environ.get(ENV_CONFIG):
        return file_config(os.environ[ENV_CONFIG], connect)
    if connect:
        return make_config(mode="peer", listen=["tcp/127.0.0.1:0"], connect=[connect])
    return make_config(mode="router", listen=[listen])


@contextmanager
def open_session(config):
    """``with open_session(cfg) as s:`` - always closes the session."""
    import zenoh

    s = zenoh.open(config)
    try:
        yield s
    finally:
        try:
            s.close()
        except Exception:  # noqa: BLE001 - closing must not mask the real error
            pass
