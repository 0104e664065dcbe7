"""Judging a drill (docs/drills.md): the recorded run (trace.parquet, raw/streams.parquet)
and the manager's record (manager.json, else manager_state.json, decoded as the typed
services.records Structs) measured against the drill's criteria.

`analyse` returns the report as a dict (what report.json holds, plus the plotted series
under ``_series``); each criterion is ``{"name", "value", "limit", "pass", "note"}``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from . import records as R
from .drill_files import Criteria, Drill, LinkFault, timeline


def _crit(name, value, limit, ok, note=""):
    return {"name": name, "value": value, "limit": limit, "pass": bool(ok), "note": note}


@dataclass
class Series:
    """The run per recorded plant tick (telemetry sorted by tick)."""

    ticks: np.ndarray  # plant ticks
    t: np.ndarray  # [s] plant time
    V: np.ndarray  # [V] (ticks x N)
    Vr: np.ndarray  # [V] the V_r in force (the configs' laws; the grid's V_ref before any)
    devmax: np.ndarray  # max_i |V - V_r| / V_r per tick (tripped DGs left out)
    share: np.ndarray  # I_t / P_n (ticks x N)
    gone: np.ndarray  # tripped or leaving: out of the sharing (ticks x N)


def series(grid, tel, cfgs, h: float) -> Series:
    """The Series of the telemetry `tel` under the configs `cfgs` (sorted by activation)."""
    N = grid.N
    ticks = np.array([m.tick for m in tel])
    V = np.array([m.V for m in tel])
    It = np.array([m.I_t for m in tel])
    tripped = np.array([m.tripped for m in tel], bool)
    gone = tripped | np.array([m.leaving or [False] * N for m in tel], bool)
    Vr = np.full((ticks.size, N), np.nan)
    for m in cfgs:
        Vr[ticks >= m.activation_tick, m.dg] = m.law.V_r
    Vr = np.where(np.isnan(Vr), grid.V_ref, Vr)
    dev = np.where(tripped, 0.0, np.abs(V - Vr) / Vr)
    P_n = np.array([g.P_n for g in grid.dgs])
    return Series(ticks, ticks * h, V, Vr, dev.max(axis=1), It / P_n, gone)


def manager_record(run_dir: Path):
    """(reconfigs, {"epoch", "lost_links", "counters"}, error) from the manager's
    manager.json (a records.ManagerReport), else its manager_state.json (a
    records.ManagerState: no counters); ([], all None, None) when neither was written,
    and the error text when the file is not a valid record."""
    none = {"epoch": None, "lost_links": None, "counters": None}
    for name, load in (("manager.json", R.load_report), ("manager_state.json", R.load_state)):
        p = run_dir / name
        if not p.exists():
            continue
        try:
            man = load(p)
        except (ValueError, OSError) as e:
            return [], none, str(e)
        return man.reconfigs, {"epoch": man.epoch, "lost_links": man.lost_links,
                               "counters": getattr(man, "counters", None)}, None
    return [], none, None


def judge_faults(d: Drill, ser: Series, recs: list[R.Reconfig], tl) -> list[dict]:
    """Per fault time of the timeline `tl`: when it was handled (the last activation
    before the next fault), the window from `after_s` after that to the next fault, the
    worst deviation and the sharing spread in it, and the settling time."""
    c, h, t, N = d.criteria, d.period, ser.t, ser.V.shape[1]
    acts = sorted(r.activation_tick for r in recs if r.activation_tick is not None)
    times = sorted({tt for tt, _ in tl if tt > 0})
    out = []
    for n, tf in enumerate(times):
        t_next = times[n + 1] if n + 1 < len(times) else t[-1] + h
        k_f, k_next = int(round(tf / h)), int(round(t_next / h))
        handled = [a for a in acts if k_f <= a < k_next]
        t_h = (max(handled) * h) if handled else tf
        w0 = t_h + c.after_s
        win = (t >= w0) & (t < t_next)
        ent = {"t": tf, "what": [w for tt, w in tl if tt == tf], "handled_t": t_h,
               "redesigns": len(handled), "window": [w0, t_next]}
        if win.any():
            ent["band_after"] = float(ser.devmax[win].max())
            act = ~ser.gone[win][-1]
            # the sharing is among the DGs under control: not those whose controller is gone
            # (the manager's `absent` of the epoch in force; the plant holds their command)
            k_end = int(ser.ticks[win][-1])
            in_force = [r for r in recs if r.activation_tick is not None and r.activation_tick <= k_end]
            if in_force:
                act[[j for j in in_force[-1].absent if 0 <= j < N]] = False
            sh = ser.share[win][-max(1, int(0.1 * win.sum())):].mean(axis=0)[act]
            ent["sharing_spread"] = float(np.max(np.abs(sh - sh.mean())) / sh.mean()) if sh.mean() > 0 else 0.0
        else:
            ent["band_after"] = None
            ent["sharing_spread"] = None
        # settling: from the fault, the first time after which V stays in band_after until t_next
        seg = (t >= tf) & (t < t_next)
        if c.band_after is not None and seg.any():
            bad = np.nonzero(ser.devmax[seg] > c.band_after)[0]
            ts = t[seg]
            ent["settling_s"] = 0.0 if bad.size == 0 else (float(ts[bad[-1]] + h - tf)
                                                           if bad[-1] + 1 < ts.size else None)
        out.append(ent)
    return out


def fault_criteria(c: Criteria, faults: list[dict]) -> list[dict]:
    """The band-after, settling and sharing criteria over the per-fault entries."""
    out = []
    if c.band_after is not None:
        vals = [f["band_after"] for f in faults if f["band_after"] is not None]
        empty = [f["t"] for f in faults if f["band_after"] is None]
        worst = max(vals) if vals else None
        out.append(_crit(f"band {c.after_s:g} s after each fault is handled", worst, c.band_after,
                         worst is not None and worst <= c.band_after and not empty,
                         f"no window after the faults at {empty} (the next one came "
                         f"before {c.after_s:g} s after it was handled)" if empty else ""))
    if c.settling_s is not None:
        vals = [f.get("settling_s") for f in faults]
        worst = None if any(v is None for v in vals) else max(vals, default=0.0)
        out.append(_crit("settling time [s]", worst, c.settling_s, worst is not None and worst <= c.settling_s))
    if c.sharing_after is not None:
        vals = [f["sharing_spread"] for f in faults if f["redesigns"] and f["sharing_spread"] is not None]
        if not vals:  # no re-design: judge the end of the run
            vals = [f["sharing_spread"] for f in faults[-1:] if f["sharing_spread"] is not None]
        worst = max(vals) if vals else None
        unjudged = [f["t"] for f in faults if f["redesigns"] and f["sharing_spread"] is None]
        out.append(_crit("sharing spread after re-design", worst, c.sharing_after,
                         worst is not None and worst <= c.sharing_after and not unjudged,
                         f"not judged after the re-designs of the faults at {unjudged} "
                         "(no window)" if unjudged else ""))
    return out


def detection(d: Drill, N: int, cfgs, stats, recs: list[R.Reconfig], stamp: dict) -> list[dict]:
    """Link faults (drop, isolate) that cut a designed link -> the first controller
    status naming the link stale, then the re-design without that link active (plant
    ticks, and wall time from the plant's stamps of those ticks [ns])."""
    h = d.period

    def links_at(k):  # the links of the configs in force at tick k (listener i -> {j})
        out = {}
        for m in cfgs:  # sorted by activation tick
            if m.activation_tick <= k:
                out[m.dg] = {p.j for p in m.law.peers}
        return out
    det = []
    for f in d.faults:
        if not isinstance(f, LinkFault) or f.kind not in ("drop", "isolate"):
            continue
        k_f = int(round(f.t / h))
        in_force = links_at(k_f)
        pairs = [(i, j) for i in range(N) for j in in_force.get(i, ())
                 if (f.kind == "drop" and f.dst in (-1, i) and f.src in (-1, j))
                 or (f.kind == "isolate" and f.dst in (i, j))]
        for i, j in pairs:
            hits = [m.tick for m in stats if m.dg == i and j in m.stale_peers and m.tick >= k_f]
            det.append({"link": [i, j], "fault_tick": k_f,
                        "detected_tick": min(hits) if hits else None,
                        "ticks": (min(hits) - k_f) if hits else None})
    for x in det:
        if x["detected_tick"] is None:
            continue
        without = [r for r in recs if x["link"] in [list(ln) for ln in r.lost_links]
                   and r.activation_tick is not None and r.activation_tick >= x["detected_tick"]]
        for tag, r in (("", next(iter(without), None)),
                       ("certified_", next((r for r in without if r.certified), None))):
            if r is None:
                continue
            a = r.activation_tick
            x[f"{tag}active_tick"] = a
            x[f"detect_to_{tag}active_ticks"] = a - x["detected_tick"]
            if a in stamp and x["detected_tick"] in stamp:
                x[f"detect_to_{tag}active_s"] = (stamp[a] - stamp[x["detected_tick"]]) * 1e-9
            if not tag:
                x["certified"] = r.certified
    return det


def triggers(recs: list[R.Reconfig]) -> list[dict]:
    """The manager's triggers (every re-design but the initial one), each answered by one
    or two epochs: an immediate reaction, then the certified re-design, when the
    configuration was not in its contingency table."""
    trig: dict[int, list[R.Reconfig]] = {}
    for r in recs:
        if r.reason != "initial":
            for tid in r.answers or [r.trigger]:
                trig.setdefault(tid, []).append(r)

    def active_for(r: R.Reconfig, tid: int):
        return r.all_active_s_by_trigger.get(str(tid), r.all_active_s)
    out = []
    for tid, rs in trig.items():
        cert = [r for r in rs if r.certified]
        last = rs[-1]
        out.append({"reason": rs[0].reason, "epochs": [r.epoch for r in rs], "react_s": rs[0].all_active_s,
                    "certified": last.certified,
                    "certified_s": active_for(cert[0], tid) if cert else None,
                    "certify_s": cert[0].certify_s if cert else None,
                    "method": last.method, "covers": last.covers,
                    "max_real_eig_actual": last.actual.max_real_eig if last.actual is not None else None})
    return out


def redesign_criteria(c: Criteria, det: list[dict], trig: list[dict], recs: list) -> list[dict]:
    """Detection time, re-design time (trigger -> active; detection -> without the link
    active), number of re-designs and their certificates."""
    out = []
    if c.detection_ticks is not None:
        vals = [x["ticks"] for x in det]
        worst = None if (not vals or any(v is None for v in vals)) else max(vals)
        out.append(_crit("detection time [ticks]", worst, c.detection_ticks,
                         worst is not None and worst <= c.detection_ticks, "" if vals else "no designed link cut"))
    rs = [t_["react_s"] for t_ in trig]
    if c.redesign_s is not None:
        worst = None if (not rs or any(v is None for v in rs)) else max(rs)
        out.append(_crit("re-design active at every DG [s wall]", worst, c.redesign_s,
                         worst is not None and worst <= c.redesign_s, "trigger -> first epoch of each trigger active"))
    if c.redesign_s is not None and det:
        f = "detect_to_certified_active_s" if c.certified else "detect_to_active_s"
        vals = [x.get(f) for x in det]
        worst = None if any(v is None for v in vals) else max(vals)
        out.append(_crit("detection -> " + ("certified " if c.certified else "")
                         + "re-design without the link active [s wall]", worst,
                         c.redesign_s, worst is not None and worst <= c.redesign_s))
    if c.min_redesigns:
        out.append(_crit("re-designs", len(recs), c.min_redesigns, len(recs) >= c.min_redesigns))
    if c.certified:
        cert = [t_["certified"] for t_ in trig]
        bad = [t_["reason"] for t_ in trig if not t_["certified"]]
        out.append(_crit("every re-design ends certified", sum(cert), len(cert),
                         bool(cert) and all(cert), f"not certified after {bad}" if bad else ""))
    return out


def analyse(d: Drill, sc, run_dir: Path, injector_log=()) -> dict:
    """Measure the recorded run against the drill's criteria."""
    import pandas as pd

    from .recorder import load_streams

    grid, h, c = sc.grid, d.period, d.criteria
    N = grid.N
    rep: dict = {"drill": d.name, "scenario": sc.name, "mode": d.mode, "duration_s": d.duration,
                 "timeline": [{"t": t, "what": w} for t, w in timeline(d)], "injector": list(injector_log),
                 "criteria": [], "faults": []}
    trace = run_dir / "trace.parquet"
    streams = run_dir / "raw" / "streams.parquet"
    if not trace.exists() or not streams.exists():
        rep["criteria"].append(_crit("trace written", False, True, False, f"{trace} missing"))
        rep["passed"] = False
        return rep
    tr = pd.read_parquet(trace)
    st = load_streams(streams)
    tel = sorted((m for m in st.get("telemetry", []) if not m.final), key=lambda m: m.tick)
    n_exp = int(round(d.duration / h)) + 1
    if not tel:
        rep["ticks"] = {"expected": n_exp, "telemetry": 0, "trace_rows": int(len(tr)), "contiguous": False}
        rep["criteria"].append(_crit("every plant tick recorded", 0, n_exp, False, "no telemetry recorded"))
        rep["passed"] = False
        return rep
    uniq = np.unique([m.tick for m in tel])
    u_cols = [f"u_{g.name}" for g in grid.dgs]
    rep["ticks"] = {"expected": n_exp, "telemetry": int(uniq.size), "trace_rows": int(len(tr)),
                    "contiguous": bool(uniq.size > 0 and uniq[0] == 0 and np.all(np.diff(uniq) == 1)),
                    "missing_commands": int(np.isnan(tr[u_cols].to_numpy()).sum())
                    if all(col in tr for col in u_cols) else None}
    ok_ticks = uniq.size == n_exp == len(tr) and rep["ticks"]["contiguous"]
    rep["criteria"].append(_crit("every plant tick recorded", int(uniq.size), n_exp, ok_ticks))
    cfgs = sorted({(m.epoch, m.dg): m for m in st.get("config", [])}.values(),
                  key=lambda m: (m.activation_tick, m.epoch))
    ser = series(grid, tel, cfgs, h)
    # during
    t = ser.t
    mask = np.ones(t.size, bool)
    for w in c.ignore_during:
        mask &= ~((t >= w[0]) & (t < w[1]))
    during = float(ser.devmax[mask].max()) if mask.any() else 0.0
    rep["band_during"] = {"max": during, "max_all": float(ser.devmax.max()),
                          "t_at_max": float(t[np.argmax(ser.devmax)])}
    if c.band_during is not None:
        rep["criteria"].append(_crit("band during (max |V-V_r|/V_r)", during, c.band_during,
                                     during <= c.band_during,
                                     f"excluding {c.ignore_during}" if c.ignore_during else ""))
    # the manager's record
    recs, summary, err = manager_record(run_dir)
    if err is not None:
        rep["criteria"].append(_crit("manager record readable", False, True, False, err))
    rep["reconfigs"] = msgspec.to_builtins(recs)
    # per fault: handled time, window, settling, sharing
    tl = sorted(timeline(d) + [(e["event_t"], e["what"]) for e in injector_log if "event_t" in e],
                key=lambda x: x[0])
    rep["timeline"] = [{"t": tt, "what": w} for tt, w in tl]
    rep["faults"] = judge_faults(d, ser, recs, tl)
    rep["criteria"] += fault_criteria(c, rep["faults"])
    stats = [m for m in st.get("status", []) if m.role == "controller"]
    rep["detection"] = detection(d, N, cfgs, stats, recs, {m.tick: m.stamp for m in tel})
    rep["triggers"] = triggers(recs)
    rep["redesign_s"] = [t_["react_s"] for t_ in rep["triggers"]]
    rep["criteria"] += redesign_criteria(c, rep["detection"], rep["triggers"], recs)
    rep["manager"] = summary
    rep["passed"] = all(x["pass"] for x in rep["criteria"])
    rep["_series"] = {"t": t, "dev": ser.devmax, "V": ser.V, "Vr": ser.Vr, "share": ser.share}
    return rep
