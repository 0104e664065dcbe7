"""Network matrices with the paper's sign convention.

B (N x L) is the DG-network incidence matrix: B[i, l] = +1 if line l leaves DG i
(i is its `from` end), -1 if it enters DG i, 0 otherwise.  The line input is
u-bar_l = (B^T V)_l = V_from - V_to and a DG's injected current is
I_i = (B I_line)_i (Eq:DGCurrentNetOut).  The weighted Laplacian of the lines
is B R^-1 B^T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .schema import Grid


def incidence(grid: Grid) -> np.ndarray:
    """B in R^{N x L} (paper's B_il = 1{l in E_i^+} - 1{l in E_i^-})."""
    B = np.zeros((grid.N, grid.L))
    for l, (a, b) in enumerate(grid.endpoints()):
        B[a, l] = 1.0
        B[b, l] = -1.0
    return B


def laplacian(grid: Grid, closed: np.ndarray | None = None) -> np.ndarray:
    """B R^-1 B^T over the closed lines (all lines if `closed` is None)."""
    B = incidence(grid)
    g = 1.0 / np.array([ln.R for ln in grid.lines])
    if closed is not None:
        g = g * np.asarray(closed, dtype=float)
    return (B * g) @ B.T


@dataclass(frozen=True)
class GridArrays:
    """The grid as numpy arrays (one per symbol of the paper)."""

    R_t: np.ndarray
    L_t: np.ndarray
    C_t: np.ndarray
    P_n: np.ndarray
    V_dc: np.ndarray
    Y: np.ndarray
    I: np.ndarray
    P: np.ndarray
    R: np.ndarray  # line resistances
    L: np.ndarray  # line inductances
    B: np.ndarray  # incidence
    pos: np.ndarray  # (N, 2)

    @property
    def N(self) -> int:
        return self.R_t.size

    @property
    def n_lines(self) -> int:
        return self.R.size


def arrays(grid: Grid) -> GridArrays:
    f = lambda attr: np.array([getattr(d, attr) for d in grid.dgs], dtype=float)
    return GridArrays(
        R_t=f("R_t"), L_t=f("L_t"), C_t=f("C_t"), P_n=f("P_n"), V_dc=f("V_dc"),
        Y=np.array([d.load.Y for d in grid.dgs], float),
        I=np.array([d.load.I for d in grid.dgs], float),
        P=np.array([d.load.P for d in grid.dgs], float),
        R=np.array([ln.R for ln in grid.lines], float),
        L=np.array([ln.L for ln in grid.lines], float),
        B=incidence(grid),
        pos=np.array([[d.position.x, d.position.y] for d in grid.dgs], float).reshape(-1, 2),
    )


def distances(grid: Grid) -> np.ndarray:
    """Euclidean distances between DG positions (drives the communication cost)."""
    p = arrays(grid).pos
    return np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
