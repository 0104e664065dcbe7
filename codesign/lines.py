"""Line passivity indices (Lm:LineDissipativityStep) in the convention of errata item 8.

Line error subsystem:  dI~_l/dt = -(R_l/L_l) I~_l + (1/L_l) u-bar_l,  y-bar_l = I~_l,
with u-bar_l = (B^T V~)_l + w-bar_l in volts (the input gain 1/L_l is kept, as the lemma
uses it; the disturbance enters through the same gain, never twice).

IF-OFP(nu-bar, rho-bar) with storage P-bar I~^2 holds iff (Prop:linear_X-EID)

    [[2 P-bar R_l / L_l - rho-bar, -P-bar / L_l + 1/2], [*, -nu-bar]] >= 0,

whose maximum is nu-bar = 0, rho-bar = R_l at P-bar = L_l / 2 (the physical energy).
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np

from .solve import solve


def line_lmi(P_bar: float, nu: float, rho: float, R: float, L: float) -> np.ndarray:
    """The 2 x 2 matrix of Eq:Lm:LineDissipativityStep1 (must be PSD)."""
    return np.array([[2 * P_bar * R / L - rho, -P_bar / L + 0.5], [-P_bar / L + 0.5, -nu]])


def line_indices(R: np.ndarray, L: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed-form maximum of the lemma: nu-bar = 0, rho-bar = R_l, P-bar = L_l / 2."""
    R = np.asarray(R, float)
    L = np.asarray(L, float)
    return np.zeros_like(R), R.copy(), L / 2.0


def line_indices_lmi(R: float, L: float, nu_fixed: float = 0.0) -> tuple[float, float, float, str]:
    """Solve the lemma's LMI numerically (max rho-bar at nu-bar = nu_fixed), in the scaled
    variable pi = P-bar / L (errata 10: P-bar itself is O(L) ~ 1e-2).  Returns
    (nu, rho, P_bar, status); used to check the closed form."""
    pi = cp.Variable()
    nu = cp.Variable()
    r = cp.Variable()  # rho-bar / R_l (scaled, errata 10)
    M = cp.bmat([[R * (2 * pi - r), -pi + 0.5], [-pi + 0.5, -nu]])
    prob = cp.Problem(cp.Maximize(r), [0.5 * (M + M.T) >> 0, pi >= 1e-9, pi <= 1e3, nu == nu_fixed, r <= 1e3])
    st = solve(prob)
    if r.value is None:
        return float("nan"), float("nan"), float("nan"), st
    return float(nu.value), float(r.value * R), float(pi.value * L), st
