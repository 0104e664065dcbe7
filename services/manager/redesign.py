"""The manager's re-design: the immediate reaction, the certified re-design of a
configuration (:class:`Redesigner`, a table of certified gains keyed by the
configuration) and the linearised check of what the plant actually runs.  No Zenoh.

Configuration key ``(edges lost, DGs gone, lines open, n)``: the undirected edges
{i, j} the manager lost, the DGs without consensus (controller absent, tripped or
leaving), the open lines, and n = 0 when the band of the load estimate
(services/manager/estimate.py) lies inside the tight sector of the design's declared load
states (Design.load_states: what the certificate of the starting design covers), else
the number of the band among those added so far that holds the estimate's (each added
band is certified WIDEN times as wide in current as the estimate it was made for, so that
a later estimate near it, e.g. a load switched back, is covered without a new solve).  The manager never reads a
scenario's events or load parameters: only the grid, the design and its measurements.
"""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

from codesign.artifact import Covers, Design
from dcmg_model.schema import GridError

from ..records import ActualCheck

Key = tuple  # (edges, gone, open_l, nx)
WIDEN = 2.0  # a re-design certifies a load-current band this many times the estimate's


class RedesignInfo(msgspec.Struct, kw_only=True):
    """How the last re-design was made (Redesigner.last_info)."""

    method: str
    certified: bool
    covers: str
    solve_s: float = 0.0  # [s] spent now (0 for a table hit)
    table_solve_s: float | None = None  # [s] the solve behind a table entry
    actual: ActualCheck | None = None
    total_s: float = 0.0
    key: list | None = None


def held_commands(st, absent, u_hold, grid) -> dict:
    """{DG: held command [V]} of the DGs whose controller is gone (absent, not tripped):
    the plant holds their last command (zero-order hold), clipped as it applies it to
    [0, V_dc]; the operating point of the others takes each as the source (u, R_t) it is
    (dcmg_model.equilibrium.operating_point, held=).  Empty when no command is known."""
    if u_hold is None or len(u_hold) != len(st.tripped):
        return {}
    from dcmg_model.network import arrays as grid_arrays

    V_dc = grid_arrays(grid).V_dc
    return {int(j): float(min(max(u_hold[j], 0.0), V_dc[j])) for j in absent
            if not st.tripped[j] and math.isfinite(u_hold[j])}


def gone_of(st, absent) -> set[int]:
    """DGs out of the consensus: controller absent, tripped or leaving."""
    return {int(j) for j in absent} | {int(j) for j in np.nonzero(st.gone)[0]}


def present_operating_point(grid, st, absent=(), u_hold=None, V_fix=None):
    """The operating point of the manager's view `st` (per island when the open lines split
    the grid); V_fix {DG: V}: the nodes a synchronism check holds (services/manager/sync.py)."""
    from dcmg_model.equilibrium import operating_point

    return operating_point(grid, st.loads, st.closed, ~st.gone, held=held_commands(st, absent, u_hold, grid),
                           V_fix=V_fix or None)


def reaction(grid, st, last: Design, lost_links=(), absent=(), u_hold=None, V_fix=None) -> Design:
    """The re-design without codesign: the operating point of the manager's view `st` (the
    estimated loads, the breakers) with the gains of `last`, the lost links, those of gone DGs
    and those across islands of the closed lines removed (k_ij = 0), marked not re-certified
    (covers 'reaction') when a link was removed.  Raises GridError when there is no
    operating point."""
    from dcmg_model.islands import cross_pairs

    gone = gone_of(st, absent)
    k = np.asarray(last.global_.k, float)
    lost = list(lost_links) + [(i, j) for i, j in cross_pairs(grid, st.closed) if k[i, j] != 0.0]
    d = last.without_links(lost, gone) if (lost or gone) else last
    return d.with_equilibrium(present_operating_point(grid, st, absent, u_hold, V_fix))


class _HeldLaw:
    """The law as the plant runs it when some controllers are gone: the plant holds their
    last command u_j; `law` has them out of service (set_active: integrator and secondary
    state frozen, their consensus and secondary links dropped, as the live controllers drop
    an absent peer); every other DG runs `law`.  Everything else is the law's."""

    def __init__(self, law, held, u_hold):
        self.law, self.held, self.u_hold = law, np.asarray(held, int), np.asarray(u_hold, float)

    def __getattr__(self, name):  # S, V_r, kappa_eff, dv, ddelta, jac_delta, ...
        return getattr(self.law, name)

    def u(self, V, I_t, v, delta=None):
        u = np.array(self.law.u(V, I_t, v) if delta is None else self.law.u(V, I_t, v, delta), float)
        u[..., self.held] = self.u_hold[self.held]
        return u

    def jac(self):
        du, ddv = (np.array(m, float) for m in self.law.jac())
        du[self.held] = 0.0
        return du, ddv


def actual_check(grid, st, d: Design, held=(), u_hold=None) -> ActualCheck:
    """Linearised check of what the plant actually runs with design `d` (not a
    certificate): the manager's view `st` (the estimated loads as the equivalent ZIP load,
    the lines and tripped DGs), the DGs in `held` on their held command u_hold[j].  The
    largest real part of the eigenvalues [1/s] at that configuration's equilibrium (held
    and frozen states and the conserved modes of the secondary layer left out:
    dcmg_model.model.reduced), or why it was not computed."""
    from dcmg_model.model import ClosedLoop, reduced, steady_state
    from dcmg_model.network import arrays as grid_arrays

    N, L = grid.N, grid.L
    try:
        law = d.law(grid)
        held = [int(j) for j in held if not st.tripped[j]]
        act = ~st.tripped
        act[held] = False
        law.set_active(act)
        a = grid_arrays(grid)
        if held:
            if u_hold is None or len(u_hold) != N:
                return ActualCheck(note="held command unknown")
            law = _HeldLaw(law, held, u_hold)
        S = int(getattr(law, "S", 0))
        cl = ClosedLoop(a, st, law)
        from dcmg_model.model import dead_mask

        extra = dead_mask(grid, st, S)  # a de-energised island is not regulated
        extra[[2 * N + j for j in held]] = True  # the integrator of a gone controller
        if S:
            extra[[3 * N + L + j for j in held]] = True  # and its secondary state
        try:
            x = steady_state(grid, st, law, frozen=extra)
        except GridError:
            return ActualCheck(held=held, note="no equilibrium found")
        A_r, _ = reduced(cl.jac(0.0, x), law, st, frozen=extra)
        ev = np.linalg.eigvals(A_r)
        on = ~st.gone
        on[held] = False  # the sharing is among the DGs under control
        sh = x[N:2 * N][on] / a.P_n[on]
        spread = float(np.max(np.abs(sh - sh.mean())) / sh.mean()) if sh.size and sh.mean() > 0 else None
        return ActualCheck(max_real_eig=float(ev.real.max()), held=held, V_min=float(x[:N].min()),
                           V_max=float(x[:N].max()), sharing_spread=spread)
    except Exception as e:  # noqa: BLE001 - a check, reported, never fatal
        return ActualCheck(note=f"{type(e).__name__}: {e}")


class TableRow(msgspec.Struct):
    key: list  # [edges, gone, open lines]
    gains: Design
    solve_s: float


class TableFile(msgspec.Struct):
    signature: list
    table: list[TableRow]


CERTIFIED = "certified re-design (codesign.pipeline.redesign_without)"


MUST_CAP_FACTOR = 2.0  # precompute: the must-kinds past the budget, up to this x the budget (the
# launcher waits 60 s for every process: 2 x the default 20 s budget leaves the rest of the start)


class Redesigner:
    """Certified re-designs for the configuration the plant is in, kept in a table.

    Forbidden links: the lost edges {i, j} and every link of a gone DG; the grid: without
    the open lines; the load states: the starting design's declared ones
    (Design.load_states; the grid's nominal for an older file) plus the four states of
    the load estimate's band when the band leaves their sector.  The local gains K0 of
    the starting design are kept and re-certified per DG; the global stage (links, k_ij)
    and the certificate are re-run by one long-lived codesign Designer, whose cached
    problems (DPP parameters) serve every entry.  The starting configuration has the
    starting design's gains.  The operating point is always that of the estimate's point
    (estimate.equivalent_loads) with the breakers now.  The "loads" contingencies
    (`anticipate`) are the bands the declared states would have as estimates, as their
    union: certified ahead, they serve every estimate within the declared envelope.  Only
    `scenario.grid` and `scenario.name` are read.

    When the starting design is not certified (fixture gains) the re-design is
    :func:`reaction` (links removed, not re-certified): ``enabled`` is False.  Raises
    GridError (DesignError is one) when no certified design exists."""

    def __init__(self, scenario, design0: Design):
        from codesign.pipeline import designer_for

        from .estimate import declared_loads

        self.name = scenario.name
        self.grid = scenario.grid
        self.design0 = design0
        self.cache: dict[Key, tuple] = {}  # key -> (gains Design, solve_s, how)
        self.failed: dict[Key, str] = {}  # configurations without a certified design -> why
        self.extra: list = []  # estimates whose band leaves the declared sector (LoadEstimate)
        self.u_hold = None  # the plant's last applied commands (the held ones of gone controllers)
        self.V_fix: dict[int, float] = {}  # the nodes a synchronism check holds (sync.SyncCheck.fix)
        self.last_info: RedesignInfo | None = None
        self.n_solved = 0
        self._klock = threading.Lock()
        self.enabled = design0.certified
        self.declared = declared_loads(design0, self.grid)
        self._sector = None  # the declared states' tight sector (computed when first needed)
        self._inside: dict[int, tuple] = {}  # id(estimate) -> (estimate, inside?) of the latest estimates
        self.anticipated: list[int] = []  # the key numbers n of the declared states' bands (anticipate)
        # re-designs as the design in force was made (its execution, periods, local stage: Design.options)
        self.designer = designer_for(design0) if self.enabled else None

    # ------------------------------------------------------------ configurations
    def key(self, st, lost_links=(), absent=(), estimate=None) -> Key:
        """(edges lost, DGs gone, lines open, n): n = 0 when the estimate's band is inside the
        declared sector (or there is no estimate), else the number of the band added that
        holds it (a new one, WIDEN times as wide in current, when none does)."""
        from dcmg_model.islands import deenergised

        with self._klock:
            # a de-energised island (no DG in service) drops out of the certificate: its DGs are
            # not "gone" from an energised system, and its loads (shed) are not judged
            dead = deenergised(self.grid, np.asarray(st.closed, bool), ~np.asarray(st.tripped, bool))
            gone = tuple(sorted(j for j in gone_of(st, absent) if not dead[j]))
            edges = tuple(sorted({(min(int(i), int(j)), max(int(i), int(j))) for i, j in lost_links}))
            open_l = tuple(int(l) for l in np.nonzero(~np.asarray(st.closed, bool))[0])
            nx = 0
            if estimate is not None and self.enabled and not self.inside(estimate, dead):
                n = next((n for n, e in enumerate(self.extra)  # a band that holds it, not known to fail
                          if e.holds(estimate, dead) and (edges, gone, open_l, n + 1) not in self.failed), -1)
                if n < 0:  # certified for a current band WIDEN times the estimate's
                    self.extra.append(estimate.widened(WIDEN))
                    n = len(self.extra) - 1
                nx = n + 1
            return (edges, gone, open_l, nx)

    def anticipate(self, half, gamma_lo, gamma_hi) -> int:
        """Add the bands of the declared load states (estimate.declared_bands; `half` [A] the
        detection threshold per DG) as the "loads" contingencies, their union first (one
        certified design for every load state within the envelope, when it certifies);
        returns how many are new."""
        from .estimate import declared_bands, union_band

        if not self.enabled:
            return 0
        n0 = len(self.anticipated)
        bands = declared_bands(self.declared, self.grid.V_ref, half, gamma_lo, gamma_hi, WIDEN)
        for b in [union_band(bands)] + bands:
            if not self.inside(b) and not any(self.extra[n - 1].holds(b) for n in self.anticipated):
                self.extra.append(b)
                self.anticipated.append(len(self.extra))
        return len(self.anticipated) - n0

    def inside(self, estimate, dead=None) -> bool:
        """Whether the estimate's band lies inside the tight sector (errata 3) of the declared
        states, with their Y_A: then the starting certificate covers it.  The band's states
        are taken at their own operating points on the full grid; one without an operating
        point is not inside (its certified design then fails and says why).  The DGs of
        `dead` (de-energised islands) are not checked."""
        dead = np.zeros(self.grid.N, bool) if dead is None else np.asarray(dead, bool)
        hit = self._inside.get((id(estimate), dead.tobytes()))
        if hit is None or hit[0] is not estimate:
            from codesign.errormodel import declared_load_states, tight_sector
            from dcmg_model.equilibrium import operating_point
            from dcmg_model.schema import GridError as _GE

            if self._sector is None:
                self._sector = tight_sector(self.grid, declared_load_states(self._source((), 0)))
            sec, g = self._sector, self.grid
            ok = True
            for ld in estimate.states:
                if dead.any():  # a shed bus's estimate is meaningless: the declared load stands in for it
                    d0 = self.declared[0]
                    ld = type(ld)(*(np.where(dead, getattr(d0, f), getattr(ld, f)) for f in ("Y", "I", "P")))
                try:
                    V_r = operating_point(g, ld).V_r
                except _GE:
                    ok = False
                    break
                dY = ld.Y - sec.Y_A
                lo, hi = -dY + ld.P / (V_r * g.V_max), -dY + ld.P / (V_r * g.V_min)
                live = ~dead  # the loads of a de-energised island are shed: not in the certificate
                if np.any((lo < sec.a - 1e-12) & live) or np.any((hi > sec.b + 1e-12) & live):
                    ok = False
                    break
            if len(self._inside) >= 32:
                self._inside.pop(next(iter(self._inside)))
            hit = self._inside[(id(estimate), dead.tobytes())] = (estimate, ok)
        return hit[1]

    def _source(self, open_l, nx: int):
        """The re-design's source: the grid (less the open lines) and a timeline whose load
        states are the declared ones, then the band of estimate nx (1-based; 0: none)."""
        from dcmg_model.schema import LoadEvent, Scenario

        g = self.grid
        if open_l:
            g = msgspec.structs.replace(g, lines=[ln for l, ln in enumerate(g.lines) if l not in open_l])
        states = list(self.declared) + (list(self.extra[nx - 1].states) if nx else [])
        ev = []
        for n, ld in enumerate(states):  # each one a load state of the timeline, at t = n
            for i in range(self.grid.N):
                ev += [LoadEvent(float(n), i, "Z", value=max(float(ld.Y[i]), 0.0)),
                       LoadEvent(float(n), i, "I", value=max(float(ld.I[i]), 0.0)),
                       LoadEvent(float(n), i, "P", value=max(float(ld.P[i]), 0.0))]
        return Scenario(self.name, g, float(len(states)), ev, "manager re-design")

    def gains(self, key: Key, solve: bool = True):
        """(gains Design, solve_s, how) of a configuration: the starting design, the table,
        or a certified re-design now (solve=True; else None when not in the table)."""
        edges, gone, open_l, nx = key
        if not (edges or gone or open_l or nx):
            return self.design0, 0.0, "the starting design's gains"
        hit = self.cache.get(key)
        if hit is not None or not solve:
            return hit
        if key in self.failed:
            raise GridError(f"no certified design for this configuration: {self.failed[key]}")
        from codesign.pipeline import redesign_without

        ts = time.perf_counter()
        nd = redesign_without(self.designer, self._source(open_l, nx), lost_links=list(edges),
                              previous=self.design0, absent_dgs=list(gone))
        solve_s = time.perf_counter() - ts
        if open_l:  # the design keeps the full grid; open lines keep the starting design's indices
            it = iter(nd.lines)
            nd = msgspec.structs.replace(nd, grid=self.design0.grid, lines=[
                self.design0.lines[l] if l in open_l else next(it) for l in range(self.grid.L)])
        est = msgspec.structs.replace(self.extra[nx - 1].band, states=len(self.extra[nx - 1].states)) if nx else None
        cov = Covers(basis="redesign", forbidden_edges=[list(e) for e in edges], gone_dgs=list(gone),
                     open_lines=[self.grid.lines[l].name for l in open_l], estimate=est)
        nd = msgspec.structs.replace(nd, certificate=msgspec.structs.replace(nd.certificate, covers=cov))
        self.n_solved += 1
        self.cache[key] = (nd, solve_s, CERTIFIED)
        return self.cache[key]

    def neighbours(self, key: Key, kinds=("links", "dgs", "lines")) -> list:
        """The single contingencies of a configuration: each line outage that splits the grid
        or an island ("splits", first: the most severe), each designed link lost ("links"),
        each DG gone or back ("dgs"), each line open or reclosed ("lines"), the loads at each
        declared state ("loads": the anticipated bands)."""
        edges, gone, open_l, nx = key
        base = self.gains(key, solve=False)
        out = []
        if "splits" in kinds:  # the line outages that split the grid (or split an island), first
            from dcmg_model.islands import labels

            closed = np.ones(self.grid.L, bool)
            closed[list(open_l)] = False
            n0 = labels(self.grid, closed).max()
            for l in range(self.grid.L):
                if closed[l]:
                    closed[l] = False
                    if labels(self.grid, closed).max() > n0:
                        out.append((edges, gone, tuple(sorted({*open_l, l})), nx))
                    closed[l] = True
        if base is not None and "links" in kinds:
            und = sorted({(min(i, j), max(i, j)) for i, j in base[0].global_.links})
            out += [(tuple(sorted({*edges, e})), gone, open_l, nx) for e in und if e not in edges]
        if "dgs" in kinds:
            out += [(edges, tuple(sorted({*gone, j})), open_l, nx) for j in range(self.grid.N) if j not in gone]
            out += [(edges, tuple(j for j in gone if j != g), open_l, nx) for g in gone]
        if "lines" in kinds:
            out += [(edges, gone, tuple(sorted({*open_l, l})), nx) for l in range(self.grid.L) if l not in open_l]
            out += [(edges, gone, tuple(l for l in open_l if l != o), nx) for o in open_l]
        if "loads" in kinds:
            out += [(edges, gone, open_l, n) for n in self.anticipated if n != nx]
        return out

    def precompute(self, key: Key, budget_s: float | None = None, pause=None, solve=None,
                   kinds=("links", "dgs", "lines"), must=()) -> dict:
        """Fill the table for `key` and its single contingencies; stops after budget_s [s]
        or when pause() is true, except for the contingencies of the kinds in `must` (the
        splits: an island must get its certified design at once), which are finished past
        the budget (up to MUST_CAP_FACTOR x budget_s: a slow machine is not a hang).
        solve(key) -> (gains, solve_s, how): where the SDPs run (default: here; the manager
        passes its solver process).  Returns counts."""
        t0 = time.perf_counter()
        done = failed = 0
        solve = solve or self.gains
        known = lambda k: k in self.cache or k in self.failed  # noqa: E731
        needed = {key, *self.neighbours(key, tuple(k for k in kinds if k in must))} if must else set()
        todo = [] if (self.gains(key, solve=False) is not None or key in self.failed) else [key]
        if not todo:
            todo = [k for k in self.neighbours(key, kinds) if not known(k)]
        n = 0
        while n < len(todo):
            el = time.perf_counter() - t0
            over = budget_s is not None and el > budget_s
            capped = over and budget_s > 0 and el > MUST_CAP_FACTOR * budget_s
            if (over and (todo[n] not in needed or capped)) or (pause and pause()):
                break
            k = todo[n]
            n += 1
            if known(k):
                continue
            try:
                self.cache[k] = solve(k)
                done += 1
            except Exception as e:  # noqa: BLE001 - no certified design for it: solved when it occurs
                self.failed[k] = f"{type(e).__name__}: {e}"
                failed += 1
            if k == key:
                todo += [x for x in self.neighbours(key, kinds) if not known(x)]
        left = len([k for k in todo if not known(k)])
        return {"solved": done, "failed": failed, "left": left, "s": time.perf_counter() - t0,
                "table": len(self.cache)}

    def _signature(self) -> list:
        return [self.design0.global_.k, [e.K0 for e in self.design0.local],
                [self.extra[n - 1].band.I_hi for n in self.anticipated]]

    def save_table(self, path) -> int:
        """The table's entries for the declared states and their anticipated bands (JSON,
        written atomically; a measured band's entries are not kept)."""
        keep = {0, *self.anticipated}
        rows = [TableRow(key=[list(map(list, k[0])), list(k[1]), list(k[2]), k[3]], gains=g, solve_s=sv)
                for k, (g, sv, _) in list(self.cache.items()) if k[3] in keep]
        p = Path(path)
        tmp = p.with_name(p.name + ".tmp")
        tmp.write_bytes(msgspec.json.encode(TableFile(self._signature(), rows)))
        tmp.replace(p)
        return len(rows)

    def load_table(self, path) -> int:
        """Entries saved by a manager of the same starting design (a restarted one)."""
        p = Path(path)
        if not p.exists():
            return 0
        try:
            doc = msgspec.json.decode(p.read_bytes(), type=TableFile)
        except (OSError, msgspec.DecodeError, msgspec.ValidationError):
            return 0
        if doc.signature != self._signature():
            return 0
        for r in doc.table:
            e, g_, o, *n = r.key  # (a file without n: the declared states)
            self.cache[(tuple(tuple(x) for x in e), tuple(g_), tuple(o), int(n[0]) if n else 0)] = (
                r.gains, r.solve_s, CERTIFIED)
        return len(doc.table)

    # ------------------------------------------------------------ the re-design
    def __call__(self, grid, st, last: Design, lost_links=(), absent=(), estimate=None) -> Design:
        """The design for the manager's view `st` (estimated loads, breakers) with
        `lost_links` lost and the controllers of `absent` gone, covering `estimate` (the
        LoadEstimate `st` was made from; None: the declared states only): certified from
        the table (or solved now), at the operating point of `st`; `last_info` says how.
        Without a certified starting design: reaction()."""
        t0 = time.perf_counter()
        if not self.enabled:
            # the starting design less what is lost or gone now (every design of this mode is one:
            # a restored link comes back with its starting gain, docs/drills.md "Restored links")
            d = reaction(grid, st, self.design0, lost_links, absent, self.u_hold, self.V_fix)
            info = RedesignInfo(method="links removed by the manager" if (lost_links or absent) else "gains kept",
                                certified=d.certified, covers=d.certificate.covers.text())
        else:
            key = self.key(st, lost_links, absent, estimate)
            cached = key in self.cache
            g, solve_s, how = self.gains(key)
            d = g.with_equilibrium(present_operating_point(grid, st, absent, self.u_hold, self.V_fix))
            if estimate is not None and key[3] == 0:  # the starting sector covers the band
                cov = msgspec.structs.replace(d.certificate.covers,
                                              estimate=msgspec.structs.replace(estimate.band, states=0))
                d = msgspec.structs.replace(d, certificate=msgspec.structs.replace(d.certificate, covers=cov))
            info = RedesignInfo(method=how + (" from the contingency table" if cached else ""),
                                certified=d.certified, covers=d.certificate.covers.text(),
                                solve_s=0.0 if cached else solve_s, table_solve_s=solve_s,
                                key=[list(map(list, key[0])), list(key[1]), list(key[2]), key[3]])
        info.actual = actual_check(grid, st, d, [j for j in absent if not st.tripped[j]], self.u_hold)
        info.total_s = time.perf_counter() - t0
        self.last_info = info
        return d


class SolverProcess:
    """The certified re-designs of a running manager, in a process of its own at a low
    CPU priority (nice 10): the SDPs never compete with the control loop's processes nor
    hold the manager's GIL.  Forked at start (before the manager has a Zenoh session or
    threads) from the Redesigner it serves, whose long-lived Designer (and its cached
    problems) lives on in the child; it dies with the manager (PDEATHSIG)."""

    def __init__(self, rd: Redesigner, nice: int = 10):
        import multiprocessing as mp

        ctx = mp.get_context("fork")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_solver_main, args=(rd, child, nice), name="dcmg-certify", daemon=True)
        self.proc.start()
        child.close()
        self.rd = rd
        self.lock = threading.Lock()

    def solve(self, key: Key):
        """(gains, solve_s, how) of a configuration; raises GridError when it has none."""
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


def _solver_main(rd: Redesigner, conn, nice: int):
    import os

    from ..runtime import set_pdeathsig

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
