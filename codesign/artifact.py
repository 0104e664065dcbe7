"""The design artifact ``design.json``, schema ``dcmg.design/1`` (one msgspec Struct).

It encodes exactly the law (dcmg_model.model.HierarchicalLaw)

    u_i = u_s,i + k_V (V_i - V_r,i) + k_I (I_ti - I_t,i) + k_v v_i + sum_j k_ij (I_ti/P_ni - I_tj/P_nj),
    dv_i/dt = V_i - V_r,i

with K0 = [k_V [V/V], k_I [V/A], k_v [V/(V s)]] per DG ("local"), k_ij [V per A/kW]
("global".k, row i = the listening DG, zero diagonal; "links" [i, j]: DG i listens to DG j),
V_r, I_t [A], u_s [V], I_s [A/kW] ("equilibrium": the design's nominal operating point).
"local".nu/rho are the scalar IF-OFP indices of each DG error subsystem (paper convention,
input in state-derivative units), "lines" the line indices of Lm:LineDissipativityStep.
"certificate".min_eig is the smallest eigenvalue of the certified matrix W (scaled by the
congruence of errata 10; positive definiteness is invariant under it) with zero slack.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import msgspec
import numpy as np

from dcmg_model.schema import Grid, GridError, Line, validate_grid

SCHEMA = "dcmg.design/1"


class Equilibrium(msgspec.Struct, forbid_unknown_fields=True):
    V_r: list[float]  # [V]
    I_s: float  # [A/kW]
    I_t: list[float]  # [A]
    I_line: list[float]  # [A]
    u_s: list[float]  # [V]


class LocalEntry(msgspec.Struct, forbid_unknown_fields=True):
    K0: list[float]  # [k_V, k_I, k_v]
    nu: float | None
    rho: float | None


class LineEntry(msgspec.Struct, forbid_unknown_fields=True):
    nu: float
    rho: float


class Global(msgspec.Struct, forbid_unknown_fields=True):
    k: list[list[float]]  # N x N [V per A/kW]
    gamma: float
    links: list[list[int]]  # [i, j]: DG i listens to DG j


class Certificate(msgspec.Struct, forbid_unknown_fields=True):
    valid: bool
    min_eig: float
    slack_trace: float
    solver: str
    status: str


class Verification(msgspec.Struct, forbid_unknown_fields=True):
    max_real_eig: float | None = None
    hinf_norm: float | None = None
    sim: dict = msgspec.field(default_factory=dict)


class Timing(msgspec.Struct, forbid_unknown_fields=True):
    total_s: float
    solver_s: float


class Design(msgspec.Struct, forbid_unknown_fields=True):
    schema: Literal["dcmg.design/1"]
    grid: Grid
    formulation: Literal["paper", "robust"]
    graph: Literal["soft", "hard"]
    equilibrium: Equilibrium
    local: list[LocalEntry]
    lines: list[LineEntry]
    global_: Global = msgspec.field(name="global")
    certificate: Certificate
    verification: Verification
    timing: Timing

    # ---------------------------------------------------------------- helpers
    @property
    def K0(self) -> np.ndarray:
        return np.array([e.K0 for e in self.local], float)

    @property
    def k(self) -> np.ndarray:
        return np.array(self.global_.k, float)

    def law(self, grid: Grid | None = None):
        """dcmg_model.model.HierarchicalLaw of this design (at its nominal operating point)."""
        return law_from_design(self, grid)


def indexed_grid(grid: Grid) -> Grid:
    """The grid with line ends as 0-based DG indices (the artifact's convention)."""
    lines = [Line(name=ln.name, from_=grid.dg_index(ln.from_), to=grid.dg_index(ln.to), R=ln.R, L=ln.L)
             for ln in grid.lines]
    return msgspec.structs.replace(grid, lines=lines)


def law_from_design(design: Design, grid: Grid | None = None):
    from dcmg_model.model import HierarchicalLaw
    g = design.grid if grid is None else grid
    eq = design.equilibrium
    return HierarchicalLaw(g, design.K0, design.k, np.array(eq.V_r), np.array(eq.u_s), np.array(eq.I_t))


def _check(design: Design, source: str) -> Design:
    N, L = design.grid.N, design.grid.L
    validate_grid(design.grid)
    for f, n in (("V_r", N), ("I_t", N), ("u_s", N), ("I_line", L)):
        v = getattr(design.equilibrium, f)
        if len(v) != n:
            raise GridError(f"{source}: equilibrium.{f} has {len(v)} entries, expected {n}")
    if len(design.local) != N:
        raise GridError(f"{source}: local has {len(design.local)} entries, expected one per DG ({N})")
    for i, e in enumerate(design.local):
        if len(e.K0) != 3:
            raise GridError(f"{source}: local[{i}].K0 = {e.K0} must be [k_V, k_I, k_v]")
    if len(design.lines) != L:
        raise GridError(f"{source}: lines has {len(design.lines)} entries, expected one per line ({L})")
    k = design.global_.k
    if len(k) != N or any(len(r) != N for r in k):
        raise GridError(f"{source}: global.k must be {N} x {N}")
    if any(k[i][i] != 0 for i in range(N)):
        raise GridError(f"{source}: global.k has a non-zero diagonal")
    for lk in design.global_.links:
        if len(lk) != 2 or not all(0 <= x < N for x in lk) or lk[0] == lk[1]:
            raise GridError(f"{source}: global.links entry {lk} is not a pair of distinct DG indices")
    return design


def dumps(design: Design) -> bytes:
    return msgspec.json.format(msgspec.json.encode(design), indent=2)


def save_design(design: Design, path) -> None:
    Path(path).write_bytes(dumps(design) + b"\n")


def loads_design(data: bytes | str, source: str = "design") -> Design:
    try:
        d = msgspec.json.decode(data, type=Design)
    except msgspec.ValidationError as e:
        raise GridError(f"{source}: {e}") from None
    except msgspec.DecodeError as e:
        raise GridError(f"{source}: not JSON: {e}") from None
    return _check(d, source)


def load_design(path) -> Design:
    p = Path(path)
    if not p.exists():
        raise GridError(f"design file {str(p)!r} does not exist")
    return loads_design(p.read_bytes(), str(p))
