"""One place that calls the solver (CLARABEL) and survives its failures.

Clarabel's chordal decomposition makes the large sparse LMIs tractable (a 16-DG certificate
takes seconds with it, minutes without), but its clique-merge step can panic on some
sparsity patterns (a Rust panic surfaces as a BaseException) or hang (see ATTEMPTS); the
solve uses the parent-child merge, is repeated without merging and, last, without
decomposition.  Returns the status string; never raises for a solver failure.
"""

from __future__ import annotations

import threading

import cvxpy as cp
import cvxpy.settings as _s
from cvxpy.reductions.solvers.conic_solvers.clarabel_conif import CLARABEL

# Clarabel 0.11's default clique merge ('clique_graph') can also HANG in its setup (no panic, no
# time limit, memory growing past 4 GB): measured on the robust analysis LMI of a 32-DG random
# grid with k = 0 (block-sparse along the lines); 'parent_child' and 'none' solve it in 0.8 s
# and cost about the same elsewhere.  So the merge is 'parent_child' first, 'none' next, and
# last no decomposition (capped); clique_graph is never used.
ATTEMPTS = ({"chordal_decomposition_merge_method": "parent_child"}, {"chordal_decomposition_merge_method": "none"},
            {"chordal_decomposition_enable": False})


# Settings for a first, cheaper attempt at a certificate LMI whose validity is decided afterwards
# in numpy from the returned numbers (smallest eigenvalue of the certified matrix > 0, every
# storage block > 0, zero slack): the problems are pre-scaled (errata 10), so Clarabel's own
# equilibration is not needed, and a gap/feasibility tolerance of 1e-6 against the LMI margin
# eps = 1e-3 cannot turn an infeasible matrix into a positive definite one.  A failed attempt is
# repeated with the defaults by the caller.  One solver thread (Clarabel's default faer KKT solver
# takes 2): on the 2 shared cores a second thread mostly waits (N = 32 analysis LMI, 5 alternating
# repeats at load ~8: median 3.0 s with 1 thread, 3.9 s with 2, 4.9 s with the default).
FAST = {"equilibrate_enable": False, "tol_gap_abs": 1e-6, "tol_gap_rel": 1e-6, "tol_feas": 1e-6, "max_threads": 1}

TIME_LIMIT = 300.0  # [s] per attempt; a solve past it returns status 'user_limit' / solver_error


class _NonzeroClarabel(CLARABEL):
    """Clarabel on the problem data without its explicit zeros.

    cvxpy keeps the sparsity pattern of a DPP problem fixed (every entry a Parameter can
    reach is stored, zero or not), and Clarabel's chordal decomposition reads its sparsity
    from that pattern.  An LMI built for a superset of the consensus pattern (every allowed
    link, the absent ones Parameter values 0: one problem for every forbidden-link pattern)
    would be decomposed as if dense (2.5x the solve time on an 8-DG grid).  Dropping the
    explicit zeros hands Clarabel exactly the data of the problem built for the actual
    pattern (measured: the same solution to the last bit)."""

    def name(self):
        return "CLARABEL_NONZERO"

    def solve_via_data(self, data, warm_start: bool, verbose: bool, solver_opts, solver_cache=None):
        A = data[_s.A].copy()
        A.eliminate_zeros()
        return super().solve_via_data({**data, _s.A: A}, warm_start, verbose, solver_opts, solver_cache)


NONZERO_CLARABEL = _NonzeroClarabel()

_state = threading.local()


class cold_starts:
    """Context manager: every solve inside (this thread) starts Clarabel afresh.

    cvxpy's default (warm_start=True) hands a re-solved problem to the Clarabel solver object
    of its previous solve when the sparsity allows (``update``), which keeps that solve's
    equilibration: the result of a solve then depends, to within the tolerances, on what was
    solved before.  Inside this context each solve depends only on its own data, so a
    long-lived Designer gives a contingency exactly the numbers a fresh one gives (the memos
    of exact inputs keep cold and warm answers apart, see :func:`cold`)."""

    def __enter__(self):
        self.saved = cold()
        _state.cold = True
        return self

    def __exit__(self, *exc):
        _state.cold = self.saved
        return False


def forget_solvers(*probs) -> None:
    """Drop the Clarabel solver objects cvxpy keeps for warm starts (problem._solver_cache):
    they cannot be pickled, and a cold start needs none (the DPP canonicalisation stays)."""
    for prob in probs:
        if prob is not None:
            prob._solver_cache = {}


def cold() -> bool:
    """True inside :class:`cold_starts` (part of the memo keys of exact inputs)."""
    return getattr(_state, "cold", False)


def solve(prob: cp.Problem, nonzero_only: bool = False, **settings) -> str:
    """Solve with Clarabel (the attempts above); nonzero_only: without the explicit zeros of
    the problem data (:class:`_NonzeroClarabel`; for problems built on a superset pattern)."""
    last = "solver_error"
    settings.setdefault("time_limit", TIME_LIMIT)
    solver = NONZERO_CLARABEL if nonzero_only else cp.CLARABEL
    for n, extra in enumerate(ATTEMPTS):
        if n == len(ATTEMPTS) - 1:  # without decomposition a large LMI takes minutes: cap it
            settings = {**settings, "time_limit": min(settings["time_limit"], 60.0)}
        try:
            prob.solve(solver=solver, warm_start=not cold(), **{**settings, **extra})
            return prob.status
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as e:  # cvxpy SolverError or a pyo3 PanicException from the solver
            last = f"solver_error: {type(e).__name__}: {str(e)[:120]}"
    return last


# ------------------------------------------------------------------ BLAS threads
# The design's dense linear algebra (eigenvalues, Lyapunov equations of the 3N+L closed loop,
# cvxpy's canonicalisation) works on matrices of a few hundred rows, where a multi-threaded
# OpenBLAS gains little and, on a small shared machine, loses a lot: measured on the 2 shared
# cores with load ~4, np.linalg.eigvals of a 140 x 140 matrix took 0.53 s with OpenBLAS's
# default threads and 0.007 s with one thread.  ``blas_threads(1)`` sets every OpenBLAS
# loaded in the process (numpy's and scipy's copies) to n threads and restores them on exit.
_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads", "openblas_set_num_threads64_",
            "openblas_set_num_threads")
_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads", "openblas_get_num_threads64_",
            "openblas_get_num_threads")
_blas_libs = None


def _openblas_libs():
    """(get, set) ctypes functions of each OpenBLAS loaded in this process (Linux; else none)."""
    global _blas_libs
    import ctypes
    found = []
    try:
        paths = sorted({ln.split()[-1] for ln in open("/proc/self/maps") if "openblas" in ln.lower()
                        and ln.split()[-1].startswith("/")})
    except OSError:
        paths = []
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        get = next((getattr(lib, g) for g in _GETTERS if hasattr(lib, g)), None)
        put = next((getattr(lib, s) for s in _SETTERS if hasattr(lib, s)), None)
        if get is not None and put is not None:
            get.restype = ctypes.c_int
            found.append((get, put))
    if _blas_libs is None or len(found) > len(_blas_libs):
        _blas_libs = found
    return _blas_libs


class blas_threads:
    """Context manager: OpenBLAS threads = n inside (see above); nests; no-op without OpenBLAS."""

    def __init__(self, n: int = 1):
        self.n = int(n)
        self.saved = []

    def __enter__(self):
        import ctypes
        self.saved = []
        for get, put in _openblas_libs():
            try:
                self.saved.append((put, int(get())))
                put(ctypes.c_int(self.n))
            except Exception:  # a foreign symbol signature: leave that library alone
                pass
        return self

    def __exit__(self, *exc):
        import ctypes
        for put, n in reversed(self.saved):
            try:
                put(ctypes.c_int(n))
            except Exception:
                pass
        return False
