"""`dcmg manager`: owns the grid model and the design, distributes per-DG configs,
re-designs on change.

Triggers of a re-design
  * a load change beyond `--threshold` (relative change of a DG's ZIP load
    parameters in the plant telemetry, against the state of the design in force),
    judged once the loads have been steady `--load-settle-ticks` plant ticks (a
    ramped load is designed for at its end);
  * a line switched (telemetry line states) or a DG tripped / reclosed;
  * a DG's controller joining or leaving (liveliness `alive/controller/<i>`);
  * a lost link reported by a controller (Status.stale_peers, confirmed after
    LOST_AFTER_TICKS plant ticks and LOST_AFTER_S of wall time).

Certified re-design (:class:`Redesigner`, docs/drills.md "Decided behaviour"): the
configuration the plant is in (links lost, DGs gone - controller absent or DG
tripped -, lines open, load state) keys a table of certified gains made by
``codesign.pipeline.redesign_without`` (local gains K0 kept, global stage and
certificate re-run with the lost links and every link of a gone DG forbidden, on the
grid without the open lines, for the declared load states plus an undeclared present
one).  The table holds every single link loss of the configuration in force, computed
before the manager declares itself alive (`--precompute-s`) and after every
re-design on a background thread (`--contingencies` adds DG and line contingencies).
A trigger whose configuration is in the table gets its certified design at once; any
other gets an immediate reaction (the design in force less the lost/absent links,
marked not re-certified) and the background thread certifies it, published as the
next epoch.  The operating point (V_r, I_s, u_s, I_t_ref) is always that of the
present plant state.  Each re-design also records a linearised check of what the plant
actually runs (held commands of gone controllers, tripped DGs): `actual_check`.  If
no certified design exists the last certified design stays in force (or, after an
immediate reaction, that reaction) and the manager says so (status text and a
`redesign_failed` counter).  Without a certified starting design (fixture gains) the
re-design is :func:`redesign` (links removed, not re-certified).

Switching: configs of epoch e+1 carry activation tick a = (latest plant tick) +
`--margin` ticks; every controller acknowledges receipt, then its switch at a.
The time from the trigger to the last 'active' ack is reported (status value
`reconfig_s`, and `reconfigs` in the final JSON, with the phase, certified flag,
certify time and what the certificate covers).
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from . import protocol as P
from . import security
from .runtime import Service, common_args, log, scenario_from_args, zenoh_kw, service_cli

DESIGN_SCHEMA = "dcmg.design/1"
LOST_AFTER_TICKS = 10  # a link reported stale this many plant ticks in a row is lost
LOST_AFTER_S = 0.05  # ... and reported at least this long ago [s wall] (a clearing report has arrived)
LOST_GRACE_TICKS = 100  # ... and the link in force this many ticks before it went stale
STATE_FILE = "manager_state.json"  # in --out: the state a restarted manager resumes from
LEAD_TAU = 0.2  # [s] time constant of the reference lead of a re-design (0: none)
LOAD_SETTLE_TICKS = 10  # a load change is designed for once the loads are steady this many ticks
LOAD_SETTLE_MAX_TICKS = 500  # ... or this many ticks after they began to move (they never settle)
TABLE_FILE = "contingencies.json"  # in --out: the certified designs of the contingency table


# ---------------------------------------------------------------- design documents
def design_doc(grid, K0, k, op, *, formulation: str = "robust", graph: str = "soft",
               certificate: dict | None = None) -> dict:
    """A dcmg.design/1 document (plain JSON data) from gains and an operating point.

    For tests whose gains are fixtures: the certificate says "not certified" (valid
    false) and the indices are 0 - nothing here claims a co-design."""
    import msgspec

    N = grid.N
    K0 = np.asarray(K0, float).reshape(N, 3)
    k = np.asarray(k, float).reshape(N, N).copy()
    np.fill_diagonal(k, 0.0)
    gd = msgspec.to_builtins(grid)
    for ln, src in zip(gd["lines"], grid.endpoints()):
        ln["from"], ln["to"] = int(src[0]), int(src[1])
    return {
        "schema": DESIGN_SCHEMA, "grid": gd, "formulation": formulation, "graph": graph,
        "equilibrium": _equilibrium(op),
        "local": [{"K0": list(map(float, K0[i])), "nu": None, "rho": None} for i in range(N)],
        "lines": [{"nu": 0.0, "rho": 0.0} for _ in grid.lines],
        "global": {"k": k.tolist(), "gamma": 0.0, "links": _links(k)},
        "certificate": certificate or {"valid": False, "min_eig": 0.0, "slack_trace": 0.0,
                                       "solver": "none", "status": "fixture gains, not certified"},
        "verification": {"max_real_eig": None, "hinf_norm": None, "sim": {}},
        "timing": {"total_s": 0.0, "solver_s": 0.0},
    }


def _equilibrium(op) -> dict:
    return {"V_r": list(map(float, op.V_r)), "I_s": float(op.I_s), "I_t": list(map(float, op.I_t)),
            "I_line": list(map(float, op.I_line)), "u_s": list(map(float, op.u_s))}


def _links(k) -> list:
    N = k.shape[0]
    return [[int(i), int(j)] for i in range(N) for j in range(N) if i != j and k[i, j] != 0.0]


def read_design(path) -> dict:
    """design.json as a dict (through codesign.artifact.load_design when it exists)."""
    p = Path(path)
    raw = p.read_bytes()
    try:
        from codesign.artifact import load_design  # noqa: F401

        import msgspec

        d = msgspec.to_builtins(load_design(p))
        if isinstance(d, dict):
            return d
    except ImportError:
        pass
    d = json.loads(raw)
    check_design(d, str(path))
    return d


def check_design(d: dict, where: str = "design") -> None:
    if d.get("schema") != DESIGN_SCHEMA:
        raise ValueError(f"{where}: schema = {d.get('schema')!r}, expected {DESIGN_SCHEMA!r}")
    for f in ("equilibrium", "local", "global"):
        if f not in d:
            raise ValueError(f"{where}: missing field {f!r}")
    for f in ("V_r", "u_s", "I_t"):
        if f not in d["equilibrium"]:
            raise ValueError(f"{where}: missing field equilibrium.{f}")


def design_arrays(d: dict):
    """(K0 (N,3), k (N,N), V_r, u_s, I_t_ref) of a design document."""
    K0 = np.array([np.asarray(loc["K0"], float).reshape(3) for loc in d["local"]])
    k = np.asarray(d["global"]["k"], float)
    eq = d["equilibrium"]
    return K0, k, np.asarray(eq["V_r"], float), np.asarray(eq["u_s"], float), np.asarray(eq["I_t"], float)


def law_of(grid, d: dict):
    from dcmg_model.model import HierarchicalLaw

    K0, k, V_r, u_s, I_t = design_arrays(d)
    return HierarchicalLaw(grid, K0, k, V_r, u_s, I_t)


def held_commands(st, absent, u_hold, grid) -> dict:
    """{DG: held command [V]} of the DGs whose controller is gone (absent, not tripped):
    the plant holds their last command (zero-order hold), so the operating point of the
    others is chosen with each of them as the source (u, R_t) it is
    (dcmg_model.equilibrium.operating_point, held=).  Empty when no command is known."""
    if u_hold is None or len(u_hold) != len(st.tripped):
        return {}
    from dcmg_model.network import arrays as grid_arrays

    # a leaving DG whose controller is gone is a held source too, until its breaker opens;
    # the command as the plant applies it: clipped to [0, V_dc] (V_t = clip(u, 0, V_dc))
    V_dc = grid_arrays(grid).V_dc
    return {int(j): float(min(max(u_hold[j], 0.0), V_dc[j])) for j in absent
            if not st.tripped[j] and math.isfinite(u_hold[j])}


def redesign(grid, plant_state, last_design: dict, lost_links=(), absent=(), u_hold=None) -> dict:
    """The re-design without codesign (fixture gains, or no certificate to keep): the
    operating point of the present plant state with the gains of `last_design`, the lost
    links and those of absent DGs removed (k_ij = 0) and the design marked not
    re-certified.  :class:`Redesigner` is what the manager uses; it falls back to this
    when the design in force is not certified.  Raises on failure."""
    from dcmg_model.equilibrium import operating_point

    K0, k, *_ = design_arrays(last_design)
    k = k.copy()
    for i, j in lost_links:
        k[i, j] = 0.0
    gone = set(int(j) for j in absent) | {int(j) for j in np.nonzero(plant_state.leaving)[0]}
    for j in gone:  # absent controllers and leaving DGs leave the consensus
        k[:, j] = 0.0
        k[j, :] = 0.0
    op = operating_point(grid, plant_state.loads, plant_state.closed, ~plant_state.gone,
                         held=held_commands(plant_state, absent, u_hold, grid))
    d = copy.deepcopy(last_design)  # gains, indices and certificate of the last design
    d["equilibrium"] = _equilibrium(op)
    d["global"]["k"] = k.tolist()
    d["global"]["links"] = _links(k)
    if lost_links or gone:  # the gains changed: the old certificate no longer covers them
        c = d.setdefault("certificate", {})
        c["valid"] = False
        c["status"] = (str(c.get("status", "")) + "; links removed by the manager "
                       f"(lost {sorted(map(list, lost_links))}, absent or leaving {sorted(gone)}), "
                       "not re-certified")
    return d


class _HeldLaw:
    """The law as the plant runs it when some controllers are gone: the plant holds their
    last command u_j (zero-order hold, services/plant.py) and their integrators are
    frozen; every other DG runs `law`."""

    def __init__(self, law, held, u_hold):
        self.law, self.held, self.u_hold = law, np.asarray(held, int), np.asarray(u_hold, float)
        self.V_r = law.V_r

    def u(self, V, I_t, v):
        u = np.array(self.law.u(V, I_t, v), float)
        u[self.held] = self.u_hold[self.held]
        return u

    def dv(self, V, I_t, v):
        d = np.array(self.law.dv(V, I_t, v), float)
        d[self.held] = 0.0
        return d

    def jac(self):
        du, ddv = (np.array(m, float) for m in self.law.jac())
        du[self.held] = 0.0
        ddv[self.held] = 0.0
        return du, ddv


def actual_check(grid, st, d: dict, held=(), u_hold=None) -> dict:
    """Linearised check of what the plant actually runs with design `d` (not a
    certificate): loads, line states and tripped DGs of `st`, the DGs in `held` on their
    held command u_hold[j] (their controller is gone).  Returns the largest real part of
    the eigenvalues [1/s] at that configuration's equilibrium (frozen states left out),
    or the reason it could not be computed."""
    from dcmg_model.model import ClosedLoop, held_mask, steady_state
    from dcmg_model.network import arrays as grid_arrays
    from dcmg_model.schema import GridError

    N = grid.N
    try:
        law = law_of(grid, d)
        law.set_active(~st.tripped)
        a = grid_arrays(grid)
        held = [int(j) for j in held if not st.tripped[j]]
        if held:
            if u_hold is None or len(u_hold) != N:
                return {"max_real_eig": None, "note": "held command unknown"}
            law = _HeldLaw(law, held, u_hold)
        cl = ClosedLoop(a, st, law)
        extra = np.zeros(3 * N + grid.L, bool)
        extra[[2 * N + j for j in held]] = True  # the integrator of a gone controller
        fz = held_mask(st) | extra
        try:
            x = steady_state(grid, st, law, frozen=extra)
        except GridError:
            return {"max_real_eig": None, "note": "no equilibrium found"}
        keep = ~fz
        ev = np.linalg.eigvals(cl.jac(0.0, x)[np.ix_(keep, keep)])
        on = ~st.gone
        on[held] = False  # the sharing is among the DGs under control
        sh = x[N:2 * N][on] / a.P_n[on]
        return {"max_real_eig": float(ev.real.max()), "held": held,
                "V_min": float(x[:N].min()), "V_max": float(x[:N].max()),
                "sharing_spread": float(np.max(np.abs(sh - sh.mean())) / sh.mean()) if sh.mean() > 0 else None}
    except Exception as e:  # noqa: BLE001 - a check, reported, never fatal
        return {"max_real_eig": None, "note": f"{type(e).__name__}: {e}"}


class Redesigner:
    """The manager's re-design (the `redesign_fn` interface
    ``(grid, plant_state, last_design, lost_links=, absent=) -> design``).

    A certified re-design (codesign.pipeline.redesign_without) for the configuration the
    plant is in, which is the key of a table of certified gains:

    * forbidden links: the lost links (i, j) (DG i no longer hears DG j; the consensus
      graph is symmetric, so the edge {i, j} goes in both directions) and every link of a
      gone DG: its controller is absent (liveliness) or the DG is tripped;
    * the grid: lines that are open are left out of the model;
    * the load states: the scenario's declared load states, plus the present one (and
      those added before) when it is not among them.

    The local gains K0 of the starting design are kept (re-certified per DG); the global
    stage (which links, k_ij) and the certificate are re-run.  The base configuration
    (nothing forbidden, every line closed, a declared load state) has the starting
    design's gains.  The operating point (V_r, u_s, I_t_ref) is always that of the present
    plant state (computed at once).  A certified re-design takes 0.3 s on a quiet 2-core
    machine and several seconds while a lockstep run loads it, so the table is filled
    ahead (:meth:`precompute`): the single contingencies of the configuration in force
    (each designed link lost; optionally each DG gone or back, each line open or
    reclosed).  Calling it with a configuration not in the table solves it there and then;
    the manager instead reacts at once with an uncertified design and has the
    configuration certified on its background thread (Manager._worker).

    When the starting design is not certified (fixture gains) or codesign is unavailable,
    :func:`redesign` (links removed, marked not re-certified) is used.  Raises
    (DesignError is a GridError) when no certified design exists: the manager then keeps
    the last certified one.  ``last_info`` describes the last result (certified, method,
    solve time, what the certificate covers, the linearised check of what the plant
    actually runs)."""

    def __init__(self, scenario, design0: dict):
        self.scenario = scenario
        self.grid = scenario.grid
        self.design0 = copy.deepcopy(design0)
        self.cache: dict = {}  # key -> (gains doc, solve_s, how)
        self.extra: list = []  # present load states added to the declared ones (Loads)
        self.u_hold = None  # the plant's last applied commands (the held ones of gone controllers)
        self.last_info: dict = {}
        self.n_solved = 0
        self._failed: dict = {}  # configurations without a certified design -> why
        self._klock = threading.Lock()
        self.declared = None
        if self.certified(design0):
            try:
                from codesign.errormodel import declared_load_states

                self.declared = [s.loads for s in declared_load_states(scenario)]
            except Exception:  # noqa: BLE001 - no codesign: no certified re-design either
                self.declared = None

    @property
    def enabled(self) -> bool:
        return self.declared is not None

    @staticmethod
    def certified(d: dict) -> bool:
        return bool((d.get("certificate") or {}).get("valid"))

    @staticmethod
    def _find(states, loads) -> int:
        for n, s in enumerate(states):
            if np.allclose(s.Y, loads.Y) and np.allclose(s.I, loads.I) and np.allclose(s.P, loads.P):
                return n
        return -1

    # ------------------------------------------------------------ configurations
    def key(self, st, lost_links=(), absent=()) -> tuple:
        """(edges lost, DGs gone, lines open, number of present load states added)."""
        gone = tuple(sorted({int(j) for j in absent} | {int(j) for j in np.nonzero(st.gone)[0]}))
        edges = tuple(sorted({(min(int(i), int(j)), max(int(i), int(j))) for i, j in lost_links}))
        open_l = tuple(int(l) for l in np.nonzero(~np.asarray(st.closed, bool))[0])
        nx = 0  # the present load state is declared: the declared states cover it
        if self._find(self.declared, st.loads) < 0:  # else: the present state, and those added before
            if self._find(self.extra, st.loads) < 0:
                self.extra.append(st.loads.copy())
            nx = len(self.extra)
        return (edges, gone, open_l, nx)

    def key_locked(self, st, lost_links=(), absent=()) -> tuple:
        with self._klock:
            return self.key(st, lost_links, absent)

    def _source(self, open_l, nx: int):
        import msgspec

        from dcmg_model.schema import LoadEvent, Scenario

        g = self.grid
        if open_l:
            g = msgspec.structs.replace(g, lines=[ln for l, ln in enumerate(g.lines) if l not in open_l])
        ev = [e for e in self.scenario.events if isinstance(e, LoadEvent)]
        t = max([float(self.scenario.duration), *(e.t for e in ev)]) + 1.0
        for n, ld in enumerate(self.extra[:nx]):  # each one a load state of the timeline
            for i in range(self.grid.N):
                ev += [LoadEvent(t + n, i, "Z", value=float(ld.Y[i])), LoadEvent(t + n, i, "I", value=float(ld.I[i])),
                       LoadEvent(t + n, i, "P", value=float(ld.P[i]))]
        return Scenario(self.scenario.name, g, t + nx, ev, "manager re-design")

    def gains(self, key, solve: bool = True):
        """(gains doc, solve_s, how) of a configuration: the starting design, the table, or
        a certified re-design now (solve=True; else None when not in the table)."""
        edges, gone, open_l, nx = key
        if not (edges or gone or open_l or nx):
            return self.design0, 0.0, "the starting design's gains"
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        if not solve:
            return None
        if key in self._failed:
            from dcmg_model.schema import GridError

            raise GridError(f"no certified design for this configuration: {self._failed[key]}")
        import msgspec

        from codesign.artifact import Design
        from codesign.pipeline import redesign_without

        ts = time.perf_counter()
        nd = redesign_without(None, self._source(open_l, nx), lost_links=list(edges),
                              previous=msgspec.convert(self.design0, Design), absent_dgs=list(gone))
        solve_s = time.perf_counter() - ts
        g = msgspec.to_builtins(nd)
        if open_l:  # the doc keeps the full grid; open lines keep the starting design's indices
            g["grid"] = copy.deepcopy(self.design0["grid"])
            it = iter(g["lines"])
            g["lines"] = [self.design0["lines"][l] if l in open_l else next(it) for l in range(self.grid.L)]
        self.n_solved += 1
        self.cache[key] = (g, solve_s, "certified re-design (codesign.pipeline.redesign_without)")
        return self.cache[key]

    def neighbours(self, key, kinds=("links", "dgs", "lines")) -> list:
        """The single contingencies of a configuration: each designed link lost ("links"),
        each DG gone or back ("dgs"), each line open or reclosed ("lines")."""
        edges, gone, open_l, nx = key
        base = self.gains(key, solve=False)
        out = []
        if base is not None and "links" in kinds:
            und = sorted({(min(i, j), max(i, j)) for i, j in base[0]["global"]["links"]})
            out += [(tuple(sorted({*edges, e})), gone, open_l, nx) for e in und if e not in edges]
        if "dgs" in kinds:
            out += [(edges, tuple(sorted({*gone, j})), open_l, nx) for j in range(self.grid.N) if j not in gone]
            out += [(edges, tuple(j for j in gone if j != g), open_l, nx) for g in gone]
        if "lines" in kinds:
            out += [(edges, gone, tuple(sorted({*open_l, l})), nx) for l in range(self.grid.L) if l not in open_l]
            out += [(edges, gone, tuple(l for l in open_l if l != o), nx) for o in open_l]
        return out

    def precompute(self, key, budget_s: float | None = None, pause=None, solve=None,
                   kinds=("links", "dgs", "lines")) -> dict:
        """Fill the table for the single contingencies of `key` (its own gains first).
        Stops after budget_s [s] or when pause() is true (the manager has a re-design to
        do); returns counts.  Configurations without a certified design are skipped.
        solve(key) -> (gains, solve_s, how): where the SDPs run (default here, in this
        thread; the manager's background thread passes its solver process)."""
        t0 = time.perf_counter()
        done = failed = 0
        solve = solve or self.gains
        over = lambda: ((budget_s is not None and time.perf_counter() - t0 > budget_s)  # noqa: E731
                        or bool(pause and pause()))
        todo = [key] if (self.gains(key, solve=False) is None and key not in self._failed) else []
        n = 0
        while n < len(todo) or n == 0:
            if n == len(todo):  # the configuration itself is in the table: its contingencies
                todo += [k for k in self.neighbours(key, kinds) if k not in self.cache and k not in self._failed]
                if n == len(todo):
                    break
            if over():
                break
            k = todo[n]
            n += 1
            if k in self.cache or k in self._failed:
                continue
            try:
                self.cache[k] = solve(k)
                done += 1
            except Exception as e:  # noqa: BLE001 - no certified design for it: solved when it occurs
                self._failed[k] = f"{type(e).__name__}: {e}"
                failed += 1
            if k == key:
                todo += [x for x in self.neighbours(key, kinds) if x not in self.cache and x not in self._failed]
        left = len([k for k in todo if k not in self.cache and k not in self._failed])
        return {"solved": done, "failed": failed, "left": left, "s": time.perf_counter() - t0,
                "table": len(self.cache)}

    def _signature(self) -> list:
        return [self.design0["global"]["k"], [e["K0"] for e in self.design0["local"]]]

    def save_table(self, path) -> int:
        """The table's entries for declared load states (JSON, written atomically)."""
        rows = [{"key": [list(map(list, k[0])), list(k[1]), list(k[2])], "gains": g, "solve_s": sv}
                for k, (g, sv, _) in list(self.cache.items()) if k[3] == 0]
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_text(json.dumps({"signature": self._signature(), "table": rows}))
        tmp.replace(p)
        return len(rows)

    def load_table(self, path) -> int:
        """Entries saved by a manager of the same starting design (a restarted one)."""
        p = Path(path)
        if not p.exists():
            return 0
        try:
            doc = json.loads(p.read_text())
        except (OSError, ValueError):
            return 0
        if doc.get("signature") != self._signature():
            return 0
        for r in doc.get("table", []):
            e, g_, o = r["key"]
            key = (tuple(tuple(x) for x in e), tuple(g_), tuple(o), 0)
            self.cache[key] = (r["gains"], float(r["solve_s"]),
                               "certified re-design (codesign.pipeline.redesign_without)")
        return len(doc.get("table", []))

    # ------------------------------------------------------------ the interface
    def __call__(self, grid, st, last: dict, lost_links=(), absent=()) -> dict:
        t0 = time.perf_counter()
        info = {"lost_links": [list(e) for e in sorted(lost_links)], "absent": sorted(int(j) for j in absent),
                "tripped": [int(j) for j in np.nonzero(st.tripped)[0]],
                "open_lines": [grid.lines[l].name for l in np.nonzero(~st.closed)[0]]}
        if not self.enabled:
            d = redesign(grid, st, last, lost_links=lost_links, absent=absent, u_hold=self.u_hold)
            info.update(method="links removed by the manager" if (lost_links or absent) else "gains kept",
                        certified=self.certified(d), covers=(d.get("certificate") or {}).get("status", ""))
        else:
            key = self.key_locked(st, lost_links, absent)
            cached = key in self.cache
            g, solve_s, how = self.gains(key)
            method = how + (" from the contingency table" if cached else "")
            edges, gone, open_l, nx = key
            d = copy.deepcopy(g)
            from dcmg_model.equilibrium import operating_point

            d["equilibrium"] = _equilibrium(operating_point(grid, st.loads, st.closed, ~st.gone,
                                                            held=held_commands(st, absent, self.u_hold, grid)))
            cov = ["local gains K0 kept, global stage re-run" if g is not self.design0 else "the starting design"]
            cov.append(f"links forbidden: edges {[list(e) for e in edges]}" if edges else "no link lost")
            if gone:
                cov.append(f"DGs {list(gone)} without consensus (each modelled running its local law)")
            if open_l:
                cov.append(f"grid without the open lines {info['open_lines']}")
            cov.append("load states: the scenario's declared ones" + (f" + {nx} present" if nx else ""))
            c = d["certificate"]
            c["status"] = str(c.get("status", "")).split(";")[0] + "; " + "; ".join(cov)
            info.update(method=method, certified=self.certified(d), covers="; ".join(cov),
                        solve_s=0.0 if cached else solve_s, table_solve_s=solve_s, links=d["global"]["links"],
                        key=[list(map(list, edges)), list(gone), list(open_l), nx])
        held = [j for j in absent if not st.tripped[j]]
        info["actual"] = actual_check(grid, st, d, held, self.u_hold)
        info["total_s"] = time.perf_counter() - t0
        self.last_info = info
        return d


def _uncertified(d: dict) -> dict:
    """The immediate reaction's design: the gains in force adapted, not re-certified."""
    c = d.setdefault("certificate", {})
    c["valid"] = False
    c["status"] = str(c.get("status", "")).split(";")[0] + "; immediate reaction, not re-certified"
    return d


class SolverProcess:
    """The certified re-designs of a running manager, in a process of their own at a low
    CPU priority (nice 10): the SDPs never compete with the control loop's processes,
    nor hold the manager's GIL.  Forked at start (before the manager has a Zenoh session
    or threads), from the Redesigner it serves; it dies with the manager (PDEATHSIG)."""

    def __init__(self, rd: "Redesigner", nice: int = 10):
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_solver_main, args=(rd, child, nice), name="dcmg-certify", daemon=True)
        self.proc.start()
        child.close()
        self.rd = rd
        self.lock = threading.Lock()

    def solve(self, key):
        """(gains, solve_s, how) of a configuration; raises GridError when it has none."""
        from dcmg_model.schema import GridError

        with self.lock:
            self.conn.send((key, list(self.rd.extra)))
            _, res, err = self.conn.recv()
        if err is not None:
            raise GridError(err)
        self.rd.n_solved += 1
        return res

    def close(self):
        if self.lock.acquire(timeout=0.2):  # idle: ask it to end
            try:
                self.conn.send(None)
            except (OSError, ValueError):
                pass
            finally:
                self.lock.release()
            self.proc.join(2.0)
        if self.proc.is_alive():  # busy with a solve nobody waits for any more
            self.proc.kill()
            self.proc.join(2.0)


def _solver_main(rd, conn, nice):
    from .runtime import set_pdeathsig

    set_pdeathsig()
    try:
        os.nice(nice)
    except OSError:
        pass
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        key, extra = msg
        rd.extra = list(extra)
        try:
            conn.send((key, rd.gains(key), None))
        except Exception as e:  # noqa: BLE001 - reported to the manager
            conn.send((key, None, f"{type(e).__name__}: {e}"))


def _public(r: dict) -> dict:
    """A reconfiguration record without its monotonic-clock stamps."""
    return {k: v for k, v in r.items() if k not in ("t_trigger", "t_redesign_done", "t_answers")}


# ---------------------------------------------------------------- the service
class Manager(Service):
    role = "manager"

    def __init__(self, scenario, design: dict, *, period: float = 1e-3, margin: int = 50,
                 threshold: float = 0.05, redesign_initial: bool = False, auto_redesign: bool = True,
                 stale_ticks: int = 3, connect: str | None = None, redesign_fn=None,
                 out: str | None = None, listen: str | None = None, mesh=(), mesh_size=None,
                 resume: bool = False, precompute_s: float = 20.0, contingencies=("links",),
                 background=("links", "dgs", "lines"), load_settle_ticks: int = LOAD_SETTLE_TICKS,
                 lead_tau: float = LEAD_TAU):
        super().__init__(scenario.grid.name, None, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        self.scenario = scenario
        self.grid = scenario.grid
        self.N = self.grid.N
        self.h = period
        self.margin = margin
        self.threshold = threshold
        self.load_settle_ticks = int(load_settle_ticks)
        if not 0 <= self.load_settle_ticks <= 100000:
            raise ValueError(f"load_settle_ticks = {load_settle_ticks!r}: expected 0..100000 ticks")
        self._load_moving = None  # (first, last) tick of a load change not yet designed for
        self.auto = auto_redesign
        self.stale_ticks = stale_ticks
        self.redesigner = None
        if redesign_fn is None:
            self.redesigner = Redesigner(scenario, design)
            redesign_fn = self.redesigner
        self.redesign_fn = redesign_fn
        self.u_last = None  # the plant's last applied commands (telemetry)
        self.Il_last = None  # the line currents of the latest telemetry [A]
        if not (lead_tau >= 0 and math.isfinite(lead_tau)):
            raise ValueError(f"lead_tau = {lead_tau!r} s: expected a finite number >= 0 (0: no lead)")
        self.lead_tau = float(lead_tau)
        self.VI_last = None  # ... and the V, I_t of that telemetry
        self._busy = False  # the worker is re-designing (the background table yields)
        self.n_triggers = 0  # re-design triggers handled (a trigger may publish two epochs)
        self.cert_request = None  # configuration the background thread is to certify (after a reaction)
        self._cert_done: list = []  # ... its requests, once certified (the worker publishes them)
        self._orphans: dict = {}  # triggers whose certification was superseded -> their clock
        self.lost_since: dict[tuple[int, int], int] = {}  # lost link -> first tick reported stale
        self.out = out
        self.lock = threading.RLock()
        self.trigger = threading.Event()
        self.reasons: list[str] = []
        self.tick = -1
        self.epoch = 1
        self.live: set[int] = set()
        self.lost_links: set[tuple[int, int]] = set()
        self.suspect: set[tuple[int, int]] = set()
        self.stale_since: dict[tuple[int, int], int] = {}  # link -> first tick reported stale
        self.stale_reports: dict[tuple[int, int], int] = {}  # link -> reports naming it in a row
        self.stale_wall: dict[tuple[int, int], float] = {}  # link -> arrival of its first stale report
        self.acks: dict[int, dict] = {}
        self.reconfigs: list[dict] = []
        self.history: list[dict] = []
        from dcmg_model.model import PlantState, steady_state

        st = PlantState.initial(scenario)
        if redesign_initial and not (resume and out and (Path(out) / STATE_FILE).exists()):
            design = self.redesign_fn(self.grid, st, design)
        self.design = design
        self.ref_state = st.copy()  # the plant state the design in force was made for
        self.plant_state = st.copy()
        law = law_of(self.grid, design)
        law.set_active(st.active)
        self.x0 = steady_state(self.grid, st, law)
        self.configs = self._configs(design, epoch=1, activation=0, reason="initial",
                                     v0=self.x0[2 * self.N:3 * self.N])
        self.link_since: dict[tuple[int, int], int] = {}  # link -> first tick it is in force
        self._note_links(0)
        self.history.append({"epoch": 1, "activation_tick": 0, "reason": "initial",
                             "V_r": design["equilibrium"]["V_r"]})
        self.seen_ctl: set[int] = set()
        self.resumed = False
        if resume and out and (Path(out) / STATE_FILE).exists():
            self._resume(Path(out) / STATE_FILE)
        from dcmg_model.network import arrays as grid_arrays

        self._nominal = grid_arrays(self.grid)
        self._last_key = None
        self.plant_done = False
        if self.auto:  # warm up (imports, caches) so that the first re-design is fast
            try:
                self.redesign_fn(self.grid, st.copy(), design)
            except Exception:  # noqa: BLE001 - a failing warm-up is reported when it matters
                pass
        self.precompute_s = precompute_s
        self.contingencies = tuple(contingencies)  # in the table before the manager is alive
        self.background = tuple(background)  # ... then, on the solver process, for every configuration
        self.precomputed: dict = {}
        self.pre_event = threading.Event()
        self.solver = None
        if self.auto and self.redesigner is not None and self.redesigner.enabled:
            if resume and out:
                n = self.redesigner.load_table(Path(out) / TABLE_FILE)
                if n:
                    log(self.name, f"contingency table: {n} certified designs taken from {TABLE_FILE}")
            # the contingency table before the manager declares itself alive: every single
            # contingency of the starting configuration (within precompute_s; the rest, and
            # those of every later configuration, on a background thread)
            if precompute_s > 0:
                self.precomputed = self._precompute(budget_s=precompute_s)
                log(self.name, "contingency table at start: {solved} certified re-designs in {s:.1f} s, "
                               "{failed} without one, {left} left for the background".format(**self.precomputed))
            self.solver = SolverProcess(self.redesigner)  # the solves while the system runs

    # ------------------------------------------------------------ contingency table
    def _config_key(self):
        with self.lock:
            st = self.plant_state.copy()
            lost = set(self.lost_links)
            absent = (set(range(self.N)) - self.live) if self.seen_ctl else set()
        return self.redesigner.key_locked(st, lost, absent)

    def _precompute(self, budget_s=None, pause=None, solve=None, kinds=None) -> dict:
        r = self.redesigner.precompute(self._config_key(), budget_s=budget_s, pause=pause, solve=solve,
                                       kinds=self.contingencies if kinds is None else kinds)
        self.counters["contingencies_solved"] += r["solved"]
        if self.out and r["solved"]:
            try:
                Path(self.out).mkdir(parents=True, exist_ok=True)
                self.redesigner.save_table(Path(self.out) / TABLE_FILE)
            except OSError as e:
                log(self.name, f"could not save the contingency table: {e}")
        return r

    def _precomputer(self):
        """Background thread, the only one that solves while the system runs: first the
        certified re-design the worker asked for (a configuration not in the table: the
        worker reacted at once with an uncertified design), then the single contingencies
        of the configuration in force; it yields between two solves whenever a re-design
        is to be made."""
        busy = lambda: (self.trigger.is_set() or self._busy or self.stop.is_set()  # noqa: E731
                        or self.plant_done or self.cert_request is not None)
        rd = self.redesigner
        while not self.stop.is_set() and not self.plant_done:
            if not self.pre_event.wait(0.2):
                continue
            self.pre_event.clear()
            with self.lock:
                req, self.cert_request = self.cert_request, None
            if req is not None:
                t0 = time.monotonic()
                try:
                    if req["key"] not in rd.cache:
                        rd.cache[req["key"]] = self.solver.solve(req["key"])
                except Exception as e:  # noqa: BLE001 - no certified design: say so, keep the reaction
                    rd._failed[req["key"]] = f"{type(e).__name__}: {e}"
                    self.counters["redesign_failed"] += 1
                    log(self.name, f"no certified re-design after '{req['reason']}' ({e}); the immediate "
                                   f"reaction (epoch {self.epoch}, not re-certified) stays in force")
                    self.publish_status(self.status_msg(self.tick, self.epoch, text=(
                        f"certified redesign failed ({e}); epoch {self.epoch} (the last certified gains "
                        f"less the lost/absent links) stays in force, not re-certified")))
                    self.pre_event.set()
                    continue
                solved = time.monotonic() - t0
                if self._config_key() == req["key"]:  # still the configuration in force
                    with self.lock:
                        self.reasons.append(f"certified re-design for '{req['reason']}'")
                        self._cert_done.append({**req, "solve_s": solved})  # its trigger's clock
                        self.trigger.set()
                else:
                    log(self.name, f"certified re-design for '{req['reason']}' superseded by a later change")
                    with self.lock:  # its triggers are answered by the next certified design
                        self._orphans.update(req.get("also") or {})
                        self._orphans[req["trigger"]] = req["t_trig"]
                self.pre_event.set()  # then the contingencies
                continue
            try:
                r = self._precompute(pause=busy, solve=self.solver.solve, kinds=self.background)
            except Exception as e:  # noqa: BLE001 - the table is an optimisation; report and go on
                log(self.name, f"contingency precomputation failed: {type(e).__name__}: {e}")
                continue
            if r["solved"] or r["failed"]:
                log(self.name, "contingency table: {solved} more certified re-designs in {s:.1f} s "
                               "({table} in the table, {left} left)".format(**r))
            if r["left"]:
                if not r["solved"]:
                    time.sleep(0.05)  # paused: a re-design is being made
                self.pre_event.set()

    # ------------------------------------------------------------ saved state (restart)
    def _save_state(self):
        """manager_state.json in --out: what a restarted manager needs to take over (the
        design and epoch in force, its activation tick, lost links, the reference state)."""
        if not self.out:
            return
        with self.lock:
            c0 = next(iter(self.configs.values()))
            doc = {"epoch": self.epoch, "activation_tick": c0.activation_tick, "reason": c0.reason,
                   "design": self.design, "lost_links": sorted(map(list, self.lost_links)),
                   "ref": {"Y": self.ref_state.loads.Y.tolist(), "I": self.ref_state.loads.I.tolist(),
                           "P": self.ref_state.loads.P.tolist(), "closed": self.ref_state.closed.tolist(),
                           "tripped": self.ref_state.tripped.tolist(),
                           "leaving": self.ref_state.leaving.tolist()},
                   "history": self.history, "reconfigs": [_public(r) for r in self.reconfigs],
                   "peers": {c.dg: [p.j for p in c.peers] for c in self.configs.values()}}
        d = Path(self.out)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(doc))
        tmp.replace(d / STATE_FILE)

    def _resume(self, path):
        doc = json.loads(Path(path).read_text())
        self.design = doc["design"]
        self.epoch = int(doc["epoch"])
        self.lost_links = {tuple(l) for l in doc.get("lost_links", [])}
        r = doc["ref"]
        st = self.ref_state
        st.loads.Y[:] = r["Y"]
        st.loads.I[:] = r["I"]
        st.loads.P[:] = r["P"]
        st.closed[:] = r["closed"]
        st.tripped[:] = r["tripped"]
        st.leaving[:] = r.get("leaving", [False] * self.N)
        self.plant_state = st.copy()
        peers = {int(i): set(js) for i, js in doc.get("peers", {}).items()}
        K0, k, *_ = design_arrays(self.design)
        absent = {j for j in range(self.N)
                  if any(k[i, j] != 0.0 and j not in peers.get(i, set()) for i in range(self.N) if i != j)}
        absent = {j for j in absent if all(j not in v for v in peers.values())}
        self.configs = self._configs(self.design, self.epoch, int(doc["activation_tick"]),
                                     doc.get("reason", "resumed"), absent=absent)
        self._note_links(int(doc["activation_tick"]))
        self.history = doc.get("history", self.history)
        self.reconfigs = doc.get("reconfigs", [])
        for rc in self.reconfigs:
            rc.setdefault("t_trigger", 0.0)
        self.n_triggers = max([int(rc.get("trigger") or 0) for rc in self.reconfigs] + [0])
        self.resumed = True
        self.counters["resumed"] += 1
        log(self.name, f"resumed from {path}: epoch {self.epoch}, lost links {sorted(self.lost_links)}")

    def _note_links(self, activation: int, old=None):
        """(lock held) the tick from which each link of the configs is in force: a link new
        in this epoch from its activation tick, a link carried over keeps its tick."""
        since = {}
        for i, c in self.configs.items():
            for p in c.peers:
                l = (i, p.j)
                since[l] = self.link_since.get(l, activation) if old and p.j in old.get(i, ()) else activation
        self.link_since = since

    def _lead(self, st, absent, d: dict):
        """The reference lead of a re-design (dcmg_model.equilibrium.reference_lead; docs/
        theory.md "Reference lead"): from the line currents of the latest telemetry to the
        equilibrium of design `d` (made for `st`: no second solve in the publish path) at
        rate 1/lead_tau; None when off or nothing measured yet."""
        I_now = self.Il_last
        if not self.lead_tau > 0 or I_now is None:
            return None
        from dcmg_model.equilibrium import OperatingPoint, reference_lead
        from dcmg_model.schema import GridError

        try:
            eq = d["equilibrium"]
            op = OperatingPoint(V_r=np.asarray(eq["V_r"], float), I_s=float(eq["I_s"]),
                                I_t=np.asarray(eq["I_t"], float), I_line=np.asarray(eq["I_line"], float),
                                u_s=np.asarray(eq["u_s"], float), residual=0.0, sharing_spread=0.0,
                                cost=0.0, active=~st.gone, closed=st.closed.copy(), loads=st.loads.copy())
            run = ~st.tripped
            run[list(absent)] = False  # no controller: no lead to follow
            return reference_lead(self.grid, op, I_now, self.lead_tau, running=run)
        except (GridError, KeyError, ValueError) as e:
            log(self.name, f"no reference lead: {e}")
            return None

    def _configs(self, d, epoch, activation, reason, v0=None, absent=(), lead=None):
        K0, k, V_r, u_s, I_t = design_arrays(d)
        from dcmg_model.network import arrays as grid_arrays

        P_n = grid_arrays(self.grid).P_n
        out = {}
        for i in range(self.N):
            peers = [P.Peer(int(j), float(k[i, j])) for j in range(self.N)
                     if j != i and k[i, j] != 0.0 and j not in absent]
            out[i] = P.Config(P.SCHEMA_VERSION, epoch, i, list(map(float, K0[i])), float(V_r[i]),
                              float(u_s[i]), float(I_t[i]), float(P_n[i]), peers, int(activation),
                              self.h, self.stale_ticks,
                              None if v0 is None else float(v0[i]),
                              f"{d.get('formulation', '')}:{epoch}", reason,
                              manager=security.expected_manager(),
                              **({} if lead is None else dict(
                                  lead_V=float(lead.V[i]), lead_I=float(lead.I[i]),
                                  lead_u=float(lead.u[i]), lead_tau=lead.tau)))
        master = security.load_key()  # the manager holds the master key; controller i holds K_i
        if master is not None:
            out = {i: security.sign(c, security.derive_key(master, security.controller_identity(i)))
                   for i, c in out.items()}
        return out

    # ------------------------------------------------------------ setup
    def setup(self):
        import zenoh

        k = self.keys
        s = self.session
        self.q_design = s.declare_queryable(k.design, self.on_query_design)
        self.q_init = s.declare_queryable(k.init, self.on_query_init)
        self.q_config = s.declare_queryable(f"{k.base}/config/*", self.on_query_config)
        self.pub_cfg = {i: s.declare_publisher(k.config(i), congestion_control=zenoh.CongestionControl.BLOCK)
                        for i in range(self.N)}
        self.subscribe(k.telemetry, P.Telemetry, self.on_telemetry)
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, self.on_ack)
        self.subscribe(f"{k.base}/status/controller/*", P.Status, self.on_status)
        self.subscribe(k.status("plant"), P.Status, self.on_plant_status)
        self.live_sub = s.liveliness().declare_subscriber(k.alive("controller", "*"),
                                                         self.on_liveliness, history=True)
        self._zenoh = zenoh
        self.worker = threading.Thread(target=self._worker, name="redesign", daemon=True)
        self.worker.start()
        if self.auto and self.redesigner is not None and self.redesigner.enabled:
            self.pre_thread = threading.Thread(target=self._precomputer, name="contingencies", daemon=True)
            self.pre_thread.start()
            self.pre_event.set()  # the rest of the starting configuration's contingencies
        for c in self.configs.values():
            self.pub_cfg[c.dg].put(P.encode(c))
        self._save_state()
        self.declare_alive()

    def on_query_design(self, query):
        with self.lock:
            payload = json.dumps(self.design).encode()
        query.reply(self.keys.design, payload)

    def on_query_init(self, query):
        msg = P.InitialState(P.SCHEMA_VERSION, list(map(float, self.x0)), 1, self.h,
                             self.design.get("formulation", ""))
        query.reply(self.keys.init, P.encode(msg))

    def on_query_config(self, query):
        try:
            i = P.Keys.last_index(query.key_expr)
        except P.ProtocolError:
            return
        with self.lock:
            c = self.configs.get(i)
            # a restarted controller gets the config in force now, to activate at once, with
            # the integrator state v0 that continues the command the plant holds for it
            if c is not None and i in self.seen_ctl and i not in self.live:
                c = self._bumpless(c)
            if c is not None:
                query.reply(self.keys.config(i), P.encode(c))

    def _bumpless(self, c):
        """(lock held) `c` with v0 such that the law's first command equals the command the
        plant holds for DG c.dg (its last one; zero-order hold): a restarted controller
        takes over without a step.  From the latest telemetry (V, I_t, u); unchanged when
        there is none or k_v = 0."""
        import msgspec

        i = c.dg
        if self.u_last is None or getattr(self, "VI_last", None) is None or not c.K0[2]:
            return c
        V, I_t = self.VI_last
        P_n = self._nominal.P_n
        s_i = I_t[i] / P_n[i]
        ld = P.config_lead(c)  # the law's first command includes what is left of its lead
        u0 = (c.u_s + c.K0[0] * (V[i] - c.V_r) + c.K0[1] * (I_t[i] - c.I_t_ref)
              + sum(p.k * (s_i - I_t[p.j] / P_n[p.j]) for p in c.peers)
              + (P.lead_factor(ld, self.tick) * ld[3] if ld is not None else 0.0))
        v0 = (self.u_last[i] - u0) / c.K0[2]
        if not math.isfinite(v0):
            return c
        c = msgspec.structs.replace(c, v0=float(v0))  # (re-signed below when a key is set)
        master = security.load_key()
        if master is not None:
            c = security.sign(c, security.derive_key(master, security.controller_identity(i)))
        self.counters["bumpless_restarts"] += 1
        log(self.name, f"controller {i} restarts: config epoch {c.epoch} with v0 = {v0:.4g} V s "
                       f"(continues the held command {self.u_last[i]:.3f} V)")
        return c

    # ------------------------------------------------------------ inputs
    def on_telemetry(self, msg: P.Telemetry, sample):
        N, L = self.N, self.grid.L
        if (len(msg.Y) != N or len(msg.closed) != L or len(msg.tripped) != N
                or len(msg.leaving) not in (0, N) or len(msg.I_l) != L):
            raise P.ProtocolError(f"telemetry sizes Y {len(msg.Y)}, closed {len(msg.closed)}, tripped "
                                  f"{len(msg.tripped)}, leaving {len(msg.leaving)}, I_l {len(msg.I_l)} "
                                  f"do not match N = {N}, L = {L}")
        with self.lock:
            self.tick = msg.tick
            if self.stale_since:  # links reported stale: lost once stale long enough (plant ticks)
                self._confirm_lost(msg.tick)
            if msg.u:
                self.u_last = msg.u  # the commands the plant applies (held for a gone controller)
                self.VI_last = (msg.V, msg.I_t)
            self.Il_last = msg.I_l  # the line currents now (the reference lead starts from them)
            leaving = msg.leaving or [False] * N
            key = (msg.Y, msg.I, msg.P, msg.closed, msg.tripped, leaving)
            if key == self._last_key:
                if self._load_moving is None:
                    return  # nothing changed since the last sample
                why = self._load_settled(msg.tick)  # a load change waits until the loads are steady
            else:
                topo = (msg.closed, msg.tripped, leaving) != self._last_key[3:] if self._last_key else True
                self._last_key = key
                st = self.plant_state
                st.loads.Y[:] = msg.Y
                st.loads.I[:] = msg.I
                st.loads.P[:] = msg.P
                st.closed[:] = msg.closed
                st.tripped[:] = msg.tripped
                st.leaving[:] = leaving
                if not self.auto:
                    return
                if topo or self.load_settle_ticks <= 0:
                    why = self._changed(st)  # a line or a breaker: at once
                    self._load_moving = None
                else:  # the loads moved: (re)start the settle clock
                    first = msg.tick if self._load_moving is None else self._load_moving[0]
                    self._load_moving = (first, msg.tick)
                    why = self._load_settled(msg.tick)
            if why:
                self.reasons.append(why)
                self.ref_state = self.plant_state.copy()  # the next change is measured from here
                self._t_trigger = time.monotonic()
                self._tick_trigger = msg.tick
                self.trigger.set()

    def _load_settled(self, tick: int) -> str:
        """A load change is designed for once the loads have not moved for
        `load_settle_ticks` plant ticks (a ramped load, a soft start, is designed for at
        its end, not at each step of it), or once they have been moving for
        LOAD_SETTLE_MAX_TICKS (a load that never settles).  Returns the trigger reason."""
        first, last = self._load_moving
        if tick - last < self.load_settle_ticks and tick - first < LOAD_SETTLE_MAX_TICKS:
            return ""
        self._load_moving = None
        return self._changed(self.plant_state)

    def _changed(self, st) -> str:
        ref = self.ref_state
        if not np.array_equal(st.closed, ref.closed):
            l = int(np.nonzero(st.closed != ref.closed)[0][0])
            return f"line {self.grid.lines[l].name} {'closed' if st.closed[l] else 'opened'}"
        if not np.array_equal(st.gone, ref.gone):  # a leaving DG's breaker opening changes nothing more
            i = int(np.nonzero(st.gone != ref.gone)[0][0])
            how = "leaving" if st.leaving[i] else ("tripped" if st.tripped[i] else "joined")
            return f"DG {self.grid.dgs[i].name} {how}"
        a = self._nominal
        for f, nom in (("Y", a.Y), ("I", a.I), ("P", a.P)):
            d = np.abs(getattr(st.loads, f) - getattr(ref.loads, f))
            scale = np.maximum(np.abs(nom), 1e-12)
            if np.any(d > self.threshold * scale):
                i = int(np.argmax(d / scale))
                return f"load {f} at {self.grid.dgs[i].name} changed by {d[i] / scale[i]:.0%} of nominal"
        return ""

    def on_liveliness(self, sample):
        try:
            i = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        import zenoh

        put = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if put:
                rejoin = i in self.seen_ctl and i not in self.live
                self.live.add(i)
                self.seen_ctl.add(i)
                self.counters["controller_joined"] += 1
                if rejoin and self.auto:
                    self.reasons.append(f"controller {i} joined")
                    self._t_trigger = time.monotonic()
                    self.trigger.set()
            else:
                self.live.discard(i)
                self.counters["controller_left"] += 1
                log(self.name, f"controller {i} left (liveliness)")
                if self.auto:
                    self.reasons.append(f"controller {i} left")
                    self._t_trigger = time.monotonic()
                    self.trigger.set()

    def on_plant_status(self, msg: P.Status, sample):
        if msg.text == "done":
            self.plant_done = True  # the run is over: leaving controllers are no news

    def on_status(self, msg: P.Status, sample):
        if msg.role != "controller" or not 0 <= msg.dg < self.N:
            return
        with self.lock:
            # a peer whose controller is gone (liveliness) is stale because it is absent, not
            # because the link is lost: the re-design without the absent DG handles it
            now_stale = {(msg.dg, j) for j in msg.stale_peers if 0 <= j < self.N and j in self.live}
            # a link is lost when its listener has reported it stale continuously for at
            # least LOST_AFTER_TICKS plant ticks (judged on plant ticks, not on wall time: a
            # passing burst of lost samples, e.g. 4 in a row at 10 % loss, is not a lost
            # link, however slowly a busy machine runs the ticks).  "Continuously": the
            # controller reports at once when its set of stale peers changes, so a link
            # named in its last report and not cleared since is still stale; the manager
            # confirms it on a later report or on the plant's telemetry ticks, once also
            # LOST_AFTER_S of wall time have passed since that report arrived (a clearing
            # report in flight has arrived by then).  Or: named in two reports at the same
            # tick (the ticks are not advancing).
            since, nrep = self.stale_since, self.stale_reports
            for l in [l for l in since if l[0] == msg.dg and l not in now_stale]:
                del since[l]
                nrep.pop(l, None)
                self.stale_wall.pop(l, None)
            for l in now_stale:
                if l not in since:
                    since[l] = msg.tick
                    self.stale_wall[l] = time.monotonic()
                nrep[l] = nrep.get(l, 0) + 1
            # (two reports at the same tick only count when they are LOST_AFTER_S apart: a
            # periodic status sent in the same millisecond as the stale-change report is not a
            # stalled plant; measured once in realtime lossy-links, a 4-sample loss burst
            # confirmed as a lost link that way)
            t_now = time.monotonic()
            self._confirm_lost(msg.tick, same_tick={
                l for l in now_stale if nrep[l] >= 2 and msg.tick == since[l]
                and t_now - self.stale_wall.get(l, t_now) >= LOST_AFTER_S})

    def _confirm_lost(self, tick: int, same_tick=()):
        """(under self.lock) declare the links stale long enough lost and trigger a re-design."""
        now = time.monotonic()
        since = self.stale_since
        confirmed = {l for l, k0 in since.items()
                     if (tick - k0 >= LOST_AFTER_TICKS and now - self.stale_wall.get(l, now) >= LOST_AFTER_S)
                     or l in same_tick}
        # both controllers alive, and the link in force for LOST_GRACE_TICKS before it went
        # stale (a listener that has just (re)subscribed has not had its first share yet)
        confirmed = {l for l in confirmed if l[0] in self.live and l[1] in self.live
                     and since[l] - self.link_since.get(l, 1 << 62) >= LOST_GRACE_TICKS}
        new = confirmed - self.lost_links
        if new and self.auto and tick > 0:
            self.lost_links |= new
            for l in new:
                self.lost_since[l] = since[l]
            log(self.name, "lost links " + ", ".join(f"{i}<-{j} (stale from tick {since[(i, j)]}, "
                                                     f"confirmed at tick {tick})" for i, j in sorted(new)))
            self.reasons.append(f"lost links {sorted(new)}")
            self._t_trigger = now
            self._tick_trigger = tick
            self.trigger.set()

    def on_ack(self, msg: P.ConfigAck, sample):
        with self.lock:
            a = self.acks.setdefault(msg.epoch, {"received": set(), "active": set()})
            a["received"].add(msg.dg)
            if msg.active:
                a["active"].add(msg.dg)
                if msg.tick > msg.activation_tick:
                    self.counters["late_switches"] += 1
            rc = next((r for r in self.reconfigs if r["epoch"] == msg.epoch), None)
            if rc is not None and rc.get("all_active_s") is None:
                need = set(rc["dgs"]) & (self.live | set(rc["dgs"]))
                if a["active"] >= need:
                    rc["all_active_s"] = time.monotonic() - rc["t_trigger"]
                    if rc.get("t_answers"):  # the certified step of several triggers: each one's time
                        rc["all_active_s_by_trigger"] = {str(k): time.monotonic() - t
                                                         for k, t in rc["t_answers"].items()}
                    if rc.get("t_redesign_done") is not None:
                        rc["active_after_redesign_s"] = time.monotonic() - rc["t_redesign_done"]
                    rc["ticks"] = msg.tick
                    log(self.name, f"epoch {msg.epoch} active at every DG "
                                   f"{rc['all_active_s'] * 1e3:.0f} ms after '{rc['reason']}'")

    # ------------------------------------------------------------ re-design
    def _worker(self):
        """Re-designs on every trigger; never solves an SDP itself: a configuration in the
        contingency table (or the starting one) gets its certified design at once; any
        other gets an immediate reaction (the design in force less the lost/absent links,
        the operating point of the present state; not re-certified) and the background
        thread is asked for the certified re-design, published as the next epoch."""
        while not self.stop.is_set():
            if not self.trigger.wait(0.1):
                continue
            time.sleep(0.002)  # gather simultaneous changes
            with self.lock:
                self.trigger.clear()
                reasons, self.reasons = self.reasons, []
                reason = "; ".join(reasons)
                done, self._cert_done = self._cert_done, []
                orphans, self._orphans = self._orphans, {}
                st = self.plant_state.copy()
                lost = set(self.lost_links)
                absent = set(range(self.N)) - self.live
                last = self.design
                t_trig = getattr(self, "_t_trigger", time.monotonic())
                tick_trig = getattr(self, "_tick_trigger", None)
                if self.redesigner is not None and self.u_last is not None:
                    self.redesigner.u_hold = list(self.u_last)
                since = {f"{i}<-{j}": self.lost_since.get((i, j)) for i, j in sorted(lost)}
            if self.plant_done or self.stop.is_set():
                continue
            follow = bool(done) and all(r.startswith("certified re-design for") for r in reasons)
            # earlier triggers waiting for their certified design (theirs, or a later one's)
            carried = dict(orphans)
            for r in done:
                carried.update(r.get("also") or {})
                carried[r["trigger"]] = r["t_trig"]
            if follow:  # the certified step of earlier triggers (the same configuration): their clocks
                d0 = done[0]
                trig, reason, t_trig, tick_trig = d0["trigger"], d0["reason"], d0["t_trig"], d0["tick_trig"]
            else:
                self.n_triggers += 1
                trig = self.n_triggers
            answers = {**carried, trig: t_trig}
            ctx = {"trigger": trig, "reason": reason, "st": st, "lost": lost, "absent": absent, "t_trig": t_trig,
                   "tick_trig": tick_trig, "since": since, "answers": answers}
            rd = self.redesigner
            self._busy = True
            try:
                if rd is not None and rd.enabled:
                    key = rd.key_locked(st, lost, absent)
                    if rd.gains(key, solve=False) is None and key not in rd._failed:
                        self._publish({**ctx, "answers": {trig: t_trig}}, "reaction", lambda: _uncertified(
                            redesign(self.grid, st, last, lost_links=lost, absent=absent,
                                     u_hold=self.redesigner.u_hold if self.redesigner else self.u_last)),
                            {"method": "immediate reaction: links removed by the manager, not re-certified "
                                       "(the certified re-design follows)",
                             "covers": "nothing (not re-certified)"})
                        with self.lock:
                            also = dict(carried)
                            old = self.cert_request  # not taken yet: superseded, its triggers wait on
                            if old is not None:
                                also.update(old.get("also") or {})
                                also[old["trigger"]] = old["t_trig"]
                            self.cert_request = {"key": key, "trigger": trig, "reason": reason, "t_trig": t_trig,
                                                 "tick_trig": tick_trig, "also": also}
                        self.pre_event.set()
                        continue
                ok = self._publish(ctx, "certified" if follow else "single",
                                   lambda: self.redesign_fn(self.grid, st, last, lost_links=lost, absent=absent))
                if ok and follow:
                    with self.lock:
                        self.reconfigs[-1]["certify_s"] = done[0]["solve_s"]
                        self.reconfigs[-1]["method"] = ("certified re-design (codesign.pipeline.redesign_without) "
                                                        "on the background thread after the reaction")
            finally:
                self._busy = False

    def _publish(self, ctx: dict, phase: str, make, info: dict | None = None) -> bool:
        """Make a design (make()), and publish it as the next epoch; False when it failed
        (the design in force stays; the manager says so)."""
        from dcmg_model.schema import GridError

        reason = ctx["reason"]
        t0 = time.monotonic()
        try:
            new = make()
            check_design(new, "re-design")
            law_of(self.grid, new)  # validates the arrays
        except (GridError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            self.counters["redesign_failed"] += 1
            log(self.name, f"re-design after '{reason}' failed: {e}; keeping epoch {self.epoch}")
            self.publish_status(self.status_msg(self.tick, self.epoch,
                                                text=f"redesign failed ({e}); keeping the last "
                                                     f"certified design, epoch {self.epoch}"))
            return False
        solve_s = time.monotonic() - t0
        if info is None:
            info = dict(self.redesigner.last_info) if self.redesigner is not None else {}
        else:
            info = {**info, "actual": actual_check(self.grid, ctx["st"], new,
                                                   [j for j in ctx["absent"] if not ctx["st"].tripped[j]],
                                                   self.redesigner.u_hold if self.redesigner else None)}
        absent = ctx["absent"]
        cert = bool((new.get("certificate") or {}).get("valid"))
        lead = self._lead(ctx["st"], absent, new)  # before the activation tick is chosen (margin)
        with self.lock:
            self.epoch += 1
            a = self.tick + self.margin
            self.design = new
            old = {i: {p.j for p in c.peers} for i, c in self.configs.items()}
            self.configs = self._configs(new, self.epoch, a, reason, absent=absent, lead=lead)
            self._note_links(a, old)
            dgs = sorted(self.live) if self.live else list(range(self.N))
            self.reconfigs.append({"epoch": self.epoch, "reason": reason, "activation_tick": a,
                                   "t_trigger": ctx["t_trig"], "solve_s": solve_s, "dgs": dgs,
                                   "certified": cert, "phase": phase, "trigger": ctx["trigger"],
                                   "answers": sorted(ctx.get("answers") or {ctx["trigger"]: 0}),
                                   "t_answers": ctx.get("answers") or {},
                                   "lost_links": sorted(map(list, ctx["lost"])), "absent": sorted(absent),
                                   "all_active_s": None, "tick_trigger": ctx["tick_trig"],
                                   "stale_since_tick": ctx["since"], "t_redesign_done": time.monotonic(),
                                   "method": info.get("method"), "covers": info.get("covers"),
                                   "certify_s": info.get("solve_s"), "table_solve_s": info.get("table_solve_s"),
                                   "actual": info.get("actual"),
                                   "lead": None if lead is None else {
                                       "tau": lead.tau, "V": lead.V.tolist(), "I": lead.I.tolist(),
                                       "residual": lead.residual}})
            self.history.append({"epoch": self.epoch, "activation_tick": a, "reason": reason,
                                 "V_r": new["equilibrium"]["V_r"], "certified": cert})
            cfgs = list(self.configs.values())
        for c in cfgs:
            self.pub_cfg[c.dg].put(P.encode(c))
        try:
            self._save_state()
        except OSError as e:
            log(self.name, f"could not save the state: {e}")
        self.counters["redesigns"] += 1
        if cert:
            self.pre_event.set()  # the contingencies of the new configuration
        act = (info.get("actual") or {}).get("max_real_eig")
        log(self.name, f"epoch {self.epoch} after '{reason}': made in {solve_s * 1e3:.0f} ms "
                       f"({info.get('method', 'redesign_fn')}; certified {cert}; linearised check of the "
                       f"plant as it runs: max Re(eig) {act if act is None else round(act, 4)} 1/s), "
                       f"active at tick {a}")
        return True

    def loop_once(self):
        with self.lock:
            last = self.reconfigs[-1] if self.reconfigs else {}
            vals = {"reconfig_s": float(last.get("all_active_s") or -1.0),
                    "live": float(len(self.live))}
            msg = self.status_msg(self.tick, self.epoch, values=vals,
                                  text=f"epoch {self.epoch}, lost links {sorted(self.lost_links)}")
        self.publish_status(msg)

    def finish(self):
        # a solve still running on a thread must end before the interpreter does (a thread
        # killed inside the solver's native code aborts the process)
        self.stop.set()
        if self.solver is not None:
            self.solver.close()  # a solve still running is not waited for
        for t in (getattr(self, "pre_thread", None), getattr(self, "worker", None)):
            if t is not None and t.is_alive():
                t.join(4.0)
        if self.out:
            d = Path(self.out)
            d.mkdir(parents=True, exist_ok=True)
            with self.lock:
                rec = [_public(r) for r in self.reconfigs]
                (d / "manager.json").write_text(json.dumps(
                    {"epoch": self.epoch, "reconfigs": rec, "history": self.history,
                     "counters": dict(self.counters), "lost_links": sorted(map(list, self.lost_links))},
                    indent=2))
                (d / "design.json").write_text(json.dumps(self.design, indent=2))


def _args(p):
    common_args(p)
    p.add_argument("--design", default=None, help="design.json (schema dcmg.design/1)")
    p.add_argument("--period", type=float, default=1e-3, help="control period h [s]")
    p.add_argument("--margin", type=int, default=50, help="activation tick margin [ticks]")
    p.add_argument("--threshold", type=float, default=0.05,
                   help="relative load change that triggers a re-design")
    p.add_argument("--lead-tau", type=float, default=LEAD_TAU,
                   help="[s] reference lead of a re-design: the line currents move to the new "
                        "equilibrium with this time constant instead of the lines' L/R (0: off)")
    p.add_argument("--load-settle-ticks", type=int, default=LOAD_SETTLE_TICKS,
                   help="a load change triggers a re-design once the loads have been steady this many "
                        f"plant ticks (a ramped load at its end; at most {LOAD_SETTLE_MAX_TICKS} ticks "
                        "after it began); 0: at once")
    p.add_argument("--stale-ticks", type=int, default=3, help="a share older than this is stale")
    p.add_argument("--redesign-initial", action="store_true",
                   help="re-choose the operating point for the initial load state")
    p.add_argument("--no-redesign", action="store_true", help="never re-design (fixed design)")
    p.add_argument("--out", default=None, help="write manager.json and the last design.json here")
    p.add_argument("--precompute-s", type=float, default=20.0,
                   help="[s] at start, before declaring itself alive, spent on the contingency table "
                        "(certified re-designs of every single contingency; the rest in the background)")
    p.add_argument("--contingencies", default="links",
                   help="the single contingencies certified before the manager declares itself alive: "
                        "comma-separated of links (a designed link lost), dgs (a DG gone or back), lines "
                        "(a line open or reclosed); 'none'")
    p.add_argument("--background", default="links,dgs,lines",
                   help="the single contingencies certified on the low-priority solver process after every "
                        "certified re-design (same names; 'none')")
    p.add_argument("--resume", action="store_true",
                   help=f"take over from {STATE_FILE} in --out if it exists (a restarted manager)")



def initial_design(scenario, path: str | None) -> dict:
    if path:
        return read_design(path)
    try:
        from codesign import pipeline  # type: ignore

        fn = getattr(pipeline, "design", None)
    except ImportError:
        fn = None
    if fn is None:
        raise SystemExit("dcmg manager: --design FILE is needed (codesign.pipeline.design is not available)")
    import msgspec

    d = fn(scenario)
    return d if isinstance(d, dict) else msgspec.to_builtins(d)



def run(ns) -> int:
    """Run with parsed arguments (`dcmg manager` calls this)."""
    sc = scenario_from_args(ns)
    d = initial_design(sc, ns.design)
    return Manager(sc, d, period=ns.period, margin=ns.margin, threshold=ns.threshold,
                   redesign_initial=ns.redesign_initial, auto_redesign=not ns.no_redesign,
                   stale_ticks=ns.stale_ticks, **zenoh_kw(ns), out=ns.out,
                   load_settle_ticks=getattr(ns, "load_settle_ticks", LOAD_SETTLE_TICKS),
                   lead_tau=getattr(ns, "lead_tau", LEAD_TAU),
                   resume=getattr(ns, "resume", False),
                   precompute_s=getattr(ns, "precompute_s", 20.0),
                   contingencies=_kinds(getattr(ns, "contingencies", "links")),
                   background=_kinds(getattr(ns, "background", "links,dgs,lines"))).run()


def _kinds(text: str) -> tuple:
    kinds = tuple(k for k in (x.strip() for x in text.split(",")) if k and k != "none")
    bad = [k for k in kinds if k not in ("links", "dgs", "lines")]
    if bad:
        raise SystemExit(f"dcmg manager: --contingencies = {text!r}: unknown {bad} (links, dgs, lines, none)")
    return kinds


add_parser, main = service_cli('manager', 'topology manager (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
