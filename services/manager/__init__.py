"""`dcmg manager`: the topology manager (docs/architecture.md).

The parts, each small enough to read in one sitting:

* :mod:`.estimate` - the load estimate from the measured telemetry (pure, no Zenoh);
* :mod:`.detect` - the lost-link detector and the change detector (pure, no Zenoh);
* :mod:`.redesign` - the immediate reaction, the certified re-design (Redesigner and
  its contingency table), the linearised check of what the plant runs, the solver process;
* :mod:`.contingency` - the thread that keeps the table filled;
* :mod:`.epochs` - epochs, per-DG configs, reconfiguration records, the saved state;
* :mod:`.service` - the Zenoh wiring and the worker (:class:`Manager`).
"""

from __future__ import annotations

import sys

from ..options import ManagerOptions
from ..runtime import service_cli
from .detect import (LOAD_SETTLE_MAX_TICKS, LOAD_SETTLE_TICKS, LOST_AFTER_S, LOST_AFTER_TICKS,  # noqa: F401
                     ChangeDetector, LostLinkDetector)
from .epochs import STATE_FILE, EpochBook  # noqa: F401
from .redesign import Redesigner, SolverProcess, actual_check, held_commands, reaction  # noqa: F401
from .service import Manager


def initial_design(scenario, path: str | None, execution: str = "networked", period: float = 1e-3,
                   primary_steps: int = 10):
    """The design to start from: design.json at `path`, or the co-design of `scenario` for the
    run's execution and control period (codesign.problem.Options: the secondary stage checks
    the loop as it will run; the converter's local stage, the local loop at the primary period)."""
    from codesign.artifact import load_design
    from codesign.pipeline import design
    from codesign.problem import Options

    if path:
        return load_design(path)
    # secondary_earns off: a run's scenario may be a drill's timeline (the events only the plant
    # and the judge know); the secondary rule simulates a scenario's events, so it is for the
    # engineer's design scenario (`dcmg design`), never for the timeline a run is drilled with
    return design(scenario, options=Options(execution=execution, control_period=float(period),
                                            primary_steps=int(primary_steps), secondary_earns=False))


def run(opts: ManagerOptions) -> int:
    """Run with parsed options (`dcmg manager` calls this)."""
    sc = opts.scenario.load()
    return Manager(sc, initial_design(sc, opts.design), opts).run()


add_parser, main = service_cli("manager", "topology manager (a Zenoh service)", sys.modules[__name__ + ".service"].__doc__,
                               ManagerOptions, run)
