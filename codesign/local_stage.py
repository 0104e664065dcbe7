"""One DG's local stage, as the DG solves it, and its independent re-check (issue 14 item 3).

The paper solves the local LMIs locally: DG i's local controller K0_i and its certificate
depend only on DG i's converter and filter (R_t, L_t, C_t, V_dc), the sector of its own load
over the declared load states and the voltage window (Th:Local_CPL; codesign.local).  A DG
process solves it for itself (:func:`solve_dg`: the synthesis LMI of codesign.local.
synthesize_dg, the gain bound and the analysis certificate of LocalLMI re-checked) and
publishes the result; the manager never takes it on trust: :func:`check` re-evaluates the
published certificate in numpy against the manager's own model of that DG (its parameters,
its sector, its gain window) - the LocalLMI matrix of the published storage P, multiplier
tau and local gain gamma at the published K0 must be negative definite, P positive definite,
tau >= 0, and the gains within the converter headroom - and only then runs the global stage
on the published gains (:func:`global_loc` gives the local-stage result the global stage
takes, codesign.formulations.Robust.solve(loc=)).

No solver runs in :func:`check`: a certificate either holds as published or is refused, with
the figure that fails it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .lmi import diag_scaling, min_eig
from .local import LocalLMI, synthesize_dg
from .problem import Problem

# a published matrix counts as symmetric within this fraction of its largest entry
SYM_TOL = 1e-9


@dataclass
class DGInputs:
    """What DG i's local stage needs of the problem (all of it about DG i itself)."""

    a: float  # [S] lower end of the load sector of phi_i (codesign.errormodel.tight_sector)
    b: float  # [S] upper end
    head: float  # [V] converter headroom min(u_s, V_dc - u_s) over the declared states
    dV: float  # [V] the voltage window of the gain bound
    dI: float  # [A] DG i's current excursion of the gain bound


@dataclass
class LocalStage:
    """DG i's local stage: the gains it runs and the certificate that they meet Th:Local_CPL."""

    dg: int
    K0: np.ndarray  # (3,) [k_V, k_I, k_v]
    P: np.ndarray  # (3, 3) storage of the local LMI (LocalLMI variables P00..P22)
    tau: float  # S-procedure multiplier of the load sector
    gamma: float  # local L2 gain from the disturbance channels
    inputs: DGInputs
    solve_s: float = 0.0
    extra: dict = field(default_factory=dict)


@dataclass
class Check:
    """The manager's verdict on a published local stage (numpy only)."""

    ok: bool
    why: str  # '' when ok; else the first failing figure, named
    max_eig_F: float | None = None  # largest eigenvalue of the (congruence-scaled) LMI matrix: < 0
    min_eig_P: float | None = None  # smallest eigenvalue of the scaled storage: > 0
    gain_used_V: float | None = None  # |k_V| dV + |k_I| dI
    headroom_V: float | None = None


def dg_inputs(p: Problem, i: int) -> DGInputs:
    """DG i's sector, headroom and gain window in the problem `p` (the same figures the
    manager's own local stage uses: codesign.formulations._headroom_inputs)."""
    from .formulations import _headroom_inputs

    us_lo, us_hi, V_dc, dV, dI = _headroom_inputs(p)
    head = min(us_lo[i], V_dc[i] - us_lo[i], V_dc[i] - us_hi[i], us_hi[i])
    return DGInputs(a=float(p.sector.a[i]), b=float(p.sector.b[i]), head=float(head), dV=float(dV), dI=float(dI[i]))


def solve_dg(p: Problem, i: int, lmi: LocalLMI | None = None) -> LocalStage:
    """DG i's local stage by the synthesis LMI (codesign.local.synthesize_dg); raises
    DesignError (stage 'local (synthesis)') naming the binding constraint when DG i has no
    local controller."""
    t0 = time.perf_counter()
    inp = dg_inputs(p, i)
    lmi = lmi or LocalLMI(accept_inaccurate=True)
    r = synthesize_dg(p.model, i, inp.a, inp.b, inp.head, inp.dV, inp.dI, lmi, p.grid.dgs[i].name)
    c = r["local"]
    return LocalStage(dg=i, K0=np.asarray(r["K0"], float), P=np.asarray(c["P"], float), tau=float(c["tau"]),
                      gamma=float(c["gamma"]), inputs=inp, solve_s=time.perf_counter() - t0,
                      extra={k: r[k] for k in ("gain_used_V", "headroom_V", "status") if k in r})


def _vector(lmi: LocalLMI, P: np.ndarray, tau: float, gamma: float) -> np.ndarray:
    v = {k: s.start for k, s in lmi.vars.slices.items()}
    x = np.zeros(lmi.vars.size)
    x[v["P00"]], x[v["P01"]], x[v["P02"]] = P[0, 0], P[0, 1], P[0, 2]
    x[v["P11"]], x[v["P12"]], x[v["P22"]] = P[1, 1], P[1, 2], P[2, 2]
    x[v["tau"]], x[v["g2"]] = tau, gamma ** 2
    return x


def check(p: Problem, i: int, K0, P, tau: float, gamma: float) -> Check:
    """Re-check a published local stage of DG i against `p` (the checker's model of DG i:
    its parameters, its sector, its gain window), in numpy.  Refused with the failing figure
    named: a malformed value, a non-symmetric or indefinite storage, a negative multiplier,
    gains beyond the headroom, or a local LMI matrix that is not negative definite at the
    published values (a forged certificate, one made for other parameters or another sector)."""
    m = p.model
    if not 0 <= i < m.N:
        return Check(False, f"dg = {i}: not a DG index in 0..{m.N - 1}")
    try:
        K0 = np.asarray(K0, float).reshape(3)
        P = np.asarray(P, float).reshape(3, 3)
        tau, gamma = float(tau), float(gamma)
    except (TypeError, ValueError) as e:
        return Check(False, f"malformed local stage of DG {i}: {e}")
    for name, val in (("K0", K0), ("P", P), ("tau", tau), ("gamma", gamma)):
        if not np.all(np.isfinite(val)):
            return Check(False, f"{name} of DG {i} = {np.asarray(val).tolist()!r} is not finite")
    if np.max(np.abs(P - P.T)) > SYM_TOL * max(1e-300, float(np.max(np.abs(P)))):
        return Check(False, f"P of DG {i} is not symmetric (|P - P^T| = {float(np.max(np.abs(P - P.T))):.3e})")
    if tau < 0:
        return Check(False, f"tau of DG {i} = {tau!r} < 0 (the sector multiplier must be >= 0)")
    if not gamma > 0:
        return Check(False, f"gamma of DG {i} = {gamma!r} must be > 0")
    inp = dg_inputs(p, i)
    used = abs(K0[0]) * inp.dV + abs(K0[1]) * inp.dI
    lmi = LocalLMI()
    T = lmi.terms(m.A_hat_i(i, K0), m.C_t[i], m.L_t[i], inp.a, inp.b)
    F = T.evaluate(_vector(lmi, P, tau, gamma))
    d = diag_scaling(F)
    eF = float(np.linalg.eigvalsh(F * d[:, None] * d[None, :])[-1])
    dp = 1.0 / np.sqrt(np.maximum(np.abs(np.diag(P)), 1e-300))
    mP = min_eig(P * dp[:, None] * dp[None, :])
    out = Check(True, "", eF, mP, float(used), float(inp.head))
    if not mP > 0:
        out.ok, out.why = False, f"P of DG {i} is not positive definite (scaled min eig {mP:.3e})"
    elif not eF < 0:
        out.ok, out.why = False, (f"the local LMI of DG {i} does not hold at the published values (scaled max eig "
                                  f"{eF:.3e} >= 0): not a certificate of K0 = {np.round(K0, 6).tolist()} for this "
                                  f"DG and its load sector [{inp.a:.4g}, {inp.b:.4g}] S")
    elif used > inp.head * (1 + 1e-9):
        out.ok, out.why = False, (f"K0 of DG {i} uses {used:.4g} V of its {inp.head:.4g} V converter headroom "
                                  f"(|k_V| dV + |k_I| dI, dV = {inp.dV:.4g} V, dI = {inp.dI:.4g} A)")
    return out


def global_loc(p: Problem, stages: list[LocalStage], how: str = "published by the DGs") -> dict:
    """The local-stage result the global stage takes (Robust.solve(loc=)), from one checked
    LocalStage per DG (in DG order)."""
    if [s.dg for s in stages] != list(range(p.model.N)):
        raise ValueError(f"global_loc: one local stage per DG in order, got DGs {[s.dg for s in stages]}")
    local = []
    for s in stages:
        c = check(p, s.dg, s.K0, s.P, s.tau, s.gamma)
        if not c.ok:
            raise ValueError(c.why)
        local.append({"P": s.P, "gamma": s.gamma, "tau": s.tau, "max_eig_F": c.max_eig_F, "min_eig_P": c.min_eig_P})
    return {"K0": np.array([s.K0 for s in stages]), "local": local, "omega": None, "zeta": None, "tried": [how],
            "method": how, "time_s": float(sum(s.solve_s for s in stages))}
