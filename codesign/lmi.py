"""Affine symmetric matrices for cvxpy with every coefficient a Parameter (DPP).

An LMI F(v) = F0 + sum_k v_k F_k is collected as a list of terms (row, col, var, coef).
Its *structure* (which variable sits at which entry) is fixed when the problem is built;
the *numbers* (coefficients, with the scaling folded in) are Parameter values.  So a
re-design after a load change only refills the numbers, and cvxpy re-uses its
canonicalisation (DPP).  The same terms evaluate the matrix in numpy at a solution,
independently of cvxpy, for the certificate re-check.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cvxpy as cp
import numpy as np
import scipy.sparse as sp


@dataclass
class VarIndex:
    """Named slices of one stacked variable vector."""

    size: int = 0
    slices: dict[str, slice] = field(default_factory=dict)

    def add(self, name: str, n: int) -> slice:
        s = slice(self.size, self.size + n)
        self.slices[name] = s
        self.size += n
        return s

    def __getitem__(self, name: str) -> slice:
        return self.slices[name]


class SymTerms:
    """Terms of a symmetric n x n affine matrix (entries added symmetrically)."""

    def __init__(self, n: int):
        self.n = n
        self.r: list[int] = []
        self.c: list[int] = []
        self.v: list[int] = []
        self.k: list[float] = []
        self.cr: list[int] = []
        self.cc: list[int] = []
        self.ck: list[float] = []

    def he(self, r: int, c: int, var: int, coef: float) -> None:
        """F += coef * v[var] * (e_r e_c^T + e_c e_r^T)  (one entry of He(P A))."""
        self.r.append(r); self.c.append(c); self.v.append(var); self.k.append(coef)
        self.r.append(c); self.c.append(r); self.v.append(var); self.k.append(coef)

    def sym(self, r: int, c: int, var: int, coef: float) -> None:
        """F[r,c] = F[c,r] += coef * v[var]  (one entry of a symmetric matrix)."""
        if r == c:
            self.r.append(r); self.c.append(c); self.v.append(var); self.k.append(coef)
        else:
            self.he(r, c, var, coef)

    def const(self, r: int, c: int, value: float) -> None:
        """Constant symmetric entry."""
        self.cr.append(r); self.cc.append(c); self.ck.append(value)
        if r != c:
            self.cr.append(c); self.cc.append(r); self.ck.append(value)

    # ---------------------------------------------------------------- evaluation
    def coefs(self, d: np.ndarray, vscale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scaled coefficient and constant vectors: entry (r,c) times d_r d_c; variable
        coefficient also times vscale[var] (v_phys = vscale * v_scaled)."""
        r, c, v = np.asarray(self.r, int), np.asarray(self.c, int), np.asarray(self.v, int)
        k = np.asarray(self.k, float) * d[r] * d[c] * vscale[v] if len(self.k) else np.zeros(0)
        cr, cc = np.asarray(self.cr, int), np.asarray(self.cc, int)
        ck = np.asarray(self.ck, float) * d[cr] * d[cc] if len(self.ck) else np.zeros(0)
        return k, ck

    def evaluate(self, v_phys: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """The matrix at physical variable values (numpy, no cvxpy), optionally D F D."""
        n = self.n
        d = np.ones(n) if d is None else d
        F = np.zeros((n, n))
        if self.k:
            r, c, v = np.asarray(self.r), np.asarray(self.c), np.asarray(self.v)
            np.add.at(F, (r, c), np.asarray(self.k) * v_phys[v])
        if self.ck:
            np.add.at(F, (np.asarray(self.cr), np.asarray(self.cc)), np.asarray(self.ck))
        return F * d[:, None] * d[None, :]


class ParamLMI:
    """cvxpy expression of D F(v) D with Parameters for the scaled coefficients."""

    def __init__(self, terms: SymTerms, x: cp.Variable, name: str = "F"):
        n = terms.n
        T = len(terms.k)
        self.terms = terms
        self.theta = cp.Parameter(T, name=f"{name}_coef")
        self.theta0 = cp.Parameter(len(terms.ck), name=f"{name}_const")
        lin = np.asarray(terms.r, int) + n * np.asarray(terms.c, int)  # column-major index
        S = sp.csc_matrix((np.ones(T), (lin, np.arange(T))), shape=(n * n, T))
        G = sp.csc_matrix((np.ones(T), (np.arange(T), np.asarray(terms.v, int))), shape=(T, x.size))
        lin0 = np.asarray(terms.cr, int) + n * np.asarray(terms.cc, int)
        S0 = sp.csc_matrix((np.ones(len(lin0)), (lin0, np.arange(len(lin0)))), shape=(n * n, len(lin0)))
        vec = S @ cp.multiply(self.theta, G @ x)
        if len(lin0):
            vec = vec + S0 @ self.theta0
        self.expr = cp.reshape(vec, (n, n), order="F")

    def set(self, d: np.ndarray, vscale: np.ndarray, terms: SymTerms | None = None) -> None:
        """Refill the numbers (same structure: same (row, col, var) sequence) -- no re-canonicalisation."""
        if terms is not None:
            if (terms.r != self.terms.r or terms.c != self.terms.c or terms.v != self.terms.v
                    or terms.cr != self.terms.cr or terms.cc != self.terms.cc):
                raise ValueError("ParamLMI.set: the terms' structure changed; build a new problem")
            self.terms = terms
        k, ck = self.terms.coefs(d, vscale)
        self.theta.value = k
        self.theta0.value = ck if ck.size else np.zeros(0)


def min_eig(M: np.ndarray) -> float:
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])


def diag_scaling(F: np.ndarray, floor: float = 1e-12) -> np.ndarray:
    """Congruence scaling d = |diag F|^-1/2 (so D F D has unit diagonal where F's is non-zero)."""
    dg = np.abs(np.diag(F))
    ref = max(floor, float(np.max(dg)) * 1e-14)
    return 1.0 / np.sqrt(np.maximum(dg, ref))
