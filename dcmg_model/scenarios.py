"""Built-in scenarios: `paper` (the fixed benchmark draw), `random` (geometric graphs, with a
parameter family: :data:`FAMILIES`, docs/model.md "Parameter families") and `authors6` (the
authors' own 6-DG draw of mjnajafi/Passivity-Control-DC-Microgrid, :func:`authors6`)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .schema import (DG, Grid, GridError, Line, Load, LoadEvent, Position, Scenario,
                     connected_components, validate_scenario)

V_REF = 48.0  # [V] benchmark reference voltage
V_DC = 120.0  # [V] converter input voltage
WINDOW = (0.95, 1.05)  # operating voltage window, relative to V_ref

# The fixed draw of ../shared/reference/paper-benchmark.md (copied, not imported).
# name, R_t [ohm], L_t [H], C_t [F], R_L [ohm], I_L [A], P_L [W], P_n [kW], x, y
_PAPER_DGS = [
    ("DG1", 0.0558, 0.00803, 0.00204, 5.712, 2.903, 91.07, 0.7552, 0.05, 0.10),
    ("DG2", 0.0459, 0.01147, 0.00194, 4.851, 3.583, 104.02, 0.7537, 0.45, 0.35),
    ("DG3", 0.0482, 0.00893, 0.00246, 4.844, 3.191, 94.38, 0.8256, 0.85, 0.20),
    ("DG4", 0.0554, 0.01094, 0.00181, 5.543, 2.632, 94.61, 0.8702, 0.65, 0.75),
]
# name, from, to, R_l [ohm], L_l [H]
_PAPER_LINES = [
    ("L1", "DG1", "DG2", 0.02143, 0.01026),
    ("L2", "DG2", "DG3", 0.02016, 0.01132),
    ("L3", "DG3", "DG4", 0.01983, 0.01190),
    ("L4", "DG2", "DG4", 0.01964, 0.00971),
]

# nominal value, relative variation (uniform +/-) of the authors' published ranges
NOMINAL = {
    "R_t": (0.05, 0.2), "L_t": (10e-3, 0.2), "C_t": (2.2e-3, 0.2), "R_L": (5.0, 0.2),
    "I_L": (3.0, 0.2), "P_L": (100.0, 0.1), "P_n": (0.8, 0.1), "R_l": (0.02, 0.1),
    "L_l": (10e-3, 0.2),
}


def paper_load_sequence(duration: float = 10.0) -> list[LoadEvent]:
    """The paper's sequence: Z only at 0 s, +I at 1 s, Z off at 3 s, Z on at 5 s, +P at 8 s."""
    return [
        LoadEvent(t=0.0, part="I", scale=0.0),
        LoadEvent(t=0.0, part="P", scale=0.0),
        LoadEvent(t=1.0, part="I", scale=1.0),
        LoadEvent(t=3.0, part="Z", scale=0.0),
        LoadEvent(t=5.0, part="Z", scale=1.0),
        LoadEvent(t=8.0, part="P", scale=1.0),
    ]


def paper_grid() -> Grid:
    dgs = [
        DG(name=n, R_t=rt, L_t=lt, C_t=ct, P_n=pn, V_dc=V_DC,
           load=Load(Y=1.0 / rl, I=il, P=pl), position=Position(x=x, y=y))
        for n, rt, lt, ct, rl, il, pl, pn, x, y in _PAPER_DGS
    ]
    lines = [Line(name=n, from_=a, to=b, R=r, L=l) for n, a, b, r, l in _PAPER_LINES]
    return Grid(name="paper", V_ref=V_REF, V_min=WINDOW[0] * V_REF, V_max=WINDOW[1] * V_REF,
                dgs=dgs, lines=lines)


def paper() -> Scenario:
    return validate_scenario(Scenario(
        name="paper", grid=paper_grid(), duration=10.0, events=paper_load_sequence(),
        description="The paper's 4-DG benchmark (fixed draw) with its load sequence.",
    ))


def default_threshold(N: int) -> float:
    """0.6 at N = 4 (the paper's), shrinking like 1/sqrt(N) but kept above the
    connectivity radius of a random geometric graph."""
    return max(0.6 * math.sqrt(4.0 / N), 1.4 * math.sqrt(math.log(N) / (math.pi * N)))


def random_grid(N: int, seed: int = 0, threshold: float | None = None,
                max_draws: int = 10_000, family: str = "paper") -> Grid:
    """N DGs uniform in the unit square; lines between DGs closer than `threshold`;
    positions redrawn until the graph is connected; parameters drawn from the family's
    ranges (:data:`FAMILIES`; 'paper' = NOMINAL, the grids of before families existed).
    The same (N, seed, threshold, family) always gives the same grid."""
    fam = family_of(family)
    if N < 2:
        raise GridError(f"random grid: N = {N} must be at least 2")
    thr = default_threshold(N) if threshold is None else threshold
    if not thr > 0:
        raise GridError(f"random grid: threshold = {thr} must be positive")
    rng = np.random.default_rng(seed)
    for _ in range(max_draws):
        pos = rng.uniform(0.0, 1.0, size=(N, 2))
        d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        edges = [(i, j) for i in range(N) for j in range(i + 1, N) if d[i, j] < thr]
        if len(connected_components(N, edges)) == 1:
            break
    else:
        raise GridError(f"random grid: no connected draw in {max_draws} tries with N = {N}, threshold = {thr}")

    ranges = fam.ranges

    def draw(key, size=None):
        nom, var = ranges[key]
        return nom * (1.0 + rng.uniform(-var, var, size=size))

    dgs = []
    for i in range(N):
        R_t, L_t, C_t, P_n = (float(draw(k)) for k in ("R_t", "L_t", "C_t", "P_n"))
        R_L, I_L, P_L = float(draw("R_L")), float(draw("I_L")), float(draw("P_L"))
        if fam.per_unit:  # loads and filter in per unit of the DG's rating (P_n kW at V_ref)
            I_n = 1000.0 * P_n / fam.V_ref  # [A] rated current
            Z_n = fam.V_ref / I_n  # [ohm] rated impedance
            R_L, I_L, P_L = R_L * Z_n, I_L * I_n, P_L * 1000.0 * P_n
        dgs.append(DG(
            name=f"DG{i + 1}", R_t=R_t, L_t=L_t, C_t=C_t, P_n=P_n, V_dc=fam.V_dc,
            load=Load(Y=1.0 / R_L, I=I_L, P=P_L),
            position=Position(x=float(pos[i, 0]), y=float(pos[i, 1])),
        ))
    lines = [Line(name=f"L{k + 1}", from_=f"DG{i + 1}", to=f"DG{j + 1}",
                  R=float(draw("R_l")), L=float(draw("L_l")))
             for k, (i, j) in enumerate(edges)]
    name = f"random-N{N}-s{seed}" if fam.name == "paper" else f"random-{fam.name}-N{N}-s{seed}"
    return Grid(name=name, V_ref=fam.V_ref, V_min=fam.window[0] * fam.V_ref,
                V_max=fam.window[1] * fam.V_ref, dgs=dgs, lines=lines)


def random(N: int = 4, seed: int = 0, threshold: float | None = None, family: str = "paper") -> Scenario:
    g = random_grid(N, seed, threshold, family=family)
    return validate_scenario(Scenario(
        name=g.name, grid=g, duration=10.0, events=paper_load_sequence(),
        description=f"Random geometric grid, N = {N}, seed = {seed}, family {family!r}, with the paper's "
                    "load sequence.",
    ))


# ------------------------------------------------------------------ parameter families
@dataclass(frozen=True)
class Family:
    """A parameter family of random grids (docs/model.md "Parameter families", with the sources).

    ranges: key -> (nominal, relative variation), drawn uniform in nominal (1 +- variation); the
    keys of NOMINAL.  per_unit False: R_L [ohm], I_L [A], P_L [W] as they are (the 'paper'
    family); True: R_L in per unit of the rated impedance V_ref / I_n, I_L of the rated current
    I_n = 1000 P_n / V_ref, P_L of the rating 1000 P_n [W] -- the DG's load scales with its
    rating, so an operating point exists for every draw.  R_t [ohm], L_t [H], C_t [F],
    R_l [ohm], L_l [H], P_n [kW] are always physical."""

    name: str
    V_ref: float  # [V]
    V_dc: float  # [V] converter input
    ranges: dict
    per_unit: bool = False
    window: tuple = WINDOW
    description: str = ""


FAMILIES = {
    "paper": Family("paper", V_REF, V_DC, NOMINAL, description="the paper's ranges (today's random grids)"),
    # 24 V vehicle bus (ISO 16750-2 24 V class; docs/model.md "Parameter families")
    "lv24": Family("lv24", 24.0, 48.0, {
        "R_t": (0.01, 0.3), "L_t": (220e-6, 0.3), "C_t": (10e-3, 0.3), "P_n": (1.0, 0.3),
        "R_L": (2.0, 0.2), "I_L": (0.2, 0.2), "P_L": (0.2, 0.2),
        "R_l": (5e-3, 0.5), "L_l": (2e-6, 0.5)}, per_unit=True,
        description="24 V vehicle bus: 0.7-1.3 kW converters on 48 V, 220 uH / 10 mF, 1-3 m cables"),
    # 48 V telecom / rack bus (ETSI EN 300 132-2)
    "telecom48": Family("telecom48", 48.0, 100.0, {
        "R_t": (0.02, 0.3), "L_t": (470e-6, 0.3), "C_t": (4.7e-3, 0.3), "P_n": (3.0, 0.3),
        "R_L": (2.0, 0.2), "I_L": (0.2, 0.2), "P_L": (0.3, 0.2),
        "R_l": (0.02, 0.5), "L_l": (10e-6, 0.5)}, per_unit=True,
        description="48 V telecom / rack bus: 2-4 kW rectifiers (100 V equivalent input), 470 uH / 4.7 mF, "
                    "10-30 m busbar or cable"),
    # 380 V building / data-centre bus (ETSI EN 300 132-3-1, EMerge Alliance 380 V DC)
    "dc380": Family("dc380", 380.0, 700.0, {
        "R_t": (0.1, 0.3), "L_t": (2e-3, 0.3), "C_t": (1e-3, 0.3), "P_n": (20.0, 0.3),
        "R_L": (2.0, 0.2), "I_L": (0.2, 0.2), "P_L": (0.3, 0.2),
        "R_l": (0.05, 0.5), "L_l": (50e-6, 0.5)}, per_unit=True,
        description="380 V building / data-centre bus: 14-26 kW converters on a 700 V link, 2 mH / 1 mF, "
                    "50-200 m feeders"),
}


def family_of(name: str) -> Family:
    """The Family of a name; a GridError names a bad value and the known ones."""
    fam = FAMILIES.get(name) if isinstance(name, str) else None
    if fam is None:
        raise GridError(f"random grid: family = {name!r}: expected one of {', '.join(FAMILIES)}")
    return fam


# ------------------------------------------------------------------ the authors' 6-DG set
def _authors_draws(seed: int = 7, N: int = 6, threshold: float = 0.6):
    """The authors' draw (mjnajafi/Passivity-Control-DC-Microgrid, main.mlx at commit c69e445:
    rng(7), numOfDGs = 6, threshold = 0.6; GenerateDG(R0 = 0.05, L0 = 0.01, C0 = 0.5,
    RL0 = 0.5, IL0 = 0.5) with variations 50/20/30/40/30 %; GenerateLine(Rl0 = 50, Ll0 = 0.01)
    with 10/20 %).  MATLAB's rng(7) is the Mersenne Twister seeded 7 and rand() its 53-bit
    double, the same stream as numpy's RandomState(7).random_sample(); rand(6, 2) fills
    column-major.  Reproduces the values main.mlx printed (DG1: R 0.0440, L 0.0083, C 0.4364,
    Y 1.5064, IL 0.4140; line 1: R 51.5740, L 0.0095; the 9 lines of its B_il)."""
    rs = np.random.RandomState(seed)
    pos = rs.random_sample(2 * N).reshape(2, N).T  # rand(N, 2), column-major
    edges = [(i, j) for i in range(N) for j in range(i + 1, N) if np.linalg.norm(pos[i] - pos[j]) < threshold]
    v = lambda x0, f: x0 * (1 + f * (2 * rs.random_sample() - 1))
    dgs = [dict(R=v(0.05, 0.5), L=v(0.01, 0.2), C=v(0.5, 0.3), RL=v(0.5, 0.4), IL=v(0.5, 0.3)) for _ in range(N)]
    lines = [dict(R=v(50.0, 0.1), L=v(0.01, 0.2)) for _ in edges]
    return pos, edges, dgs, lines


def authors6_grid() -> Grid:
    """The authors' 6-DG grid (see :func:`_authors_draws`): 48 V reference, V_dc = 120 V
    (main.mlx's V_nom), C_t 0.36-0.62 F, R_t 0.037-0.063 ohm, L_t 8.3-11.7 mH, lines 46-52 ohm
    and 8-12 mH, Z + I loads (Y 1.5-2.8 S, I 0.41-0.64 A; the authors' model has no CPL).
    P_n [kW] is each DG's own load at 48 V (Y 48^2 + I 48)/1000, so that every DG carries its
    own load and an operating point exists (issue 14)."""
    pos, edges, dgs, lines = _authors_draws()
    out = []
    for i, d in enumerate(dgs):
        Y = 1.0 / d["RL"]
        out.append(DG(name=f"DG{i + 1}", R_t=float(d["R"]), L_t=float(d["L"]), C_t=float(d["C"]),
                      P_n=float((Y * V_REF**2 + d["IL"] * V_REF) / 1000.0), V_dc=V_DC,
                      load=Load(Y=float(Y), I=float(d["IL"]), P=0.0),
                      position=Position(x=float(pos[i, 0]), y=float(pos[i, 1]))))
    ln = [Line(name=f"L{k + 1}", from_=f"DG{i + 1}", to=f"DG{j + 1}", R=float(l["R"]), L=float(l["L"]))
          for k, ((i, j), l) in enumerate(zip(edges, lines))]
    return Grid(name="authors6", V_ref=V_REF, V_min=WINDOW[0] * V_REF, V_max=WINDOW[1] * V_REF, dgs=out, lines=ln)


def authors6_load_sequence() -> list[LoadEvent]:
    """Uniform load steps of the authors' grid: every load to 80 % at 2 s (load shedding),
    back to 100 % at 5 s, its impedance part to 110 % at 8 s.  Uniform, because its lines are
    46-52 ohm: a DG's load cannot be carried by the others (0.05 A across the 2.4 V half-window
    per line), so only load changes that keep every DG's load near its share have an operating
    point; the paper's sequence (Z off at 3 s leaves I loads not proportional to P_n) has none
    (DesignError at stage 'operating point', largest feasible scale 0.77; tested)."""
    return [LoadEvent(t=2.0, part="ZIP", scale=0.8), LoadEvent(t=5.0, part="ZIP", scale=1.0),
            LoadEvent(t=8.0, part="Z", scale=1.1)]


def authors6(sequence: str = "own") -> Scenario:
    """The authors' 6-DG grid (:func:`authors6_grid`) with its own uniform load steps
    (:func:`authors6_load_sequence`), or with sequence='paper' the paper's (no operating
    point at 3 s)."""
    ev = authors6_load_sequence() if sequence == "own" else paper_load_sequence()
    return validate_scenario(Scenario(
        name="authors6", grid=authors6_grid(), duration=10.0, events=ev,
        description="The authors' 6-DG draw (mjnajafi/Passivity-Control-DC-Microgrid main.mlx at c69e445, "
                    f"rng(7)), P_n = each DG's load at 48 V, with the {sequence} load sequence.",
    ))


BUILTIN = {"paper": paper, "random": random, "authors6": authors6}


def get(name_or_file: str, **kw) -> Scenario:
    """A built-in scenario by name (``random`` takes N, seed, threshold, family) or a TOML file."""
    if name_or_file in BUILTIN:
        if name_or_file == "random":
            return random(**kw)
        return BUILTIN[name_or_file]()
    from pathlib import Path
    from .io import load_scenario
    if Path(name_or_file).suffix == ".toml" or Path(name_or_file).exists():
        return load_scenario(name_or_file)
    raise GridError(f"scenario {name_or_file!r}: not a built-in ({', '.join(BUILTIN)}) nor a file")
