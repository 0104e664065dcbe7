"""Security of a dcmg deployment: config authenticity and the Zenoh access control.

Two independent layers (docs/deploy.md, "Security"):

1. **Zenoh access control on the routers** (:func:`acl_config`, :func:`router_config`).
   Every process connects as a Zenoh *client* to a router over mutual TLS; the router knows
   who it is by the common name (CN) of its client certificate (``docker/make-certs.sh``)
   and applies a default-deny ACL built from the key layout of :class:`services.protocol.Keys`:
   only ``manager`` may put ``config/*``, ``controller-<i>`` may put only ``cmd/<i>``,
   ``share/<i>``, ``ack/<i>`` and its own status, ``plant`` only ``meas/*``, ``telemetry``,
   ``truth`` and its status, ...  A denied put is dropped at the router: no subscriber sees
   it.  The observation boundary (docs/protocol.md): the ground truth ``truth`` and the
   load events on ``events`` (:func:`truth_keys`) reach only the recorder - the control
   side (:data:`CONTROL_SIDE`: the manager, the monitor, every controller) may not
   subscribe to them, and an explicit egress deny rule keeps the router from forwarding
   them to those identities whatever they subscribe to.

2. **Config authenticity in the controller** (:class:`ConfigGuard`).  Each config carries
   its ``epoch`` and the manager's identity (``manager``) and, when a key is configured, an
   HMAC-SHA256 tag (``sig``).  A controller accepts a config only if it names the expected
   manager, its epoch is newer than the last one accepted, and (with a key) the tag
   verifies.  This holds even where the ACL is absent (one host, peer mode) or bypassed.

Keys (HMAC-SHA256, RFC 2104; hex text in files or environment variables):

* the manager holds a 32-byte *master* key ``K`` (``config-master.key``);
* controller ``i`` holds only ``K_i = HMAC(K, "dcmg-config/controller-<i>")``
  (``config-controller-<i>.key``; :func:`derive_key`, the same derivation as
  ``make-certs.sh`` does with ``openssl dgst -mac HMAC``);
* the manager signs the config for DG ``i`` with ``K_i``, so a controller that knows its own
  key cannot forge a config for any other DG, and a config for DG ``j`` does not verify at
  DG ``i``.
* ``$DCMG_CONFIG_KEY`` (hex) or ``$DCMG_CONFIG_KEY_FILE`` (a file with the hex) give a
  process its key (:func:`load_key`): the manager's master key, a controller's own key.

The tag covers the whole message with its ``sig`` field emptied (:func:`signing_bytes`), so
epoch, DG, gains, peers, activation tick and the manager's name are all authenticated.
The guard is independent of the exact Config Struct: it needs attributes ``epoch`` and
``manager`` (and ``sig``, ``dg`` when used); :meth:`ConfigGuard.check` takes the values.

Known limits: a restarted controller starts with no last epoch, so it would accept a
replayed old config once (the controller should also require ``activation_tick`` in the
future); the HMAC key of a DG is shared by the manager and that DG only (no public-key
signatures: the standard library has none and the allowed packages add none).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import sys
from pathlib import Path
from typing import Any, Iterable, NamedTuple

CONFIG_KEY_ENV = "DCMG_CONFIG_KEY"
CONFIG_KEY_FILE_ENV = "DCMG_CONFIG_KEY_FILE"
KEY_LABEL = "dcmg-config/"  # derive_key: K_i = HMAC(K, KEY_LABEL + identity)
DEFAULT_MANAGER = "manager"
SIG_FIELD = "sig"


def expected_manager(env: dict | None = None) -> str:
    """The managers' identities: $DCMG_MANAGER_ID (a comma list with a standby manager:
    "manager,manager-1"), else "manager" (the certificate CN in docker/)."""
    env = os.environ if env is None else env
    return env.get("DCMG_MANAGER_ID") or DEFAULT_MANAGER


def manager_identity(mid: int = 0) -> str:
    """The identity of manager `mid` (its configs' `manager` field, its certificate CN):
    "manager" for the first, "manager-<mid>" for a standby."""
    if isinstance(mid, bool) or not isinstance(mid, int) or mid < 0:
        raise ValueError(f"manager id = {mid!r}: expected an integer >= 0")
    return DEFAULT_MANAGER if mid == 0 else f"{DEFAULT_MANAGER}-{mid}"


def controller_identity(i: int) -> str:
    """The identity (certificate CN, key label) of the controller of DG index i."""
    if not isinstance(i, int) or i < 0:
        raise ValueError(f"DG index i = {i!r}: expected an integer >= 0")
    return f"controller-{i}"


# ================================================================ config authenticity
def derive_key(master: bytes, identity: str) -> bytes:
    """K_identity = HMAC-SHA256(master, "dcmg-config/" + identity) (32 bytes)."""
    if len(master) < 16:
        raise ValueError(f"config master key: {len(master)} bytes, need at least 16")
    return hmac.new(master, (KEY_LABEL + identity).encode(), hashlib.sha256).digest()


def parse_key(text: str, what: str = "config key") -> bytes:
    """A key written as hex (whitespace ignored); at least 16 bytes."""
    s = "".join(text.split())
    try:
        key = bytes.fromhex(s)
    except ValueError:
        raise ValueError(f"{what}: not hexadecimal ({len(s)} characters)") from None
    if len(key) < 16:
        raise ValueError(f"{what}: {len(key)} bytes, need at least 16 (32 recommended)")
    return key


def load_key(env: dict | None = None) -> bytes | None:
    """The key from $DCMG_CONFIG_KEY (hex) or $DCMG_CONFIG_KEY_FILE, else None."""
    env = os.environ if env is None else env
    if env.get(CONFIG_KEY_ENV):
        return parse_key(env[CONFIG_KEY_ENV], f"${CONFIG_KEY_ENV}")
    path = env.get(CONFIG_KEY_FILE_ENV)
    if path:
        p = Path(path)
        if not p.is_file():
            raise ValueError(f"${CONFIG_KEY_FILE_ENV} = {path}: no such file")
        return parse_key(p.read_text(), f"${CONFIG_KEY_FILE_ENV} = {path}")
    return None


def _get(msg: Any, name: str, default=None):
    if isinstance(msg, dict):
        return msg.get(name, default)
    return getattr(msg, name, default)


def signing_bytes(msg: Any, field: str = SIG_FIELD) -> bytes:
    """The bytes a config tag covers: the MessagePack of `msg` with its `field` emptied.

    msgspec Structs are encoded as they go on the wire (field order fixed by the Struct);
    dicts are encoded with sorted keys."""
    import msgspec

    if isinstance(msg, msgspec.Struct):
        if field in msg.__struct_fields__:
            msg = msgspec.structs.replace(msg, **{field: b""})
        return msgspec.msgpack.encode(msg)
    if isinstance(msg, dict):
        body = {k: v for k, v in msg.items() if k != field}
        return msgspec.msgpack.Encoder(order="sorted").encode(body)
    raise TypeError(f"signing_bytes: a msgspec Struct or a dict, not {type(msg).__name__}")


def tag(msg: Any, key: bytes, field: str = SIG_FIELD) -> bytes:
    """HMAC-SHA256(key, signing_bytes(msg)) (32 bytes)."""
    return hmac.new(key, signing_bytes(msg, field), hashlib.sha256).digest()


def sign(msg: Any, key: bytes, field: str = SIG_FIELD):
    """A copy of `msg` with `field` = its tag (msgspec Struct with a `sig: bytes` field, or dict)."""
    import msgspec

    t = tag(msg, key, field)
    if isinstance(msg, msgspec.Struct):
        if field not in msg.__struct_fields__:
            raise TypeError(f"sign: {type(msg).__name__} has no field {field!r} for the tag")
        return msgspec.structs.replace(msg, **{field: t})
    if isinstance(msg, dict):
        return {**msg, field: t}
    raise TypeError(f"sign: a msgspec Struct or a dict, not {type(msg).__name__}")


class Verdict(NamedTuple):
    ok: bool
    reason: str


class ConfigGuard:
    """The controller's check of each incoming config (see the module docstring).

    ``ConfigGuard(expected_manager="manager", key=K_i, dg=i).accept(msg) -> (ok, reason)``

    * ``manager`` must be `expected_manager` (one of them, a comma list with a standby:
      "manager,manager-1"; absent or different -> rejected);
    * ``term`` (the issuing manager's term, services/manager/lease.py) must not be older than
      the newest term accepted (a config of a term that lost the lease is refused: "term");
    * within a term, ``epoch`` must be an integer greater than the last accepted epoch (>=
      `min_epoch` for the first one); a repeat of the accepted epoch is rejected as a
      duplicate (same content) or as conflicting (different content); a newer term's first
      config is taken whatever its epoch;
    * with `key`, ``sig`` must be HMAC-SHA256(key, signing_bytes(msg)) (compare_digest);
      without a key, a config that carries a tag is accepted only if `require_signature`
      is False (default when no key: identity and epoch only);
    * with `dg`, the config must be addressed to that DG index.

    The guard's state changes only on acceptance.  `rejected` counts rejections by kind
    (identity, stale, duplicate, conflict, signature, dg, malformed) for status reports.
    """

    KINDS = ("identity", "stale", "duplicate", "conflict", "signature", "dg", "malformed", "term")

    def __init__(self, expected_manager: str = DEFAULT_MANAGER, key: bytes | None = None, *,
                 dg: int | None = None, min_epoch: int = 0, require_signature: bool | None = None,
                 field: str = SIG_FIELD):
        if not expected_manager or not isinstance(expected_manager, str):
            raise ValueError(f"expected_manager = {expected_manager!r}: a non-empty identity")
        if key is not None and len(key) < 16:
            raise ValueError(f"config key: {len(key)} bytes, need at least 16")
        self.expected_manager = expected_manager
        self.managers = frozenset(m.strip() for m in expected_manager.split(",") if m.strip())
        self.key = key
        self.dg = dg
        self.min_epoch = int(min_epoch)
        self.require_signature = (key is not None) if require_signature is None else require_signature
        if self.require_signature and key is None:
            raise ValueError("require_signature=True needs a key")
        self.field = field
        self.epoch: int | None = None  # last accepted
        self.term: int | None = None  # of the last accepted
        self._digest: bytes | None = None
        self.accepted = 0
        self.rejected = {k: 0 for k in self.KINDS}

    def _no(self, kind: str, reason: str) -> Verdict:
        self.rejected[kind] += 1
        return Verdict(False, reason)

    def accept(self, msg: Any) -> Verdict:
        """Check a config message (a Struct or dict with epoch, manager[, sig, dg])."""
        try:
            body = signing_bytes(msg, self.field)
        except TypeError as e:
            return self._no("malformed", str(e))
        return self.check(_get(msg, "epoch"), _get(msg, "manager"), _get(msg, self.field),
                          body=body, dg=_get(msg, "dg"), term=_get(msg, "term"))

    def check(self, epoch: Any, manager: Any, sig: bytes | None = None, *,
              body: bytes | None = None, dg: Any = None, term: Any = None) -> Verdict:
        """The same check from the values (`body`: the bytes the tag covers)."""
        if manager is None or manager == "":
            return self._no("identity", "config carries no manager identity "
                                        f"(expected manager = {self.expected_manager!r})")
        if manager not in self.managers:
            return self._no("identity", f"config from manager = {manager!r}, expected "
                                        f"{self.expected_manager!r}")
        if isinstance(epoch, bool) or not isinstance(epoch, int):
            return self._no("malformed", f"config epoch = {epoch!r}: not an integer")
        term = 0 if term is None else term
        if isinstance(term, bool) or not isinstance(term, int) or term < 0:
            return self._no("malformed", f"config term = {term!r}: not an integer >= 0")
        if self.dg is not None and dg != self.dg:
            return self._no("dg", f"config for dg = {dg!r}, this controller is dg {self.dg}")
        if self.key is not None or (sig and self.require_signature):
            if not sig:
                return self._no("signature", f"config epoch {epoch} carries no signature "
                                             f"({self.field!r} empty) but a key is configured")
            if body is None:
                return self._no("malformed", "signature check needs the signed bytes (body)")
            want = hmac.new(self.key, body, hashlib.sha256).digest()
            if not hmac.compare_digest(bytes(sig), want):
                return self._no("signature", f"config epoch {epoch} from {manager!r}: "
                                             "signature does not verify with this controller's key")
        elif self.require_signature:
            return self._no("signature", f"config epoch {epoch} is unsigned, a signature is required")
        digest = hashlib.sha256(body).digest() if body is not None else None
        if self.term is not None and term < self.term:
            return self._no("term", f"config epoch {epoch} of term {term} from {manager!r}: older than "
                                    f"the term in force {self.term} (that manager lost the lease)")
        if self.epoch is None or term > self.term:
            if self.epoch is None and epoch < self.min_epoch:
                return self._no("stale", f"config epoch {epoch} < minimum {self.min_epoch}")
        elif epoch == self.epoch:
            if digest is not None and digest == self._digest:
                return self._no("duplicate", f"config epoch {epoch}: duplicate of the accepted one")
            return self._no("conflict", f"config epoch {epoch}: differs from the config "
                                        "already accepted at this epoch")
        elif epoch < self.epoch:
            return self._no("stale", f"stale config epoch {epoch} <= last accepted {self.epoch}")
        self.epoch, self.term = epoch, term
        self._digest = digest
        self.accepted += 1
        return Verdict(True, f"accepted config epoch {epoch} (term {term}) from {manager!r}")


# ================================================================ Zenoh access control
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]
SERVICE_ROLES = ("manager", "plant", "recorder", "monitor", "launcher")
CONTROL_SIDE = ("manager", "monitor")  # + controller-<i>: what only instruments may inform


def truth_keys(grid: str) -> list[str]:
    """The keys that carry ground truth (docs/protocol.md, "The observation boundary"):
    `truth` (noiseless states, ZIP loads, events) and `events` (load, line and DG events sent
    to the plant: a load event announces what no instrument measures)."""
    K = _keys(grid)
    return [K.truth, K.events]


def control_side(n_dg: int) -> list[str]:
    """The identities that may read only what an instrument gives."""
    return [*CONTROL_SIDE, *(controller_identity(i) for i in range(n_dg))]


def _keys(grid: str):
    from services.protocol import Keys

    return Keys(grid)


def grants(grid: str, n_dg: int) -> dict[str, dict[str, list[str]]]:
    """identity -> {zenoh message type -> key expressions} that identity may send (ingress).

    The key layout is services.protocol.Keys (docs/protocol.md)."""
    if not isinstance(n_dg, int) or n_dg < 1:
        raise ValueError(f"n_dg = {n_dg!r}: the number of DGs must be an integer >= 1")
    K = _keys(grid)
    star = "*"
    alive_all = K.alive("**")
    common = {  # every service: read the design, watch liveliness, obey ctl, see faults
        "query": [K.design, K.faults("state")],  # faults/state: the fault set in force (a drill)
        "declare_liveliness_subscriber": [alive_all],
        "liveliness_query": [alive_all],
        "declare_subscriber": [K.ctl, K.faults()],
    }

    def role(extra: dict[str, list[str]]) -> dict[str, list[str]]:
        out = {m: list(v) for m, v in common.items()}
        for m, v in extra.items():
            out.setdefault(m, [])
            out[m] += [k for k in v if k not in out[m]]
        return out

    g: dict[str, dict[str, list[str]]] = {}
    g["manager"] = role({  # (its lease on manager/state: a standby follows it, services/manager/lease.py)
        "put": [K.config(star), K.events, K.permit, K.status("manager"), K.manager_state],
        "declare_queryable": [K.config(star), K.design],
        "reply": [K.config(star), K.design],
        "declare_subscriber": [K.telemetry, K.ack(star), K.status("**"), K.manager_state, K.local(star)],
        "query": [K.local(star)],  # the DGs' own local stages (--local-stages dg)
        "liveliness_token": [K.alive("manager")],
    })
    g["plant"] = role({
        "put": [K.meas(star), K.telemetry, K.truth, K.status("plant")],
        "declare_subscriber": [K.cmd(star), K.events, K.config(star), K.ack(star), K.permit],
        "liveliness_token": [K.alive("plant")],
    })
    g["recorder"] = role({  # every stream, the ground truth included
        "put": [K.status("recorder")],
        "declare_subscriber": [K.all],
        "liveliness_token": [K.alive("recorder")],
    })
    g["monitor"] = role({  # the control side's view: readings, commands, configs, status
        "put": [K.status("monitor")],
        "declare_subscriber": [K.telemetry, K.status("**"), K.meas(star), K.cmd(star),
                               K.share(star), K.config(star), K.ack(star), K.permit],
        "liveliness_token": [K.alive("monitor")],
    })
    g["launcher"] = role({  # `dcmg up --connect` / `dcmg drill --connect` (docs/deploy.md)
        "put": [K.ctl, K.events, K.faults(), K.status("launcher")],
        "declare_queryable": [K.faults("state")],  # the drill answers a (re)started controller
        "reply": [K.faults("state")],
        "declare_subscriber": [K.status("**"), K.ack(star), K.telemetry],
        "liveliness_token": [K.alive("launcher")],
    })
    for i in range(n_dg):
        g[controller_identity(i)] = role({
            "put": [K.cmd(i), K.share(i), K.ack(i), K.log(i), K.status("controller", i), K.local(i)],
            "declare_subscriber": [K.meas(i), K.share(star), K.config(i)],
            "query": [K.config(i)],
            "declare_queryable": [K.local(i)],  # its own local stage (--local-stages dg)
            "reply": [K.local(i)],
            "liveliness_token": [K.alive("controller", i)],
        })
    return g


def acl_config(grid: str, n_dg: int, *, routers: Iterable[str] = ("router",),
               attribute: str = "cert_common_names") -> dict:
    """The `access_control` section of a dcmg router (Zenoh 1.x schema), default deny.

    Each identity of :func:`grants` is a subject matched by `attribute`
    (``cert_common_names`` with mutual TLS, or ``usernames`` with user/password auth);
    its ingress rules allow exactly its grants.  `routers` (CNs of the other routers of a
    mesh) are trusted for every message under dcmg/<grid>/** (their clients were checked by
    their own router).  Egress of every message under dcmg/<grid>/** is allowed to every
    subject: what a client receives is bounded by what it may subscribe to or serve."""
    if attribute not in ("cert_common_names", "usernames"):
        raise ValueError(f"attribute = {attribute!r}: cert_common_names or usernames")
    K = _keys(grid)
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    for ident, per_msg in grants(grid, n_dg).items():
        ids = []
        for m in ALL_MESSAGES:
            if per_msg.get(m):
                rid = f"{ident}/{m}"
                rules.append({"id": rid, "permission": "allow", "flows": ["ingress"],
                              "messages": [m], "key_exprs": per_msg[m]})
                ids.append(rid)
        subjects.append({"id": ident, attribute: [ident]})
        policies.append({"id": ident, "rules": ids, "subjects": [ident]})
    routers = list(routers)
    rules.append({"id": "egress", "permission": "allow", "flows": ["egress"],
                  "messages": list(ALL_MESSAGES), "key_exprs": [K.all]})
    subjects.append({"id": "any"})  # a subject without attributes matches every session
    policies.append({"id": "egress", "rules": ["egress"], "subjects": ["any"]})
    # the observation boundary: no subscription of the control side to the truth (ingress),
    # and the router never forwards it to them (egress), whatever they subscribe to; a deny
    # rule takes precedence over the allow rules (tests/services/test_observation.py)
    truth = truth_keys(grid)
    rules.append({"id": "truth-deny-ingress", "permission": "deny", "flows": ["ingress"],
                  "messages": ["declare_subscriber", "query"], "key_exprs": truth})
    rules.append({"id": "truth-deny-egress", "permission": "deny", "flows": ["egress"],
                  "messages": ["put", "delete", "reply"], "key_exprs": truth})
    subjects.append({"id": "control-side", attribute: control_side(n_dg)})
    policies.append({"id": "truth-deny", "rules": ["truth-deny-ingress", "truth-deny-egress"],
                     "subjects": ["control-side"]})
    if routers:
        rules.append({"id": "mesh", "permission": "allow", "flows": ["ingress"],
                      "messages": list(ALL_MESSAGES), "key_exprs": [K.all]})
        subjects.append({"id": "routers", "cert_common_names": routers})
        policies.append({"id": "mesh", "rules": ["mesh"], "subjects": ["routers"]})
    return {"enabled": True, "default_permission": "deny",
            "rules": rules, "subjects": subjects, "policies": policies}


def tls_section(certs_dir: str, name: str, *, server: bool, mtls: bool = True) -> dict:
    """transport.link.tls of Zenoh 1.x for identity `name` with files <certs_dir>/{ca,name}.pem."""
    d = certs_dir.rstrip("/")
    t: dict = {"root_ca_certificate": f"{d}/ca.pem",
               "connect_certificate": f"{d}/{name}.pem", "connect_private_key": f"{d}/{name}.key"}
    if server:
        t["listen_certificate"] = f"{d}/{name}.pem"
        t["listen_private_key"] = f"{d}/{name}.key"
        t["enable_mtls"] = bool(mtls)
    else:
        t["enable_mtls"] = bool(mtls)
    return t


def router_config(grid: str, n_dg: int, *, certs_dir: str, listen: list[str],
                  connect: list[str] | None = None, name: str = "router",
                  routers: Iterable[str] = ("router",), acl: bool = True) -> dict:
    """A complete router configuration (JSON-able) for ``dcmg router --config``.

    Only TLS links are accepted (transport.link.protocols = ["tls"]), clients must present
    a certificate of the CA (mutual TLS), multicast scouting is off, and the ACL is
    :func:`acl_config`."""
    cfg: dict = {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "connect": {"endpoints": list(connect or [])},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {"protocols": ["tls"],
                               "tls": tls_section(certs_dir, name, server=True)}},
    }
    if acl:
        cfg["access_control"] = acl_config(grid, n_dg, routers=[r for r in routers])
    return cfg


def client_config(*, certs_dir: str, connect: list[str], cert: str = "client") -> dict:
    """A client configuration for every dcmg service: Zenoh client mode (all traffic through
    the router, so the router's ACL sees it), TLS with the certificate <certs_dir>/<cert>.pem."""
    return {
        "mode": "client",
        "connect": {"endpoints": list(connect)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": tls_section(certs_dir, cert, server=False)}},
    }


def dumps_json5(cfg: dict, header: str) -> str:
    """JSON (a subset of JSON5) with a // comment header, as the files in docker/zenoh/."""
    lines = [f"// {h}" if h else "//" for h in header.strip().splitlines()]
    return "\n".join(lines) + "\n" + json.dumps(cfg, indent=2) + "\n"


def loads_json5(text: str) -> dict:
    """Read the files written by :func:`dumps_json5` (leading // comment lines, then JSON)."""
    body = "\n".join(ln for ln in text.splitlines() if not ln.lstrip().startswith("//"))
    return json.loads(body)


# docker/zenoh/*.json5: the deployed files are generated from these functions so that they
# follow services.protocol.Keys; tests/services/test_deploy_static.py checks they are current.
DEPLOY = {"grid": "paper", "n_dg": 4, "certs_dir": "/run/dcmg/tls",
          "listen": ["tls/[::]:7447"], "connect": ["tls/router:7447"]}
_HEADER = ("{what}\n"
           "GENERATED by `python -m services.security write-configs docker/zenoh` from\n"
           "services/security.py and the key layout of services/protocol.py: edit those, not this.\n"
           "Zenoh 1.x configuration. Certificates: docker/make-certs.sh (mounted at {certs}).\n")


def deploy_files(grid: str = DEPLOY["grid"], n_dg: int = DEPLOY["n_dg"], *, name: str = "router",
                 routers: Iterable[str] | None = None, mesh: list[str] | None = None,
                 connect: list[str] | None = None, certs_dir: str | None = None) -> dict[str, str]:
    """name -> text of docker/zenoh/router.json5 and client.json5.

    `name`: the CN of this router's certificate; `routers`: CNs of the routers trusted as
    mesh neighbours (default [name]); `mesh`: endpoints of the other routers to connect to;
    `connect`: the clients' router endpoint(s) (default tls/router:7447); `certs_dir`: where
    the files are (default /run/dcmg/tls, the containers' mount point; a host without
    containers: the directory with ca.pem, client.pem/.key or router.pem/.key)."""
    d = DEPLOY
    certs = certs_dir or d["certs_dir"]
    router = router_config(grid, n_dg, certs_dir=certs, listen=d["listen"], connect=mesh,
                           name=name, routers=list(routers) if routers else [name])
    client = client_config(certs_dir=certs, connect=connect or d["connect"])
    return {
        "router.json5": dumps_json5(router, _HEADER.format(
            what=f"dcmg router for grid {grid!r} ({n_dg} DGs): mutual TLS, default-deny ACL.",
            certs=certs)),
        "client.json5": dumps_json5(client, _HEADER.format(
            what="every dcmg service: Zenoh client of the router over mutual TLS; the container "
                 "mounts its own\ncertificate as client.pem/client.key (its CN is its identity "
                 "in the ACL).", certs=certs)),
    }


def _main(argv: list[str] | None = None) -> int:
    import argparse

    p = argparse.ArgumentParser(prog="python -m services.security",
                                description="dcmg deployment security helpers")
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("write-configs", help="write router.json5 and client.json5")
    w.add_argument("outdir")
    w.add_argument("--grid", default=DEPLOY["grid"])
    w.add_argument("--n", type=int, default=DEPLOY["n_dg"], help="number of DGs")
    w.add_argument("--name", default="router", help="CN of this router's certificate")
    w.add_argument("--router", action="append", default=None,
                   help="CN of a trusted router of the mesh (repeat; default: --name)")
    w.add_argument("--mesh", action="append", default=None, metavar="ENDPOINT",
                   help="connect this router to another router (repeat)")
    w.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="the clients' router endpoint (default tls/router:7447)")
    w.add_argument("--certs-dir", default=None, metavar="DIR",
                   help=f"directory of the certificates named in the files (default {DEPLOY['certs_dir']}, "
                        "the containers' mount point)")
    a = sub.add_parser("acl", help="print the access_control section as JSON")
    a.add_argument("--grid", default=DEPLOY["grid"])
    a.add_argument("--n", type=int, default=DEPLOY["n_dg"])
    a.add_argument("--router", action="append", default=None, help="trusted router CN (repeat)")
    k = sub.add_parser("derive-key", help="print K_i = HMAC(master, 'dcmg-config/<identity>') in hex")
    k.add_argument("master_file")
    k.add_argument("identity", help="e.g. controller-0")
    ns = p.parse_args(argv)
    try:
        if ns.cmd == "write-configs":
            out = Path(ns.outdir)
            out.mkdir(parents=True, exist_ok=True)
            files = deploy_files(ns.grid, ns.n, name=ns.name, routers=ns.router, mesh=ns.mesh,
                                 connect=ns.connect, certs_dir=ns.certs_dir)
            for name, text in files.items():
                (out / name).write_text(text)
                print(f"wrote {out / name}")
        elif ns.cmd == "acl":
            print(json.dumps(acl_config(ns.grid, ns.n, routers=ns.router or ["router"]), indent=2))
        elif ns.cmd == "derive-key":
            master = parse_key(Path(ns.master_file).read_text(), ns.master_file)
            print(derive_key(master, ns.identity).hex())
    except (ValueError, OSError) as e:
        print(f"services.security {ns.cmd}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(_main())
