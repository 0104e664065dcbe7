"""`dcmg drill NAME|FILE --out DIR`: a scripted fault drill of the whole multi-process
system (docs/drills.md).

A drill file (TOML) names a scenario, a timeline of faults and events and the pass
criteria.  The drill runs `dcmg up` (lockstep by default) with the drill's plant
events in the scenario's timeline, injects the message-path faults
(services/faults.py, ``dcmg/<grid>/faults/set``) and the process faults (kill and
restart of a controller or the manager, through the launcher's supervisor) at their
plant times, then judges the recorded run against the criteria and writes
report.json, report.md and figures with the faults marked.  Exit code 0 when every
criterion holds, 1 when one fails, 2 on bad input.

The drill is in four modules: services/drill_files.py (the drill file Structs, the
built-in drills, loading and the timeline), services/drill_run.py (the scenario, the
run through the launcher, the fault Injector), services/drill_judge.py (the criteria,
from the recorded streams and the manager's typed record, services/records.py) and
services/drill_report.py (report.json, report.md, the figure).  This module is the
command line (`dcmg drill`, `dcmg fault`, ``python -m services.drill``) and re-exports
their public names (``from services import drill as D; D.load_drill(...)``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import msgspec

from . import faults as F
from . import protocol as P
from .drill_files import (Criteria, DeferredEvent, Drill, LinkFault, ProcessFault, builtin_names,
                          check_drill, event_label, fault_ends, load_drill, timeline)
from .drill_judge import analyse
from .drill_report import write_report
from .drill_run import ROLE, Injector, run_drill, scenario_for
from .options import DrillOptions, OptionsError, add_arguments, from_namespace

__all__ = ["Criteria", "DeferredEvent", "Drill", "LinkFault", "ProcessFault", "builtin_names", "check_drill",
           "event_label", "fault_ends", "load_drill", "timeline", "analyse", "write_report", "ROLE", "Injector", "run_drill",
           "scenario_for", "add_parser", "run", "run_fault", "main"]


# ---------------------------------------------------------------- CLI
def _args(p):
    add_arguments(p, DrillOptions)


def add_parser(subparsers):
    f = subparsers.add_parser("fault", help="inject message-path faults into a running system (faults/set)",
                              description="Publish a message-path fault (link drop, loss, delay, isolation) or "
                                          "clear them all, on faults/set of a running system; every controller "
                                          "applies it to the shares it receives.")
    _fault_args(f)
    f.set_defaults(_func=run_fault, _name="fault")
    p = subparsers.add_parser("drill", help="run a fault drill of the whole system and judge it",
                              description="Run a fault drill (a built-in one or a drill TOML file, "
                                          "docs/drills.md) on the whole multi-process system, judge it on the "
                                          "plant's ground truth and write report.json and report.md.")
    _args(p)
    p.set_defaults(_func=run)
    return p


def _fault_args(p):
    from .zsession import DEFAULT_ENDPOINT

    p.add_argument("kind", choices=[*F.KINDS, "clear"], help="the fault (clear: remove every fault)")
    p.add_argument("--grid", default="paper", help="grid name (the key chunk of dcmg/<grid>/...)")
    p.add_argument("--connect", default=DEFAULT_ENDPOINT, help="the launcher's router endpoint")
    p.add_argument("--dst", type=int, default=-1, help="listening DG (0-based; -1 every DG)")
    p.add_argument("--src", type=int, default=-1, help="sending DG (-1 every DG)")
    p.add_argument("--p", type=float, default=0.0, help="loss probability")
    p.add_argument("--delay-ticks", type=int, default=0, help="delay of each share [ticks] (kind delay)")
    p.add_argument("--jitter-ticks", type=int, default=0, help="extra random delay, uniform in 0..J [ticks]")
    p.add_argument("--from-tick", type=int, default=0, help="first plant tick (0: at once)")
    p.add_argument("--until-tick", type=int, default=-1, help="end tick (-1: open ended)")
    p.add_argument("--seed", type=int, default=0, help="seed of the loss and jitter draws")
    p.add_argument("--n", type=int, default=64, help="number of DGs of the grid (bounds check)")
    p.add_argument("--revision", type=int, default=None, help="FaultSet revision (default: wall clock ms)")


def run_fault(ns) -> int:
    """Publish one FaultSet (replacing the set in force) on dcmg/<grid>/faults/set."""
    from .zsession import client_config, open_session

    faults = [] if ns.kind == "clear" else [F.Fault(ns.kind, ns.dst, ns.src, ns.p, ns.delay_ticks,
                                                       ns.jitter_ticks, ns.from_tick, ns.until_tick, ns.seed)]
    try:
        for f in faults:
            F.check(f, ns.n)
    except ValueError as e:
        print(f"dcmg fault: error: {e}", file=sys.stderr)
        return 2
    rev = ns.revision if ns.revision is not None else int(time.time() * 1e3) % (1 << 40)
    fs = F.FaultSet(F.SCHEMA_VERSION, faults, rev, "dcmg fault")
    keys = P.Keys(ns.grid)
    with open_session(client_config(ns.connect)) as s:
        s.put(F.set_key(keys), F.encode(fs), **P.qos("faults"))  # reliable (protocol.QOS)
        time.sleep(0.2)  # let it leave before the session closes
    print(f"dcmg fault: published {ns.kind} on {F.set_key(keys)} (revision {rev})")
    return 0


def with_overrides(d: Drill, opts: DrillOptions) -> Drill:
    """The drill `d` with the command line's --mode, --execution, --primary-steps, --period and
    --sensor-noise on|off."""
    if opts.mode:
        d.mode = opts.mode
    if getattr(opts, "execution", None):
        d.execution = opts.execution
    if getattr(opts, "primary_steps", None) is not None:
        d.primary_steps = opts.primary_steps
        check_drill(d, f"drill {d.name} with --primary-steps {opts.primary_steps}")
    sn = getattr(opts, "sensor_noise", None)
    if sn is not None:
        d.sensor_noise = sn in (True, "on")
    if opts.period is not None:
        d.period = opts.period
        check_drill(d, f"drill {d.name} with --period {opts.period}")
    return d


def run_all(opts: DrillOptions) -> int:
    """`dcmg drill --all`: every built-in drill in turn, each judged and reported in
    <out>/<name>; a summary line per drill (pass, its failed criteria, wall time) and a
    total; 0 when all pass, 1 when one fails, 2 when one could not run."""
    base = Path(opts.out or "out/drill")
    rows, worst = [], 0
    names = builtin_names()
    for n, name in enumerate(names, 1):
        print(f"dcmg drill --all: [{n}/{len(names)}] {name}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            d = with_overrides(load_drill(name), opts)
            rep = run_drill(d, base / name, listen=opts.listen, timeout=opts.timeout, rt_priority=opts.rt_priority,
                            connect=opts.connect, wrap=opts.wrap)
        except (ValueError, OSError) as e:
            rows.append((name, "ERROR", str(e), time.monotonic() - t0))
            worst = 2
            continue
        failed = [c["name"] for c in rep["criteria"] if not c["pass"]]
        rows.append((name, "PASS" if rep["passed"] else "FAIL", "; ".join(failed), time.monotonic() - t0))
        worst = max(worst, 0 if rep["passed"] else 1)
    w = max(len(r[0]) for r in rows)
    for name, verdict, why, wall in rows:
        print(f"  {name:<{w}}  {verdict:5s} {wall:6.1f} s  {why}")
    ok = sum(r[1] == "PASS" for r in rows)
    print(f"dcmg drill --all: {ok} of {len(rows)} passed; reports in {base}/<name>/report.md")
    return worst


def chaos_grid(name: str | None):
    """(grid, grid file or None) of --grid: None the paper grid, a file, or a built-in grid name."""
    from importlib import resources

    from dcmg_model import scenarios
    from dcmg_model.io import load_grid

    if name is None:
        return scenarios.get("paper").grid, None
    p = Path(name)
    if not p.is_file():
        cand = resources.files("services") / "drills" / "grids" / f"{name}.toml"
        if not cand.is_file():
            known = sorted(q.name[:-5] for q in (resources.files("services") / "drills" / "grids").iterdir()
                           if q.name.endswith(".toml"))
            raise ValueError(f"--grid {name!r}: not a file nor a built-in grid ({', '.join(known)})")
        p = Path(str(cand))
    return load_grid(p), str(p.resolve())


def chaos_file(opts: DrillOptions) -> Path:
    """--chaos SEED: draw the schedule, write it as <out>/chaos-<seed>.toml; its path."""
    from .chaos import schedule, to_toml

    grid, grid_file = chaos_grid(opts.grid)
    d = schedule(grid, opts.chaos, opts.faults, grid_file=grid_file)
    base = Path(opts.out or f"out/drill/chaos-{grid.name}-{opts.chaos}")
    base.mkdir(parents=True, exist_ok=True)
    path = base / f"chaos-{opts.chaos}.toml"
    path.write_text(to_toml(d))
    load_drill(str(path))  # what is written is a valid drill file
    return path


def run(ns) -> int:
    """`dcmg drill` with parsed arguments (a DrillOptions, or the Namespace of its parser)."""
    try:
        opts = ns if isinstance(ns, DrillOptions) else from_namespace(DrillOptions, ns)
    except OptionsError as e:
        print(f"dcmg drill: error: {e}", file=sys.stderr)
        return 2
    if opts.list:
        for n in builtin_names():
            print(n)
        return 0
    if opts.all:
        if opts.drill is not None:
            print(f"dcmg drill: error: --all runs every built-in drill; it takes no drill ({opts.drill!r})",
                  file=sys.stderr)
            return 2
        return run_all(opts)
    if opts.chaos is not None:
        if opts.drill is not None:
            print(f"dcmg drill: error: --chaos draws its own drill; it takes no drill ({opts.drill!r})",
                  file=sys.stderr)
            return 2
        try:
            path = chaos_file(opts)
        except (ValueError, OSError) as e:
            print(f"dcmg drill: error: {e}", file=sys.stderr)
            return 2
        print(f"dcmg drill --chaos {opts.chaos}: wrote {path} (replay: dcmg drill {path})", flush=True)
        opts = msgspec.structs.replace(opts, drill=str(path), out=str(path.parent))
    elif opts.grid is not None:
        print("dcmg drill: error: --grid applies to --chaos only (a drill file names its own grid)", file=sys.stderr)
        return 2
    if opts.drill is None:
        print("dcmg drill: error: give a drill name or file (--list shows the built-in ones; --all runs them)",
              file=sys.stderr)
        return 2
    try:
        d = with_overrides(load_drill(opts.drill), opts)
        out = Path(opts.out or f"out/drill/{d.name}")
        rep = run_drill(d, out, listen=opts.listen, timeout=opts.timeout, rt_priority=opts.rt_priority,
                        connect=opts.connect, wrap=opts.wrap)
    except (ValueError, OSError) as e:
        print(f"dcmg drill: error: {e}", file=sys.stderr)
        return 2
    for c in rep["criteria"]:
        v = c["value"]
        print(f"  {'ok  ' if c['pass'] else 'FAIL'} {c['name']}: {v:.4g}" if isinstance(v, float)
              else f"  {'ok  ' if c['pass'] else 'FAIL'} {c['name']}: {v}", f"(limit {c['limit']})")
    print(f"dcmg drill {d.name}: {'PASS' if rep['passed'] else 'FAIL'}; wrote {out / 'report.md'}")
    return 0 if rep["passed"] else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="dcmg drill", description=__doc__.split("\n")[0])
    _args(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
