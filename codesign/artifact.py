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


class LoadStateEntry(msgspec.Struct, forbid_unknown_fields=True):
    """One load state a design is certified for: per DG the ZIP parts (Eq:LoadModel)."""

    Y: list[float]  # [S] per DG
    I: list[float]  # [A] per DG
    P: list[float]  # [W] per DG


class EstimateBand(msgspec.Struct, forbid_unknown_fields=True):
    """The manager's load estimate a re-design covers (services/manager/estimate.py): per DG
    the load current at V0 in [I_lo, I_hi] and the incremental conductance in [g_lo, g_hi],
    every Z/I/P composition with those; `states` load states of that band were added to the
    declared ones (0: the band's sector lies inside the declared states' sector)."""

    V0: float  # [V] the voltage the band is stated at (the grid's V_ref)
    I_lo: list[float]  # [A] per DG
    I_hi: list[float]  # [A]
    g_lo: list[float]  # [S]
    g_hi: list[float]  # [S]
    states: int = 0

    def text(self) -> str:
        w = max((h - l) / 2 for l, h in zip(self.I_lo, self.I_hi)) if self.I_lo else 0.0
        how = f"{self.states} band states added" if self.states else "inside the declared states' sector"
        return (f"the load estimate's band (load current at {self.V0:g} V within +/-{w:.3g} A, "
                f"incremental conductance in [{min(self.g_lo, default=0):.3g}, {max(self.g_hi, default=0):.3g}] S, "
                f"any Z/I/P composition; {how})")


class Covers(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """What a certificate covers (the configuration its LMI was solved for), structured:
    `basis` is "design" (a full co-design), "redesign" (local gains K0 kept, global stage
    re-run), "fixture" (gains given, nothing certified) or "reaction" (the certified gains
    in force less lost/absent links: not re-certified)."""

    basis: Literal["design", "redesign", "fixture", "reaction"] = "design"
    forbidden_edges: list[list[int]] = []  # {i, j} as [min, max]: links the LMI had no variable for
    gone_dgs: list[int] = []  # DGs without consensus (controller absent, tripped or leaving)
    open_lines: list[str] = []  # lines left out of the model
    extra_load_states: int = 0  # present load states added to the scenario's declared ones
    removed_links: list[list[int]] = []  # reaction: links the manager set to 0 (not re-certified)
    estimate: EstimateBand | None = None  # the manager's load estimate the certificate covers
    # DGs whose local stage (K0 and its local certificate) the DG solved itself and the
    # designer re-checked before the global stage (codesign.local_stage)
    local_by_dgs: list[int] = []

    def text(self) -> str:
        out = {"design": ["a full co-design"], "redesign": ["local gains K0 kept, global stage re-run"],
               "fixture": ["fixture gains, not certified"],
               "reaction": ["immediate reaction: the gains in force less the lost/absent links, not re-certified"]
               }[self.basis]
        if self.basis in ("design", "redesign"):
            out.append(f"links forbidden: edges {self.forbidden_edges}" if self.forbidden_edges else "no link lost")
        if self.removed_links:
            out.append(f"links removed {self.removed_links}")
        if self.local_by_dgs:
            out.append(f"local stages of DGs {self.local_by_dgs} solved by the DGs, re-checked")
        if self.gone_dgs:
            out.append(f"DGs {self.gone_dgs} without consensus (each modelled running its local law)")
        if self.open_lines:
            out.append(f"grid without the open lines {self.open_lines}")
        if self.basis in ("design", "redesign"):
            out.append("load states: the declared ones"
                       + (f" + {self.extra_load_states} present" if self.extra_load_states else ""))
        if self.estimate is not None:
            out.append(self.estimate.text())
        return "; ".join(out)


class Certificate(msgspec.Struct, forbid_unknown_fields=True):
    valid: bool
    min_eig: float
    slack_trace: float
    solver: str
    status: str  # the solver's status
    covers: Covers = msgspec.field(default_factory=Covers)


class Verification(msgspec.Struct, forbid_unknown_fields=True):
    max_real_eig: float | None = None
    hinf_norm: float | None = None
    sim: dict = msgspec.field(default_factory=dict)
    secondary: dict = msgspec.field(default_factory=dict)  # the extended loop (codesign.verify.secondary_checks)


class Secondary(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """The secondary layer of a design (codesign.secondary; issue 11 item 3): kappa (N x N,
    symmetric, zero diagonal) [V/s per A/kW] = c x the link weights; `certified` the
    certificate of the extended loop (Lyapunov LMI with the sector on the invariant subspace of
    the conserved sums of delta, re-evaluated in numpy: `certificate`); `figures` the numbers
    behind the choice (loop rate scan, predicted sharing spreads, max Re eig, sampled radius);
    `reason` says why kappa = 0 when no magnitude was certified (an honest failure)."""

    kappa: list[list[float]]  # [V/s per A/kW]
    c: float = 0.0  # [V/s per A/kW] kappa = c * weights
    T_p: float = 0.0  # [s] the proportional time: reference shift delta + T_p d delta/dt (Eq:secondary_pi)
    certified: bool = False
    certificate: dict = {}
    figures: dict = {}
    reason: str = ""


class Timing(msgspec.Struct, forbid_unknown_fields=True):
    total_s: float
    solver_s: float


class DesignOptions(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """The design options a re-design must use again (codesign.problem.Options; the manager
    builds its Designer from them): the execution the design is for, its periods, the local
    stage's method, structure and decay requirement, the sampling period of its local check."""
    execution: Literal["networked", "converter"] = "networked"
    control_period: float = 1e-3  # [s]
    primary_steps: int = 10
    decay_rate: float | None = 0.25  # [1/s]
    local_method: Literal["auto", "scan", "synthesis"] = "auto"
    structure: Literal["full", "pi"] | None = None
    sampled_period: float | None = None  # [s]

    @classmethod
    def of(cls, o) -> "DesignOptions":
        return cls(execution=o.execution, control_period=float(o.control_period), primary_steps=int(o.primary_steps),
                   decay_rate=None if o.decay_rate is None else float(o.decay_rate), local_method=o.local_method,
                   structure=o.structure, sampled_period=None if o.sampled_period is None else float(o.sampled_period))

    def options(self, **kw):
        """codesign.problem.Options with these fields (and `kw`)."""
        from .problem import Options
        return Options(execution=self.execution, control_period=self.control_period, primary_steps=self.primary_steps,
                       decay_rate=self.decay_rate, local_method=self.local_method, structure=self.structure,
                       sampled_period=self.sampled_period, **kw)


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
    load_states: list[LoadStateEntry] = []  # the declared load states certified for (old files: none)
    secondary: Secondary | None = None  # the secondary layer (codesign.secondary; old files: none)
    options: DesignOptions | None = None  # what it was designed with (old files: none = the defaults)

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

    def local_law(self, i: int, h: float, lead=None, drop=()):
        """The dcmg_model.local_law.LocalLaw of DG i (what its controller runs): K0, the
        equilibrium's V_r, u_s, I_t, P_n of the grid, the consensus row k_i less the links to
        the DGs in `drop`, control period h [s] and an optional Lead."""
        from dcmg_model.local_law import LocalLaw, Peer, design_kappa, design_tp, sec_peers
        from dcmg_model.network import arrays as grid_arrays

        eq, K = self.equilibrium, self.local[i].K0
        row = self.global_.k[i]
        drop = set(int(j) for j in drop)
        sec = sec_peers(design_kappa(self), i, drop)
        return LocalLaw(dg=int(i), K0=(float(K[0]), float(K[1]), float(K[2])), V_r=float(eq.V_r[i]),
                        u_s=float(eq.u_s[i]), I_t_ref=float(eq.I_t[i]),
                        P_n=float(grid_arrays(self.grid).P_n[i]), h=float(h),
                        peers=tuple(Peer(j, float(row[j])) for j in range(self.grid.N)
                                    if j != i and row[j] != 0.0 and j not in drop),
                        lead=lead, sec=sec, sec_tp=design_tp(self) if sec else 0.0)

    @property
    def certified(self) -> bool:
        return bool(self.certificate.valid)

    def with_equilibrium(self, op) -> "Design":
        """The design at operating point `op` (dcmg_model.equilibrium.OperatingPoint)."""
        return msgspec.structs.replace(self, equilibrium=equilibrium_of(op))

    def without_links(self, lost=(), gone=()) -> "Design":
        """The immediate reaction: k_ij = 0 for the lost links (i, j) (both directions) and
        every link of a gone DG; the certificate is marked not valid, covers 'reaction'."""
        k = np.array(self.global_.k, float)
        rm = set()
        for i, j in lost:
            for a, b in ((i, j), (j, i)):
                if k[a, b] != 0.0:
                    rm.add((min(a, b), max(a, b)))
                k[a, b] = 0.0
        for j in gone:
            for i in range(k.shape[0]):
                for a, b in ((i, j), (j, i)):
                    if k[a, b] != 0.0:
                        rm.add((min(a, b), max(a, b)))
            k[:, j] = 0.0
            k[j, :] = 0.0
        cov = Covers(basis="reaction", gone_dgs=sorted(int(j) for j in gone),
                     removed_links=[list(e) for e in sorted(rm)])
        cert = msgspec.structs.replace(self.certificate, valid=False, covers=cov)
        sec = self.secondary
        if sec is not None:  # the secondary layer rides on the same links: removed with them
            kap = np.array(sec.kappa, float) * (k != 0) * (k.T != 0)
            sec = msgspec.structs.replace(sec, kappa=kap.tolist(), certified=False,
                                          reason="links removed by the manager, not re-certified")
        return msgspec.structs.replace(self, global_=Global(k=k.tolist(), gamma=self.global_.gamma,
                                                            links=links_of(k)), certificate=cert, secondary=sec)


def equilibrium_of(op) -> Equilibrium:
    return Equilibrium(V_r=[float(x) for x in op.V_r], I_s=float(op.I_s), I_t=[float(x) for x in op.I_t],
                       I_line=[float(x) for x in op.I_line], u_s=[float(x) for x in op.u_s])


def links_of(k) -> list[list[int]]:
    """[[i, j], ...] with k_ij != 0 (DG i listens to DG j), i != j."""
    k = np.asarray(k, float)
    N = k.shape[0]
    return [[int(i), int(j)] for i in range(N) for j in range(N) if i != j and k[i, j] != 0.0]


def fixture_design(grid: Grid, K0, k, op, *, formulation: str = "robust", graph: str = "soft") -> Design:
    """A Design of given gains at operating point `op`, for tests and fixture runs: its
    certificate says not certified (valid false, covers 'fixture') and the indices are
    None / 0 - nothing here claims a co-design."""
    N = grid.N
    K0 = np.asarray(K0, float).reshape(N, 3)
    k = np.asarray(k, float).reshape(N, N).copy()
    np.fill_diagonal(k, 0.0)
    return _check(Design(
        schema=SCHEMA, grid=indexed_grid(grid), formulation=formulation, graph=graph,
        equilibrium=equilibrium_of(op),
        local=[LocalEntry(K0=[float(x) for x in K0[i]], nu=None, rho=None) for i in range(N)],
        lines=[LineEntry(nu=0.0, rho=0.0) for _ in grid.lines],
        global_=Global(k=k.tolist(), gamma=0.0, links=links_of(k)),
        certificate=Certificate(valid=False, min_eig=0.0, slack_trace=0.0, solver="none",
                                status="fixture gains, not certified", covers=Covers(basis="fixture")),
        verification=Verification(), timing=Timing(total_s=0.0, solver_s=0.0)), "fixture design")


def indexed_grid(grid: Grid) -> Grid:
    """The grid with line ends as 0-based DG indices (the artifact's convention)."""
    lines = [Line(name=ln.name, from_=grid.dg_index(ln.from_), to=grid.dg_index(ln.to), R=ln.R, L=ln.L,
                  meter=ln.meter) for ln in grid.lines]
    return msgspec.structs.replace(grid, lines=lines)


def law_from_design(design: Design, grid: Grid | None = None):
    from dcmg_model.model import HierarchicalLaw
    g = design.grid if grid is None else grid
    eq = design.equilibrium
    from dcmg_model.local_law import design_kappa, design_tp
    return HierarchicalLaw(g, design.K0, design.k, np.array(eq.V_r), np.array(eq.u_s), np.array(eq.I_t),
                           kappa=design_kappa(design), T_p=design_tp(design))


def k0_law(design: Design, grid: Grid | None = None):
    """The design's local law alone: its K0 and operating point, no consensus (k = 0) and no
    secondary layer - the "no coordination" baseline of verify and of the secondary rule."""
    from dcmg_model.model import HierarchicalLaw
    g = design.grid if grid is None else grid
    eq = design.equilibrium
    return HierarchicalLaw(g, design.K0, np.zeros_like(design.k), np.array(eq.V_r), np.array(eq.u_s), np.array(eq.I_t))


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
    if design.secondary is not None:  # kappa: N x N, finite, >= 0, symmetric, zero diagonal
        kap = design.secondary.kappa
        if len(kap) != N or any(len(r) != N for r in kap):
            raise GridError(f"{source}: secondary.kappa must be {N} x {N}")
        for i in range(N):
            for j in range(N):
                x = kap[i][j]
                if not (np.isfinite(x) and x >= 0 and x == kap[j][i] and (i != j or x == 0)):
                    raise GridError(f"{source}: secondary.kappa[{i}][{j}] = {x!r}: secondary gains must be finite, "
                                    ">= 0 [V/s per A/kW], symmetric, with a zero diagonal")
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
