"""``dcmg router``: a Zenoh router (zenoh-python session in router mode).

    dcmg router [--config FILE.json5] [--listen ENDPOINT ...] [--connect ENDPOINT ...]
    python -m services.router ...            (the same, without the CLI)
    python -m services.router --probe [--config CLIENT.json5] [--connect ENDPOINT]
                              [--liveliness KEYEXPR] [--timeout S]

The router is Zenoh's own routing in a zenoh-python session opened with ``mode: "router"``
(the same code as ``zenohd``, no plugins).  The configuration file (JSON5, Zenoh 1.x schema,
e.g. docker/zenoh/router.json5 with TLS and the ACL of services/security.py) is loaded as is;
``--listen`` / ``--connect`` replace its endpoint lists (``--connect`` to other routers builds a
mesh).  Multicast scouting is switched off unless the file enables it.  The admin space is
enabled read-only so the router can report the locators it really listens on (port 0 picks
a free port); with the ACL (default deny) remote sessions cannot read it.

On start the router prints one line ``dcmg router: ready zid=<zid> listening on <locators>``
on stdout (flushed) and runs until SIGINT or SIGTERM, then closes its session and exits 0.

``--probe`` is the container health check: it opens a *client* session with the given
configuration (default $DCMG_ZENOH_CONFIG, endpoint default $DCMG_ZENOH_CONNECT), and exits 0 if
a router answers within --timeout seconds (and, with --liveliness, if a liveliness token
matching KEYEXPR is alive), else 1 with the reason on stderr.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time

from .options import RouterOptions
from .runtime import service_cli

ENV_CONFIG = "DCMG_ZENOH_CONFIG"
ENV_CONNECT = "DCMG_ZENOH_CONNECT"
ENV_LIVELINESS = "DCMG_HEALTH_LIVELINESS"


class RouterError(Exception):
    """A configuration or start-up error of the router (one line for the user)."""


def _endpoint(ep: str) -> str:
    if not isinstance(ep, str) or "/" not in ep or ":" not in ep:
        raise RouterError(f"endpoint {ep!r}: expected <proto>/<host>:<port>, e.g. tls/0.0.0.0:7447")
    return ep


def build_config(config_file: str | None = None, listen: list[str] | None = None,
                 connect: list[str] | None = None, mode: str = "router"):
    """A zenoh.Config in `mode` from `config_file` (or defaults) with endpoint overrides."""
    import zenoh

    if config_file:
        if not os.path.isfile(config_file):
            raise RouterError(f"--config {config_file}: no such file")
        try:
            cfg = zenoh.Config.from_file(config_file)
        except Exception as e:  # zenoh.ZError: bad JSON5 or unknown field
            raise RouterError(f"--config {config_file}: {str(e).splitlines()[0]}") from None
    else:
        cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps([_endpoint(e) for e in listen]))
    elif mode != "router":
        cfg.insert_json5("listen/endpoints", "[]")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps([_endpoint(e) for e in connect]))
    if json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router":
        cfg.insert_json5("adminspace", json.dumps(
            {"enabled": True, "permissions": {"read": True, "write": False}}))
    return cfg


def locators(session, timeout: float = 2.0) -> list[str]:
    """The locators this router session listens on (from its own admin space)."""
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=timeout):
        if reply.ok is not None:
            try:
                return list(json.loads(reply.ok.payload.to_string()).get("locators") or [])
            except (ValueError, AttributeError):
                return []
    return []


def serve(opts: RouterOptions, stop: threading.Event | None = None, out=None,
          signalled: list | None = None) -> int:
    """Open the router, print the ready line, serve until `stop` is set (SIGINT/SIGTERM)."""
    import zenoh

    out = sys.stdout if out is None else out
    stop = threading.Event() if stop is None else stop
    cfg = build_config(opts.config, list(opts.listen) or None, list(opts.connect) or None,
                       mode="router")
    zenoh.try_init_log_from_env()
    try:
        session = zenoh.open(cfg)
    except Exception as e:  # zenoh.ZError: bad ACL/TLS files, address in use, ...
        raise RouterError(f"cannot open the router: {str(e).splitlines()[0]}") from None
    try:
        locs = locators(session)
        print(f"dcmg router: ready zid={session.info.zid()} listening on "
              f"{' '.join(locs) if locs else '(no listener)'}", file=out, flush=True)
        while not stop.wait(0.5) and not signalled:
            pass
    finally:
        session.close()
    print("dcmg router: stopped", file=out, flush=True)
    return 0


def _install_signals(signalled: list) -> None:
    """SIGINT/SIGTERM append to `signalled`, which run() polls every 0.5 s: a flag only, since
    an Event.set() in a handler can deadlock against the main thread's own stop.wait() (the
    Event's lock is not reentrant)."""
    def handler(signum, frame):
        signalled.append(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, handler)


def probe(config_file: str | None, connect: str | None, liveliness: str | None,
          timeout: float = 3.0) -> tuple[bool, str]:
    """(healthy, message): a client session reaches a router [and sees the token]."""
    import zenoh

    config_file = config_file or os.environ.get(ENV_CONFIG) or None
    connect = connect or os.environ.get(ENV_CONNECT) or None
    cfg = build_config(config_file, None, [connect] if connect else None, mode="client")
    cfg.insert_json5("scouting/timeout", json.dumps(int(timeout * 1000)))
    try:
        s = zenoh.open(cfg)
    except Exception as e:
        return False, f"no router reachable ({str(e).splitlines()[0]})"
    try:
        t_end = time.monotonic() + timeout
        while not s.info.routers_zid():
            if time.monotonic() > t_end:
                return False, "connected to no router"
            time.sleep(0.05)
        rz = ",".join(str(z) for z in s.info.routers_zid())
        if liveliness:
            alive = [str(r.ok.key_expr) for r in s.liveliness().get(liveliness, timeout=timeout)
                     if r.ok is not None]
            if not alive:
                return False, f"router {rz} up, but no liveliness token matches {liveliness}"
            return True, f"router {rz}; alive: {' '.join(alive)}"
        return True, f"router {rz}"
    finally:
        s.close()


def run(opts: RouterOptions) -> int:
    """``dcmg router`` / ``python -m services.router``: serve, or with --probe the health check."""
    if opts.probe:
        try:
            ok, msg = probe(opts.config, opts.connect[0] if opts.connect else None,
                            opts.liveliness or os.environ.get(ENV_LIVELINESS) or None, opts.timeout)
        except RouterError as e:
            ok, msg = False, str(e)
        print(f"dcmg router probe: {'ok' if ok else 'FAIL'}: {msg}",
              file=sys.stdout if ok else sys.stderr, flush=True)
        return 0 if ok else 1
    stop, signalled = threading.Event(), []
    _install_signals(signalled)
    try:
        return serve(opts, stop, signalled=signalled)
    except RouterError as e:
        print(f"dcmg router: error: {e}", file=sys.stderr)
        return 2


add_parser, main = service_cli(
    "router", "run a Zenoh router (zenoh-python, router mode) until SIGINT/SIGTERM", __doc__,
    RouterOptions, run)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
