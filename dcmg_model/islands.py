"""Islands of a DC microgrid: the connected parts of the network of closed lines.

An island is a set of PCCs (DG nodes) joined by closed lines.  It is *energised* when
at least one of its DGs is in service (not tripped): it is a microgrid of its own,
with its own current-sharing ratio and operating point.  An island whose DGs are all
tripped has no source: its PCC capacitors discharge into its loads (the plant's ODE
does this by itself; below CPL_V_MIN a CPL is a resistor) - it is de-energised.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .schema import Grid, connected_components


@dataclass(frozen=True)
class Island:
    dgs: tuple[int, ...]  # DG (PCC) indices, ascending
    lines: tuple[int, ...]  # closed lines inside the island
    energised: bool  # at least one DG in service

    def names(self, grid: Grid) -> str:
        return "{" + ", ".join(grid.dgs[i].name for i in self.dgs) + "}"


def islands(grid: Grid, closed=None, tripped=None) -> list[Island]:
    """The islands of `grid` with the lines `closed` (default all) and the DGs `tripped`
    (default none), in the order of their smallest DG index."""
    closed = np.ones(grid.L, bool) if closed is None else np.asarray(closed, bool)
    tripped = np.zeros(grid.N, bool) if tripped is None else np.asarray(tripped, bool)
    ends = grid.endpoints()
    comps = connected_components(grid.N, [e for e, c in zip(ends, closed) if c])
    out = []
    for c in comps:
        members = set(c)
        ls = tuple(l for l, (a, b) in enumerate(ends) if closed[l] and a in members)
        out.append(Island(tuple(sorted(c)), ls, bool(np.any(~tripped[list(c)]))))
    return sorted(out, key=lambda isl: isl.dgs[0])


def island_of(parts: list[Island], N: int) -> np.ndarray:
    """Per DG, the index of its island in `parts`."""
    out = np.full(N, -1, int)
    for n, isl in enumerate(parts):
        out[list(isl.dgs)] = n
    return out
