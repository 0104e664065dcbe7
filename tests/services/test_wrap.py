"""`dcmg up --wrap ROLE=COMMAND` (services/launcher.py): a child runs under a command prefix
(e.g. `ip netns exec HOST env ...`, tests/services/test_netns_deploy.py), a restarted child
gets the same prefix, and bad items are refused naming the item."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from services import launcher as L
from services.options import RouterOptions

NAMES = ["recorder", "manager", "controller/0", "controller/1", "plant"]


def test_parse_wrap():
    w = L.parse_wrap(["plant=ip netns exec h1", "controller/1 = env A='x y' nice -n 5"], NAMES)
    assert w == {"plant": ["ip", "netns", "exec", "h1"], "controller/1": ["env", "A=x y", "nice", "-n", "5"]}
    assert L.parse_wrap((), NAMES) == {}
    for bad, msg in [("plant", "ROLE=COMMAND"), ("=env", "ROLE=COMMAND"), ("plant=", "empty command"),
                     ("controller/7=env", "no child 'controller/7'"), ("monitor=env", "no child 'monitor'")]:
        with pytest.raises(ValueError, match=msg):
            L.parse_wrap([bad], NAMES)
    with pytest.raises(ValueError, match="twice"):
        L.parse_wrap(["plant=env", "plant=nice"], NAMES)


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def test_a_wrapped_child_and_its_restart_run_under_the_prefix(tmp_path):
    """The prefix execs the child: the launcher's pid is the service's (signals reach it)."""
    sup = L.Supervisor(tmp_path / "logs", wrap={"router": ["env", "DCMG_WRAPPED=yes"],
                                                "other": ["env", "DCMG_WRAPPED=too"]})
    try:
        opts = RouterOptions(probe=True, connect=("tcp/127.0.0.1:1",), timeout=0.5)
        c = sup.spawn_service("router", "router", opts)
        assert c.argv[:2] == ["env", "DCMG_WRAPPED=yes"] and c.argv[2] == sys.executable, c.argv
        t_end = time.monotonic() + 10
        while not _cmdline(c.pid).startswith(f"{sys.executable} -m services.router") and c.poll() is None \
                and time.monotonic() < t_end:  # until `env` has exec'd the service
            time.sleep(0.01)
        env = Path(f"/proc/{c.pid}/environ").read_bytes().split(b"\0") if c.poll() is None else None
        assert env is not None and b"DCMG_WRAPPED=yes" in env
        c.proc.wait(30)
        r = sup.restart("router")
        assert r.argv == c.argv, (r.argv, c.argv)  # the same prefix and command line
        o = sup.spawn("other", [sys.executable, "-c", "import os; print(os.environ['DCMG_WRAPPED'])"])
        assert o.proc.wait(30) == 0
        o.close()
        assert o.log_path.read_text().strip() == "too"
        r.proc.wait(30)
    finally:
        sup.stop_all(grace=5.0)
