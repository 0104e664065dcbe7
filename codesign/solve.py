"""One place that calls the solver (CLARABEL) and survives its failures.

Clarabel's chordal decomposition makes the large sparse LMIs tractable (a 16-DG certificate
takes seconds with it, minutes without), but its clique-merge step can panic on some
sparsity patterns (a Rust panic surfaces as a BaseException); the solve is then repeated
with the parent-child merge and, last, without decomposition.  Returns the status string;
never raises for a solver failure.
"""

from __future__ import annotations

import cvxpy as cp

ATTEMPTS = ({}, {"chordal_decomposition_merge_method": "parent_child"}, {"chordal_decomposition_enable": False})


TIME_LIMIT = 300.0  # [s] per attempt; a solve past it returns status 'user_limit' / solver_error


def solve(prob: cp.Problem, **settings) -> str:
    last = "solver_error"
    settings.setdefault("time_limit", TIME_LIMIT)
    for n, extra in enumerate(ATTEMPTS):
        if n == len(ATTEMPTS) - 1:  # without decomposition a large LMI takes minutes: cap it
            settings = {**settings, "time_limit": min(settings["time_limit"], 60.0)}
        try:
            prob.solve(solver=cp.CLARABEL, **{**settings, **extra})
            return prob.status
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as e:  # cvxpy SolverError or a pyo3 PanicException from the solver
            last = f"solver_error: {type(e).__name__}: {str(e)[:120]}"
    return last
