"""Several hosts on one machine: the compose deployment (docker/compose.yaml) emulated with
Linux network namespaces (docs/deploy.md, "Several hosts on one machine").

Every service runs in its own network namespace ("host") with its own address on a private
bridge; the bridge itself lives in a namespace of its own, so the root namespace's
interfaces are never touched.  Only the addresses of this private subnet (and each
namespace's own loopback) are ever used::

    with Lab() as lab:                                  # bridge namespace dcmg<pid>x<n>-br
        h = lab.add_host("router", "10.231.0.1")        # namespace dcmg<pid>x<n>-router, eth0
        p = lab.popen("router", [python, "-m", "services.router", ...], env, log_path)
    # leaving the block: every process started here is stopped (SIGTERM, then SIGKILL),
    # whatever is left in the namespaces is killed, the namespaces (and their veths) deleted

:class:`Deployment` takes the services of docker/compose.yaml as they are: the command of
each (``dcmg <sub> ...`` run as ``python -m services.<sub> ...`` in the service's namespace),
its environment, and its mounts, materialised under ``<workdir>/hosts/<service>/`` (each
container path ``/x/y`` becomes ``<root>/x/y``): the certificates made by
docker/make-certs.sh (the router's with ``DCMG_ROUTER_SANS=IP:<router address>``), the
config keys, and the Zenoh files written by ``python -m services.security write-configs
--certs-dir <root>/run/dcmg/tls --connect tls/<router>:7447``, i.e. the deployed files with
only the certificate paths and the endpoint changed.  ``DCMG_ROUTER`` is set to
``tls/<router address>:7447``, the variable compose itself uses for a second host.

Root (CAP_NET_ADMIN, CAP_SYS_ADMIN) and iproute2 are needed: :func:`available` says
whether namespaces can be made here.
"""

from __future__ import annotations

import itertools
import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
MAKE_CERTS = DOCKER / "make-certs.sh"
SUBNET = "10.231.0"  # the private bridge: 10.231.0.0/24, inside namespaces only
PORT = 7447
# compose service -> its address on the bridge (the router first)
ADDRESSES = {"router": 1, "manager": 2, "plant": 3, "recorder": 4, "launcher": 5, "rogue": 66,
             "controller-0": 10, "controller-1": 11, "controller-2": 12, "controller-3": 13}
# `dcmg up` child name <-> compose service
CHILD_SERVICE = {"recorder": "recorder", "manager": "manager", "plant": "plant",
                 **{f"controller/{i}": f"controller-{i}" for i in range(16)}}
_counter = itertools.count()


class NetnsError(RuntimeError):
    """A namespace, link or address could not be made (the command and its stderr)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and r.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: exit {r.returncode}: {r.stderr.strip()}")
    return r


def available() -> tuple[bool, str]:
    """(True, "") when network namespaces can be made here, else (False, why)."""
    if sys.platform != "linux":
        return False, f"network namespaces are Linux only (platform {sys.platform})"
    if shutil.which("ip") is None:
        return False, "iproute2's `ip` is not installed"
    name = f"dcmgprobe{os.getpid()}x{next(_counter)}"
    try:
        r = _ip("netns", "add", name, check=False)
        if r.returncode != 0:
            return False, f"`ip netns add` is not permitted here: {r.stderr.strip()} (needs root / CAP_SYS_ADMIN)"
        r = _ip("-n", name, "link", "add", "probe0", "type", "veth", "peer", "name", "probe1", check=False)
        if r.returncode != 0:
            return False, f"veth pairs cannot be made: {r.stderr.strip()}"
        return True, ""
    finally:
        _ip("netns", "del", name, check=False)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale() -> list[str]:
    """Delete the namespaces that earlier runs of this helper left behind (names
    dcmg<pid>x<n>-*, dcmgprobe<pid>x<n>, whose process <pid> is gone: a run killed outright)."""
    r = _ip("netns", "list", check=False)
    gone = []
    for line in r.stdout.splitlines():
        name = line.split()[0] if line.split() else ""
        m = re.fullmatch(r"dcmg(?:probe)?(\d+)x\d+(-[\w-]+)?", name)
        if m and not _alive(int(m.group(1))):
            _kill_netns_pids(name)
            _ip("netns", "del", name, check=False)
            gone.append(name)
    return gone


def _kill_netns_pids(ns: str) -> list[int]:
    from .conftest import kill_pids

    r = _ip("netns", "pids", ns, check=False)
    return kill_pids(int(p) for p in r.stdout.split() if p.isdigit())


class Lab:
    """A private bridge and hosts on it, each a network namespace (see the module docstring)."""

    def __init__(self, subnet: str = SUBNET):
        self.prefix = f"dcmg{os.getpid()}x{next(_counter)}"
        self.subnet = subnet
        self.bridge = f"{self.prefix}-br"
        self.hosts: dict[str, tuple[str, str]] = {}  # name -> (namespace, address)
        self.procs: list[tuple[str, subprocess.Popen]] = []
        self.namespaces: list[str] = []
        self.leftovers: list[int] = []  # pids found in the namespaces at close (should be none)

    def __enter__(self) -> "Lab":
        try:
            self._netns(self.bridge)
            _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
            _ip("-n", self.bridge, "link", "set", "br0", "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _netns(self, name: str) -> None:
        _ip("netns", "add", name)
        self.namespaces.append(name)
        _ip("-n", name, "link", "set", "lo", "up")

    def ns(self, host: str) -> str:
        return self.hosts[host][0]

    def address(self, host: str) -> str:
        return self.hosts[host][1]

    def add_host(self, name: str, address: str | None = None) -> str:
        """A namespace with eth0 = `address`/24 on the bridge (default SUBNET.<ADDRESSES[name]>)."""
        if name in self.hosts:
            raise NetnsError(f"host {name!r} exists")
        address = address or f"{self.subnet}.{ADDRESSES[name]}"
        ns = f"{self.prefix}-{name}"
        self._netns(ns)
        port = f"p{len(self.hosts)}"  # its end on the bridge (a name inside the bridge's namespace)
        _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", port, "netns", self.bridge)
        _ip("-n", self.bridge, "link", "set", port, "master", "br0")
        _ip("-n", self.bridge, "link", "set", port, "up")
        _ip("-n", ns, "addr", "add", f"{address}/24", "dev", "eth0")
        _ip("-n", ns, "link", "set", "eth0", "up")
        self.hosts[name] = (ns, address)
        return ns

    def argv(self, host: str, argv: list[str]) -> list[str]:
        """`argv` run in `host`'s namespace (ip netns exec execs it: same pid)."""
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def popen(self, host: str, argv: list[str], env: dict, log_path: Path, **kw) -> subprocess.Popen:
        """Start `argv` in `host`'s namespace, output to `log_path`; stopped at close."""
        log = open(log_path, "ab")
        try:
            p = subprocess.Popen(self.argv(host, argv), env=env, stdout=log, stderr=subprocess.STDOUT,
                                 start_new_session=True, cwd=str(ROOT), **kw)
        finally:
            log.close()
        self.procs.append((host, p))
        return p

    def run(self, host: str, argv: list[str], env: dict, timeout: float = 60.0) -> subprocess.CompletedProcess:
        return subprocess.run(self.argv(host, argv), env=env, capture_output=True, text=True,
                              timeout=timeout, cwd=str(ROOT))

    def stop(self, p: subprocess.Popen, grace: float = 10.0) -> int:
        """SIGTERM, then SIGKILL (the process group) after `grace` seconds; the exit code."""
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(grace)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(p.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    p.kill()
                p.wait(10)
        return p.returncode

    def close(self) -> None:
        """Stop every process started here, kill anything left in the namespaces, delete
        them (their veths go with them).  Safe to call twice; never raises for cleanup."""
        for _, p in reversed(self.procs):
            try:
                self.stop(p, grace=5.0)
            except Exception:  # noqa: BLE001 - clean up the rest regardless
                pass
        self.procs.clear()
        for ns in reversed(self.namespaces):
            self.leftovers += _kill_netns_pids(ns)
            _ip("netns", "del", ns, check=False)
        self.namespaces.clear()

    def remaining(self) -> list[str]:
        """This lab's namespaces still present (none after close)."""
        r = _ip("netns", "list", check=False)
        return [ln.split()[0] for ln in r.stdout.splitlines() if ln.startswith(self.prefix)]


# ---------------------------------------------------------------- the compose deployment
_VAR = re.compile(r"\$\{([A-Z_][A-Z0-9_]*)(?::-([^}]*))?\}")


def interpolate(obj, env: dict):
    """Compose variable interpolation (${VAR}, ${VAR:-default}) with `env`."""
    if isinstance(obj, str):
        def sub(m):
            if env.get(m.group(1)):
                return env[m.group(1)]
            if m.group(2) is None:
                raise ValueError(f"compose: ${{{m.group(1)}}} is not set and has no default")
            return m.group(2)
        return _VAR.sub(sub, obj)
    if isinstance(obj, list):
        return [interpolate(x, env) for x in obj]
    if isinstance(obj, dict):
        return {k: interpolate(v, env) for k, v in obj.items()}
    return obj


def load_compose(env: dict, path: Path = COMPOSE) -> dict:
    """docker/compose.yaml (YAML: anchors and merge keys resolved, the x-* extension fields
    dropped) interpolated with `env` (a variable not in it: its default)."""
    import yaml

    doc = yaml.safe_load(path.read_text())
    if not isinstance(doc, dict):
        raise ValueError(f"{path}: not a YAML mapping")
    return interpolate({k: v for k, v in doc.items() if not str(k).startswith("x-")}, env)


def healthcheck(dockerfile: Path = DOCKER / "Dockerfile") -> list[str]:
    """The image's HEALTHCHECK command (exec form)."""
    text = dockerfile.read_text().replace("\\\n", " ")
    m = re.search(r"^HEALTHCHECK .*?CMD\s+(\[.*?\])\s*$", text, re.M)
    if not m:
        raise ValueError(f"{dockerfile}: no HEALTHCHECK CMD [...]")
    return json.loads(m.group(1))


def make_certs(out: Path, router_sans: str, identities: str | None = None) -> Path:
    """docker/make-certs.sh OUT with DCMG_ROUTER_SANS (and, if given, DCMG_CERT_IDENTITIES)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCMG_")}
    env["DCMG_ROUTER_SANS"] = router_sans
    if identities:
        env["DCMG_CERT_IDENTITIES"] = identities
    r = subprocess.run(["bash", str(MAKE_CERTS), str(out)], env=env, capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        raise RuntimeError(f"make-certs.sh failed ({r.returncode}): {r.stderr}")
    return out


class Service:
    """One compose service materialised on this machine: argv, env, its files under root."""

    def __init__(self, name: str, argv: list[str], env: dict, root: Path, identity: str):
        self.name, self.argv, self.env, self.root, self.identity = name, argv, env, root, identity

    def env_words(self) -> list[str]:
        """`env K=V ...` for a command prefix (dcmg up --wrap): the service's own environment."""
        return ["env", *(f"{k}={v}" for k, v in self.env.items())]


class Deployment:
    """docker/compose.yaml on a :class:`Lab`: each service in its own namespace (see the
    module docstring).  `extra` identities (e.g. the drill's `launcher`) get a host and a
    client configuration of their own, as a service without a command."""

    def __init__(self, lab: Lab, workdir: Path, python: str = sys.executable, extra=("launcher",)):
        self.lab, self.workdir, self.python = lab, Path(workdir), python
        self.router_ip = f"{lab.subnet}.{ADDRESSES['router']}"
        self.endpoint = f"tls/{self.router_ip}:{PORT}"
        self.certs = make_certs(self.workdir / "certs", f"IP:{self.router_ip}")
        self.compose = load_compose({"DCMG_ROUTER": self.endpoint})
        self.services: dict[str, Service] = {}
        self.healthy: set[str] = set()  # services whose health check passed (up)
        self.out = self.workdir / "out"  # the recorder's /data (compose: ../out/compose)
        self.out.mkdir(parents=True, exist_ok=True)
        self.base_env = {k: v for k, v in os.environ.items()
                         if not k.startswith(("DCMG_", "ZENOH_", "RUST_LOG"))}
        for name, svc in self.compose["services"].items():
            self.services[name] = self._materialise(name, svc)
        for ident in extra:
            self.services[ident] = self._materialise(ident, self._client_like(ident))
        for name in self.services:
            lab.add_host(name)

    # -------------------------------------------------------------- materialise
    def _client_like(self, ident: str) -> dict:
        """A service entry for `ident` shaped as the compose clients (its certificate as
        client.pem, the client configuration, RUST_LOG=warn), without a command."""
        return {"environment": {"DCMG_ZENOH_CONFIG": "/etc/dcmg/zenoh/client.json5",
                                "DCMG_ZENOH_CONNECT": self.endpoint, "DCMG_IDENTITY": ident,
                                "RUST_LOG": "warn"},
                "volumes": ["./zenoh:/etc/dcmg/zenoh:ro", "./certs/ca.pem:/run/dcmg/tls/ca.pem:ro",
                            f"./certs/{ident}.pem:/run/dcmg/tls/client.pem:ro",
                            f"./certs/{ident}.key:/run/dcmg/tls/client.key:ro"]}

    def _materialise(self, name: str, svc: dict) -> Service:
        root = self.workdir / "hosts" / name
        mounts: list[tuple[str, str]] = []
        identity = name
        for vol in svc.get("volumes", []):
            host, target = vol.split(":")[:2]
            mounts.append((host, target))
            dst = root / target.lstrip("/")
            if host == "./zenoh":  # the generated files, this host's paths and endpoint
                dst.mkdir(parents=True, exist_ok=True)
                certs_dir = root / "run/dcmg/tls"
                r = subprocess.run([self.python, "-m", "services.security", "write-configs", str(dst),
                                    "--certs-dir", str(certs_dir), "--connect", self.endpoint],
                                   cwd=ROOT, capture_output=True, text=True, timeout=60)
                if r.returncode != 0:
                    raise RuntimeError(f"write-configs for {name}: {r.stderr}")
            elif host.startswith("./certs/"):
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(self.certs / host[len("./certs/"):], dst)
                if target in ("/run/dcmg/tls/client.pem", "/run/dcmg/tls/router.pem"):
                    identity = Path(host).stem
            elif host == "../out/compose":
                dst.parent.mkdir(parents=True, exist_ok=True)
                if not dst.exists():
                    dst.symlink_to(self.out, target_is_directory=True)
            else:
                raise ValueError(f"{name}: mount {vol!r} not known to this emulation")
        targets = sorted({t for _, t in mounts}, key=len, reverse=True)

        def path(v: str) -> str:
            for t in targets:
                if v == t or v.startswith(t.rstrip("/") + "/"):
                    return str(root) + v
            return v

        env = {k: path(str(v)) for k, v in svc.get("environment", {}).items()}
        argv = []
        if "command" in svc:
            cmd = [path(a) for a in svc["command"]]
            argv = [self.python, "-m", f"services.{cmd[0]}", *cmd[1:]]
        return Service(name, argv, env, root, identity)

    # -------------------------------------------------------------- running
    def env(self, name: str) -> dict:
        return {**self.base_env, **self.services[name].env}

    def log(self, name: str) -> Path:
        d = self.workdir / "logs"
        d.mkdir(exist_ok=True)
        return d / f"{name}.log"

    def start(self, name: str) -> subprocess.Popen:
        s = self.services[name]
        if not s.argv:
            raise ValueError(f"{name}: no command (an extra identity)")
        return self.lab.popen(name, s.argv, self.env(name), self.log(name))

    def probe(self, name: str, *extra: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
        """The image's HEALTHCHECK in `name`'s namespace with its environment."""
        hc = healthcheck()
        assert hc[:2] == ["python", "-m"], hc
        return self.lab.run(name, [self.python, *hc[1:], *extra], self.env(name), timeout=timeout)

    def wait_healthy(self, name: str, timeout: float = 90.0, proc: subprocess.Popen | None = None) -> float:
        """Until the health check of `name` passes (compose: service_healthy); seconds taken."""
        t0 = time.monotonic()
        while True:
            r = self.probe(name)
            if r.returncode == 0:
                return time.monotonic() - t0
            if proc is not None and proc.poll() is not None:
                raise RuntimeError(f"{name} exited {proc.returncode}:\n{self.tail(name)}")
            if time.monotonic() - t0 > timeout:
                raise RuntimeError(f"{name} not healthy after {timeout} s: {r.stderr.strip()}\n{self.tail(name)}")
            time.sleep(0.5)

    def tail(self, name: str, n: int = 20) -> str:
        try:
            return "\n".join(self.log(name).read_text(errors="replace").splitlines()[-n:])
        except OSError:
            return ""

    def wrap(self, name: str) -> str:
        """The `dcmg up --wrap` item of compose service `name`'s `dcmg up` child: its
        namespace and its own environment (credentials, keys, identity)."""
        child = next(c for c, s in CHILD_SERVICE.items() if s == name)
        return f"{child}=" + shlex.join(["ip", "netns", "exec", self.lab.ns(name), *self.services[name].env_words()])

    # -------------------------------------------------------------- compose up / down
    def order(self) -> list[str]:
        """The compose services in a start order that honours depends_on."""
        svcs = self.compose["services"]
        done: list[str] = []
        while len(done) < len(svcs):
            ready = [n for n, s in svcs.items() if n not in done
                     and all(d in done for d in s.get("depends_on", {}))]
            if not ready:
                raise ValueError(f"compose: a depends_on cycle among {sorted(set(svcs) - set(done))}")
            done += ready
        return done

    def up(self, timeout: float = 120.0, only=None, procs: dict | None = None) -> dict[str, subprocess.Popen]:
        """`docker compose up [only...]` emulated: each service started once its dependencies
        are started (service_started) or pass the health check (service_healthy); `procs`:
        the services already up (a second call starts the rest)."""
        procs = {} if procs is None else procs
        t_end = time.monotonic() + timeout
        for name in self.order():
            if name in procs or (only is not None and name not in only):
                continue
            for dep, cond in self.compose["services"][name].get("depends_on", {}).items():
                if dep not in procs:
                    raise ValueError(f"{name} depends on {dep}, which is not up")
                if cond.get("condition") == "service_healthy" and dep not in self.healthy:
                    self.wait_healthy(dep, max(1.0, t_end - time.monotonic()), procs.get(dep))
                    self.healthy.add(dep)
            procs[name] = self.start(name)
        return procs

    def wait_recorded(self, n_ticks: int, timeout: float = 20.0) -> list[int]:
        """Until the recorder's flushed parts hold the plant's truth of ticks 0..n_ticks-1 (the
        last batches may still be crossing the router when the plant exits), or `timeout`;
        the ticks recorded so far.  What an operator checks before `docker compose down`."""
        from services.drill_judge import plant_rows
        from services.recorder import load_streams

        t_end = time.monotonic() + timeout
        while True:
            try:
                ticks = sorted({m.tick for m in plant_rows(load_streams(self.out / "streams.parquet"))})
            except (FileNotFoundError, OSError, ValueError):
                ticks = []
            if ticks == list(range(n_ticks)) or time.monotonic() > t_end:
                return ticks
            time.sleep(0.5)

    def down(self, procs: dict[str, subprocess.Popen], grace: float = 20.0) -> dict[str, int]:
        """`docker compose down`: SIGTERM in reverse start order (dependents first, the router
        last); exit codes."""
        rcs = {}
        for name in reversed(self.order()):
            if name in procs:
                rcs[name] = self.lab.stop(procs[name], grace)
        self.healthy.clear()
        return rcs


ROGUE = r'''
"""A rogue host: a session with someone else's valid certificate (a client configuration
file), which asks the manager for the current config of DG `dg` (allowed to that identity),
forges a newer one that names the manager and is tagged with the key it holds, and puts it
on config/<dg> (the ACL must drop it).  Prints a JSON summary."""
import json, sys, time
import msgspec, zenoh
from services import protocol as P, security as S

cfg_file, grid, dg, key_file, epoch = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4], int(sys.argv[5])
K = P.Keys(grid)
s = zenoh.open(zenoh.Config.from_file(cfg_file))
out = {"routers": 0, "design_replies": 0, "config": None}
try:
    t_end = time.monotonic() + 10
    while not list(s.info.routers_zid()) and time.monotonic() < t_end:
        time.sleep(0.05)
    out["routers"] = len(list(s.info.routers_zid()))
    out["design_replies"] = sum(r.ok is not None for r in s.get(K.design, timeout=5.0))
    real = None
    for r in s.get(K.config(dg), timeout=5.0):
        if r.ok is not None:
            real = P.decode(r.ok.payload.to_bytes(), P.Config)
    if real is not None:
        key = S.parse_key(open(key_file).read())
        forged = S.sign(msgspec.structs.replace(real, epoch=epoch, manager="manager", sig=b""), key)
        out["config"] = {"real_epoch": real.epoch, "forged_epoch": epoch,
                         "guard_would_accept": S.ConfigGuard("manager", key=key, dg=dg).accept(forged).ok}
        pub = s.declare_publisher(K.config(dg))
        for _ in range(5):
            pub.put(P.encode(forged))
            time.sleep(0.1)
finally:
    s.close()
print(json.dumps(out))
'''


def drill_argv(dep: "Deployment", drill: str, out: Path, mode: str, *extra: str) -> list[str]:
    """`python -m services.drill DRILL` as the launcher host runs it against the deployment:
    --connect to the router, each child wrapped into its service's namespace and environment."""
    argv = [dep.python, "-m", "services.drill", drill, "--mode", mode, "--out", str(out),
            "--connect", dep.endpoint]
    for child, svc in CHILD_SERVICE.items():
        if svc in dep.compose["services"]:
            argv += ["--wrap", dep.wrap(svc)]
    return [*argv, *extra]


def run_drill(dep: "Deployment", drill: str, out: Path, mode: str = "realtime", *extra: str,
              timeout: float = 240.0) -> tuple[int, float]:
    """Run `drill` from the `launcher` host (identity launcher: faults/set) with the
    deployment's services as its children; (exit code, wall seconds).  The report is in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    p = dep.lab.popen("launcher", drill_argv(dep, drill, out, mode, *extra), dep.env("launcher"),
                      out / "drill.log")
    try:
        rc = p.wait(timeout)
    except subprocess.TimeoutExpired:
        rc = dep.lab.stop(p, 20.0)
    return rc, time.monotonic() - t0
