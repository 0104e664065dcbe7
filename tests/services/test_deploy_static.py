"""Static checks of the container deployment (no Docker engine in CI).

* docker/compose.yaml is YAML whose shared blocks are anchors in `x-*` extension fields,
  merged with `<<:` (parsed with PyYAML's safe loader, which resolves anchors and merge keys
  the way compose does);
* every service runs `dcmg <subcommand> ...` and that argv parses with the real dcmg CLI
  parser (services.cli.build_parser): a missing subcommand or flag fails here;
* every mounted host file exists in the repository or is produced by docker/make-certs.sh,
  every container path a service refers to (environment, command, Zenoh config) is mounted
  or copied into the image;
* docker/zenoh/*.json5 are what services/security.py generates from services/protocol.py;
* identities: each service's certificate CN is a subject of the router ACL and matches its
  role (controller-<i> runs --dg i);
* the Dockerfile: slim Python base, non-root USER, the package installed from the repository
  (every COPY source exists, every package of pyproject.toml copied), a HEALTHCHECK whose
  command exists;
* docs/deploy.md's one-host steps are the compose file's.
"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import subprocess
import tomllib
from pathlib import Path, PurePosixPath

import pytest
import yaml

from services import security as S

ROOT = Path(__file__).resolve().parents[2]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
DEPLOY_MD = ROOT / "docs" / "deploy.md"
# the subcommands compose runs, and the module that provides each (issue 4 / issue 6)
PROVIDERS = {"router": "services.router", "plant": "services.plant", "controller": "services.controller",
             "manager": "services.manager", "recorder": "services.recorder"}


def load_compose(path: Path = COMPOSE) -> dict:
    """The compose document with the defaults that docs/deploy.md's one-host steps use (no
    variable set): tests/services/netns.py's reader (anchors, merge keys, x-* dropped)."""
    from .netns import load_compose as load

    return load({}, path)


@pytest.fixture(scope="module")
def compose() -> dict:
    return load_compose()


@pytest.fixture(scope="module")
def services(compose) -> dict:
    return compose["services"]


@pytest.fixture(scope="module")
def dockerfile() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) with continuation lines joined, comments dropped."""
    out, cur = [], ""
    for ln in DOCKERFILE.read_text().splitlines():
        if not cur and (not ln.strip() or ln.lstrip().startswith("#")):
            continue
        if ln.rstrip().endswith("\\"):
            cur += ln.rstrip()[:-1] + " "
            continue
        cur += ln
        instr, _, rest = cur.strip().partition(" ")
        out.append((instr.upper(), rest.strip()))
        cur = ""
    return out


@pytest.fixture(scope="module")
def made_certs(tmp_path_factory) -> set[str]:
    """The file names docker/make-certs.sh writes with its defaults."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    out = tmp_path_factory.mktemp("certs")
    env = {k: v for k, v in os.environ.items() if not k.startswith("DCMG_")}
    subprocess.run(["bash", str(DOCKER / "make-certs.sh"), str(out)], check=True, env=env,
                   capture_output=True, timeout=60)
    return {p.name for p in out.iterdir()}


def image_entrypoint(dockerfile) -> list[str]:
    ep = [json.loads(a) for i, a in dockerfile if i == "ENTRYPOINT"]
    assert ep, "Dockerfile has no ENTRYPOINT"
    return ep[-1]


def argv_of(svc: dict, dockerfile) -> list[str]:
    cmd = svc.get("command")
    assert isinstance(cmd, list) and cmd, f"command must be a non-empty list, got {cmd!r}"
    ep = svc.get("entrypoint", image_entrypoint(dockerfile))
    return list(ep) + list(cmd)


def test_compose_has_the_services_of_issue_6(services):
    names = set(services)
    assert {"router", "plant", "manager", "recorder"} <= names, names
    assert {f"controller-{i}" for i in range(4)} <= names, names


def test_compose_shares_its_repeated_blocks_through_anchors():
    """The blocks every service repeats (image, user, restart, the router dependency, the Zenoh
    client environment) are written once, as anchors merged with `<<:`; the raw YAML has no
    copy of them."""
    text = COMPOSE.read_text()
    raw = yaml.compose(text)  # the node graph, before anchors are resolved
    keys = {k.value for k, _ in raw.value}
    assert {"x-client-env", "x-service", "x-controller"} <= keys, keys
    body = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    for line in ("image: dcmg:latest", "DCMG_ZENOH_CONFIG: /etc/dcmg/zenoh/client.json5",
                 "pull_policy: never", "DCMG_MANAGER_ID: manager"):
        assert sum(ln.strip() == line for ln in body) <= 2, f"{line!r} is copied, not anchored"
    services = load_compose()["services"]
    for name, svc in services.items():
        if name == "router":
            continue
        env = svc["environment"]
        assert env["DCMG_ZENOH_CONFIG"] == "/etc/dcmg/zenoh/client.json5", name
        assert env["DCMG_MANAGER_ID"] == "manager" and svc["pull_policy"] == "never", name
        assert svc["depends_on"]["router"] == {"condition": "service_healthy"}, name
    for i in range(4):
        env = services[f"controller-{i}"]["environment"]
        assert env["DCMG_CONFIG_KEY_FILE"] == "/run/dcmg/keys/config.key"
        assert env["DCMG_IDENTITY"] == f"controller-{i}"


def test_compose_yaml_is_plain_yaml_1_2():
    """No value that YAML 1.1 and 1.2 read differently (compose reads 1.2, PyYAML 1.1): the
    booleans-to-be (no, on, off) and base-60 numbers (7447:7447) are quoted."""
    for node in _scalars(yaml.compose(COMPOSE.read_text())):
        if node.style is None and isinstance(node.value, str):
            v = node.value
            assert v.lower() not in {"yes", "no", "on", "off", "y", "n"}, f"unquoted {v!r}"
            assert not re.fullmatch(r"\d+(:\d+)+", v), f"unquoted {v!r} (base 60 in YAML 1.1)"


def _scalars(node):
    if isinstance(node, yaml.ScalarNode):
        yield node
    elif isinstance(node, yaml.SequenceNode):
        for x in node.value:
            yield from _scalars(x)
    elif isinstance(node, yaml.MappingNode):
        for k, v in node.value:
            yield from _scalars(k)
            yield from _scalars(v)


def test_every_command_exists_in_the_cli(services, dockerfile):
    """`dcmg <sub> <flags>` of every service parses with the real CLI parser."""
    from services import cli

    parser = cli.build_parser()
    subs = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    available = set(subs.choices)
    problems = []
    for name, svc in services.items():
        argv = argv_of(svc, dockerfile)
        assert argv[0] == "dcmg", f"service {name}: runs {argv[0]!r}, expected the dcmg CLI"
        sub = argv[1]
        if sub not in available:
            problems.append(f"service {name}: `dcmg {sub}` is not a subcommand of services/cli.py "
                            f"(has: {', '.join(sorted(available))}; provider: "
                            f"{PROVIDERS.get(sub, '?')}.add_parser)")
            continue
        try:
            parser.parse_args(argv[1:])
        except SystemExit as e:  # argparse: unknown flag or bad value
            problems.append(f"service {name}: `{shlex.join(argv)}` does not parse (exit {e.code})")
    assert not problems, "\n".join(problems)


def test_every_command_parses_with_its_module(services, dockerfile):
    """The same argv against each provider module's own add_parser (independent of the
    CLI wiring): catches a flag that compose uses and the service does not have."""
    import argparse
    import importlib

    problems = []
    for name, svc in services.items():
        argv = argv_of(svc, dockerfile)
        mod = importlib.import_module(PROVIDERS[argv[1]])
        p = argparse.ArgumentParser(prog="dcmg", exit_on_error=False)
        mod.add_parser(p.add_subparsers(dest="command"))
        try:
            p.parse_args(argv[1:])
        except (SystemExit, argparse.ArgumentError) as e:
            problems.append(f"service {name}: `{shlex.join(argv)}` rejected by "
                            f"{PROVIDERS[argv[1]]} ({e})")
    assert not problems, "\n".join(problems)


def _mounts(svc: dict) -> list[tuple[str, str]]:
    out = []
    for v in svc.get("volumes", []):
        parts = v.split(":")
        assert len(parts) in (2, 3) and (len(parts) == 2 or parts[2] in ("ro", "rw")), v
        out.append((parts[0], parts[1]))
    return out


def _image_files(dockerfile) -> dict[str, Path]:
    """Container directory -> repository directory of the Dockerfile's COPY into /etc etc."""
    m = {}
    for instr, args in dockerfile:
        if instr == "COPY" and not args.startswith("--"):
            *srcs, dst = args.split()
            if len(srcs) == 1 and dst.startswith("/"):
                m[dst.rstrip("/")] = ROOT / srcs[0]
    return m


def _resolve(path: str, svc: dict, dockerfile, made: set[str]) -> str | None:
    """Why container `path` is not provided to `svc`, or None if it is."""
    p = PurePosixPath(path)
    for host, target in _mounts(svc):
        t = PurePosixPath(target)
        if p == t or t in p.parents:
            rel = p.relative_to(t)
            if host.startswith("./certs/"):
                name = PurePosixPath(host).name if str(rel) == "." else str(rel)
                return None if name in made else f"{path}: {host} is not made by docker/make-certs.sh"
            src = (DOCKER / host / rel).resolve()
            return None if src.exists() else f"{path}: mounted from {host}, {src} does not exist"
    for target, src in _image_files(dockerfile).items():
        t = PurePosixPath(target)
        if t in p.parents:
            f = src / p.relative_to(t)
            return None if f.exists() else f"{path}: copied from {src}, {f} does not exist"
    return f"{path}: neither mounted nor copied into the image"


def _container_paths(svc: dict) -> list[str]:
    vals = list(svc.get("command", [])) + list(svc.get("environment", {}).values())
    return [v for v in vals if isinstance(v, str) and v.startswith(("/etc/dcmg", "/run/dcmg"))]


def _zenoh_file_paths(cfg_path: Path) -> list[str]:
    cfg = S.loads_json5(cfg_path.read_text())
    tls = cfg.get("transport", {}).get("link", {}).get("tls", {})
    return [v for v in tls.values() if isinstance(v, str) and v.startswith("/")]


def test_every_referenced_file_exists(services, dockerfile, made_certs):
    problems = []
    for name, svc in services.items():
        for host, target in _mounts(svc):
            if host.startswith("./certs/"):
                if PurePosixPath(host).name not in made_certs:
                    problems.append(f"{name}: {host} is not written by docker/make-certs.sh")
            elif host.startswith("../out/"):
                pass  # an output directory (docs/deploy.md: mkdir -p out/compose)
            elif not (DOCKER / host).exists():
                problems.append(f"{name}: mounted {host} does not exist ({(DOCKER / host).resolve()})")
        paths = _container_paths(svc)
        # the Zenoh configuration the service loads, and the files that configuration names
        cfgs = [p for p in paths if p.endswith(".json5")]
        for c in cfgs:
            why = _resolve(c, svc, dockerfile, made_certs)
            if why:
                problems.append(f"{name}: {why}")
                continue
            paths += _zenoh_file_paths(DOCKER / "zenoh" / PurePosixPath(c).name)
        for p in paths:
            why = _resolve(p, svc, dockerfile, made_certs)
            if why:
                problems.append(f"{name}: {why}")
    assert not problems, "\n".join(problems)


def test_output_mounts_are_documented(services):
    doc = DEPLOY_MD.read_text()
    for name, svc in services.items():
        for host, _ in _mounts(svc):
            if host.startswith("../out/"):
                d = "out/" + host[len("../out/"):]
                assert f"mkdir -p {d}" in doc, f"{name} mounts {host}: docs/deploy.md must create {d}"


def test_zenoh_configs_are_generated_and_current():
    for name, text in S.deploy_files().items():
        f = DOCKER / "zenoh" / name
        assert f.exists(), f"{f} missing: run python -m services.security write-configs docker/zenoh"
        assert f.read_text() == text, (f"{f} is stale: run python -m services.security "
                                       "write-configs docker/zenoh")
        cfg = S.loads_json5(text)
        assert cfg["scouting"]["multicast"]["enabled"] is False
    router = S.loads_json5((DOCKER / "zenoh" / "router.json5").read_text())
    assert router["mode"] == "router" and router["access_control"]["default_permission"] == "deny"
    assert router["transport"]["link"]["protocols"] == ["tls"]
    assert router["transport"]["link"]["tls"]["enable_mtls"] is True
    client = S.loads_json5((DOCKER / "zenoh" / "client.json5").read_text())
    assert client["mode"] == "client"  # all traffic through the router's ACL


def _identity(svc: dict) -> str | None:
    for host, target in _mounts(svc):
        if target in ("/run/dcmg/tls/client.pem", "/run/dcmg/tls/router.pem"):
            return PurePosixPath(host).stem
    return None


def test_identities_match_roles_and_the_acl(services, dockerfile):
    router = S.loads_json5((DOCKER / "zenoh" / "router.json5").read_text())
    subjects = {cn for s in router["access_control"]["subjects"] for cn in s.get("cert_common_names", [])}
    grid = S.DEPLOY["grid"]
    from services.protocol import Keys

    K = Keys(grid)
    for name, svc in services.items():
        ident = _identity(svc)
        assert ident is not None, f"{name}: mounts no certificate"
        assert ident in subjects, f"{name}: certificate CN {ident!r} is not a subject of the ACL"
        argv = argv_of(svc, dockerfile)
        env = svc.get("environment", {})
        if argv[1] == "controller":
            i = int(argv[argv.index("--dg") + 1])
            assert ident == S.controller_identity(i), (name, ident, i)
            assert env.get("DCMG_HEALTH_LIVELINESS") == K.alive("controller", i), name
            assert any(h == f"./certs/config-controller-{i}.key" for h, _ in _mounts(svc)), \
                f"{name}: must mount its own config key only"
        elif argv[1] == "router":
            assert ident == "router"
        else:
            assert ident == argv[1], (name, ident)
            assert env.get("DCMG_HEALTH_LIVELINESS", K.alive(argv[1])) == K.alive(argv[1]), name
        if "--scenario" in argv:
            assert argv[argv.index("--scenario") + 1] == grid, f"{name}: the ACL is made for {grid!r}"
        if argv[1] != "router":
            assert env.get("DCMG_ZENOH_CONFIG") == "/etc/dcmg/zenoh/client.json5", name
    keys = [h for s in services.values() for h, _ in _mounts(s) if "config-master" in h]
    assert keys == ["./certs/config-master.key"], "only the manager holds the master key"
    assert "config-master" in " ".join(h for h, _ in _mounts(services["manager"]))


def test_dockerfile(dockerfile):
    instrs = [i for i, _ in dockerfile]
    base = next(a for i, a in dockerfile if i == "FROM")
    assert re.fullmatch(r"python:3\.\d+-slim(-\w+)?", base), base
    users = [a for i, a in dockerfile if i == "USER"]
    assert users and users[-1].split(":")[0] not in ("root", "0"), users
    # the package from the repository: COPY sources exist, every package is copied, pip install .
    py = tomllib.loads((ROOT / "pyproject.toml").read_text())
    copied = set()
    for i, a in dockerfile:
        if i == "COPY":
            *srcs, dst = a.split()
            for s in srcs:
                assert (ROOT / s).exists(), f"COPY {s}: not in the repository (context: the root)"
                copied.add(s.rstrip("/"))
    for pkg in py["tool"]["setuptools"]["packages"]:  # a subpackage comes with its top-level folder
        assert pkg.split(".")[0] in copied, f"package {pkg} of pyproject.toml is not copied into the image"
    readme = py["project"].get("readme")
    assert readme is None or readme in copied, f"pyproject readme {readme} not copied"
    # the tested versions: pip install -c constraints.txt . (the file copied, every line a pin)
    assert any(i == "RUN" and re.search(r"pip install -c constraints\.txt \.(\s|$)", a) for i, a in dockerfile)
    assert "constraints.txt" in copied
    pins = [ln for ln in (ROOT / "constraints.txt").read_text().splitlines() if ln and not ln.startswith("#")]
    assert pins and all(re.fullmatch(r"[A-Za-z0-9_.\-]+==[A-Za-z0-9_.+\-]+", ln) for ln in pins), pins
    names = {ln.split("==")[0].lower().replace("_", "-") for ln in pins}
    for dep in py["project"]["dependencies"]:
        assert re.split(r"[<>=!~ ]", dep)[0].lower() in names, f"{dep} has no pin in constraints.txt"
    assert image_entrypoint(dockerfile) == ["dcmg"] and "dcmg" in py["project"]["scripts"]
    # HEALTHCHECK: exec form, its module exists and has the --probe flag
    hc = [a for i, a in dockerfile if i == "HEALTHCHECK"]
    assert len(hc) == 1 and "CMD" in hc[0], hc
    cmd = json.loads(hc[0][hc[0].index("CMD") + 3:].strip())
    assert cmd[:3] == ["python", "-m", "services.router"] and "--probe" in cmd, cmd
    from services import router

    router.main  # noqa: B018 - the module the health check runs
    assert "--probe" in (ROOT / "services" / "router.py").read_text()
    assert instrs.index("USER") < instrs.index("HEALTHCHECK")
    # the BuildKit ignore file keeps .venv, out/ and certificates out of the context
    ign = (DOCKER / "Dockerfile.dockerignore").read_text().split()
    assert "**" in ign and "!docker/certs/**" not in ign


def test_compose_build_context(services):
    builds = {n: s["build"] for n, s in services.items() if "build" in s}
    assert builds, "one service must build the image"
    for n, b in builds.items():
        ctx = (DOCKER / b["context"]).resolve()
        assert ctx == ROOT, f"{n}: build context {ctx}, expected the repository root"
        assert (ctx / b["dockerfile"]).resolve() == DOCKERFILE
    image = {s.get("image") for s in services.values()}
    assert len(image) == 1, f"one image for all services, got {image}"
    for n, s in services.items():
        if "build" not in s:
            assert s.get("pull_policy") == "never", f"{n}: would try to pull {s.get('image')}"
        for dep in s.get("depends_on", {}):
            assert dep in services, f"{n} depends on unknown service {dep}"


def _one_host_section() -> str:
    doc = DEPLOY_MD.read_text()
    m = re.search(r"^## One host with compose\n(.*?)(?=^## )", doc, re.S | re.M)
    assert m, "docs/deploy.md needs a section '## One host with compose'"
    return m.group(1)


def test_deploy_doc_one_host_steps_match_compose(services):
    sec = _one_host_section()
    shell = "\n".join(re.findall(r"```(?:bash|sh)\n(.*?)```", sec, re.S))
    assert "docker/make-certs.sh" in shell
    assert "docker compose -f docker/compose.yaml build" in shell
    assert "docker compose -f docker/compose.yaml up" in shell
    assert "mkdir -p out/compose" in shell
    for name in services:
        assert f"`{name}`" in sec, f"docs/deploy.md one-host section does not mention service {name}"
    ports = [p for s in services.values() for p in s.get("ports", [])]
    for p in ports:
        assert p.split(":")[0] in sec, f"published port {p} not in the one-host section"
    # the compose commands quoted in the doc are the compose file's
    for name, svc in services.items():
        line = "dcmg " + " ".join(svc["command"])
        assert line in sec, f"docs/deploy.md does not show `{line}` for {name}"


def test_make_certs_default_identities_are_the_acl_identities():
    """docker/make-certs.sh without DCMG_CERT_IDENTITIES makes a certificate for every
    identity of the router ACL (services/security.grants): a deployment can run every
    role, the drill's `launcher` (faults/set, docs/deploy.md) included; and no certificate
    for a CN the ACL does not know."""
    text = (DOCKER / "make-certs.sh").read_text()
    m = re.search(r'^ids="\$\{DCMG_CERT_IDENTITIES:-([^}]*)\}"', text, re.M)
    assert m, "make-certs.sh: ids=\"${DCMG_CERT_IDENTITIES:-...}\" not found"
    default = m.group(1).split()
    acl = list(S.grants(S.DEPLOY["grid"], S.DEPLOY["n_dg"]))
    assert sorted(default) == sorted(acl), (default, acl)
    assert f'"{m.group(1)}"' in text.split("set -euo")[0], "the header's documented default differs"


def test_write_configs_certs_dir_changes_only_the_paths(tmp_path):
    """`write-configs --certs-dir DIR --connect EP` (a host without containers,
    tests/services/netns.py): the deployed files with the certificate paths and the clients'
    endpoint replaced, nothing else."""
    rc = S._main(["write-configs", str(tmp_path), "--certs-dir", "/srv/tls/", "--connect", "tls/10.0.0.1:7447"])
    assert rc == 0
    for name in ("client.json5", "router.json5"):
        mine = S.loads_json5((tmp_path / name).read_text())
        deployed = S.loads_json5((DOCKER / "zenoh" / name).read_text())
        tls = mine["transport"]["link"]["tls"]
        assert all(v.startswith("/srv/tls/") and "//" not in v for k, v in tls.items() if k != "enable_mtls"), tls
        back = json.loads(json.dumps(mine).replace("/srv/tls/", "/run/dcmg/tls/")
                          .replace("tls/10.0.0.1:7447", "tls/router:7447"))
        assert back == deployed, name


def test_deploy_doc_netns_recipe():
    """docs/deploy.md's namespaces recipe: valid bash, the deployment's own tools
    (make-certs.sh with the router's address as SAN, write-configs --certs-dir, the
    compose commands) and the drill attached with --connect and --wrap."""
    doc = DEPLOY_MD.read_text()
    m = re.search(r"^## Several hosts on one machine: network namespaces\n(.*?)(?=^## )", doc, re.S | re.M)
    assert m, "docs/deploy.md needs a section '## Several hosts on one machine: network namespaces'"
    blocks = re.findall(r"```bash\n(.*?)```", m.group(1), re.S)
    assert len(blocks) >= 2, "the recipe: the services, then the drill"
    for b in blocks:
        r = subprocess.run(["bash", "-n"], input=b, text=True, capture_output=True)
        assert r.returncode == 0, r.stderr
    text = "\n".join(blocks)
    for s in ('DCMG_ROUTER_SANS="IP:10.231.0.1" docker/make-certs.sh', "write-configs", "--certs-dir",
              "services.router --config", "services.drill link-drop", "--connect tls/10.231.0.1:7447",
              "--wrap", "DCMG_IDENTITY=launcher", "ip netns del"):
        assert s in text, f"the namespaces recipe lacks {s!r}"
    services = load_compose()["services"]
    for name in ("manager", "plant", "recorder"):  # compose's commands, the endpoint aside
        cmd = " ".join(services[name]["command"][1:]).replace("tls/router:7447", "tls/10.231.0.1:7447")
        cmd = cmd.replace("--out /data", "--out $W/out")
        assert f"services.{name} {cmd}" in re.sub(r"\s*\\\n\s*", " ", text), (name, cmd)
