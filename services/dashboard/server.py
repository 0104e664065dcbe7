"""`dcmg dashboard`: a live web page of a running grid, served on 127.0.0.1:8050 by default.

Part of the control side: a zenoh *client* of the launcher's router (as `dcmg monitor`) that
subscribes only to what instruments and services publish - `telemetry` (readings and
status contacts), `status/**`, `config/*`, `ack/*`, `faults/set`, `permit` and the
liveliness tokens `alive/**` - and queries `config/*` once at start (the configs in force
when it joins a running system).  Never `truth`, never `events` (docs/protocol.md, "The
observation boundary").  Every sample is decoded with services.protocol.decode; a
malformed one is counted (`malformed`, `malformed.<key>`) and dropped, one with impossible
content (a telemetry of the wrong length, a config for DG 9 of 4) is counted as
`rejected.<key>` and dropped; the service goes on.

HTTP (standard library only: http.server.ThreadingHTTPServer):

* ``/`` the page (static/index.html, dashboard.js, dashboard.css: hand-written, shipped with
  the package, nothing from a CDN);
* ``/api/grid`` JSON: the DG names and ratings, the lines as edges of the physical graph,
  V_ref and the +-5 % band (state.grid_doc);
* ``/api/state`` JSON: one frame (below), for scripts;
* ``/api/stream`` Server-Sent Events: one JSON frame about every 0.1 s (state.GridView.frame):
  the telemetry points since the client's previous frame, the state per DG, per line, the
  communication links, the epochs and the log.  A new client's first frame carries the
  whole history kept (up to state.MAX_POINTS points).

Thread model:

* zenoh callback threads (subscribers, liveliness, the config query's replies) decode the
  sample and update the one `GridView` under `Dashboard.lock`; nothing else happens
  there: no I/O, no JSON, no client queue - a slow page can never hold up zenoh;
* the main thread (Service.run, every `--every` = 0.1 s) takes the lock, builds one frame
  for the oldest cursor of the connected clients, releases it, encodes each client's part
  as JSON and offers it to that client's bounded queue (`put_nowait`); a client whose
  queue is full (it does not read) is dropped - never waited for;
* HTTP threads (one per connection, ThreadingHTTPServer, daemon threads) serve the static
  files and the JSON (the state read under the lock), and each ``/api/stream`` thread
  writes its queue's frames to its socket (a write timeout of `SEND_TIMEOUT`); a
  disconnected or dropped client ends its own thread only.
"""

from __future__ import annotations

import ipaddress
import json
import mimetypes
import queue
import socket
import sys
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources

from .. import protocol as P
from ..faults import FaultSet
from ..options import DashboardOptions
from ..runtime import Service, log, service_cli
from .state import GridView, grid_doc

ROLE = "dashboard"
DEFAULT_LISTEN = "127.0.0.1:8050"
QUEUE_FRAMES = 20  # frames a client may lag behind (2 s at 10 Hz) before it is dropped
SEND_TIMEOUT = 5.0  # [s] a blocked write to a client's socket: the client is dropped
KEEPALIVE_S = 5.0  # [s] an SSE comment when no frame came (detects a gone client)
STATIC = ("index.html", "dashboard.js", "dashboard.css")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}


def parse_listen(text: str, flag: str = "--listen") -> tuple[str, int]:
    """HOST:PORT -> (host, port); IPv6 in brackets ([::1]:8050).  ValueError naming `flag`
    and the value."""
    s = str(text).strip()
    bad = f"{flag} {text!r}: expected HOST:PORT, e.g. {DEFAULT_LISTEN}"
    if s.startswith("["):
        host, sep, port = s[1:].partition("]:")
        if not sep:
            raise ValueError(bad)
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"{bad} ({host!r} is not an IPv6 address)") from None
    else:
        host, sep, port = s.rpartition(":")
        if not sep or not host or ":" in host:
            raise ValueError(bad)
        ok = all(c.isalnum() or c in "-._" for c in host)
        if not ok:
            raise ValueError(f"{bad} (bad host {host!r})")
    if not port.isdigit():
        raise ValueError(f"{bad} (port {port!r} is not a number)")
    p = int(port)
    if not 0 <= p <= 65535:
        raise ValueError(f"{bad} (port {p} outside 0..65535)")
    return host, p


def static_bytes(name: str) -> bytes:
    """A file of the package's static/ directory (importlib.resources: works from a wheel)."""
    return resources.files(__package__).joinpath("static", name).read_bytes()


# ---------------------------------------------------------------- clients of /api/stream
class Client:
    """One /api/stream connection: its bounded queue of encoded frames and its cursors."""

    def __init__(self, n: int, maxsize: int = QUEUE_FRAMES):
        self.n = n
        self.q: queue.Queue = queue.Queue(maxsize=maxsize)
        self.since_pt = 0
        self.since_log = 0
        self.dropped = False
        self.closed = False


class Hub:
    """The connected stream clients.  `offer` never blocks: a full queue drops the client."""

    def __init__(self, maxsize: int = QUEUE_FRAMES):
        self.maxsize = maxsize
        self.lock = threading.Lock()
        self.clients: list[Client] = []
        self.n = 0
        self.dropped = 0
        self.served = 0

    def add(self) -> Client:
        with self.lock:
            self.n += 1
            c = Client(self.n, self.maxsize)
            self.clients.append(c)
            self.served += 1
            return c

    def remove(self, c: Client) -> None:
        with self.lock:
            c.closed = True
            if c in self.clients:
                self.clients.remove(c)

    def live(self) -> list[Client]:
        with self.lock:
            return [c for c in self.clients if not c.dropped and not c.closed]

    def offer(self, c: Client, data: bytes) -> bool:
        """Queue `data` for client `c`; drop the client (False) if its queue is full."""
        try:
            c.q.put_nowait(data)
            return True
        except queue.Full:
            with self.lock:
                if not c.dropped:
                    c.dropped = True
                    self.dropped += 1
            return False

    def close_all(self) -> None:
        with self.lock:
            for c in self.clients:
                c.closed = True
            self.clients.clear()


def client_part(frame: dict, c: Client) -> dict:
    """Client `c`'s frame from one built for the oldest cursor: its new points and log
    entries only (points have consecutive seqs ending at frame['pts']['seq'])."""
    pts = frame["pts"]
    n_new = max(0, pts["seq"] - c.since_pt)
    out = dict(frame)
    if n_new < len(pts["t"]):
        cut = len(pts["t"]) - n_new
        out["pts"] = {"seq": pts["seq"], "t": pts["t"][cut:], "V": pts["V"][cut:], "s": pts["s"][cut:]}
    out["log"] = [e for e in frame["log"] if e["seq"] > c.since_log]
    return out


def encode_event(obj) -> bytes:
    """One SSE event: ``data: <json>\\n\\n`` (no NaN: the frame holds None instead)."""
    return b"data: " + json.dumps(obj, separators=(",", ":"), allow_nan=False).encode() + b"\n\n"


# ---------------------------------------------------------------- HTTP
class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    dashboard: "Dashboard"

    def handle_error(self, request, client_address):  # a client that went away: not a crash
        e = sys.exc_info()[1]
        self.dashboard.count("http_errors")
        if not isinstance(e, (ConnectionError, socket.timeout, TimeoutError)):
            log(ROLE, f"http: {type(e).__name__}: {e}", "warning")


class Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "dcmg-dashboard"

    def log_message(self, fmt, *args):  # the access log at debug level only
        log(ROLE, "http " + (fmt % args), "debug")

    def _send(self, code: int, body: bytes, ctype: str) -> None:
        self.send_response(code)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, obj) -> None:
        self._send(200, json.dumps(obj, separators=(",", ":"), allow_nan=False).encode(),
                   "application/json")

    def do_HEAD(self):
        self.do_GET()

    def do_GET(self):
        d = self.server.dashboard
        path = self.path.split("?", 1)[0]
        if path in ("/", "/index.html"):
            path = "/static/index.html"
        if path.startswith("/static/") and path[len("/static/"):] in STATIC:
            name = path[len("/static/"):]
            ext = name[name.rfind("."):]
            self._send(200, static_bytes(name), _TYPES.get(ext) or mimetypes.guess_type(name)[0]
                       or "application/octet-stream")
        elif path == "/api/grid":
            self._json(d.grid_json)
        elif path == "/api/state":
            self._json(d.snapshot())
        elif path == "/api/health":
            self._json(d.health())
        elif path == "/api/stream":
            self._stream(d)
        else:
            self._send(404, b"not found\n", "text/plain; charset=utf-8")

    def _stream(self, d: "Dashboard") -> None:
        self.connection.settimeout(SEND_TIMEOUT)  # a write blocked this long: the client is gone
        self.send_response(200)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Accel-Buffering", "no")
        self.end_headers()
        if self.command == "HEAD":
            return
        c = d.hub.add()
        try:
            self.wfile.write(b"retry: 1000\n\n")
            self.wfile.flush()
            while not c.dropped and not c.closed and not d.stop.is_set():
                try:
                    data = c.q.get(timeout=KEEPALIVE_S)
                except queue.Empty:
                    data = b": keepalive\n\n"
                self.wfile.write(data)
                self.wfile.flush()
        except (ConnectionError, socket.timeout, TimeoutError, OSError):
            d.count("clients_gone")
        finally:
            d.hub.remove(c)
            self.close_connection = True


# ---------------------------------------------------------------- the service
class Dashboard(Service):
    role = ROLE

    def __init__(self, grid, opts: DashboardOptions | None = None):
        opts = DashboardOptions() if opts is None else opts
        super().__init__(grid.name, None, connect=opts.connect, status_period=opts.every)
        self.opts = opts
        self.grid = grid
        self.lock = threading.Lock()
        self.view = GridView(grid)
        self.counters = self.view.counters  # Service.counters: one Counter, under self.lock
        self.grid_json = grid_doc(grid)
        self.hub = Hub()
        self.httpd: _Server | None = None
        self._http_thread: threading.Thread | None = None
        self._subs: list = []

    # ------------------------------------------------------------ HTTP side
    def bind(self) -> tuple[str, int]:
        """Bind the HTTP server on --listen (OSError: in use, not permitted, ...); the
        (host, port) it listens on (port 0: the one the kernel gave)."""
        host, port = parse_listen(self.opts.listen)
        cls = _Server
        if ":" in host:
            cls = type("_Server6", (_Server,), {"address_family": socket.AF_INET6})
        self.httpd = cls((host, port), Handler)
        self.httpd.dashboard = self
        return host, self.httpd.server_address[1]

    def serve(self) -> None:
        """Start the HTTP thread (bind() first)."""
        if self.httpd is None:
            self.bind()
        self._http_thread = threading.Thread(target=self.httpd.serve_forever, kwargs={"poll_interval": 0.2},
                                             name="http", daemon=True)
        self._http_thread.start()

    def count(self, name: str, n: int = 1) -> None:
        with self.lock:
            self.counters[name] += n

    def snapshot(self) -> dict:
        with self.lock:
            return self.view.frame()

    def health(self) -> dict:
        with self.lock:
            counters = dict(self.counters)
            samples = self.view.pt_seq
        return {"ok": True, "samples": samples, "counters": counters, "clients": len(self.hub.live()),
                "clients_dropped": self.hub.dropped, "clients_served": self.hub.served}

    def broadcast(self) -> int:
        """One frame to every live stream client (the main thread; see the thread model).
        Returns the number of clients served."""
        clients = self.hub.live()
        if not clients:
            return 0
        with self.lock:
            frame = self.view.frame(since_pt=min(c.since_pt for c in clients),
                                    since_log=min(c.since_log for c in clients))
        frame["clients"] = len(clients)
        n = 0
        for c in clients:
            part = client_part(frame, c)
            if self.hub.offer(c, encode_event(part)):
                c.since_pt, c.since_log = frame["pts"]["seq"], frame["log_seq"]
                n += 1
            else:
                log(ROLE, f"stream client {c.n} dropped: {self.hub.maxsize} frames not read")
        return n

    # ------------------------------------------------------------ zenoh side
    def open(self):
        import zenoh

        from ..zsession import client_config

        zenoh.try_init_log_from_env()
        self.session = zenoh.open(client_config(self.connect))
        self._io_thread = threading.Thread(target=self._io_loop, name="io", daemon=True)
        self._io_thread.start()
        return self.session

    def decoder(self, cat: str, typ: type, handler):
        """The zenoh callback of a subscription: decode (protocol.decode), count malformed
        samples and impossible content, update the view under the lock.  Never raises."""
        lock, counters = self.lock, self.counters

        def cb(sample):
            try:
                msg = P.decode(sample.payload.to_bytes(), typ)
            except Exception:  # noqa: BLE001 - ProtocolError, or a payload that is not bytes
                with lock:
                    counters["malformed"] += 1
                    counters[f"malformed.{cat}"] += 1
                return
            try:
                with lock:
                    handler(msg, sample)
            except Exception as e:  # noqa: BLE001 - a bad message must not kill the service
                with lock:
                    counters["handler_errors"] += 1
                    counters[f"rejected.{cat}"] += 1
                    n = counters["handler_errors"]
                if n <= 5:
                    log(ROLE, f"{cat}: {type(e).__name__}: {e}")

        return cb

    def subscribe(self, key: str, typ: type, handler, raw: bool = False):
        cat = key.split("/")[2] if key.count("/") >= 2 else key
        sub = self.session.declare_subscriber(key, self.decoder(cat, typ, handler))
        self._subs.append(sub)
        return sub

    def _key_dg(self, sample) -> int | None:
        try:
            return P.Keys.last_index(str(sample.key_expr))
        except (P.ProtocolError, AttributeError):
            return None

    def on_alive_sample(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        token = key.split("/alive/", 1)[1] if "/alive/" in key else None
        if not token:
            self.count("malformed.alive")
            return
        with self.lock:
            self.view.on_alive(token, sample.kind == zenoh.SampleKind.PUT)

    def query_configs(self) -> None:
        """The configs in force when joining (the manager's queryable on config/*)."""
        cb = self.decoder("config", P.Config, lambda m, s: self.view.on_config(m, self._key_dg(s), fresh=False))
        try:
            for reply in self.session.get(f"{self.keys.base}/config/*", timeout=3.0):
                if reply.ok is not None:
                    cb(reply.ok)
        except Exception as e:  # noqa: BLE001 - no manager yet: the configs come when published
            log(ROLE, f"config query: {type(e).__name__}: {e}", "debug")

    def setup(self):
        k = self.keys
        v = self.view
        self.subscribe(k.telemetry, P.Telemetry, lambda m, s: v.on_telemetry(m))
        self.subscribe(f"{k.base}/status/**", P.Status, lambda m, s: v.on_status(m))
        self.subscribe(f"{k.base}/config/*", P.Config, lambda m, s: v.on_config(m, self._key_dg(s)))
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, lambda m, s: v.on_ack(m))
        self.subscribe(k.faults("set"), FaultSet, lambda m, s: v.on_faults(m))
        self.subscribe(k.permit, P.Permit, lambda m, s: v.on_permit(m))
        self._subs.append(self.session.liveliness().declare_subscriber(
            k.alive("**"), self.on_alive_sample, history=True))
        self.defer(self.query_configs)
        if self._http_thread is None:
            self.serve()
        host, port = self.httpd.server_address[:2]
        log(ROLE, f"serving http://{host if ':' not in host else '[' + host + ']'}:{port}/ "
                  f"(grid {self.grid.name}, zenoh {self.connect or 'default router'})")

    def on_control(self, msg, sample) -> None:
        """A 'stop' of the launcher ends the run, not the page: it stays up with the last
        state (SIGINT/SIGTERM stop it; `dcmg up --dashboard` stops it with the others)."""
        if msg.cmd == "stop":
            self.view.on_stop()

    def loop_once(self):
        self.broadcast()

    def finish(self):
        self.hub.close_all()
        if self.httpd is not None:
            self.httpd.shutdown()
            self.httpd.server_close()


def run(opts: DashboardOptions) -> int:
    """Run with its options (`dcmg dashboard` calls this): 2 on a bad --listen or a port
    that cannot be bound, else the service's exit code."""
    try:
        parse_listen(opts.listen)
    except ValueError as e:
        print(f"dcmg dashboard: error: {e}", file=sys.stderr)
        return 2
    sc = opts.scenario.load()
    d = Dashboard(sc.grid, opts)
    try:
        d.bind()
    except OSError as e:
        print(f"dcmg dashboard: error: cannot listen on {opts.listen}: {e}", file=sys.stderr)
        return 2
    return d.run()


add_parser, main = service_cli(ROLE, "live web page of a running system (default http://127.0.0.1:8050/)",
                               __doc__, DashboardOptions, run)
