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


def subgrid(grid: Grid, isl: Island) -> Grid:
    """The island as a grid of its own: its DGs (in ascending order) and its closed lines,
    their ends re-indexed to the island's DGs; the grid's window and I_s bounds."""
    import msgspec

    pos = {g: n for n, g in enumerate(isl.dgs)}
    ends = grid.endpoints()
    lines = [msgspec.structs.replace(grid.lines[l], from_=pos[ends[l][0]], to=pos[ends[l][1]]) for l in isl.lines]
    return msgspec.structs.replace(grid, name=f"{grid.name} island {isl.names(grid)}",
                                   dgs=[grid.dgs[i] for i in isl.dgs], lines=lines)


def deenergised(grid: Grid, closed=None, sources=None) -> np.ndarray:
    """Per DG (PCC): whether its island has no source (no DG in `sources`, default: none
    tripped).  Their voltages decay to 0 (their loads collapse)."""
    sources = np.ones(grid.N, bool) if sources is None else np.asarray(sources, bool)
    out = np.zeros(grid.N, bool)
    for isl in islands(grid, closed, ~sources):
        if not isl.energised:
            out[list(isl.dgs)] = True
    return out


def labels(grid: Grid, closed=None) -> np.ndarray:
    """Per DG, the index of its island (islands of the closed lines, in the order of
    :func:`islands`)."""
    return island_of(islands(grid, closed), grid.N)


def describe(grid: Grid, op) -> str:
    """The islands of an operating point in words: each island's DGs and I_s, the
    de-energised ones named as such ("" for one island)."""
    if op.island is None or op.n_islands <= 1:
        return ""
    out = []
    for n in range(op.n_islands):
        names = "{" + ", ".join(grid.dgs[i].name for i in np.nonzero(op.island == n)[0]) + "}"
        Is = op.I_s_island[n] if n < len(op.I_s_island) else float("nan")
        out.append(f"{names} de-energised" if Is != Is else f"{names} I_s {Is:.4f} A/kW")
    return "islands " + "; ".join(out)


def describe_state(grid: Grid, closed, tripped=None) -> str:
    """The islands of the closed lines in words, the de-energised ones marked ("" for one
    island)."""
    parts = islands(grid, closed, tripped)
    if len(parts) <= 1:
        return ""
    return "islands " + "; ".join(isl.names(grid) + ("" if isl.energised else " de-energised") for isl in parts)


def cross_pairs(grid: Grid, closed=None) -> list[tuple[int, int]]:
    """The ordered pairs (i, j) of DGs in different islands of the closed lines: the links a
    design may not have (sharing across islands is meaningless)."""
    lab = labels(grid, closed)
    return [(i, j) for i in range(grid.N) for j in range(grid.N) if lab[i] != lab[j]]
