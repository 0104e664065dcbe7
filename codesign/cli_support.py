"""CLI pieces for `dcmg design` and `dcmg verify` (wired into services/cli.py by the lead).

    dcmg design --scenario NAME|FILE [--n N --seed S] [--formulation paper|robust]
                [--graph soft|hard] [--structure full|pi] --out design.json [--figure topo.png]
    dcmg verify design.json [--scenario NAME|FILE] [--no-sim] [--report report.json]
                [--execution networked|converter --secondary-period T --primary-steps M --latency-ms X]

`design` prints a summary table and writes design.json and a topology figure (physical lines
and communication links); an infeasible design prints the stage that failed and the nearest
numbers and exits 2 (never a traceback).  `verify` re-runs the independent verification
(codesign.verify) and exits 1 if any check fails.
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

import numpy as np


def add_design_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("design", help="co-design local/global controllers and the communication topology",
                              description="Co-design a grid: the operating point (V_r, I_s), the local "
                                          "controllers and their certificates, the consensus gains and which "
                                          "communication links exist; writes design.json and a topology figure.")
    p.add_argument("--scenario", required=True, help="built-in name (paper, random, authors6) or a TOML file")
    p.add_argument("--n", type=int, default=None, help="number of DGs (random)")
    p.add_argument("--seed", type=int, default=None, help="seed (random)")
    p.add_argument("--family", default=None,
                   help="parameter family of the random grid: paper (default), lv24, telecom48, dc380 "
                        "(docs/model.md 'Parameter families')")
    p.add_argument("--local-method", choices=("auto", "scan", "synthesis"), default="auto",
                   help="robust local stage: the pole-placement scan, the synthesis LMI, or auto (the scan where "
                        "it meets the decay requirement with a stable 1 ms sampled loop, else the synthesis)")
    p.add_argument("--formulation", choices=("paper", "robust"), default="robust",
                   help="paper: the paper's local and global LMIs as printed; robust: searched local gains "
                        "with LMI certificates and the network dissipation LMI (docs/formulations.md)")
    p.add_argument("--graph", choices=("soft", "hard"), default="soft",
                   help="communication-cost model of the topology design: soft (weighted l1) or hard "
                        "(mixed-integer link choice) (docs/theory.md)")
    p.add_argument("--structure", choices=("full", "pi"), default=None,
                   help="local gains: full = [k_V, k_I, k_v], pi = [k_V, 0, k_v] (default: robust full, paper pi)")
    p.add_argument("--execution", choices=("networked", "converter"), default="networked",
                   help="the execution the design is for (docs/theory.md \"Two executions\"): networked (default; "
                        "the whole law per --period) or converter (the local law in the converters' firmware at "
                        "--period / --primary-steps, the network part per --period, one period late): the "
                        "secondary stage checks that sampled loop, the local stage the local loop at its rate; "
                        "recorded in the design (the manager re-designs the same way)")
    p.add_argument("--period", type=float, default=1e-3, metavar="SECONDS",
                   help="control period: the networked h, the converter's secondary period (default 0.001)")
    p.add_argument("--primary-steps", type=int, default=10, metavar="M",
                   help="converter execution: firmware periods per control period (default 10)")
    p.add_argument("--decay-rate", type=float, default=0.25, metavar="PER_S",
                   help="robust local stage: required decay rate of the networked loop [1/s] (default 0.25; a "
                        "converter design can ask more: its local loop runs at the primary rate)")
    p.add_argument("--out", required=True, help="design.json to write")
    p.add_argument("--figure", default=None, help="topology figure (default: <out>.topology.png)")
    p.add_argument("--no-verify", action="store_true",
                   help="skip the independent verification (eigenvalues, H-inf, simulation) stored in the artifact")
    p.set_defaults(func=cmd_design)
    return p


def add_verify_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("verify", help="independent verification of a design.json",
                              description="Check a design.json independently of the solver that made it: "
                                          "the certificate's eigenvalues, the linearised closed loop, the "
                                          "H-infinity norm and a nonlinear simulation; exits 1 when a check fails.")
    p.add_argument("design", help="design.json")
    p.add_argument("--scenario", default=None,
                   help="scenario whose load sequence is simulated (default: the paper sequence on the design's grid)")
    p.add_argument("--no-sim", action="store_true", help="skip the nonlinear simulation")
    p.add_argument("--report", default=None, help="write the full report (JSON)")
    p.add_argument("--execution", choices=("networked", "converter"), default="networked",
                   help="networked (default): the checks of the whole law per control period; converter: also "
                        "the sampled-data loop of the converter execution (network part per secondary period, "
                        "delayed one period plus --latency-ms; the local law in the firmware at the primary "
                        "rate): spectral radius, margins of the secondary period and of the delay, a nonlinear "
                        "run (docs/theory.md \"Two executions\")")
    p.add_argument("--secondary-period", type=float, default=None, metavar="SECONDS",
                   help="converter execution: the secondary period T_s (default 0.001)")
    p.add_argument("--primary-steps", type=int, default=None, metavar="M",
                   help="converter execution: primary periods per secondary period (default 10: h_p = T_s / M)")
    p.add_argument("--latency-ms", type=float, default=None, metavar="MS",
                   help="converter execution: the transport latency added to one period of set-point delay "
                        "(default 0; rounded up to primary periods)")
    p.add_argument("--margin-scan-ms", type=float, default=None, metavar="MS",
                   help="converter execution: how far the margins are scanned (default 100 ms)")
    p.set_defaults(func=cmd_verify)
    return p


def _fmt(x, nd=4):
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{nd}g}"
    return str(x)


def summary_table(design) -> str:
    g = design.grid
    rows = [f"design {g.name}: formulation {design.formulation}, graph {design.graph}, N = {g.N}, L = {g.L}",
            f"{'DG':6s} {'k_V':>9s} {'k_I':>9s} {'k_v':>10s} {'nu':>9s} {'rho':>9s} {'V_r [V]':>9s} {'links in':>10s}"]
    for i, (d, e) in enumerate(zip(g.dgs, design.local)):
        lin = ",".join(g.dgs[j].name for a, j in design.global_.links if a == i)
        rows.append(f"{d.name:6s} {e.K0[0]:9.4g} {e.K0[1]:9.4g} {e.K0[2]:10.4g} {_fmt(e.nu):>9s} {_fmt(e.rho):>9s} "
                    f"{design.equilibrium.V_r[i]:9.4f} {lin:>10s}")
    k = np.array(design.global_.k)
    c = design.certificate
    rows.append(f"links {len(design.global_.links)}, max |k_ij| = {np.abs(k).max():.4g} V per A/kW, "
                f"gamma = {design.global_.gamma:.4g}")
    rows.append(f"certificate: valid = {c.valid}, min eig W = {c.min_eig:.3e}, slack = {c.slack_trace}, "
                f"{c.solver} {c.status}; time {design.timing.total_s:.2f} s (solver {design.timing.solver_s:.2f} s)")
    sec = getattr(design, "secondary", None)
    if sec is not None:
        if sec.c > 0:
            ce = sec.certificate
            ch = (sec.figures.get("chosen") or {})
            rows.append(f"secondary layer: kappa = {sec.c:.4g} x link weights [V/s per A/kW], T_p = {sec.T_p:g} s, on "
                        f"{int(np.count_nonzero(np.array(sec.kappa)) // 2)} links; extended loop certified = "
                        f"{sec.certified} (min eig W = {ce.get('min_eig', float('nan')):.3e}, slack 0, "
                        f"{ce.get('solver', '-')} {ce.get('status', '-')}); predicted worst spread "
                        f"{100 * ch.get('worst', float('nan')):.3g} % 1-2 s after an event, references held")
        else:
            rows.append(f"secondary layer: none (kappa = 0): {sec.reason}")
    v = design.verification
    if v.hinf_norm is not None:
        rows.append(f"verification: max Re(eig) = {v.max_real_eig:.4g} 1/s, H-inf = {v.hinf_norm:.4g} (gamma {design.global_.gamma:.4g})")
    if v.secondary:
        rows.append(f"extended loop (delta states, invariant subspace): max Re(eig) = {v.secondary['max_real_eig']:.4g} 1/s, "
                    f"H-inf = {v.secondary['hinf_norm']:.4g} (gamma {design.global_.gamma:.4g})")
    return "\n".join(rows)


def topology_figure(design, path) -> None:
    from matplotlib.figure import Figure  # no pyplot: the user's backend is left alone
    g = design.grid
    pos = np.array([[d.position.x, d.position.y] for d in g.dgs])
    fig = Figure(figsize=(9, 4.2))
    axs = fig.subplots(1, 2)
    for ax, title in zip(axs, ("physical lines", f"communication ({design.graph} graph)")):
        ax.set_title(title)
        ax.set_aspect("equal")
        ax.set_xlim(-0.05, 1.05)
        ax.set_ylim(-0.05, 1.05)
        ax.scatter(pos[:, 0], pos[:, 1], s=220, c="#cfe3ff", edgecolors="k", zorder=3)
        for i, d in enumerate(g.dgs):
            ax.annotate(d.name, pos[i], ha="center", va="center", fontsize=8, zorder=4)
    for a, b in g.endpoints():
        axs[0].plot(*pos[[a, b]].T, "k-", lw=2)
        axs[1].plot(*pos[[a, b]].T, color="0.85", lw=1)
    k = np.array(design.global_.k)
    mx = np.abs(k).max() if k.size else 1.0
    phys = {(a, b) for a, b in g.endpoints()} | {(b, a) for a, b in g.endpoints()}
    for i, j in design.global_.links:
        col = "tab:blue" if (i, j) in phys else "tab:red"
        axs[1].annotate("", xy=pos[i], xytext=pos[j],
                        arrowprops=dict(arrowstyle="->", color=col, lw=0.8 + 2.5 * abs(k[i, j]) / (mx or 1),
                                        shrinkA=11, shrinkB=11, connectionstyle="arc3,rad=0.12"))
    axs[1].text(0.0, -0.04, "blue: along a line, red: extra link; width ~ |k_ij|", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def progress_wanted(stream) -> bool:
    """A progress line goes to `stream` only on a terminal, and not under -q ($DCMG_LOG =
    warning or error, services/runtime.py)."""
    import os

    quiet = os.environ.get("DCMG_LOG", "").strip().lower() in ("warning", "error")
    return not quiet and bool(getattr(stream, "isatty", lambda: False)())


class Ticker:
    """``with Ticker("co-design (N = 32)"):`` - on a terminal (stderr a TTY) a line with the
    phase and its elapsed time, rewritten twice a second by a thread and closed with the
    phase's time when the block ends; nothing when stderr is not a terminal."""

    def __init__(self, label: str, stream=None):
        self.label = label
        self.stream = sys.stderr if stream is None else stream
        self.on = progress_wanted(self.stream)

    def __enter__(self):
        import threading
        import time

        self.t0 = time.monotonic()
        self._stop = threading.Event()
        if self.on:
            def run():
                while not self._stop.wait(0.5):
                    self.stream.write(f"\r{self.label}: {time.monotonic() - self.t0:6.1f} s")
                    self.stream.flush()
            self._th = threading.Thread(target=run, name="ticker", daemon=True)
            self._th.start()
        return self

    def __exit__(self, *exc):
        import time

        self._stop.set()
        if self.on:
            self._th.join(1.0)
            self.stream.write(f"\r{self.label}: {time.monotonic() - self.t0:6.1f} s{' (failed)' if exc[0] else ''}\n")
            self.stream.flush()
        return False


def cmd_design(args) -> int:
    from dcmg_model.schema import GridError, Scenario
    from .artifact import save_design
    from .errormodel import DesignError
    from .formulations import Options
    from .pipeline import Designer, resolve
    warnings.filterwarnings("ignore", module="cvxpy")
    try:
        src = resolve(args.scenario, args.n, args.seed, getattr(args, "family", None))
        try:
            opts = Options(structure=args.structure, local_method=getattr(args, "local_method", "auto"),
                           execution=getattr(args, "execution", "networked"),
                           control_period=getattr(args, "period", 1e-3), primary_steps=getattr(args, "primary_steps", 10),
                           decay_rate=getattr(args, "decay_rate", 0.25))
        except ValueError as e:  # names the option and its value
            raise GridError(str(e).replace("Options.control_period", "--period").replace(
                "Options.primary_steps", "--primary-steps").replace("Options.execution", "--execution").replace(
                "Options.decay_rate", "--decay-rate")) from None
        designer = Designer(args.formulation, args.graph, opts)
        ver = not getattr(args, "no_verify", False)
        N = (src.grid if isinstance(src, Scenario) else src).N
        with Ticker(f"dcmg design: co-design (N = {N})"):
            d = designer.design(src)
        if ver:
            from .verify import verify as _verify

            with Ticker("dcmg design: verification (eigenvalues, H-inf, nonlinear run)"):
                d.verification, designer.last_report = _verify(d, src if isinstance(src, Scenario) else None,
                                                               simulate=True)
    except DesignError as e:
        print(f"design failed at stage '{e.stage}': {e.reason}", file=sys.stderr)
        for k, v in e.nearest.items():
            print(f"  {k}: {json.dumps(v, default=float)[:300]}", file=sys.stderr)
        return 2
    except GridError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    save_design(d, args.out)
    fig = args.figure or str(Path(args.out).with_suffix("")) + ".topology.png"
    with Ticker("dcmg design: topology figure"):
        topology_figure(d, fig)
    print(summary_table(d))
    print(f"wrote {args.out} and {fig}")
    return 0 if d.certificate.valid else 1


def _converter_timing(args):
    """(Timing, latency [s], scan [s]) of verify's converter options, or None for the networked
    execution (which takes none of them).  SampledError / GridError name the option."""
    from dcmg_model.schema import GridError
    from .sampled import timing

    opts = {"--secondary-period": getattr(args, "secondary_period", None),
            "--primary-steps": getattr(args, "primary_steps", None),
            "--latency-ms": getattr(args, "latency_ms", None), "--margin-scan-ms": getattr(args, "margin_scan_ms", None)}
    if getattr(args, "execution", "networked") != "converter":
        given = [k for k, v in opts.items() if v is not None]
        if given:
            raise GridError(f"{given[0]} needs --execution converter")
        return None
    lat_ms = 0.0 if args.latency_ms is None else args.latency_ms
    if not (np.isfinite(lat_ms) and lat_ms >= 0):
        raise GridError(f"--latency-ms = {lat_ms!r} must be finite and >= 0")
    scan_ms = 100.0 if args.margin_scan_ms is None else args.margin_scan_ms
    if not (np.isfinite(scan_ms) and scan_ms > 0):
        raise GridError(f"--margin-scan-ms = {scan_ms!r} must be positive")
    T = 1e-3 if args.secondary_period is None else args.secondary_period
    if not (np.isfinite(T) and T > 0):
        raise GridError(f"--secondary-period = {T!r} s must be positive")
    M = 10 if args.primary_steps is None else args.primary_steps
    if M < 1:
        raise GridError(f"--primary-steps = {M!r} must be >= 1")
    return timing(T, M, latency=lat_ms * 1e-3), lat_ms * 1e-3, scan_ms * 1e-3


def converter_lines(cv: dict) -> list[str]:
    """The converter execution's figures of a verify report, printed."""
    tm, ln, lo, mg = cv["timing"], cv["linear"], cv["local"], cv["margins"]
    ms = lambda x: "-" if x is None else f"{1e3 * x:.4g} ms"  # noqa: E731

    def lim(m, key):
        if m[key] is None:
            return "unstable at the chosen point"
        return (f"{ms(m[key])} (stable up to the scanned limit {ms(m['scan_max_s'])})" if m["limited_by_scan"]
                else ms(m[key]))

    rows = [f"converter execution: T_s = {ms(tm['secondary_period_s'])}, M = {tm['primary_steps']} "
            f"(h_p = {ms(tm['primary_period_s'])}), set-point delay {tm['delay_primary_periods']} primary periods = "
            f"{ms(tm['delay_s'])} (one period + latency {ms(tm['latency_s'])})",
            f"  sampled loop (lifted, exact): spectral radius {ln['rho']:.7g} at the worst of {len(ln['points'])} "
            f"points (slowest mode {ln['decay_1_s']:.4g} 1/s); networked at h = T_s: {ln['rho_networked']:.7g}",
            f"  local law alone at h_p (network part held): spectral radius {lo['rho']:.7g} "
            f"({lo['decay_1_s']:.4g} 1/s); stable up to h_p = {lim(lo, 'primary_period_max_s')}",
            f"  margins: secondary period up to {lim(mg['secondary_period'], 'secondary_period_max_s')} "
            f"(h_p fixed, delay one period + latency); delay up to {lim(mg['delay'], 'delay_max_s')} at T_s"
            + (f" ({ms(mg['delay']['spare_s'])} beyond the expected delay)" if mg["delay"]["delay_max_s"] is not None
               else "")]
    sm = cv.get("sim")
    if sm:
        rows.append(f"  nonlinear run (scenario, delay as above): V in [{sm['V_min']:.4g}, {sm['V_max']:.4g}] V, "
                    f"back in the window {ms(sm['max_last_outside_window_s'])} after an event at the latest, stage "
                    f"ends within {100 * sm['max_end_error_rel']:.3g} % of V_r; networked at T_s: V in "
                    f"[{sm['networked_V_min']:.4g}, {sm['networked_V_max']:.4g}] V, back in "
                    f"{ms(sm['networked_max_last_outside_window_s'])}")
    return rows


def cmd_verify(args) -> int:
    from dcmg_model import scenarios
    from dcmg_model.schema import GridError, Scenario
    from .artifact import load_design
    from .sampled import SampledError
    from .solve import blas_threads
    from .verify import verify
    warnings.filterwarnings("ignore", module="cvxpy")
    try:
        conv = _converter_timing(args)
        d = load_design(args.design)
        if args.scenario:
            sc = scenarios.get(args.scenario)
            if sc.grid.N != d.grid.N:
                raise GridError(f"--scenario {args.scenario!r} has N = {sc.grid.N}, the design has N = {d.grid.N}")
            import msgspec
            sc = msgspec.structs.replace(sc, grid=d.grid)
        else:
            sc = Scenario(name=d.grid.name, grid=d.grid, duration=10.0,
                          events=scenarios.paper_load_sequence(), description="paper load sequence")
        kw = {} if conv is None else {"execution": "converter", "timing": conv[0], "latency": conv[1],
                                      "scan_s": conv[2]}
        with blas_threads(1):  # small matrices: OpenBLAS threads only contend (codesign.solve)
            v, rep = verify(d, sc, simulate=not args.no_sim, **kw)
    except (GridError, SampledError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    for name, ok in rep["checks"].items():
        print(f"{'PASS' if ok else 'FAIL'}  {name}")
    print(f"max Re(eig) = {v.max_real_eig:.4g} 1/s; H-inf (physical channels -> error states) = {v.hinf_norm:.5g}; "
          f"gamma = {d.global_.gamma:.5g}; recomputed certificate min eig = {rep['recertify'].get('min_eig')}")
    sec = rep.get("secondary", {})
    if sec.get("linear"):
        ln = sec["linear"]
        line = (f"extended loop (secondary layer, kappa = {sec['c']:.4g} x link weights, T_p = {sec.get('T_p', 0.0):g} s): max Re(eig) = "
                f"{ln['max_real_eig']:.4g} 1/s on the invariant subspace; H-inf (physical channels -> error states) = "
                f"{ln['hinf_norm']:.5g} (gamma = {ln['gamma']:.5g}); recomputed certificate min eig = "
                f"{sec['recertify'].get('min_eig')}")
        if "sim_held" in sec:
            sm = sec["sim_held"]
            line += (f"; references held: spread 1 s after an event <= {100 * sm['max_spread_after']:.3g} %, "
                     f"stage end <= {100 * sm['max_spread_end']:.3g} %")
        print(line)
    elif sec.get("present"):
        print(f"secondary layer: none (kappa = 0): {sec.get('reason')}")
    if rep.get("converter"):
        print("\n".join(converter_lines(rep["converter"])))
    if args.report:
        Path(args.report).write_text(json.dumps(rep, indent=1, default=float))
    return 0 if rep["ok"] else 1
