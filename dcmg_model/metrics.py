"""Per-stage performance metrics of a simulated run (a stage runs from one event to the next).

For every stage [t0, t1) with the reference V_r in force during it:

- ``max_dev_V`` [V], ``max_dev_rel`` [-]: max over DGs and time of |V_i - V_r,i| (and / V_r,i);
- ``settling_time`` [s after t0]: from when on every |V_i - V_r,i| <= band V_r,i (band 1 %)
  until the stage ends; null if the stage ends outside the band;
- ``settling_time_to_final`` [s]: the same into +/-band around the end-of-stage voltages
  (meaningful for droop, whose voltages settle away from V_r);
- ``end_error_V`` [V], ``end_error_rel`` [-]: max_i |V_i - V_r,i| at the stage's last sample;
- ``sharing_spread_end`` [-]: max_i |I_ti/P_ni - mean| / mean over the DGs in service (within
  each island of the stage's closed lines: the largest of the islands') at the
  last sample; ``sharing_spread_integral`` [s]: its time integral over the stage;
  ``sharing_spread_mean`` [-] = integral / stage length;
- ``sharing_spread_1s`` [-]: the spread at the first sample >= t0 + 1 s and
  ``sharing_spread_from_1s`` [-] its max from then to the stage end (null for a stage
  shorter than 1 s: the issue-11 acceptance "from 1 s after every event");
- ``end_error_ref_rel`` [-]: max_i |V_i - V_ref| / V_ref and ``V_mean_end_rel`` [-]:
  |mean_i V_i - V_ref| / V_ref at the stage's last sample (DGs in service; with a secondary
  layer V_i ends at V_r,i + delta_i, not at V_r,i);
- ``V_min``, ``V_max`` [V] over the stage and ``window_ok`` (within the grid's [V_min, V_max]).
"""

from __future__ import annotations

import numpy as np

BAND = 0.01  # settling band, relative
AFTER = 1.0  # [s] after an event, where sharing_spread_1s / sharing_spread_from_1s look


def sharing_spread(I_t: np.ndarray, P_n: np.ndarray, active=None) -> np.ndarray:
    """max_i |I_ti/P_ni - mean| / mean over active DGs (last axis); 0 where the mean is 0."""
    r = I_t / P_n
    if active is not None:
        r = r[..., np.asarray(active, bool)]
    mean = r.mean(axis=-1)
    dev = np.abs(r - mean[..., None]).max(axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(np.abs(mean) > 1e-12, dev / np.abs(mean), 0.0)


def island_spread(grid, I_t: np.ndarray, P_n: np.ndarray, active, closed=None) -> np.ndarray:
    """The sharing spread per sample, the largest of the spreads within each island of the
    closed lines (dcmg_model.islands): proportional sharing holds per island."""
    from .islands import labels

    active = np.asarray(active, bool)
    lab = labels(grid, None if closed is None else np.asarray(closed, bool))
    out = np.zeros(I_t.shape[:-1])
    for n in range(int(lab.max()) + 1):
        sel = active & (lab == n)
        if sel.sum() >= 2:
            out = np.maximum(out, sharing_spread(I_t, P_n, sel))
    return out


def _settling(t: np.ndarray, err: np.ndarray, tol: np.ndarray, t0: float):
    """First time after which err <= tol for all DGs until the end (None if not at the end)."""
    out = np.any(np.abs(err) > tol, axis=1)
    if out.size == 0 or out[-1]:
        return None
    if not out.any():
        return 0.0
    last_out = int(np.nonzero(out)[0][-1])
    return float(t[last_out + 1] - t0)


def _trapz(y: np.ndarray, t: np.ndarray) -> float:
    if t.size < 2:
        return 0.0
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)))


def metrics(result, band: float = BAND) -> dict:
    """Metrics JSON-ready dict: run info, per-stage metrics and a summary."""
    g = result.grid
    P_n = np.array([d.P_n for d in g.dgs])
    t, V, I_t = result.t, result.V, result.I_t
    stages_out = []
    n_st = len(result.stages)
    for k, st in enumerate(result.stages):
        t0, t1 = st["t0"], st["t1"]
        if k < n_st - 1:
            sel = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
        else:
            sel = t >= t0 - 1e-12
        if not sel.any():
            continue
        tt, VV, II = t[sel], V[sel], I_t[sel]
        V_r = np.asarray(st["V_r"], float)
        dev = VV - V_r
        active = np.asarray(st.get("active", [True] * g.N), bool)
        spread = island_spread(g, II, P_n, active, st.get("closed"))
        live = V_r > 0  # a de-energised island (V_r = 0, docs/theory.md §13) has no voltage to hold
        if not live.all():
            V_r = np.where(live, V_r, 1.0)
            dev = np.where(live, VV - V_r, 0.0)
        # the integral runs to the stage end t1 (hold the last sample)
        t_int = np.append(tt, t1) if tt[-1] < t1 else tt
        s_int = np.append(spread, spread[-1]) if tt[-1] < t1 else spread
        integ = _trapz(s_int, t_int)
        length = max(t1 - t0, 1e-12)
        late = tt >= t0 + AFTER - 1e-9
        Vend = VV[-1][active] if active.any() else VV[-1]
        stages_out.append({
            "index": k, "t0": t0, "t1": t1, "event": st.get("label", ""),
            "V_r_mean": float(V_r.mean()),
            "max_dev_V": float(np.abs(dev).max()),
            "max_dev_rel": float((np.abs(dev) / V_r).max()),
            "settling_time": _settling(tt, dev, band * V_r, t0),
            "settling_time_to_final": _settling(tt, VV - VV[-1], band * np.abs(VV[-1]), t0),
            "end_error_V": float(np.abs(dev[-1]).max()),
            "end_error_rel": float((np.abs(dev[-1]) / V_r).max()),
            "sharing_spread_end": float(spread[-1]),
            "sharing_spread_integral": integ,
            "sharing_spread_mean": integ / length,
            "sharing_spread_1s": float(spread[late][0]) if late.any() else None,
            "sharing_spread_from_1s": float(spread[late].max()) if late.any() else None,
            "end_error_ref_rel": float(np.abs(Vend - g.V_ref).max() / g.V_ref),
            "V_mean_end_rel": float(abs(Vend.mean() - g.V_ref) / g.V_ref),
            "V_min": float(VV.min()), "V_max": float(VV.max()),
            "window_ok": bool(VV.min() >= g.V_min - 1e-9 and VV.max() <= g.V_max + 1e-9),
        })
    later = [s for s in stages_out if s["index"] > 0]
    st_times = [s["settling_time"] for s in later]
    summary = {
        "max_dev_rel": max((s["max_dev_rel"] for s in stages_out), default=None),
        "max_end_error_rel": max((s["end_error_rel"] for s in stages_out), default=None),
        "max_settling_time": (None if any(x is None for x in st_times) else max(st_times, default=0.0)),
        "all_settled": all(x is not None for x in st_times),
        "max_sharing_spread_end": max((s["sharing_spread_end"] for s in stages_out), default=None),
        "sharing_spread_integral": float(sum(s["sharing_spread_integral"] for s in stages_out)),
        "max_sharing_spread_from_1s": max((s["sharing_spread_from_1s"] for s in stages_out
                                           if s["sharing_spread_from_1s"] is not None), default=None),
        "max_end_error_ref_rel": max((s["end_error_ref_rel"] for s in stages_out), default=None),
        "max_V_mean_end_rel": max((s["V_mean_end_rel"] for s in stages_out), default=None),
        "window_ok": all(s["window_ok"] for s in stages_out),
        "mean_abs_dev_rel": float(np.mean(np.abs(V - _vr_per_sample(result)) / _vr_per_sample(result))),
    }
    meta = result.meta
    return {
        "format": "dcmg.metrics/1",
        "scenario": meta.get("scenario"), "controller": meta.get("controller"),
        "mode": meta.get("mode"), "control_period": meta.get("control_period"),
        "band": band, "wall_time_s": meta.get("wall_time_s"), "speed_ratio": meta.get("speed_ratio"),
        "stages": stages_out, "summary": summary,
    }


def _vr_per_sample(result) -> np.ndarray:
    out = np.empty_like(result.V)
    for k, st in enumerate(result.stages):
        sel = result.t >= st["t0"] - 1e-12
        out[sel] = np.asarray(st["V_r"], float)
    return out
