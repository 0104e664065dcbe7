"""The drill's report (docs/drills.md): report.json, report.md and the figure
drill_voltages.png (voltages and the worst deviation, faults and re-designs marked)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .drill_files import Drill
from .runtime import log

ROLE = "drill"


def write_report(rep: dict, d: Drill, out: Path) -> None:
    ser = rep.pop("_series", None)
    (out / "report.json").write_text(json.dumps(rep, indent=2, default=_jd))
    lines = [f"# drill {d.name}: {'PASS' if rep['passed'] else 'FAIL'}", "", d.description.strip(), "",
             f"scenario `{rep['scenario']}`, {rep['mode']}, {rep.get('execution', 'networked')} execution, "
             f"{d.duration:g} s, wall {rep.get('wall_s', 0):.1f} s, "
             f"sensor noise {_noise(rep.get('sensor_noise'))}; judged on the plant's `{rep.get('ticks', {}).get('stream')}` "
             "rows (the physics, not the measurements)",
             "", "| criterion | value | limit | result | note |", "|---|---|---|---|---|"]
    for c in rep["criteria"]:
        v = c["value"]
        vs = f"{v:.4g}" if isinstance(v, float) else str(v)
        lines.append(f"| {c['name']} | {vs} | {c['limit']} | {'pass' if c['pass'] else 'FAIL'} | {c['note']} |")
    lines += ["", "## Timeline", ""] + [f"* t = {x['t']:g} s: {x['what']}" for x in rep["timeline"]]
    lines += ["", "## Per fault", ""]
    for f in rep["faults"]:
        w0, w1 = f["window"]
        lines.append(f"* t = {f['t']:g} s {', '.join(f['what'])}: over at {f.get('over_t', f['t']):.3f} s, handled at "
                     f"{f['handled_t']:.3f} s ({f['redesigns']} re-design(s)); window [{w0:.3f}, {w1:.3f}) s: "
                     f"max dev {_pct(f['band_after'])} (100 ms mean; instantaneous {_pct(f.get('ripple_after'))}), sharing spread max {_pct(f['sharing_spread'])} "
                     f"(at {_t(f.get('t_sharing_max'))} s), at the end {_pct(f.get('sharing_end'))}; "
                     f"settling {_s(f.get('settling_s'))} s")
    if rep.get("restarts"):
        lines += ["", "## Restarted processes", ""] + [
            f"* {r['process']}: killed at tick {r['killed_tick']}, "
            + (f"alive again at tick {r['back_tick']}" if r["back_tick"] is not None else "NOT back before the end")
            for r in rep["restarts"]]
    if rep.get("detection"):
        lines += ["", "## Detection", ""] + [
            f"* link {x['link'][0]}<-{x['link'][1]}: detected {x['ticks']} ticks after the fault; "
            f"re-design without it active {x.get('detect_to_active_ticks')} ticks "
            f"({_s(x.get('detect_to_active_s'))} s wall) after detection, certified {x.get('certified')}; "
            f"the certified one {x.get('detect_to_certified_active_ticks')} ticks "
            f"({_s(x.get('detect_to_certified_active_s'))} s wall)" for x in rep["detection"]]
    if rep.get("triggers"):
        lines += ["", "## Re-designs", "", "| trigger | epochs | active [s] | certified | certified active [s] "
                  "| certify solve [s] | max Re eig as run [1/s] | how |", "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {t['reason']} | {t['epochs']} | {_s(t['react_s'])} | {t['certified']} | "
                  f"{_s(t['certified_s'])} | {_s(t['certify_s'])} | {_s(t['max_real_eig_actual'])} | "
                  f"{t['method']}; covers: {t['covers']} |" for t in rep["triggers"]]
    lines += ["", "![voltages](drill_voltages.png)", ""]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    if ser is not None:
        try:
            _figure(ser, rep, out / "drill_voltages.png", d.period)
        except Exception as e:  # noqa: BLE001
            log(ROLE, f"figure failed: {e}", "warning")


def _t(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def _pct(v) -> str:
    return "- (no window)" if v is None else f"{100 * v:.3f} %"


def _noise(sn) -> str:
    if not sn:
        return "-"
    return ("on" if sn["applied"] else "off") + ("" if sn["applied"] == sn["requested"]
                                                 else f" (the drill asks {'on' if sn['requested'] else 'off'}: "
                                                      f"{sn.get('note', '')})")


def _s(v) -> str:
    return "-" if v is None else (f"{v:.3g}" if isinstance(v, float) else str(v))


def _figure(ser, rep, path, h: float = 1e-3):
    from matplotlib.figure import Figure  # no pyplot: the user's backend is left alone

    t = ser["t"]
    sp = ser.get("spread")
    fig = Figure(figsize=(9, 6 if sp is None else 8))
    ax = fig.subplots(2 if sp is None else 3, 1, sharex=True)
    for i in range(ser["V"].shape[1]):
        ax[0].plot(t, ser["V"][:, i], lw=0.8, label=f"V {i}")
    ax[0].plot(t, ser["Vr"][:, 0], "k--", lw=0.6, label="V_r (DG 0)")
    ax[0].set_ylabel("V [V]")
    ax[1].plot(t, 100 * ser["dev"], lw=0.8)
    ax[1].axhline(5, color="r", lw=0.6)
    ax[1].axhline(1, color="orange", lw=0.6)
    ax[1].set_ylabel("max |V-V_r|/V_r [%]")
    if sp is not None:
        ax[2].plot(t, 100 * sp, lw=0.8)
        ax[2].axhline(2, color="orange", lw=0.6)
        for f in ser.get("faults", []):  # the judged windows
            if f.get("sharing_spread") is not None:
                ax[2].axvspan(f["window"][0], f["window"][1], color="g", alpha=0.08)
        ax[2].set_ylabel("sharing spread [%]")
        ax[2].set_ylim(0, max(5.0, min(50.0, 100 * float(np.nanmax(sp)) if sp.size else 5.0)))
    ax[-1].set_xlabel("t [s]")
    for x in rep["timeline"]:
        for a in ax:
            a.axvline(x["t"], color="grey", ls=":", lw=0.8)
        ax[0].annotate(x["what"], (x["t"], ax[0].get_ylim()[1]), rotation=90, fontsize=6, va="top")
    for r in rep.get("reconfigs", []):
        if r.get("activation_tick") is not None and r.get("reason") != "initial":
            ax[1].axvline(r["activation_tick"] * h, color="g", lw=0.6)
    ax[0].legend(fontsize=6, loc="lower right")
    fig.suptitle(f"drill {rep['drill']} ({'PASS' if rep['passed'] else 'FAIL'}); green: re-design active"
                 + ("" if sp is None else ", judged windows shaded"))
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _jd(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, (set, tuple)):
        return list(o)
    raise TypeError(type(o).__name__)

