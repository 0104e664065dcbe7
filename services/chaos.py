"""Randomised fault schedules (issue 17 item 4): `dcmg drill --chaos SEED [--faults K] [--grid G]`.

:func:`schedule` draws K faults from the fault types below for a grid, with a seeded
``random.Random`` (the same seed and grid give the same drill), places them one after the
other in *slots* whose length leaves each fault its judging window (the fault, its handling,
then ``after_s`` = 1 s and more before the next one), and returns an ordinary
:class:`services.drill_files.Drill`; :func:`to_toml` writes it as a drill file, so that a
failing seed is replayed exactly with ``dcmg drill FILE``.  It is judged with the standard
criteria (voltage band during and after, sharing within 2 % in each island, every re-design
certified, every tick recorded).

Fault types (``KINDS``) and their slots [s of plant time]:

==================  ===========================================================  =====
kind                what                                                         slot
==================  ===========================================================  =====
``link-drop``       one consensus link between physical neighbours dropped        3
                    for good (at most one per drill: lost links are not restored)
``link-loss``       10 % loss on every link for 2 s                               5
``link-delay``      2 ticks + up to 2 of jitter on every link for 2 s             5
``link-isolate``    every link to and from one DG dropped for 2 s (at most one)   5
``controller-kill`` one controller SIGKILLed, started again 3 s later             9
``double-kill``     two controllers killed at the same tick, both started again   9
                    at the same tick 3 s later (needs N >= 3)
``manager-kill``    the manager SIGKILLed and started again at once (--resume)    7
``line-outage``     a line opens (a split where it is a bridge), recloses 4 s     8
                    later (a close between islands goes through the synchronism
                    check)
``load-step``       half of one DG's constant-current load switched on, or off     3
                    again, through a 100 ms soft start
``dg-trip``         one DG's breaker trips, recloses (the DG joins) 3 s later;     7
                    the 200 ms after the trip are left out of the band during
                    (``ignore_during``): the trip interrupts the DG's current at
                    once, a breaker step that no controller holds within 5 %
                    (docs/drills.md, "The voltage band"); the band after is judged
``dg-leave``        one DG leaves gracefully, joins again 3 s later               7
==================  ===========================================================  =====

Spacing rules: the slots do not overlap, and each holds its fault *and its recovery* (the
restart, the reclose, the rejoin, the end of a loss/delay/isolation), so at most one DG is
out of the control loop at a time (two for a double kill) and every fault is judged on a
window of its own; a restarted process gets 6 s of plant time before the next slot (it needs
2-6 s of wall time to be back; the lockstep plant runs at about 1000 ticks/s meanwhile).  The
schedule starts at 0.5 s; the duration is the end of the last slot plus 1 s.
"""

from __future__ import annotations

import random

from dcmg_model.schema import DGLeaveEvent, DGTripEvent, LineEvent, LoadEvent

from .drill_files import Criteria, Drill, LinkFault, ProcessFault

KINDS = ("link-drop", "link-loss", "link-delay", "link-isolate", "controller-kill", "double-kill",
         "manager-kill", "line-outage", "load-step", "dg-trip", "dg-leave")
# a restarted process needs 2-6 s of wall time to be back (imports, session, config), the
# lockstep plant runs on meanwhile at about 1000 ticks/s: its slot leaves it 6 s after the restart
# (the 2 s link faults and the lines get more: their end and a reclose are handled by a re-design
# each - a restored link, a line state the table may not hold yet: measured up to 2.5 s)
SLOT = {"link-drop": 3.0, "link-loss": 5.0, "link-delay": 5.0, "link-isolate": 5.0, "controller-kill": 9.0,
        "double-kill": 9.0, "manager-kill": 7.0, "line-outage": 8.0, "load-step": 3.0, "dg-trip": 7.0,
        "dg-leave": 7.0}
AWAY_S = 3.0  # [s] a killed controller is away this long
BACK_S = 3.0  # [s] a DG is back this long after it went
LINE_BACK_S = 4.0  # [s] a line recloses this long after it opened
START_S = 0.5
TRIP_IGNORE_S = 0.2  # [s] after a DG trip, left out of band_during (a breaker step: docs/drills.md)


def schedule(grid, seed: int, faults: int = 4, scenario: str = "paper", grid_file: str | None = None,
             kinds=KINDS) -> Drill:
    """A drill of `faults` faults drawn with `seed` for `grid` (module doc)."""
    if faults < 1:
        raise ValueError(f"--faults = {faults}: at least one fault")
    bad = [k for k in kinds if k not in SLOT]
    if bad:
        raise ValueError(f"chaos: unknown fault kind(s) {bad}; known: {', '.join(KINDS)}")
    rng = random.Random(seed)
    N = grid.N
    nbrs = sorted({(min(a, b), max(a, b)) for a, b in ((grid.dg_index(ln.from_), grid.dg_index(ln.to))
                                                           for ln in grid.lines)})
    load_on = [False] * N
    used: set[str] = set()
    d = Drill(name=f"chaos-{seed}", scenario=scenario, grid=grid_file, keep_scenario_events=False,
              description=f"chaos schedule: seed {seed}, {faults} faults on grid {grid.name!r} "
                          f"(services/chaos.py; replay: dcmg drill THIS_FILE)",
              criteria=Criteria(band_during=0.05, band_after=0.01, after_s=1.0, sharing_after=0.02,
                                certified=True))
    t = START_S
    for _ in range(faults):
        options = [k for k in kinds if _possible(k, N, nbrs, used)]
        kind = rng.choice(options)
        _add(d, kind, t, rng, grid, nbrs, load_on, seed)
        if kind in ("link-drop", "link-isolate"):
            used.add(kind)
        t += SLOT[kind]
    d.duration = round(t + 1.0, 3)
    d.faults.sort(key=lambda f: f.t)
    d.events.sort(key=lambda e: e.t)
    return d


def _possible(kind: str, N: int, nbrs, used) -> bool:
    if kind in used:
        return False  # one permanent link loss / one isolation per drill
    if kind == "double-kill":
        return N >= 3
    if kind == "link-drop":
        return bool(nbrs)
    if kind in ("dg-trip", "dg-leave", "controller-kill", "link-isolate"):
        return N >= 2
    return True


def _add(d: Drill, kind: str, t: float, rng: random.Random, grid, nbrs, load_on, seed: int) -> None:
    N = grid.N
    name = lambda i: grid.dgs[i].name  # noqa: E731
    if kind == "link-drop":
        a, b = rng.choice(nbrs)
        dst, src = (a, b) if rng.random() < 0.5 else (b, a)
        d.faults.append(LinkFault(t=t, kind="drop", dst=dst, src=src))
    elif kind == "link-loss":
        d.faults.append(LinkFault(t=t, kind="loss", p=0.1, until=t + 2.0, seed=seed))
    elif kind == "link-delay":
        d.faults.append(LinkFault(t=t, kind="delay", delay_ticks=2, jitter_ticks=2, until=t + 2.0, seed=seed))
    elif kind == "link-isolate":
        d.faults.append(LinkFault(t=t, kind="isolate", dst=rng.randrange(N), until=t + 2.0))
    elif kind == "controller-kill":
        d.faults.append(ProcessFault(t=t, process=f"controller/{rng.randrange(N)}", restart=True,
                                     restart_at=t + AWAY_S))
    elif kind == "double-kill":
        i, j = rng.sample(range(N), 2)
        for k in sorted((i, j)):
            d.faults.append(ProcessFault(t=t, process=f"controller/{k}", restart=True, restart_at=t + AWAY_S))
    elif kind == "manager-kill":
        d.faults.append(ProcessFault(t=t, process="manager", restart=True))
    elif kind == "line-outage":
        ln = grid.lines[rng.randrange(grid.L)].name
        d.events += [LineEvent(t=t, line=ln, closed=False), LineEvent(t=t + LINE_BACK_S, line=ln, closed=True)]
    elif kind == "load-step":
        i = rng.randrange(N)
        load_on[i] = not load_on[i]
        d.events.append(LoadEvent(t=t, dg=name(i), part="I", scale=0.5 if load_on[i] else 0.0, ramp=0.1))
    elif kind == "dg-trip":
        i = rng.randrange(N)
        d.events += [DGTripEvent(t=t, dg=name(i)), DGTripEvent(t=t + BACK_S, dg=name(i), reclose=True)]
        d.criteria.ignore_during.append([t, round(t + TRIP_IGNORE_S, 6)])
    elif kind == "dg-leave":
        i = rng.randrange(N)
        d.events += [DGLeaveEvent(t=t, dg=name(i)), DGTripEvent(t=t + BACK_S, dg=name(i), reclose=True)]
    else:  # pragma: no cover - KINDS and SLOT are checked in schedule
        raise ValueError(kind)


def to_toml(d: Drill) -> str:
    """The drill as a drill file (docs/drills.md), loadable with drill_files.load_drill."""
    from dcmg_model.io import dumps_toml

    return "# generated by services/chaos.py - replay: dcmg drill THIS_FILE\n" + dumps_toml(d)
