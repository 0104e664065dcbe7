"""Session configuration, two-process pub/sub on loopback, liveliness across processes."""

import json
import signal
import subprocess
import sys
import textwrap
import threading
import time

import pytest

from services import zsession
from services.zsession import free_port, open_session, peer_config, router_config

from .conftest import ENV, ROOT, kill_leftovers, wait_for


def test_config_explicit_no_multicast():
    c = zsession.config_dict(mode="peer", listen=["tcp/127.0.0.1:0"], connect=["tcp/127.0.0.1:7447"])
    assert c["scouting"]["multicast"]["enabled"] is False
    assert c["connect"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    assert c["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    r = zsession.config_dict(mode="router", listen=[zsession.DEFAULT_ENDPOINT])
    assert r["mode"] == "router" and r["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ValueError, match="mode 'bogus'"):
        zsession.config_dict(mode="bogus")
    with pytest.raises(ValueError, match="endpoint 'nope'"):
        zsession.config_dict(connect=["nope"])
    # zenoh accepts the config and reads back multicast off
    cfg = peer_config("tcp/127.0.0.1:7447")
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


ECHO = textwrap.dedent("""
    import sys, time, zenoh
    from services.zsession import open_session, peer_config
    ep = sys.argv[1]
    with open_session(peer_config(ep)) as s:
        pub = s.declare_publisher("test/pong")
        sub = s.declare_subscriber("test/ping", lambda smp: pub.put(b"pong:" + smp.payload.to_bytes()))
        tok = s.liveliness().declare_token("test/alive/echo")
        print("ready", flush=True)
        time.sleep(60)
""")


def test_two_process_pubsub_and_liveliness():
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    echo = None
    try:
        with open_session(router_config(ep)) as s:
            alive = []
            got = []
            ev = threading.Event()

            def on_alive(sample):
                alive.append(str(sample.kind))

            def on_pong(sample):
                got.append(sample.payload.to_bytes())
                ev.set()

            lsub = s.liveliness().declare_subscriber("test/alive/**", on_alive, history=True)
            sub = s.declare_subscriber("test/pong", on_pong)
            echo = subprocess.Popen([sys.executable, "-c", ECHO, ep], cwd=ROOT, env=ENV,
                                    stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            assert echo.stdout.readline().strip() == b"ready"
            wait_for(lambda: any("PUT" in a for a in alive), 10, "the echo's liveliness token")
            for i in range(10):  # subscription propagation: retry until the round trip works
                s.put("test/ping", f"{i}".encode())
                if ev.wait(0.5):
                    break
            assert got and got[0].startswith(b"pong:")
            echo.send_signal(signal.SIGKILL)  # no clean shutdown: liveliness must still drop
            echo.wait(5)
            wait_for(lambda: any("DELETE" in a for a in alive), 15, "the token to disappear")
            lsub.undeclare()
            sub.undeclare()
    finally:
        if echo is not None and echo.poll() is None:
            echo.kill()
            echo.wait(5)
        kill_leftovers(ep)
