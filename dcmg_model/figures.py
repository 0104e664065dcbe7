"""Figures in the style of the paper's (matplotlib, PNG files).

Drawn on matplotlib.figure.Figure objects and saved directly (no pyplot, no global backend
change): importing this module leaves the user's matplotlib backend as it is (a notebook's
inline plots keep working).

- :func:`plot_voltages`: PCC voltages V_i(t) with the reference (Fig. voltagecurrent (a));
- :func:`plot_currents`: per-unit currents I_ti/P_ni [A/kW] (Fig. voltagecurrent (b));
- :func:`plot_average_voltage`: the average PCC voltage of several runs side by side
  (Fig. droop_control: the proposed controller vs droop).
Events are marked by dotted vertical lines labelled with their description.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

_STYLE = {"font.size": 9, "axes.grid": True, "grid.alpha": 0.3, "lines.linewidth": 1.2,
          "figure.dpi": 120, "savefig.dpi": 150}


def _mark_events(ax, result, label: bool = True) -> None:
    seen = set()
    for st in result.stages[1:]:
        t = st["t0"]
        if t in seen:
            continue
        seen.add(t)
        ax.axvline(t, color="0.4", ls=":", lw=0.8)
        if label:
            ax.annotate(st["label"].replace(" at all DGs", ""), (t, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(2, -2), textcoords="offset points", fontsize=6, va="top", rotation=90,
                        color="0.35")


def _title(result, what: str) -> str:
    m = result.meta
    mode = "continuous" if m.get("mode") == "continuous" else f"ZOH {m.get('control_period')} s"
    return f"{what} - {m.get('scenario')} / {m.get('controller')} ({mode})"


def plot_voltages(result, path) -> Path:
    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=(6.4, 3.4))
        ax = fig.subplots()
        for i, dg in enumerate(result.grid.dgs):
            ax.plot(result.t, result.V[:, i], label=dg.name)
        # reference in force (mean over DGs, per stage)
        for st in result.stages:
            ax.hlines(np.mean(st["V_r"]), st["t0"], st["t1"], colors="k", linestyles="--", lw=0.8)
        ax.plot([], [], "k--", lw=0.8, label="$V_r$")
        g = result.grid
        ax.axhspan(g.V_min, g.V_max, color="tab:green", alpha=0.05)
        _mark_events(ax, result)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("PCC voltage $V_i$ [V]")
        ax.set_title(_title(result, "PCC voltages"), fontsize=9)
        _legend(ax, result.grid.N + 1)
        fig.tight_layout()
        fig.savefig(path)
    return Path(path)


def plot_currents(result, path) -> Path:
    P_n = np.array([d.P_n for d in result.grid.dgs])
    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=(6.4, 3.4))
        ax = fig.subplots()
        for i, dg in enumerate(result.grid.dgs):
            ax.plot(result.t, result.I_t[:, i] / P_n[i], label=dg.name)
        _mark_events(ax, result)
        ax.set_xlabel("time [s]")
        ax.set_ylabel("per-unit current $I_{ti}/P_{ni}$ [A/kW]")
        ax.set_title(_title(result, "Per-unit currents"), fontsize=9)
        _legend(ax, result.grid.N)
        fig.tight_layout()
        fig.savefig(path)
    return Path(path)


def plot_average_voltage(results: dict, path) -> Path:
    """Average PCC voltage of each run in `results` ({label: SimResult}), side by side."""
    items = list(results.items())
    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=(3.4 * len(items) + 0.6, 3.2))
        axes = fig.subplots(1, len(items), sharey=True, squeeze=False)
        for ax, (label, r) in zip(axes[0], items):
            ax.plot(r.t, r.V.mean(axis=1), color="tab:blue", label="mean $V_i$")
            ax.hlines([np.mean(st["V_r"]) for st in r.stages], [st["t0"] for st in r.stages],
                      [st["t1"] for st in r.stages], colors="k", linestyles="--", lw=0.8)
            ax.plot([], [], "k--", lw=0.8, label="$V_r$")
            ax.axhspan(r.grid.V_min, r.grid.V_max, color="tab:green", alpha=0.05)
            _mark_events(ax, r, label=False)
            ax.set_title(label, fontsize=9)
            ax.set_xlabel("time [s]")
            ax.legend(fontsize=7, loc="lower right")
        axes[0][0].set_ylabel("average PCC voltage [V]")
        fig.suptitle(f"Average voltage - {items[0][1].meta.get('scenario')}", fontsize=9)
        fig.tight_layout()
        fig.savefig(path)
    return Path(path)


def _legend(ax, n: int) -> None:
    if n <= 10:
        ax.legend(fontsize=7, ncol=min(n, 5), loc="lower right")


def write_figures(result, out_dir, compare: dict | None = None) -> list[Path]:
    """voltages.png, currents.png and average_voltage.png (with `compare` runs side by side)."""
    out = Path(out_dir)
    runs = {result.meta.get("controller", "run"): result}
    if compare:
        runs.update(compare)
    return [plot_voltages(result, out / "voltages.png"), plot_currents(result, out / "currents.png"),
            plot_average_voltage(runs, out / "average_voltage.png")]
