"""Independent verification of a design (no use of the design's own LMI numbers).

1. Linearised closed loop from the *physical ODE* (``dcmg_model.model.linearize``: Jacobian
   of DGEQ + Eq:line + ZIP loads + the law) at every declared load state; max Re(eig) < 0;
   its decay rate -max Re(eig) [1/s] is reported beside the lines' bound min_l R_l/L_l and,
   if asked (``decay_rate``), checked against the design requirement.
2. H-infinity norm from physical disturbances (w_v/C_t into dV, w_c/L_t into dI_t, w-bar/L_l
   into dI_l) to all error states (V~, I~_t, v~, I~_l), by bisection on the Hamiltonian
   (exact to a relative 1e-6), reported next to gamma (the channels coincide with the
   design's, so hinf <= gamma must hold).
3. Re-certification: a fresh network dissipation LMI (codesign.global_, analysis form) for
   the stored K0 and k, its matrix re-evaluated in numpy, smallest eigenvalue > 0.
4. Nonlinear simulation of the scenario (dcmg_model.simulate.simulate) with the design and
   V_r re-chosen at every load event (as the manager will), beside the same design with
   k = 0 and the droop baseline; the acceptance figures of issue 3 per stage.
5. With ``execution='converter'`` (:func:`converter_checks`, codesign/sampled.py): the
   sampled-data closed loop of the converter execution - the network part sampled at the
   secondary period and its set-points delayed - exact at every declared state: spectral
   radius, the local law alone at the primary rate, the margins (largest secondary period,
   largest delay), and a nonlinear run of the scenario in that execution with the delay.
"""

from __future__ import annotations

import time

import numpy as np

from dcmg_model.metrics import metrics as sim_metrics
from dcmg_model.model import DroopLaw, HierarchicalLaw, PlantState, disturbance_input, linearize
from dcmg_model.network import arrays
from dcmg_model.schema import Grid, Scenario
from dcmg_model.simulate import ideal_redesign

from .artifact import Design, Verification, k0_law, law_from_design
from .errormodel import DesignError, declared_load_states, tight_sector


def physical_Bw(grid: Grid) -> np.ndarray:
    """The physical disturbance channels of the grid's ODE (dcmg_model.model.disturbance_input)."""
    a = arrays(grid)
    return disturbance_input(a.C_t, a.L_t, a.L)


def hinf_norm(A: np.ndarray, B: np.ndarray, C: np.ndarray, rtol: float = 1e-6) -> tuple[float, float]:
    """||C (sI - A)^-1 B||_inf for stable A (D = 0): lower bound from a frequency sweep, then
    bisection on the Hamiltonian H(g) = [[A, B B^T/g^2], [-C^T C, -A^T]] (g > norm iff H has
    no eigenvalue on the imaginary axis).  Returns (norm, peak frequency [rad/s])."""
    ev = np.linalg.eigvals(A)
    if ev.real.max() >= 0:
        return float("inf"), float("nan")
    n = A.shape[0]
    wmax = 10 * max(1.0, float(np.abs(ev).max()))
    ws = np.concatenate([[0.0], np.geomspace(1e-3, wmax, 400), np.abs(ev.imag)])
    best, wbest = 0.0, 0.0
    I = np.eye(n)
    for w in ws:
        s = np.linalg.svd(C @ np.linalg.solve(1j * w * I - A, B), compute_uv=False)[0]
        if s > best:
            best, wbest = float(s), float(w)
    lo, hi = best, 2.0 * best + 1e-12
    BB, CC = B @ B.T, C.T @ C

    def crosses(g):
        H = np.block([[A, BB / g**2], [-CC, -A.T]])
        e = np.linalg.eigvals(H)
        tol = 1e-8 * max(1.0, float(np.abs(e).max()))
        im = e[np.abs(e.real) < tol]
        return im.size > 0, (np.abs(im.imag).max() if im.size else None)

    while crosses(hi)[0]:
        lo, hi = hi, 2 * hi
    while hi - lo > rtol * hi:
        mid = 0.5 * (lo + hi)
        c, w = crosses(mid)
        if c:
            lo = mid
            wbest = w if w is not None else wbest
        else:
            hi = mid
    return float(hi), float(wbest)


def _state_for(grid: Grid, loads) -> PlantState:
    st = PlantState.nominal(grid)
    st.loads = loads.copy()
    return st


def linear_checks(design: Design, scenario: Scenario | None = None) -> dict:
    """Eigenvalues and H-inf norm of the physical linearisation at every declared state."""
    grid = design.grid
    src = scenario if scenario is not None else grid
    states = declared_load_states(src)
    Bw = physical_Bw(grid)
    n = Bw.shape[0]
    out = []
    for s in states:
        law = HierarchicalLaw.from_operating_point(grid, design.K0, design.k, s.op)
        A = linearize(grid, s.op, law, _state_for(grid, s.loads))
        mx = float(np.linalg.eigvals(A).real.max())
        h, w = hinf_norm(A, Bw, np.eye(n)) if mx < 0 else (float("inf"), float("nan"))
        out.append({"t": s.t, "max_real_eig": mx, "decay_1_s": -mx, "hinf": h, "peak_rad_s": w})
    a = arrays(grid)
    mx_all = max(o["max_real_eig"] for o in out)
    # decay [1/s] = -max Re eig over the declared states, beside the bound set by the lines
    # (min_l R_l/L_l: no gains of the law's structure make the loop faster; codesign.local.line_limit)
    return {"states": out, "max_real_eig": mx_all, "decay_1_s": -mx_all,
            "line_limit_1_s": float(np.min(a.R / a.L)) if a.n_lines else float("inf"),
            "hinf_norm": max(o["hinf"] for o in out)}


def recertify(design: Design, scenario: Scenario | None = None) -> dict:
    """A fresh analysis LMI (network dissipation with block-diagonal storage) for the stored gains."""
    from .errormodel import NetworkedModel
    from .global_ import RobustData, RobustGlobal
    from .lmi import min_eig
    grid = design.grid
    src = scenario if scenario is not None else grid
    states = declared_load_states(src)
    sector = tight_sector(grid, states)
    m = NetworkedModel.of(grid, sector.Y_A)
    G = RobustGlobal(m, [])
    K0 = design.K0
    c0 = np.column_stack([np.zeros(m.N), m.L_t / 2, np.zeros(m.N)])
    d = RobustData(m, sector, K0, c0, [], k_fixed=design.k, free_I_column=True)
    gam = float(design.global_.gamma) if np.isfinite(design.global_.gamma) else 100.0
    for gb in (gam / 3.0, 30.0, gam, 300.0):  # the scaling only conditions the problem
        r = G._run("analysis", d, max(gb, 1.0))
        if r["x"] is not None and r["status"] == "optimal":
            break
    if r["x"] is None:
        return {"valid": False, "status": r["status"], "min_eig": None, "gamma": None}
    W = -r["T"].evaluate(r["x"], r["D"])
    Pm = min(min_eig(t.evaluate(r["x"])) for t in r["Ps"])
    V = G.lay_a.vars
    return {"valid": bool(min_eig(W) > 0 and Pm > 0 and r["status"] == "optimal"), "status": r["status"],
            "min_eig": min_eig(W), "P_min_eig": Pm, "gamma": float(np.sqrt(r["x"][V["g2"]][0]))}




def _transient_dev(res) -> list[float]:
    """Per stage: max_i,t |V_i(t) - V_i(end of stage)| [V] (the transient part of the deviation)."""
    out = []
    for st in res.stages:
        sel = (res.t >= st["t0"] - 1e-12) & (res.t <= st["t1"] + 1e-12)
        V = res.V[sel]
        out.append(float(np.abs(V - V[-1]).max()) if V.size else 0.0)
    return out


def _sel(res, st):
    return (res.t >= st["t0"] - 1e-12) & (res.t < st["t1"] - 1e-12) if st["t1"] < res.t[-1] else (res.t >= st["t0"] - 1e-12)


def simulation_checks(design: Design, scenario: Scenario) -> dict:
    """Nonlinear runs: design, design with k = 0, droop; the acceptance figures per stage."""
    from dcmg_model.simulate import simulate
    grid = design.grid
    sc = scenario
    t0 = time.perf_counter()
    runs = {}
    droop_inner, droop_rule = droop_inner_loop(design, sc)
    laws = {"design": law_from_design(design),
            "k0": k0_law(design),
            "droop": DroopLaw(grid, K0=droop_inner)}
    for name, law in laws.items():
        res = simulate(sc, law, redesign=ideal_redesign if name != "droop" else None)
        runs[name] = (res, sim_metrics(res))
    md, mk, mr = runs["design"][1], runs["k0"][1], runs["droop"][1]
    td, tr = _transient_dev(runs["design"][0]), _transient_dev(runs["droop"][0])
    nominal = [i for i, st in enumerate(runs["design"][0].stages)]
    from dcmg_model.equilibrium import Loads
    nom = Loads.nominal(grid)
    # the stage(s) at the nominal load: replay the load state of each stage
    from .errormodel import _apply_load_event
    from dcmg_model.schema import LoadEvent
    cur = nom.copy()
    st_loads = []
    groups = sorted({e.t for e in sc.events})
    for t in groups:
        for e in sc.events:
            if e.t == t and isinstance(e, LoadEvent):
                cur = _apply_load_event(grid, nom, cur, e)
        st_loads.append(cur.copy())
    stage_nominal = [np.allclose(l.Y, nom.Y) and np.allclose(l.I, nom.I) and np.allclose(l.P, nom.P)
                     for l in st_loads]
    stages = []
    for k, (sd, sk, sr) in enumerate(zip(md["stages"], mk["stages"], mr["stages"])):
        stages.append({
            "index": k, "t0": sd["t0"], "event": sd["event"],
            "end_error_rel": sd["end_error_rel"],
            "max_dev_V": sd["max_dev_V"], "max_dev_V_droop": sr["max_dev_V"],
            "transient_dev_V": td[k], "transient_dev_V_droop": tr[k],
            "spread_integral": sd["sharing_spread_integral"], "spread_integral_k0": sk["sharing_spread_integral"],
            "spread_end": sd["sharing_spread_end"],
            "nominal_load": bool(stage_nominal[k]) if k < len(stage_nominal) else False,
            "u_max": float(runs["design"][0].u[_sel(runs["design"][0], sd)].max()),
            "u_min": float(runs["design"][0].u[_sel(runs["design"][0], sd)].min()),
        })
    ev = [s for s in stages if s["index"] > 0]
    checks = {
        "within_1pct_end_of_every_stage": all(s["end_error_rel"] <= 0.01 for s in stages),
        "smaller_transient_than_droop_every_event": all(s["transient_dev_V"] < s["transient_dev_V_droop"] for s in ev),
        "smaller_max_dev_than_droop_every_event": all(s["max_dev_V"] < s["max_dev_V_droop"] for s in ev),
        "spread_le_1pct_at_nominal": all(s["spread_end"] <= 0.01 for s in stages if s["nominal_load"]) and
        any(s["nominal_load"] for s in stages),
        "consensus_earns_links_every_event": all(s["spread_integral"] < s["spread_integral_k0"] for s in ev),
    }
    return {"stages": stages, "checks": checks, "wall_s": time.perf_counter() - t0,
            "window_ok": md["summary"]["window_ok"], "droop_inner_loop": droop_rule}


def droop_inner_loop(design: Design, scenario: Scenario):
    """The droop baseline's inner loop: its own pole placement (dcmg_model.laws.local_pi_gains,
    docs/model.md) where that loop is admissible under the converter-headroom rule every design
    obeys (codesign.local.gain_ok: |k_V| dV + |k_I| dI <= min(u_s, V_dc - u_s) over the declared
    load states), else the design's own K0 -- a baseline is compared as a controller the same
    converter could run; with identical inner loops the two differ only in the sharing layer.
    On the paper grid the standalone gains are admissible (unchanged); on grids with large
    filters (the authors' 0.36-0.62 F) the 300 rad/s placement needs k_V ~ -770..-1350, 15-25
    times the headroom.  Returns (K0 or None for the standalone gains, the rule's record)."""
    from dcmg_model.laws import local_pi_gains
    from .local import gain_ok
    grid = design.grid
    try:
        states = declared_load_states(scenario)
    except DesignError:
        return None, {"inner": "standalone", "reason": "no declared load states"}
    a = arrays(grid)
    u_s = np.array([s.op.u_s for s in states])
    I_t = np.array([s.op.I_t for s in states])
    V_r = np.array([s.op.V_r for s in states])
    dI = np.maximum(0.5 * (I_t.max(axis=0) - I_t.min(axis=0)), 0.05 * I_t.max(axis=0))
    dV = max(float(np.max(grid.V_max - V_r)), float(np.max(V_r - grid.V_min)))
    K = local_pi_gains(grid)
    ok = gain_ok(K, u_s.min(axis=0), a.V_dc, dV, dI, share=1.0) & gain_ok(K, a.V_dc - u_s.max(axis=0), a.V_dc, dV, dI,
                                                                            share=1.0)
    if np.all(ok):
        return None, {"inner": "standalone"}
    head = np.minimum(np.minimum(u_s.min(axis=0), a.V_dc - u_s.min(axis=0)), np.minimum(a.V_dc - u_s.max(axis=0),
                                                                                          u_s.max(axis=0)))
    used = np.abs(K[:, 0]) * dV + np.abs(K[:, 1]) * dI
    return np.asarray(design.K0, float), {"inner": "design K0", "standalone_over_headroom_max": float(np.max(used / head)),
                                          "dgs_over": [grid.dgs[i].name for i in np.nonzero(~ok)[0]]}


def _sec_tp(design: Design) -> float:
    from dcmg_model.local_law import design_tp
    return design_tp(design)


def _sec_kappa(design: Design):
    sec = getattr(design, "secondary", None)
    if sec is None or not sec.c > 0:
        return None
    return np.asarray(sec.kappa, float)


def secondary_linear_checks(design: Design, scenario: Scenario | None = None) -> dict:
    """The extended loop (with the delta states of the secondary layer), from the physical ODE's
    Jacobian (dcmg_model.model.jacobian with the design's law, kappa included) restricted by
    dcmg_model.model.reduced to the invariant subspace of the conserved sums of delta: max Re(eig)
    and the H-inf norm from the physical channels to the physical error states [V, I_t, v, I_l],
    at every declared state (its own reference, delta = 0) and at the equilibria with the
    references held at the nominal operating point (delta != 0: codesign.secondary.held_equilibrium)."""
    from dcmg_model.model import jacobian, reduced
    from .secondary import held_equilibrium, _x_of
    kap = _sec_kappa(design)
    tp = _sec_tp(design)
    grid = design.grid
    src = scenario if scenario is not None else grid
    states = declared_load_states(src)
    a = arrays(grid)
    N, L = grid.N, grid.L
    Bw = np.vstack([physical_Bw(grid), np.zeros((N, 2 * N + L))])
    C = np.eye(3 * N + L, 3 * N + L + N)
    ref = states[0].op
    out = []
    for kind, s in [("reference", s) for s in states] + [("held", s) for s in states[1:]]:
        if kind == "reference":
            law = HierarchicalLaw.from_operating_point(grid, design.K0, design.k, s.op, kappa=kap, T_p=tp)
            x = np.concatenate([s.op.V_r, s.op.I_t, np.zeros(N), s.op.I_line, np.zeros(N)])
        else:
            law = HierarchicalLaw.from_operating_point(grid, design.K0, design.k, ref, kappa=kap, T_p=tp)
            try:
                e = held_equilibrium(grid, s.loads, ref.V_r, ref.u_s, ref.I_t, design.K0, design.k, kap)
            except ValueError as err:
                out.append({"kind": kind, "t": s.t, "error": str(err), "max_real_eig": float("inf"),
                            "hinf": float("inf")})
                continue
            x = _x_of(e)
        st = _state_for(grid, s.loads)
        J = jacobian(x, a, st, law)
        Ar, T = reduced(J, law, st)
        mx = float(np.linalg.eigvals(Ar).real.max())
        h, w = hinf_norm(Ar, T.T @ Bw, C @ T) if mx < 0 else (float("inf"), float("nan"))
        out.append({"kind": kind, "t": s.t, "max_real_eig": mx, "hinf": h, "peak_rad_s": w,
                    "reduced_dim": int(Ar.shape[0])})
    return {"states": out, "max_real_eig": max(o["max_real_eig"] for o in out),
            "hinf_norm": max(o["hinf"] for o in out), "gamma": float(design.global_.gamma)}


def secondary_simulation_checks(design: Design, scenario: Scenario, after_s: float = 1.0) -> dict:
    """The scenario's load events with the references held (no re-design: the secondary layer
    alone, sensor noise off), continuous solver: per event the sharing spread `after_s` [s] after
    it and at the stage end, the voltages at the stage end (relative to V_ref) and the average."""
    from dcmg_model.simulate import simulate
    t0 = time.perf_counter()
    res = simulate(scenario, law_from_design(design))
    out = held_run_figures(res, design.grid, after_s)
    out["wall_s"] = time.perf_counter() - t0
    return out


def held_run_figures(res, grid: Grid, after_s: float = 1.0) -> dict:
    """Per event of a run: spread `after_s` after it, at the stage end, end-of-stage voltages."""
    from dcmg_model.metrics import sharing_spread
    P_n = arrays(grid).P_n
    ev = []
    for k, st in enumerate(res.stages):
        t1 = st["t1"]
        i_end = int(np.searchsorted(res.t, t1 - 1e-9)) - 1 if k < len(res.stages) - 1 else res.t.size - 1
        act = np.asarray(st.get("active", [True] * grid.N), bool)
        row = {"t0": st["t0"], "event": st.get("label", ""),
               "spread_end": float(sharing_spread(res.I_t[i_end], P_n, act)),
               "V_end_dev_rel": float(np.max(np.abs(res.V[i_end] - grid.V_ref)) / grid.V_ref),
               "V_avg_dev_rel": float(abs(np.mean(res.V[i_end]) - grid.V_ref) / grid.V_ref)}
        ta = st["t0"] + after_s
        if k > 0 and ta <= t1 + 1e-9:
            i = min(int(np.searchsorted(res.t, ta - 1e-9)), res.t.size - 1)
            row["spread_after"] = float(sharing_spread(res.I_t[i], P_n, act))
        ev.append(row)
    after = [e["spread_after"] for e in ev if "spread_after" in e]
    return {"stages": ev, "after_s": after_s, "max_spread_after": max(after, default=0.0),
            "max_spread_end": max(e["spread_end"] for e in ev),
            "max_V_end_dev_rel": max(e["V_end_dev_rel"] for e in ev),
            "max_V_avg_dev_rel": max(e["V_avg_dev_rel"] for e in ev)}


def secondary_checks(design: Design, scenario: Scenario | None, simulate: bool, rep: dict) -> dict:
    """The extended loop's part of verify: figures into rep["secondary"], checks into rep["checks"]."""
    from .secondary import certify_kappa
    sec = getattr(design, "secondary", None)
    if sec is None:
        rep["secondary"] = {"present": False}
        return {}
    kap = _sec_kappa(design)
    out = {"present": True, "c": sec.c, "T_p": sec.T_p, "certified": sec.certified, "reason": sec.reason}
    ch = rep["checks"]
    if kap is None:  # kappa = 0: the design says why (an honest failure is a failed check)
        ch["secondary_layer_present"] = False
        rep["secondary"] = out
        return out
    lin = secondary_linear_checks(design, scenario)
    out["linear"] = lin
    ch["secondary_stable_every_state"] = bool(lin["max_real_eig"] < 0)
    ch["secondary_certificate_stored_valid"] = bool(sec.certified and (sec.certificate.get("min_eig") or 0) > 0
                                                    and sec.certificate.get("slack_trace", 0.0) == 0.0)
    src = scenario if scenario is not None else design.grid
    rc = certify_kappa(design.grid, declared_load_states(src), design.K0, design.k, kap, _sec_tp(design))
    out["recertify"] = {k: rc[k] for k in ("valid", "status", "min_eig", "P_min_eig")}
    ch["secondary_certificate_recomputed_valid"] = bool(rc["valid"])
    if simulate and scenario is not None:
        sm = secondary_simulation_checks(design, scenario)
        out["sim_held"] = sm
        ch["secondary_sharing_2pct_1s_after_every_event"] = bool(sm["max_spread_after"] <= 0.02)
        ch["secondary_V_end_within_1pct"] = bool(sm["max_V_end_dev_rel"] <= 0.01)
    rep["secondary"] = out
    return out


WINDOW_RECOVERY_S = 0.05  # [s] the converter run is back in [V_min, V_max] this long after every event


def window_figures(res, grid: Grid) -> list[dict]:
    """Per stage of a run: V range, the time spent outside [V_min, V_max] and the last time
    outside after the stage's start [s] (None: never), the end error relative to V_r."""
    out_ = (res.V < grid.V_min - 1e-9) | (res.V > grid.V_max + 1e-9)
    bad = out_.any(axis=1)
    dt = float(np.median(np.diff(res.t))) if res.t.size > 1 else 0.0
    m = sim_metrics(res)
    rows = []
    for st, ms in zip(res.stages, m["stages"]):
        sel = _sel(res, st)
        tb = res.t[sel][bad[sel]]
        rows.append({"t0": st["t0"], "event": st.get("label", ""), "V_min": ms["V_min"], "V_max": ms["V_max"],
                     "max_dev_V": ms["max_dev_V"], "end_error_rel": ms["end_error_rel"],
                     "time_outside_window_s": float(bad[sel].sum() * dt),
                     "last_outside_window_s": float(tb.max() - st["t0"]) if tb.size else None})
    return rows


def converter_checks(design: Design, scenario: Scenario | None, tm, latency: float = 0.0, simulate: bool = True,
                     scan_s: float = 0.1, rep: dict | None = None) -> dict:
    """The converter execution's part of verify (codesign/sampled.py): at timing `tm`
    (codesign.sampled.Timing: T_s, M, the set-point delay D) the lifted loop's spectral
    radius at every declared state (and held equilibrium), the networked execution at the
    same period for comparison, the local law alone at the primary rate, the margins - the
    largest T_s (h_p fixed, delay one period + `latency` [s]) and the largest delay at T_s,
    scanned up to `scan_s` [s] - and, if `simulate`, the scenario in the converter execution
    with the delay (V_r re-chosen at every event) beside the networked execution sampled at
    T_s: back within [V_min, V_max] WINDOW_RECOVERY_S after every event, every stage ending
    within 1 % of V_r.  Figures into rep["converter"], checks into rep["checks"]."""
    from . import sampled as S

    t0 = time.perf_counter()
    lat = S.latency_steps(latency, tm.h_p)
    pts = S.point_models(design, scenario, tm.T_s)
    rows = []
    for pm in pts:
        lf = S.lifted(pm, tm)
        rows.append({"point": pm.label, "rho": lf.rho, "decay_1_s": lf.decay_1_s, "dim": int(lf.F_r.shape[0]),
                     "rho_networked": S.lifted(pm, S.Timing(tm.T_s, 1, 0)).rho,
                     "rho_local": S.local_radius(pm, tm.h_p)})
    rho = max(r["rho"] for r in rows)
    rho_loc = max(r["rho_local"] for r in rows)
    out = {"timing": {**tm.describe(), "latency_s": float(latency), "latency_primary_periods": lat},
           "linear": {"points": rows, "rho": rho, "decay_1_s": S.decay_rate(rho, tm.T_s),
                      "rho_networked": max(r["rho_networked"] for r in rows)},
           "local": {"rho": rho_loc, "decay_1_s": S.decay_rate(rho_loc, tm.h_p),
                     **S.primary_margin(pts, tm.h_p, max(1, int(round(scan_s / tm.h_p))))}}
    n_scan = max(tm.M, int(round(scan_s / tm.h_p)))
    out["margins"] = {"secondary_period": S.period_margin(pts, tm.h_p, tm.M, lat, n_scan),
                      "delay": S.delay_margin(pts, tm, max(tm.D, n_scan))}
    out["linear_wall_s"] = time.perf_counter() - t0
    rep = {"checks": {}} if rep is None else rep
    ch = rep["checks"]
    ch["converter_stable_every_state"] = bool(rho < 1.0)
    ch["converter_local_stable_every_state"] = bool(rho_loc < 1.0)
    if simulate and scenario is not None:
        from dcmg_model.simulate import simulate as run

        t1 = time.perf_counter()
        law = law_from_design(design)
        res = run(scenario, law, control_period=tm.T_s, execution="converter", primary_steps=tm.M,
                  setpoint_delay=tm.D, redesign=ideal_redesign)
        conv = window_figures(res, design.grid)
        net = window_figures(run(scenario, law_from_design(design), control_period=tm.T_s, redesign=ideal_redesign),
                             design.grid)
        ev = conv[1:]
        sm = {"stages": conv, "networked_stages": net, "window_recovery_s": WINDOW_RECOVERY_S,
              "V_min": min(r["V_min"] for r in conv), "V_max": max(r["V_max"] for r in conv),
              "max_end_error_rel": max(r["end_error_rel"] for r in conv),
              "max_last_outside_window_s": max((r["last_outside_window_s"] or 0.0) for r in conv),
              "networked_V_min": min(r["V_min"] for r in net), "networked_V_max": max(r["V_max"] for r in net),
              "networked_max_last_outside_window_s": max((r["last_outside_window_s"] or 0.0) for r in net),
              "wall_s": time.perf_counter() - t1}
        out["sim"] = sm
        ch["converter_sim_in_window_50ms_after_every_event"] = bool(
            all((r["last_outside_window_s"] or 0.0) <= WINDOW_RECOVERY_S for r in ev)
            and conv[0]["last_outside_window_s"] is None)
        ch["converter_sim_within_1pct_end_of_every_stage"] = bool(sm["max_end_error_rel"] <= 0.01)
    rep["converter"] = out
    return out


def verify(design: Design, scenario: Scenario | None = None, simulate: bool = True,
           decay_rate: float | None = None, execution: str = "networked", timing=None,
           latency: float = 0.0, scan_s: float = 0.1) -> tuple[Verification, dict]:
    """Run every check; returns (Verification for the artifact, report with pass/fail per check).

    decay_rate [1/s]: if given (> 0), also check that the linearised physical closed loop decays
    at least this fast at every declared state (max Re eig <= -decay_rate; the requirement of
    codesign.formulations.Options.decay_rate).  The achieved decay is reported in any case
    (report["linear"]["decay_1_s"], beside the lines' bound "line_limit_1_s").

    execution: 'networked' (the default: the checks above) or 'converter': also
    :func:`converter_checks` at `timing` (codesign.sampled.Timing; default T_s = 1 ms, M = 10,
    the delay one period plus `latency` [s]; the margins scanned up to `scan_s` [s])."""
    if execution not in ("networked", "converter"):
        raise ValueError(f"execution = {execution!r}: expected 'networked' or 'converter'")
    if execution == "converter" and timing is None:
        from .sampled import timing as _timing

        timing = _timing(1e-3, 10, latency=latency)
    rep = {"checks": {}}
    lin = linear_checks(design, scenario)
    rep["linear"] = lin
    rep["checks"]["stable_every_state"] = lin["max_real_eig"] < 0
    if decay_rate:
        rep["checks"]["decay_rate_met"] = bool(lin["decay_1_s"] >= float(decay_rate))
    rep["checks"]["hinf_le_gamma"] = bool(lin["hinf_norm"] <= design.global_.gamma * (1 + 1e-6))
    rc = recertify(design, scenario)
    rep["recertify"] = rc
    rep["checks"]["certificate_recomputed_valid"] = bool(rc["valid"])
    rep["checks"]["certificate_stored_valid"] = bool(design.certificate.valid and design.certificate.min_eig > 0
                                                     and design.certificate.slack_trace == 0.0)
    sim = {}
    if simulate and scenario is not None:
        s = simulation_checks(design, scenario)
        rep["sim"] = s
        rep["checks"].update(s["checks"])
        sim = {"checks": s["checks"], "stages": s["stages"], "wall_s": s["wall_s"]}
    so = secondary_checks(design, scenario, simulate, rep)
    if execution == "converter":
        converter_checks(design, scenario, timing, latency, simulate, scan_s, rep=rep)
    sv = {}
    if so.get("linear"):
        sv = {"max_real_eig": so["linear"]["max_real_eig"], "hinf_norm": so["linear"]["hinf_norm"],
              "certificate_recomputed_valid": so["recertify"]["valid"]}
        if "sim_held" in so:
            sv.update({k: so["sim_held"][k] for k in ("max_spread_after", "max_spread_end", "max_V_end_dev_rel",
                                                      "max_V_avg_dev_rel")})
    v = Verification(max_real_eig=lin["max_real_eig"], hinf_norm=lin["hinf_norm"], sim=sim, secondary=sv)
    rep["ok"] = all(bool(x) for x in rep["checks"].values())
    return v, rep
