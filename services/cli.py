"""The ``dcmg`` command line (console script ``dcmg = services.cli:main``).

Subcommands are registered with :func:`subcommand`; adding one is one decorated
function that takes the parsed ``argparse.Namespace`` and returns an exit code::

    @subcommand("design", "co-design controller and communication topology",
                arg("--scenario", default="paper"), arg("--out", default="out"))
    def design(ns) -> int:
        ...
        return 0

Bad input (unknown scenario, bad TOML, a wrong unit, a missing file, ...) raises
GridError / CliError / OSError inside a subcommand; :func:`main` turns it into one
line ``dcmg <cmd>: error: ...`` on stderr and exit code 2, never a traceback.
Heavy imports happen inside the subcommand functions so ``dcmg --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable


class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


@dataclass
class Subcommand:
    name: str
    help: str
    args: list = field(default_factory=list)
    func: Callable | None = None


SUBCOMMANDS: dict[str, Subcommand] = {}


def arg(*flags, **kw):
    """An argument of a subcommand (the arguments of ``ArgumentParser.add_argument``)."""
    return (flags, kw)


def subcommand(name: str, help: str, *args):
    """Register ``func(ns) -> int`` as ``dcmg <name>`` with the given :func:`arg` arguments."""

    def deco(func):
        if name in SUBCOMMANDS:
            raise RuntimeError(f"subcommand {name!r} registered twice")
        SUBCOMMANDS[name] = Subcommand(name, help, list(args), func)
        return func

    return deco


def package_version() -> str:
    """The installed package's version (pyproject.toml's when run from a source tree)."""
    try:
        from importlib.metadata import PackageNotFoundError, version

        return version("dcmg")
    except PackageNotFoundError:  # pragma: no cover - a source tree without the package installed
        import tomllib
        from pathlib import Path

        return tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())["project"]["version"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dcmg",
        description="DC microgrid: dissipativity-based control and communication-topology co-design.")
    p.add_argument("--version", action="version", version=f"dcmg {package_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for sc in SUBCOMMANDS.values():
        sp = sub.add_parser(sc.name, help=sc.help, description=sc.help)
        for flags, kw in sc.args:
            sp.add_argument(*flags, **kw)
        sp.set_defaults(_func=sc.func, _name=sc.name)
    _add_codesign_parsers(sub)
    _add_service_parsers(sub)
    from .runtime import add_log_flags, show_defaults  # (the service modules above import it anyway)

    for sp in sub.choices.values():  # -v / -q on every subcommand (service_cli adds its own)
        if "--verbose" not in sp._option_string_actions:
            add_log_flags(sp)
        show_defaults(sp)
    return p


def _add_codesign_parsers(sub) -> None:
    """`dcmg design` and `dcmg verify` from codesign.cli_support (issue 3)."""
    try:
        from codesign import cli_support
    except ImportError:
        return
    for name, add in (("design", cli_support.add_design_parser), ("verify", cli_support.add_verify_parser)):
        sp = add(sub)
        sp.set_defaults(_func=sp.get_default("func"), _name=name)


# The Zenoh services (issue 4): each module's add_parser(subparsers) adds its subcommand
# and sets _func to its run(ns).  Listed by module; a module that is absent is skipped.
SERVICE_MODULES = ("services.plant", "services.controller", "services.manager", "services.recorder",
                   "services.monitor", "services.dashboard", "services.launcher", "services.router",
                   "services.drill")


def _add_service_parsers(sub) -> None:
    import importlib

    for mod_name in SERVICE_MODULES:
        try:
            mod = importlib.import_module(mod_name)
        except ImportError:
            continue
        if not hasattr(mod, "add_parser"):
            continue
        sp = mod.add_parser(sub)
        if sp is not None:
            sp.set_defaults(_name=sp.prog.split()[-1])


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    ns = parser.parse_args(argv)  # argparse itself exits 2 with a one-line message on bad flags
    if getattr(ns, "command", None) is None:  # bare `dcmg`: the help, not an error
        parser.print_help()
        return 0
    from .runtime import apply_log_flags

    restore = apply_log_flags(ns)
    try:
        return _call(ns)
    finally:
        restore()


def _call(ns) -> int:
    from dcmg_model.schema import GridError

    try:
        import msgspec
        decode_errors: tuple = (msgspec.DecodeError, msgspec.ValidationError)
    except ImportError:  # pragma: no cover
        decode_errors = ()
    try:
        return int(ns._func(ns) or 0)
    except (CliError, GridError, OSError, *decode_errors) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"dcmg {ns._name}: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"dcmg {ns._name}: interrupted", file=sys.stderr)
        return 130


# ---------------------------------------------------------------- shared helpers
def load_scenario_arg(name: str, n: int | None = None, seed: int | None = None,
                      threshold: float | None = None):
    """--scenario NAME|FILE [--n N --seed S --threshold T] -> Scenario."""
    from dcmg_model import scenarios

    if name == "random":
        kw = {"N": 4 if n is None else n, "seed": 0 if seed is None else seed, "threshold": threshold}
        return scenarios.get("random", **kw)
    if n is not None or seed is not None or threshold is not None:
        raise CliError(f"--n/--seed/--threshold apply only to --scenario random, not {name!r}")
    return scenarios.get(name)


def _progress_printer(label: str):
    from codesign.cli_support import progress_wanted

    tty = progress_wanted(sys.stderr)
    last = [-1]

    def cb(t: float, T: float) -> None:
        pct = int(100 * t / T) if T > 0 else 100
        if tty:
            print(f"\r{label}: {pct:3d}% (t = {t:.2f} / {T:g} s)", end="" if pct < 100 else "\n",
                  file=sys.stderr, flush=True)
        elif pct // 10 != last[0] // 10 or pct == 100 and last[0] != 100:
            print(f"{label}: {pct:3d}% (t = {t:.2f} / {T:g} s)", file=sys.stderr, flush=True)
        last[0] = pct

    return cb


# ---------------------------------------------------------------- dcmg streams
@subcommand(
    "streams", "decode a recorded run's streams into one table per stream",
    arg("file", help="raw/streams.parquet of a run (dcmg up / drill --out DIR: DIR/raw/streams.parquet); "
        "a recorder killed before it combined its parts: the same path, its streams.parts are read"),
    arg("--out", default=None, help="write each stream as OUT/<stream>.parquet with decoded columns "
        "(pandas.read_parquet); without it only the list is printed"),
    arg("--only", default=None, help="comma list of streams, e.g. telemetry,config (default: every stream)"),
)
def streams_cmd(ns) -> int:
    """Print every stream of a recorded run with its rows and columns; write them decoded."""
    from .stream_frames import frames, names

    kinds = None if ns.only is None else [k.strip() for k in ns.only.split(",") if k.strip()]
    fr = frames(ns.file, kinds)
    if kinds is not None and (missing := sorted(set(kinds) - set(fr))):
        have = names(ns.file)
        raise CliError(f"--only: no stream {', '.join(missing)} in {ns.file} (it has: {', '.join(have) or 'none'})")
    for name, df in fr.items():
        print(f"{name:<10} {len(df):7d} rows  {df.shape[1]:3d} columns")
    if ns.out is not None:
        out = Path(ns.out)
        out.mkdir(parents=True, exist_ok=True)
        for name, df in fr.items():
            df.to_parquet(out / f"{name}.parquet", index=False)
        print(f"wrote {len(fr)} files to {out}")
    return 0


# ---------------------------------------------------------------- dcmg simulate
@subcommand(
    "simulate", "simulate a scenario offline; writes trace.parquet, metrics.json and figures",
    arg("--scenario", default="paper", help="built-in name (paper, random), a scenario TOML file, or a grid "
        "TOML file (its nominal loads, no events, 10 s)"),
    arg("--n", type=int, default=None, help="number of DGs (random scenario)"),
    arg("--seed", type=int, default=None, help="random seed (random scenario)"),
    arg("--threshold", type=float, default=None, help="line distance threshold (random scenario)"),
    arg("--controller", choices=["hierarchical", "droop"], default=None,
        help="control law (default: hierarchical with --design, else droop)"),
    arg("--design", default=None, help="design.json from `dcmg design` (needed by hierarchical)"),
    arg("--period", "--control-period", dest="control_period", type=float, default=None, metavar="SECONDS",
        help="sample-and-hold controller at this period (default: continuous)"),
    arg("--redesign", action="store_true",
        help="re-choose the operating point (V_r, I_s, u_S) at every event, as the manager does "
             "(default: keep the design's operating point)"),
    arg("--sensor-noise", choices=["on", "off"], default=None,
        help="what the sampled controllers read (dcmg_model/sensors.py, as the plant service): "
             "'on' = the 16-bit chain with 0.1 %% / 0.5 %% of full scale noise, 'off' = the states "
             "(default: on with --control-period, off in continuous mode)"),
    arg("--sensor-seed", type=int, default=0, help="seed of the sensors' noise (default: 0, the plant's)"),
    arg("--execution", choices=["networked", "converter"], default="networked",
        help="with --period and --design: where the law runs (docs/theory.md \"Two executions\"): networked "
             "(the whole law per period) or converter (the network part per period, the local PI in the "
             "converters at the primary rate) (default: networked)"),
    arg("--primary-steps", type=int, default=10, help="converter execution: primary periods per control "
        "period (default: 10)"),
    arg("--out", default="out/simulate", help="output directory"),
)
def cmd_simulate(ns) -> int:
    scenario = load_scenario_arg(ns.scenario, ns.n, ns.seed, ns.threshold)
    controller = ns.controller or ("hierarchical" if ns.design else "droop")
    if controller == "hierarchical" and not ns.design:
        raise CliError("--controller hierarchical needs --design FILE (its gains come from the "
                       "co-design); run `dcmg design` first")
    if ns.control_period is not None and not ns.control_period > 0:
        raise CliError(f"--period (--control-period) = {ns.control_period} must be positive")
    noise = ns.sensor_noise or ("on" if ns.control_period is not None else "off")
    if noise == "on" and ns.control_period is None:
        raise CliError("--sensor-noise on needs --control-period (the sensors are sampled with the controller)")
    if not 0 <= ns.sensor_seed < 2 ** 63:
        raise CliError(f"--sensor-seed = {ns.sensor_seed} must be in 0 .. 2^63 - 1")
    if ns.execution == "converter" and (ns.control_period is None or not ns.design):
        raise CliError("--execution converter needs --period SECONDS and --design FILE (the converters run "
                       "the design's local law at the primary rate)")
    if not 1 <= ns.primary_steps <= 10000:
        raise CliError(f"--primary-steps = {ns.primary_steps} must be in 1 .. 10000")
    from dcmg_model.equilibrium import operating_point
    from dcmg_model.figures import write_figures
    from dcmg_model.metrics import metrics
    from dcmg_model.model import DroopLaw
    from dcmg_model.simulate import simulate, write_trace

    grid = scenario.grid
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)

    def redesign(g, st):
        return operating_point(g, st.loads, st.closed, ~st.tripped)

    from dcmg_model.sensors import SensorModel

    def run(law, name):
        cb = None if ns.quiet else _progress_printer(f"simulate {scenario.name} ({name})")
        rd = redesign if (hasattr(law, "set_operating_point") and ns.redesign) else None
        sens = SensorModel.for_grid(grid, noise == "on", ns.sensor_seed)  # a fresh model per run
        ex = ns.execution if hasattr(law, "local") else "networked"  # the droop baseline: networked
        res = simulate(scenario, law, control_period=ns.control_period, redesign=rd, progress=cb,
                       sensors=sens, execution=ex, primary_steps=ns.primary_steps if ex == "converter" else 1)
        res.meta["sensor_noise"] = noise
        return res

    runs = {}
    if ns.design:
        from codesign.artifact import load_design

        hier = load_design(ns.design).law(grid)
        runs["hierarchical"] = run(hier, "hierarchical")
        # the baseline gets the same inner-loop gains as the design (a fair comparison)
        runs["droop"] = run(DroopLaw(grid, K0=hier.K0), "droop")
    else:
        runs["droop"] = run(DroopLaw(grid), "droop")
    main_run = runs[controller]
    others = {k: v for k, v in runs.items() if k != controller}
    write_trace(main_run, out / "trace.parquet")
    m = metrics(main_run)
    if others:
        m["comparison"] = {k: metrics(v) for k, v in others.items()}
    (out / "metrics.json").write_text(json.dumps(m, indent=2))
    figs = write_figures(main_run, out, compare=others)
    s = m["summary"]
    print(f"scenario {scenario.name}: {controller}, {main_run.meta['mode']}, "
          f"{main_run.meta['duration_s']:g} s simulated in {main_run.meta['wall_time_s']:.2f} s "
          f"({main_run.meta['speed_ratio']:.0f}x real time)")
    print(f"max deviation {100 * s['max_dev_rel']:.2f} %, worst end-of-stage error "
          f"{100 * s['max_end_error_rel']:.3f} %, worst end-of-stage sharing spread "
          f"{100 * s['max_sharing_spread_end']:.2f} %")
    for st in m["stages"]:  # per stage: sharing 1 s after its event and at its end, voltages at its end
        f1 = st["sharing_spread_from_1s"]
        print(f"  stage {st['index']} t = {st['t0']:g} s ({st['event'] or 'initial'}): sharing spread "
              + (f"from 1 s {100 * f1:.3f} %, " if f1 is not None else "")
              + f"end {100 * st['sharing_spread_end']:.3f} %; end max |V - V_ref| {100 * st['end_error_ref_rel']:.3f} %,"
              f" |mean V - V_ref| {100 * st['V_mean_end_rel']:.3f} %")
    print(f"wrote {out / 'trace.parquet'}, {out / 'metrics.json'}, " + ", ".join(str(f) for f in figs))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
