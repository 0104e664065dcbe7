"""The launcher's process supervision with dummy children: spawn, stop, escalate, detect
failure, and no orphans even when the launcher itself is SIGKILLed."""

import os
import signal
import subprocess
import sys
import textwrap
import time

from services.launcher import Supervisor

from .conftest import ENV, ROOT, wait_for

SLEEPER = "import time\nwhile True: time.sleep(0.1)"
STUBBORN = ("import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
            "print('armed', flush=True)\nwhile True: time.sleep(0.1)")


def _alive(pid: int) -> bool:
    try:
        st = open(f"/proc/{pid}/stat").read().split(")")[-1].split()[0]
    except OSError:
        return False
    return st != "Z"


def test_spawn_stop_all(tmp_path):
    sup = Supervisor(tmp_path / "logs", env=ENV)
    kids = [sup.spawn(f"sleeper/{i}", [sys.executable, "-c", SLEEPER]) for i in range(3)]
    time.sleep(0.3)
    assert all(c.poll() is None for c in kids)
    t0 = time.monotonic()
    sup.stop_all(grace=5.0)
    assert time.monotonic() - t0 < 5.0
    assert all(c.poll() is not None for c in kids)
    assert not any(_alive(c.pid) for c in kids)
    assert sup.failed() == []  # stopped by us: not a failure


def test_escalates_to_sigkill(tmp_path):
    sup = Supervisor(tmp_path / "logs", env=ENV)
    c = sup.spawn("stubborn", [sys.executable, "-c", STUBBORN])
    wait_for(lambda: "armed" in c.log_path.read_text(), 10, "the child to ignore SIGTERM")
    t0 = time.monotonic()
    sup.stop_all(grace=0.5)
    assert c.poll() == -signal.SIGKILL
    assert time.monotonic() - t0 < 5.0
    assert not _alive(c.pid)


def test_failed_child_detected(tmp_path):
    sup = Supervisor(tmp_path / "logs", env=ENV)
    ok = sup.spawn("ok", [sys.executable, "-c", SLEEPER])
    bad = sup.spawn("bad", [sys.executable, "-c", "import sys; print('boom'); sys.exit(3)"])
    wait_for(lambda: bad.poll() is not None, 10, "the failing child")
    assert [c.name for c in sup.failed()] == ["bad"]
    assert "boom" in bad.tail()
    sup.stop_all(grace=5.0)
    assert [c.name for c in sup.failed()] == ["bad"]
    assert ok.poll() is not None


PARENT = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from services.launcher import Supervisor
    sup = Supervisor(Path(sys.argv[1]))
    kids = [sup.spawn(f"k{i}", [sys.executable, "-c", "import time\\nwhile True: time.sleep(0.1)"])
            for i in range(2)]
    print(" ".join(str(c.pid) for c in kids), flush=True)
    time.sleep(60)
""")


def test_no_orphans_when_launcher_killed(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", PARENT, str(tmp_path / "logs")], cwd=ROOT, env=ENV,
                         stdout=subprocess.PIPE)
    pids = []
    try:
        pids = [int(x) for x in p.stdout.readline().split()]
        assert len(pids) == 2 and all(_alive(x) for x in pids)
        p.kill()  # SIGKILL: the launcher cannot clean up; PR_SET_PDEATHSIG must
        p.wait(5)
        wait_for(lambda: not any(_alive(x) for x in pids), 10, "the orphans to die")
    finally:
        for x in pids:
            if _alive(x):
                os.kill(x, signal.SIGKILL)
        if p.poll() is None:
            p.kill()


def test_stuck_service_dumps_its_stacks_before_sigkill(tmp_path):
    """A dcmg service that does not stop in the grace period gets SIGUSR1 first (its
    faulthandler writes every thread's stack to its log), then SIGKILL."""
    sup = Supervisor(tmp_path / "logs", env=ENV)
    code = ("import faulthandler, signal, sys, time; faulthandler.register(signal.SIGUSR1, all_threads=True); "
            "signal.signal(signal.SIGTERM, signal.SIG_IGN); print('armed', flush=True); time.sleep(60)")
    c = sup.spawn("stuck", [sys.executable, "-c", code, "services.stuck"])
    assert c.dumps_stacks
    wait_for(lambda: "armed" in c.log_path.read_text(), 10, "the child to ignore SIGTERM")
    sup.stop_all(grace=0.5)
    assert c.poll() == -signal.SIGKILL
    assert "Thread" in c.log_path.read_text() or "Current thread" in c.log_path.read_text()


def test_stop_signal_handler_takes_no_lock(monkeypatch):
    """SIGTERM/SIGINT handlers only set a flag.  The handler runs in the main thread, which
    may be inside stop.wait() holding the Event's own (non-reentrant) lock: an Event.set()
    there deadlocks (seen: a controller hung at its stop; its stacks showed on_signal ->
    Event.set inside Event.wait).  Called here while that lock is held, it must return."""
    import threading

    from services.runtime import Service

    svc = Service("paper")
    handlers = {}
    monkeypatch.setattr(signal, "signal", lambda s, h: handlers.setdefault(s, h))

    def no_session():
        raise RuntimeError("no session in this test")

    monkeypatch.setattr(svc, "open", no_session)
    assert svc.run() == 1  # installs the handlers, then stops at open()
    done = threading.Event()

    def call():
        with svc.stop._cond:  # what Event.wait holds in the main thread
            handlers[signal.SIGTERM](signal.SIGTERM, None)
        done.set()

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(2.0)
    assert done.is_set(), "the signal handler blocked on the stop Event's lock"
    assert svc._signalled
