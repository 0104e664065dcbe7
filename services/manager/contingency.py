"""The manager's contingency table, kept filled on a background thread.

The only thread that solves SDPs while the system runs (through the forked
:class:`~.redesign.SolverProcess`): first the certified re-design the worker asked for
(a configuration not in the table: the worker has reacted at once with an uncertified
design), then the single contingencies of the configuration in force; it yields
between two solves whenever the worker has a re-design to make.  A finished request
goes back to the worker as a :class:`CertDone` (or :class:`CertFailed`) event.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgspec

from ..runtime import log

TABLE_FILE = "contingencies.json"  # in --out: the certified designs of the contingency table


class CertRequest(msgspec.Struct, kw_only=True):
    """A configuration to certify, and the triggers that wait for it (their clocks)."""

    key: tuple
    trigger: int
    reason: str
    t_trig: float
    tick_trig: int | None
    also: dict[int, float] = {}  # earlier triggers answered by the same certified design


class CertDone(msgspec.Struct):
    req: CertRequest
    solve_s: float
    current: bool  # still the configuration in force when it finished


class CertFailed(msgspec.Struct):
    req: CertRequest
    why: str


class Contingencies:
    """The table's background filler (see module doc).  `config_key()` gives the key of
    the configuration in force; `post(event)` hands a result to the worker; `busy()`
    is true while the worker has work (the filler pauses)."""

    def __init__(self, rd, solver, kinds, config_key, post, busy, counters, out=None, name="manager"):
        self.rd, self.solver, self.kinds = rd, solver, tuple(kinds)
        self.config_key, self.post, self.busy = config_key, post, busy
        self.counters, self.out, self.name = counters, out, name
        self.wake = threading.Event()
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.request: CertRequest | None = None  # taken by the thread
        self.thread: threading.Thread | None = None

    def fill(self, budget_s=None, pause=None, solve=None, kinds=None, key=None, must=()) -> dict:
        """Fill the table for the configuration in force, or `key` (see Redesigner.precompute;
        `must`: kinds finished past the budget); saved."""
        r = self.rd.precompute(self.config_key() if key is None else key, budget_s=budget_s, pause=pause,
                               solve=solve, kinds=self.kinds if kinds is None else kinds, must=must)
        self.counters["contingencies_solved"] += r["solved"]
        if self.out and r["solved"]:
            try:
                Path(self.out).mkdir(parents=True, exist_ok=True)
                self.rd.save_table(Path(self.out) / TABLE_FILE)
            except OSError as e:
                log(self.name, f"could not save the contingency table: {e}", "warning")
        return r

    def ask(self, req: CertRequest) -> None:
        """Certify `req` next; a request not taken yet is superseded (its triggers carried)."""
        with self.lock:
            old = self.request
            if old is not None:
                req.also = {**req.also, **old.also, old.trigger: old.t_trig}
            self.request = req
        self.wake.set()

    def pending(self) -> bool:
        return self.request is not None

    def start(self) -> None:
        self.thread = threading.Thread(target=self._run, name="contingencies", daemon=True)
        self.thread.start()
        self.wake.set()

    def close(self, timeout: float = 4.0) -> None:
        self.stop.set()
        self.wake.set()
        if self.thread is not None and self.thread.is_alive():
            self.thread.join(timeout)

    def _run(self) -> None:
        rd = self.rd
        pause = lambda: self.busy() or self.stop.is_set() or self.request is not None  # noqa: E731
        while not self.stop.is_set():
            if not self.wake.wait(0.2):
                continue
            self.wake.clear()
            with self.lock:
                req, self.request = self.request, None
            if req is not None:
                t0 = time.monotonic()
                try:
                    if req.key not in rd.cache:
                        rd.cache[req.key] = self.solver.solve(req.key)
                except Exception as e:  # noqa: BLE001 - no certified design: say so, keep the reaction
                    rd.failed[req.key] = f"{type(e).__name__}: {e}"
                    self.post(CertFailed(req, f"{type(e).__name__}: {e}"))
                    self.wake.set()
                    continue
                self.post(CertDone(req, time.monotonic() - t0, self.config_key() == req.key))
                self.wake.set()  # then the contingencies
                continue
            try:
                r = self.fill(pause=pause, solve=self.solver.solve)
            except Exception as e:  # noqa: BLE001 - the table is an optimisation; report and go on
                log(self.name, f"contingency precomputation failed: {type(e).__name__}: {e}", "warning")
                continue
            if r["solved"] or r["failed"]:
                log(self.name, "contingency table: {solved} more certified re-designs in {s:.1f} s "
                               "({table} in the table, {left} left)".format(**r))
            if r["left"]:
                if not r["solved"]:
                    time.sleep(0.05)  # paused: a re-design is being made
                self.wake.set()
