"""Simultaneous restarts (issue 17 item 1): processes killed at the same tick and started again
at the same tick, in lockstep, over real zenoh sessions between real processes on loopback.

* two controllers, ten kill-restart-return cycles in a row in one run (DCMG_RESTART_RUNS,
  default 10; `Cycles` waits for their return instead of a timeline): the run completes,
  every tick is recorded, both processes are back each time (their commands reach the plant
  again), and no tick after a return is as slow as the controllers' peer timeout;
* the manager and two controllers together (the manager with --resume): the same checks.

What makes it hold by construction (docs/protocol.md "Sessions"): every child keeps its
endpoint for the run (a unix socket the launcher owns), each pair of children is linked by
the later one, which zenoh keeps reconnecting, and a lockstep wait waits only for a peer whose
liveliness token it sees over that link."""

from __future__ import annotations

import json
import os

import numpy as np

from services import drill as D
from services.drill_files import Criteria, Drill, ProcessFault
from dcmg_model.schema import LoadEvent

from .conftest import kill_leftovers

PEER_TIMEOUT = 0.5  # [s] the controllers' default (ControllerOptions.peer_timeout)
NO_CRITERIA = Criteria(band_during=None, band_after=None, sharing_after=None, redesign_s=None)


def _drill(name: str, procs: list[str], duration: float = 5.0, kill: float = 0.3,
           back: float = 0.5) -> Drill:
    """`procs` killed at `kill` and started again at `back` [s], a load step while they are away.
    Lockstep does not wait for a process that is away: the 4.5 s after the restart are what a
    restarted process has to come back in (a controller's start: 1-2 s of wall time on a quiet
    2-core machine, 3-4 s under load, while the plant runs on at ~1000 ticks/s)."""
    return Drill(name=name, scenario="paper", duration=duration, keep_scenario_events=False,
                 faults=[ProcessFault(t=kill, process=p, restart_at=back) for p in procs],
                 events=[LoadEvent(t=0.5 * (kill + back), dg="DG2", part="I", scale=0.5)],
                 criteria=NO_CRITERIA)


def _run_and_check(d: Drill, out, procs: list[str]) -> dict:
    """One run of drill `d`; asserts what the issue's acceptance asks; returns its figures."""
    from services.zsession import free_port

    n_ticks = int(round(d.duration / d.period)) + 1
    ep = f"tcp/127.0.0.1:{free_port()}"
    try:
        rep = D.run_drill(d, out, listen=ep, wall_timeout=60)
    finally:
        kill_leftovers(ep)
    run = out / "run"
    assert rep["launcher_rc"] == 0, (out, [c for c in rep.get("criteria", []) if not c["pass"]])
    assert rep["ticks"]["recorded"] == rep["ticks"]["trace_rows"] == n_ticks and rep["ticks"]["contiguous"], \
        (out, rep["ticks"])
    kills = [e for e in rep["injector"] if str(e.get("what", "")).startswith("killed ")]
    assert sorted(e["what"] for e in kills) == sorted(f"killed {p}" for p in procs), kills
    # killed at the same tick, started again at the same tick (the Injector's plant tick)
    assert len({e["tick"] for e in kills}) == 1 and len({e.get("restart_tick") for e in kills}) == 1, kills
    backs = [e.get("back_tick") for e in kills]
    assert None not in backs, kills  # every restarted process declared its token again
    stamps = np.load(run / "plant_stats.stamp_ns.npy")
    back = max(backs)
    after = np.diff(stamps[back:]) * 1e-9
    assert after.size > 100, (back, after.size)  # the run went on well after the return
    slowest = float(after.max())
    assert slowest < PEER_TIMEOUT, (out, back, slowest)
    # the restarted controllers control their DGs again: each answered the ticks after its
    # return (the plant waited for none of them in vain: no command timeout)
    plant = json.loads((run / "plant_stats.json").read_text())
    assert plant["timeouts"] == 0, plant.get("counters")
    assert plant["counters"].get("ack_timeouts", 0) == 0, plant["counters"]  # every ack reached the plant
    rec = json.loads((run / "raw" / "recorder.json").read_text())
    for p in procs:
        if p.startswith("controller/"):
            got = rec["logs"][p.split("/")[1]]["command_ticks"]
            assert got >= n_ticks - back, (p, got, n_ticks - back)
    return {"back_ticks": backs, "kill_tick": kills[0]["tick"], "restart_tick": kills[0]["restart_tick"],
            "slowest_tick_after_s": slowest, "ticks": n_ticks, "wall_s": rep["wall_s"]}


class Cycles:
    """A launcher hook (launcher.run_up's hook, as the drill Injector): kills `procs` at the same
    plant tick, starts them again at the same tick `away` ticks later, waits until every one of
    them has declared its liveliness token again, lets the run go on `gap` ticks, and again,
    until the run ends: as many cycles as the run holds, each timed on what it waited for (not
    on a timeline: a restart under load takes 1.5-4 s of wall time, thousands of lockstep ticks)."""

    def __init__(self, procs: list[str], last_kill: int, away=(100, 1000), gap: int = 300):
        import threading

        # away: ticks between the kill and the restart, in turn (a long one lets the others'
        # connectors back off, the case of the issue: 6.5 s away)
        self.procs, self.away, self.gap, self.last_kill = list(procs), tuple(away), gap, last_kill
        self.lock = threading.Lock()
        self.tick = -1
        self.cycles: list[dict] = []
        self.state, self.at = "run", 300  # the first kill at tick 300
        self.waiting: set[str] = set()

    def started(self, s, sup, keys):
        import zenoh

        from services import protocol as P

        def on_tel(sample):
            try:
                m = P.decode(sample.payload.to_bytes(), P.Telemetry)
            except P.ProtocolError:
                return
            with self.lock:
                self.tick = max(self.tick, m.tick)

        def on_alive(sample):
            if sample.kind == zenoh.SampleKind.PUT:
                with self.lock:
                    self.waiting.discard(str(sample.key_expr).split("/alive/", 1)[-1])

        self.subs = [s.declare_subscriber(keys.telemetry, on_tel),
                     s.liveliness().declare_subscriber(f"{keys.base}/alive/**", on_alive)]

    def poll(self, s, sup):
        with self.lock:
            tick, waiting = self.tick, set(self.waiting)
        if self.state == "run" and self.at <= tick <= self.last_kill:
            for p in self.procs:
                sup.kill(p)
            self.cycles.append({"kill_tick": tick})
            self.state, self.at = "away", tick + self.away[(len(self.cycles) - 1) % len(self.away)]
        elif self.state == "away" and tick >= self.at:
            with self.lock:
                self.waiting = set(self.procs)
            for p in self.procs:
                sup.restart(p, ["--resume"] if p.startswith("manager") else [])
            self.cycles[-1]["restart_tick"] = tick
            self.state = "back?"
        elif self.state == "back?" and not waiting:
            self.cycles[-1]["back_tick"] = tick  # every one's token came back by this tick
            self.state, self.at = "run", tick + self.gap


def _cycling_run(tmp_path, procs: list[str], duration: float, want: int) -> dict:
    """A lockstep run of the paper grid of `duration` s (a load step now and then) under Cycles;
    asserts what the issue's acceptance asks, for every cycle; returns the figures."""
    from services import launcher as L
    from services.drill_run import scenario_for, up_options
    from services.zsession import free_port

    steps = [LoadEvent(t=t, dg="DG2", part="I", scale=1.5 if n % 2 == 0 else 1 / 1.5)
             for n, t in enumerate(float(x) for x in np.arange(1.0, duration, 2.5))]
    d = Drill(name="restart-cycles", scenario="paper", duration=duration, keep_scenario_events=False,
              events=steps, criteria=NO_CRITERIA)
    tmp_path.mkdir(parents=True, exist_ok=True)
    sc, path = scenario_for(d, tmp_path)
    ep = f"tcp/127.0.0.1:{free_port()}"
    n_ticks = int(round(duration / d.period)) + 1
    hook = Cycles(procs, last_kill=n_ticks - 5000)  # the last cycle has 5000 ticks to come back in
    try:
        rc = L.run_up(up_options(d, path, tmp_path, listen=ep, wall_timeout=300), hook=hook)
    finally:
        kill_leftovers(ep)
    run = tmp_path / "run"
    rec = json.loads((run / "raw" / "recorder.json").read_text())
    plant = json.loads((run / "plant_stats.json").read_text())
    stamps = np.load(run / "plant_stats.stamp_ns.npy")
    done = [c for c in hook.cycles if "back_tick" in c]
    figures = []
    for n, c in enumerate(done):  # the ticks from their return to the next kill (or the end)
        end = hook.cycles[n + 1]["kill_tick"] if n + 1 < len(hook.cycles) else n_ticks - 1
        after = np.diff(stamps[c["back_tick"]:end + 1]) * 1e-9
        figures.append({**c, "slowest_tick_after_s": float(after.max()) if after.size else None,
                        "slowest_at_tick": int(c["back_tick"] + 1 + after.argmax()) if after.size else None,
                        "ticks_after": int(after.size)})
    out = {"cycles": figures, "rc": rc, "ticks": rec["ticks"], "plant_timeouts": plant["timeouts"],
           "ticks_per_s": plant["ticks_per_s"]}
    (tmp_path / "restarts.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out))
    assert rc == 0, out
    # every tick recorded (the plant's truth rows 0 .. duration/period, contiguous)
    assert rec["ticks"] == n_ticks and rec["truth"]["contiguous"] and rec["truth"]["missing_batches"] == 0, rec
    assert len(done) == len(hook.cycles) >= want, (len(done), want, hook.cycles)  # every cycle back
    for f in figures:
        assert f["ticks_after"] >= 100, f  # the run went on after their return
        assert f["slowest_tick_after_s"] < PEER_TIMEOUT, f  # no wait for a peer that cannot answer
    assert plant["timeouts"] == 0, plant["counters"]  # the plant waited for no one in vain
    assert plant["counters"].get("ack_timeouts", 0) == 0, plant["counters"]  # every ack reached the plant
    # the restarted controllers answered every tick but those they were away for (and the up to
    # 49 of their last unsent log batch that each SIGKILL loses)
    away = sum(c["back_tick"] - c["kill_tick"] + 50 for c in done)
    for p in procs:
        if p.startswith("controller/"):
            got = rec["logs"][p.split("/")[1]]["command_ticks"]
            assert got >= n_ticks - away, (p, got, n_ticks - away)
    return out


def test_two_controllers_killed_and_restarted_at_once(tmp_path):
    """Ten (DCMG_RESTART_RUNS) cycles in a row in one lockstep run: controller/0 and
    controller/2 killed at the same tick, started again at the same tick, back, the run goes
    on; every tick recorded, no tick after a return slower than the peer timeout."""
    want = int(os.environ.get("DCMG_RESTART_RUNS", "10"))
    _cycling_run(tmp_path, ["controller/0", "controller/2"], duration=5.0 * want, want=want)


def test_manager_and_controllers_restarted_together(tmp_path):
    procs = ["manager", "controller/1", "controller/3"]
    # the restarted controllers wait for their configs from the restarted manager (its start:
    # 5-10 s of wall time on this loaded 2-core machine, measured: back 3000-13000 ticks after
    # the restart), while the plant runs on at ~1000-1400 ticks/s: more plant time for them
    d = _drill("manager-and-two", procs, duration=20.0)
    fig = _run_and_check(d, tmp_path / "run", procs)
    print(json.dumps(fig))
