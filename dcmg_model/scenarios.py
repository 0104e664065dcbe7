"""Built-in scenarios: `paper` (the fixed benchmark draw) and `random` (geometric graphs)."""

from __future__ import annotations

import math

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
                max_draws: int = 10_000) -> Grid:
    """N DGs uniform in the unit square; lines between DGs closer than `threshold`;
    positions redrawn until the graph is connected; parameters drawn from NOMINAL.
    The same (N, seed, threshold) always gives the same grid."""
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

    def draw(key, size=None):
        nom, var = NOMINAL[key]
        return nom * (1.0 + rng.uniform(-var, var, size=size))

    dgs = []
    for i in range(N):
        dgs.append(DG(
            name=f"DG{i + 1}", R_t=float(draw("R_t")), L_t=float(draw("L_t")),
            C_t=float(draw("C_t")), P_n=float(draw("P_n")), V_dc=V_DC,
            load=Load(Y=float(1.0 / draw("R_L")), I=float(draw("I_L")), P=float(draw("P_L"))),
            position=Position(x=float(pos[i, 0]), y=float(pos[i, 1])),
        ))
    lines = [Line(name=f"L{k + 1}", from_=f"DG{i + 1}", to=f"DG{j + 1}",
                  R=float(draw("R_l")), L=float(draw("L_l")))
             for k, (i, j) in enumerate(edges)]
    return Grid(name=f"random-N{N}-s{seed}", V_ref=V_REF, V_min=WINDOW[0] * V_REF,
                V_max=WINDOW[1] * V_REF, dgs=dgs, lines=lines)


def random(N: int = 4, seed: int = 0, threshold: float | None = None) -> Scenario:
    g = random_grid(N, seed, threshold)
    return validate_scenario(Scenario(
        name=g.name, grid=g, duration=10.0, events=paper_load_sequence(),
        description=f"Random geometric grid, N = {N}, seed = {seed}, with the paper's load sequence.",
    ))


BUILTIN = {"paper": paper, "random": random}


def get(name_or_file: str, **kw) -> Scenario:
    """A built-in scenario by name (``random`` takes N, seed, threshold) or a TOML file."""
    if name_or_file in BUILTIN:
        if name_or_file == "random":
            return random(**kw)
        return BUILTIN[name_or_file]()
    from pathlib import Path
    from .io import load_scenario
    if Path(name_or_file).suffix == ".toml" or Path(name_or_file).exists():
        return load_scenario(name_or_file)
    raise GridError(f"scenario {name_or_file!r}: not a built-in ({', '.join(BUILTIN)}) nor a file")
