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
    d0 = initial_design(sc, opts.design)
    recs = []
    if opts.local_stages == "dg":
        d0, recs = dg_local_stages(sc, d0, opts)
    m = Manager(sc, d0, opts)
    m.core.local_stages = recs
    return m.run()


def dg_local_stages(sc, d0, opts: ManagerOptions):
    """(design, records): the DGs' own local stages gathered from the bus (in a child process:
    this one opens no Zenoh session before the Manager forks its solver), each re-checked, and
    the global stage on the accepted gains (services/local_stages.py); the starting design `d0`
    when the global stage has no certified design on them (said, and recorded)."""
    import msgspec
    import numpy as np

    from codesign.errormodel import DesignError

    from .. import security
    from ..local_stages import adopt, collect
    from ..records import LocalStageRecord
    from ..runtime import log

    name = "manager" if opts.manager_id == 0 else f"manager/{opts.manager_id}"
    msgs, bad = collect(opts.zenoh.connect, sc.grid.name, sc.grid.N, opts.local_timeout_s)
    for b in bad:
        log(name, f"local stage refused: {b}", "warning")
    log(name, f"local stages: {len(msgs)} of {sc.grid.N} DGs published one")
    try:
        d, recs = adopt(sc, d0, msgs, security.load_key())
    except (DesignError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        log(name, f"no certified design on the DGs' local stages ({e}); the starting design stays", "warning")
        return d0, [LocalStageRecord(dg=i, accepted=False, why=f"global stage: {e}") for i in range(sc.grid.N)]
    for r in recs:
        if r["accepted"]:
            log(name, f"local stage of DG {r['dg']} accepted (re-checked: max eig {r['max_eig_F']:.3e} < 0, "
                      f"P min eig {r['min_eig_P']:.3e} > 0, gain {r['gain_used_V']:.4g} of {r['headroom_V']:.4g} V)")
        else:
            log(name, f"local stage of DG {r['dg']} refused: {r['why']}; {r.get('kept', '')}", "warning")
    log(name, f"global stage on the DGs' local gains: certified {d.certificate.valid}, "
              f"{recs[0].get('global_s', 0.0):.2f} s")
    fields = set(LocalStageRecord.__struct_fields__)
    return d, [msgspec.convert({k: v for k, v in r.items() if k in fields}, LocalStageRecord) for r in recs]


add_parser, main = service_cli("manager", "topology manager (a Zenoh service)", sys.modules[__name__ + ".service"].__doc__,
                               ManagerOptions, run)
