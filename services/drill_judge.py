"""Judging a drill (docs/drills.md): the recorded run (trace.parquet, raw/streams.parquet)
and the manager's record (manager.json, else manager_state.json, decoded as the typed
services.records Structs) measured against the drill's criteria.

The judge works on the physics: the plant's ground-truth rows (noiseless V, I_t, breaker
states; `plant_rows`), never on the noisy measurements the control side sees.  Every
fault of the timeline is judged on its own window (`judge_faults`): the voltage band and
the current-sharing spread hold there whether or not the manager re-designed.

`analyse` returns the report as a dict (what report.json holds, plus the plotted series
under ``_series``); each criterion is ``{"name", "value", "limit", "pass", "note"}``.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import msgspec
import numpy as np

from . import records as R
from .drill_files import Criteria, Drill, LinkFault, fault_ends, recoveries, timeline


def _crit(name, value, limit, ok, note=""):
    return {"name": name, "value": value, "limit": limit, "pass": bool(ok), "note": note}


@dataclass
class Series:
    """The run per recorded plant tick (the plant's truth rows sorted by tick)."""

    ticks: np.ndarray  # plant ticks
    t: np.ndarray  # [s] plant time
    V: np.ndarray  # [V] (ticks x N)
    Vr: np.ndarray  # [V] the V_r in force (the configs' laws; the grid's V_ref before any)
    devmax: np.ndarray  # max_i |V - V_r| / V_r per tick (tripped DGs left out)
    share: np.ndarray  # I_t / P_n (ticks x N)
    gone: np.ndarray  # tripped or leaving: out of the sharing (ticks x N)
    devavg: np.ndarray | None = None  # devmax of V's SMOOTH_S trailing mean (the steady band, ripple out)
    island: np.ndarray | None = None  # per tick and DG its island of the closed lines (dcmg_model.islands)
    groups: np.ndarray | None = None  # per tick and DG its sharing group: island x reachable peers (comm_groups)

    @property
    def band(self) -> np.ndarray:
        """The deviation the band after a fault is judged on (devavg; devmax without it)."""
        return self.devmax if self.devavg is None else self.devavg


def series(grid, tel, cfgs, h: float) -> Series:
    """The Series of the plant rows `tel` (truth: V [V], I_t [A], tripped, leaving per DG)
    under the configs `cfgs` (sorted by activation)."""
    N = grid.N
    ticks = np.array([m.tick for m in tel])
    V = np.array([m.V for m in tel])
    It = np.array([m.I_t for m in tel])
    tripped = np.array([m.tripped for m in tel], bool)
    gone = tripped | np.array([getattr(m, "leaving", None) or [False] * N for m in tel], bool)
    Vr = np.full((ticks.size, N), np.nan)
    for m in cfgs:
        Vr[ticks >= m.activation_tick, m.dg] = m.law.V_r
    Vr = np.where(np.isnan(Vr), grid.V_ref, Vr)
    Vr = np.where(Vr > 0, Vr, grid.V_ref)  # a de-energised island's DGs (V_r = 0) are tripped: not judged
    dev = np.where(tripped, 0.0, np.abs(V - Vr) / Vr)
    Va = _moving_mean(V, max(1, int(round(SMOOTH_S / h)))) if V.size else V
    dev_avg = np.where(tripped, 0.0, np.abs(Va - Vr) / Vr)
    P_n = np.array([g.P_n for g in grid.dgs])
    return Series(ticks, ticks * h, V, Vr, dev.max(axis=1), It / P_n, gone,
                  dev_avg.max(axis=1) if V.size else None, island_series(grid, [m.closed for m in tel]))


def island_series(grid, closed_rows) -> np.ndarray:
    """(ticks x N) each DG's island of the closed lines per tick (one computation per breaker
    state)."""
    from dcmg_model.islands import labels

    memo: dict[tuple, np.ndarray] = {}
    out = np.zeros((len(closed_rows), grid.N), int)
    for n, c in enumerate(closed_rows):
        key = tuple(bool(x) for x in c)
        if key not in memo:
            memo[key] = labels(grid, np.array(key, bool))
        out[n] = memo[key]
    return out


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


def cuts(d: Drill, N: int) -> list[tuple[float, float, set]]:
    """(from, until [s], the undirected peer links {(i, j), i < j} it cuts) of each fault of
    the share stream that removes every message of a link: `isolate` (every link of its DG),
    `drop`, and `loss` with p >= 1 (src / dst -1: every DG).  Loss below 1 and delays leave a
    link usable (the consensus runs on the shares that get through)."""
    out = []
    for f in d.faults:
        if not isinstance(f, LinkFault) or f.stream != "share":
            continue
        if not (f.kind in ("isolate", "drop") or (f.kind == "loss" and f.p >= 1.0)):
            continue
        every = range(N)
        if f.kind == "isolate":
            ends = [f.dst] if f.dst >= 0 else list(every)
            cut = {(min(a, b), max(a, b)) for a in ends for b in every if a != b}
        else:
            src = [f.src] if f.src >= 0 else list(every)
            dst = [f.dst] if f.dst >= 0 else list(every)
            cut = {(min(a, b), max(a, b)) for a in src for b in dst if a != b}
        out.append((f.t, np.inf if f.until is None else f.until, cut))
    return out


def comm_groups(d: Drill, N: int, t: np.ndarray, island: np.ndarray | None) -> np.ndarray | None:
    """(ticks x N) each DG's sharing group: the DGs of its island that it can reach over the
    peer links the drill's faults leave (every pair of DGs may be linked: the manager chooses
    the links; a cut link is one whose messages the fault removes, `cuts`).  Proportional
    sharing is a consensus over the communication graph: a DG cut from every peer (an
    isolation) follows its own reference, and no controller can share with it until a link
    comes back (docs/drills.md "What sharing is judged over").  None without such faults."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    cs = cuts(d, N)
    if not cs or t.size == 0:
        return None
    isl = island if island is not None else np.zeros((t.size, N), int)
    out = np.zeros((t.size, N), int)
    memo: dict[tuple, np.ndarray] = {}
    bounds = np.array(sorted({x for a, b, _ in cs for x in (a, b) if np.isfinite(x)}))
    seg = np.searchsorted(bounds, t + 1e-9, side="right")  # the cut set is constant per segment
    mid = [(bounds[k - 1] if k > 0 else -np.inf) for k in range(bounds.size + 1)]
    seg_cut = [frozenset().union(*(c for a, b, c in cs if a <= m < b)) for m in mid]
    for n in range(t.size):
        cut = seg_cut[seg[n]]
        key = (cut, tuple(isl[n]))
        if key not in memo:
            pairs = [(a, b) for a in range(N) for b in range(a + 1, N)
                     if (a, b) not in cut and isl[n, a] == isl[n, b]]
            r = [a for a, _ in pairs] + [b for _, b in pairs]
            c = [b for _, b in pairs] + [a for a, _ in pairs]
            g = coo_matrix((np.ones(len(r)), (r, c)), shape=(N, N))
            memo[key] = connected_components(g, directed=False)[1]
        out[n] = memo[key]
    return out


def _moving_mean(x: np.ndarray, m: int) -> np.ndarray:
    """The trailing mean of `x` (ticks x N) over `m` ticks (fewer at the start)."""
    if m <= 1 or x.shape[0] == 0:
        return x
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    k = np.arange(1, x.shape[0] + 1)
    lo = np.maximum(k - m, 0)
    return (c[k] - c[lo]) / (k - lo)[:, None]


def spread(share: np.ndarray, act: np.ndarray, island: np.ndarray | None = None) -> np.ndarray:
    """The current-sharing spread per tick, max_i |s_i - mean(s)| / mean(s) over the DGs
    under control (`act`, ticks x N); 0 where fewer than two are or the mean is <= 0.  With
    `island` (ticks x N labels): the largest of the spreads within each island (proportional
    sharing holds per island; across islands it is meaningless)."""
    if island is not None and island.size and island.max() > 0:
        return np.max([spread(share, act & (island == n)) for n in range(int(island.max()) + 1)], axis=0)
    n = act.sum(axis=1)
    s = np.where(act, share, 0.0)
    mean = s.sum(axis=1) / np.maximum(n, 1)
    dev = np.where(act, np.abs(share - mean[:, None]), 0.0).max(axis=1)
    ok = (n >= 2) & (mean > 0)
    return np.where(ok, dev / np.where(ok, mean, 1.0), 0.0)


def under_control(ser: Series, recs: list[R.Reconfig]) -> np.ndarray:
    """(ticks x N) the DGs under control at each tick: not tripped, not leaving, and not
    absent in the epoch in force (the manager's `absent`: their controller is gone, the
    plant holds their command)."""
    act = ~ser.gone.copy()
    N = act.shape[1]
    for r in sorted((r for r in recs if r.activation_tick is not None), key=lambda r: r.activation_tick):
        rows = ser.ticks >= r.activation_tick
        act[rows] = ~ser.gone[rows]
        bad = [j for j in r.absent if 0 <= j < N]
        if bad:
            act[np.ix_(rows, bad)] = False
    return act


SMOOTH_S = 0.1  # [s] trailing mean of V and of the shares before the band after a fault and the
# sharing spread are taken: steady-state quantities, as a DC power-quality meter averages them;
# the physical currents and voltages carry the jitter that the sensor noise puts into the
# commands (ripple), reported on its own (`ripple_after`) and bounded by the band during
# (instantaneous) - docs/drills.md


def sharing_series(ser: Series, act: np.ndarray, h: float) -> np.ndarray:
    """The sharing spread per tick of the shares' SMOOTH_S trailing mean over the DGs
    under control `act` (under_control)."""
    return spread(_moving_mean(ser.share, max(1, int(round(SMOOTH_S / h)))), act,
                  ser.island if ser.groups is None else ser.groups)


def judge_faults(d: Drill, ser: Series, recs: list[R.Reconfig], tl, ends: dict | None = None) -> list[dict]:
    """Per fault time of the timeline `tl` (t > 0): when it was handled (the last
    re-design activated between it and the next fault whose trigger came after it), its window (docs/drills.md:
    from `after_s` after the fault is over - `ends`: the end of a ramp - or after it was
    handled, whichever is later, to the next fault), and in that window the worst voltage
    deviation, the worst current-sharing spread (of the shares' SMOOTH_S trailing mean,
    over the DGs under control) and its value at the end; the settling time.  Every
    fault is judged the same, whether or not a re-design happened."""
    c, h, t = d.criteria, d.period, ser.t
    ends = ends or {}
    # (activation, trigger tick) of every epoch; a re-design triggered before a fault (a late
    # certified epoch of an earlier trigger) does not handle it: it is judged in its window
    acts = [(r.activation_tick, r.tick_trigger) for r in recs if r.activation_tick is not None]
    times = sorted({tt for tt, _ in tl if tt > 0})
    act = under_control(ser, recs)
    sp = sharing_series(ser, act, h)
    out = []
    for n, tf in enumerate(times):
        t_next = times[n + 1] if n + 1 < len(times) else t[-1] + h
        k_f, k_next = int(round(tf / h)), int(round(t_next / h))
        handled = [a for a, trig in acts if k_f <= a < k_next and (trig is None or trig >= k_f)]
        t_h = (max(handled) * h) if handled else tf
        t_end = max(tf, ends.get(tf, tf))
        w0 = max(t_end, t_h) + c.after_s
        win = (t >= w0 - 1e-6 * h) & (t < t_next)
        ent = {"t": tf, "what": [w for tt, w in tl if tt == tf], "over_t": t_end, "handled_t": t_h,
               "redesigns": len(handled), "window": [w0, t_next]}
        if win.any():
            ent["band_after"] = float(ser.band[win].max())
            ent["ripple_after"] = float(ser.devmax[win].max())
            ent["sharing_spread"] = float(sp[win].max())
            ent["t_sharing_max"] = float(t[win][np.argmax(sp[win])])
            # the former figure: the spread of the mean shares over the window's last 10 %
            last = np.nonzero(win)[0][-max(1, int(0.1 * win.sum())):]
            a = act[last[-1]]
            grp = ser.island if ser.groups is None else ser.groups
            isl = grp[last[-1]][None] if grp is not None else None
            ent["sharing_end"] = float(spread(ser.share[last].mean(axis=0)[None], a[None], isl)[0])
        else:
            ent["band_after"] = ent["ripple_after"] = ent["sharing_spread"] = ent["sharing_end"] = None
        # settling: from the fault, the first time after which V stays in band_after until t_next
        seg = (t >= tf) & (t < t_next)
        if c.band_after is not None and seg.any():
            bad = np.nonzero(ser.band[seg] > c.band_after)[0]
            ts = t[seg]
            ent["settling_s"] = 0.0 if bad.size == 0 else (float(ts[bad[-1]] + h - tf)
                                                           if bad[-1] + 1 < ts.size else None)
        out.append(ent)
    # a fault undone before it was handled and after_s had passed (a 2-s isolation whose certified
    # re-design came 1.2 s after it) has no steady state of its own to judge: it is judged with
    # its recovery, the next entry, whose window holds the state after both (its band during holds
    # throughout)
    back = recoveries(d)
    for n, ent in enumerate(out[:-1]):
        nxt = out[n + 1]
        if ent["band_after"] is None and nxt["band_after"] is not None \
                and abs(back.get(ent["t"], -1.0) - nxt["t"]) <= 1e-9 * max(1.0, nxt["t"]):
            ent["judged_with"] = nxt["t"]
    return out


def fault_criteria(c: Criteria, faults: list[dict]) -> list[dict]:
    """The band-after, settling and sharing criteria over the per-fault entries: each
    holds in every fault's window; a fault without a window fails both, named."""
    out = []
    empty = [f["t"] for f in faults if f["band_after"] is None and f.get("judged_with") is None]
    why = (f"no window after the faults at {empty} (the next one came before {c.after_s:g} s "
           "after it was over and handled)") if empty else ""
    if c.band_after is not None:
        vals = [f["band_after"] for f in faults if f["band_after"] is not None]
        worst = max(vals) if vals else None
        out.append(_crit(f"band {c.after_s:g} s after each fault is handled", worst, c.band_after,
                         worst is not None and worst <= c.band_after and not empty,
                         why or ("" if faults else "no fault after t = 0")))
    if c.settling_s is not None:
        vals = [f.get("settling_s") for f in faults]
        worst = None if any(v is None for v in vals) else max(vals, default=0.0)
        out.append(_crit("settling time [s]", worst, c.settling_s, worst is not None and worst <= c.settling_s))
    if c.sharing_after is not None:
        vals = [f["sharing_spread"] for f in faults if f["sharing_spread"] is not None]
        worst = max(vals) if vals else None
        at = [f["t"] for f in faults if f["sharing_spread"] is not None and f["sharing_spread"] > c.sharing_after]
        out.append(_crit(f"sharing spread {c.after_s:g} s after each fault is handled", worst, c.sharing_after,
                         worst is not None and worst <= c.sharing_after and not empty,
                         why or (f"above the limit in the windows of the faults at {at}" if at else "")
                         or ("" if faults else "no fault after t = 0")))
    return out


def restarts(injector_log) -> list[dict]:
    """The restarted processes (the drill's kill-and-restart faults, from the Injector's
    log) and whether each was alive again before the end of the run."""
    out = []
    for e in injector_log:
        if not str(e.get("what", "")).startswith("killed ") or not (e.get("restarted") or "restart_at" in e):
            continue
        out.append({"process": e["what"][len("killed "):], "killed_tick": e.get("tick"),
                    "restarted": bool(e.get("restarted")), "back_tick": e.get("back_tick")})
    return out


def restart_criterion(rs: list[dict]) -> list[dict]:
    if not rs:
        return []
    missing = [r["process"] for r in rs if r["back_tick"] is None]
    return [_crit("every restarted process back", len(rs) - len(missing), len(rs), not missing,
                  f"not alive again before the end of the run: {missing}" if missing else "")]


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


def acked_active_s(r: R.Reconfig, acks, stamp: dict) -> float | None:
    """Trigger -> every expected DG's 'active' ack of epoch r.epoch [s wall], from the recorded
    acks and the plant's wall stamps of the trigger's tick and of the last ack's tick; None
    when a DG never acknowledged or a stamp is missing.  The fallback for a record that the
    manager could not complete (killed after the epoch was published, before its acks came
    back: a restarted manager resumes the record as saved)."""
    if r.tick_trigger is None or r.tick_trigger not in stamp:
        return None
    want = set(r.dgs) if r.dgs else None
    got = {}
    for a in acks:
        if a.epoch == r.epoch and a.active:
            got[a.dg] = min(got.get(a.dg, a.tick), a.tick)
    if not got or (want is not None and not want <= set(got)):
        return None
    last = max(got[i] for i in (want if want is not None else got))
    if last not in stamp:
        return None
    return max(0.0, (stamp[last] - stamp[r.tick_trigger]) * 1e-9)


def triggers(recs: list[R.Reconfig], acks=(), stamp: dict | None = None) -> list[dict]:
    """The manager's triggers (every re-design but the initial one), each answered by one
    or two epochs: an immediate reaction, then the certified re-design, when the
    configuration was not in its contingency table.  A trigger whose first epoch's record has
    no 'active everywhere' time is timed from the recorded acks (:func:`acked_active_s`)."""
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
        react, src = rs[0].all_active_s, "manager record"
        if react is None and stamp:
            react, src = acked_active_s(rs[0], acks, stamp), "recorded acks and plant stamps"
        out.append({"reason": rs[0].reason, "epochs": [r.epoch for r in rs], "react_s": react, "react_from": src,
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


def island_events(grid, rows, statuses, h: float) -> tuple[list[dict], list[dict]]:
    """(islands, criteria): every change of the islands in the truth rows (a split, a merge,
    an island de-energised or re-energised: the plant's trace events) and, when an island
    was de-energised, whether the manager said so (a status text of the manager naming it)."""
    out, crit = [], []
    for m in rows:
        for e in m.events or ():
            if any(w in e for w in ("island", "synchronism", "pre-charge", "shed", "picked up")):
                out.append({"t": m.tick * h, "tick": m.tick, "what": e})
    dead = [e for e in out if e["what"].startswith("island ") and " de-energised:" in e["what"]]
    if dead:
        said = [s for s in statuses if s.role == "manager" and "de-energised: island" in (s.text or "")]
        crit.append(_crit("de-energised islands reported by the manager", len(said), len(dead), bool(said),
                          "" if said else "no manager status names a de-energised island"))
    return out, crit


def recloses(grid, rows, plant_stats: dict | None) -> tuple[list[dict], list[dict]]:
    """(recloses, criteria): every close of a line whose ends were in different islands (from
    the truth rows: the tick the line closed, the true |dV| across it at that tick, before any
    current flows through it) with
    the synchronism check's answer that let it through (the plant's record); the criterion:
    each such close was permitted by the check."""
    from dcmg_model.islands import labels

    ends = grid.endpoints()
    recs = list((plant_stats or {}).get("recloses", []))
    out = []
    for prev, m in zip(rows, rows[1:]):
        for l, (c0, c1) in enumerate(zip(prev.closed, m.closed)):
            if c1 and not c0:
                a, b = ends[l]
                lab = labels(grid, np.array(prev.closed, bool))
                if lab[a] == lab[b]:
                    continue
                name = grid.lines[l].name
                r = next((r for r in recs if r["line"] == name and r["grant"] and r["answered_tick"] == m.tick), None)
                out.append({"line": name, "tick": m.tick, "t": float(m.t),
                            "dV_true": abs(m.V[a] - m.V[b]), "dV_true_pct": 100 * abs(m.V[a] - m.V[b])
                            / grid.V_ref, "permitted": r is not None,
                            "dV_measured": r.get("dV_measured") if r else None, "how": r.get("reason") if r else None,
                            "requested_tick": r.get("requested_tick") if r else None})
    refused = [r for r in recs if not r["grant"]]
    pending = (plant_stats or {}).get("reclose_pending", [])
    crit = []
    if out or refused or pending:
        bad = [x["line"] for x in out if not x["permitted"]]
        worst = max((x["dV_true"] for x in out), default=None)
        note = "; ".join(filter(None, [f"closed without a permit: {bad}" if bad else "",
                                       f"refused: {[r['line'] for r in refused]}" if refused else "",
                                       f"still held at the end: {pending}" if pending else "",
                                       f"|dV| true at the closes {[round(x['dV_true'], 4) for x in out]} V"]))
        crit.append(_crit("every reclose between islands through the synchronism check", len(out) - len(bad),
                          len(out), not bad and bool(out), note))
    return out, crit


# the streams the judge reads (the per-tick meas, cmd, share and the controllers' logs are not
# decoded: a long drill's judge then holds the truth rows, not every message)
JUDGED_STREAMS = ("truth", "config", "status", "ack", "telemetry")


def plant_rows(st: dict) -> list:
    """The plant's per-tick ground truth (`truth`: TruthRow, noiseless states, sorted by
    tick, the closing row left out).  The judge never judges on the readings the control
    side sees (`telemetry`, `meas`: noisy)."""
    return sorted((m for m in st.get("truth", []) if not m.final), key=lambda m: m.tick)


def stamps(st: dict, rows) -> dict:
    """{plant tick: the plant's wall stamp [ns]} from the rows that carry one."""
    for src in (rows, st.get("telemetry", [])):
        out = {m.tick: m.stamp for m in src if getattr(m, "stamp", None) is not None}
        if out:
            return out
    return {}


def analyse(d: Drill, sc, run_dir: Path, injector_log=(), sensor_noise: dict | None = None) -> dict:
    """Measure the recorded run against the drill's criteria (`sensor_noise`: what the run
    was asked for and given, from drill_run.up_options; reported, and a failed criterion
    when the drill's setting could not be applied)."""
    import pandas as pd

    from .recorder import load_streams

    grid, h, c = sc.grid, d.period, d.criteria
    N = grid.N
    rep: dict = {"drill": d.name, "scenario": sc.name, "mode": d.mode, "execution": d.execution,
                 "duration_s": d.duration,
                 "timeline": [{"t": t, "what": w} for t, w in timeline(d)], "injector": list(injector_log),
                 "criteria": [], "faults": []}
    if sensor_noise is not None:
        rep["sensor_noise"] = sensor_noise
        if sensor_noise.get("applied") != sensor_noise.get("requested"):
            rep["criteria"].append(_crit("sensor noise as the drill asks", sensor_noise.get("applied"),
                                         sensor_noise.get("requested"), False, sensor_noise.get("note", "")))
    trace = run_dir / "trace.parquet"
    streams = run_dir / "raw" / "streams.parquet"
    if not trace.exists() or not streams.exists():
        rep["criteria"].append(_crit("trace written", False, True, False, f"{trace} missing"))
        rep["passed"] = False
        return rep
    tr = pd.read_parquet(trace)
    st = load_streams(streams, JUDGED_STREAMS)
    tel, stream = plant_rows(st), "truth"
    n_exp = int(round(d.duration / h)) + 1
    if not tel:
        rep["ticks"] = {"expected": n_exp, "stream": stream, "recorded": 0, "trace_rows": int(len(tr)),
                        "contiguous": False}
        rep["criteria"].append(_crit("every plant tick recorded", 0, n_exp, False,
                                     "no truth row recorded"))
        rep["passed"] = False
        return rep
    uniq = np.unique([m.tick for m in tel])
    u_cols = [f"u_{g.name}" for g in grid.dgs]
    rep["ticks"] = {"expected": n_exp, "stream": stream, "recorded": int(uniq.size), "trace_rows": int(len(tr)),
                    "contiguous": bool(uniq.size > 0 and uniq[0] == 0 and np.all(np.diff(uniq) == 1)),
                    "missing_commands": int(np.isnan(tr[u_cols].to_numpy()).sum())
                    if all(col in tr for col in u_cols) else None}
    ok_ticks = uniq.size == n_exp == len(tr) and rep["ticks"]["contiguous"]
    rep["criteria"].append(_crit("every plant tick recorded", int(uniq.size), n_exp, ok_ticks, f"{stream} rows"))
    cfgs = sorted({(m.epoch, m.dg): m for m in st.get("config", [])}.values(),
                  key=lambda m: (m.activation_tick, m.epoch))
    ser = series(grid, tel, cfgs, h)
    ser.groups = comm_groups(d, N, ser.t, ser.island)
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
    ends = fault_ends(d)
    for e in injector_log:
        if "event_t" in e:
            ends[e["event_t"]] = max(ends.get(e["event_t"], e["event_t"]), e["event_t"] + e.get("ramp", 0.0))
    rep["timeline"] = [{"t": tt, "what": w} for tt, w in tl]
    rep["faults"] = judge_faults(d, ser, recs, tl, ends)
    rep["criteria"] += fault_criteria(c, rep["faults"])
    rep["restarts"] = restarts(injector_log)
    rep["criteria"] += restart_criterion(rep["restarts"])
    stats = [m for m in st.get("status", []) if m.role == "controller"]
    stamp = stamps(st, tel)
    rep["detection"] = detection(d, N, cfgs, stats, recs, stamp)
    rep["triggers"] = triggers(recs, st.get("ack", []), stamp)
    rep["redesign_s"] = [t_["react_s"] for t_ in rep["triggers"]]
    rep["criteria"] += redesign_criteria(c, rep["detection"], rep["triggers"], recs)
    rep["manager"] = summary
    ps = run_dir / "plant_stats.json"
    try:
        pstats = json.loads(ps.read_text()) if ps.exists() else None
    except (OSError, ValueError):
        pstats = None
    rep["islands"], crit_i = island_events(grid, tel, st.get("status", []), h)
    rep["recloses"], crit_r = recloses(grid, tel, pstats)
    rep["criteria"] += crit_i + crit_r
    rep["passed"] = all(x["pass"] for x in rep["criteria"])
    rep["_series"] = {"t": t, "dev": ser.devmax, "V": ser.V, "Vr": ser.Vr, "share": ser.share,
                      "spread": sharing_series(ser, under_control(ser, recs), h), "faults": rep["faults"]}
    return rep
